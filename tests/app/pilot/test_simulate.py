"""``wand-teleop simulate`` end to end: a real SQLite file with every target reached."""

from __future__ import annotations

import contextlib
import io
import signal
import sqlite3
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.cli import main
from app.data.storage import Store
from app.errors import StorageError
from app.experiment.design import paper_design_text
from app.experiment.mapping import Mode
from app.pilot.simulate import (
    DEFAULT_CONTROL_PERIOD_S,
    merge_database,
    participant_label,
    protocol_trials,
    simulated_answers,
)

TARGETS = 2  # 1 outer + 1 centre per trial keeps the whole protocol to ~3 simulated minutes


def simulate(tmp: Path, *extra: str) -> tuple[int, Path]:
    db = tmp / "study.sqlite"
    argv = ["simulate", "--seed", "1", "--db", str(db), "--targets", str(TARGETS), "--no-progress"]
    return main([*argv, *extra]), db


@pytest.fixture(scope="module")
def one_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code, db = simulate(tmp_path_factory.mktemp("one"), "--participants", "1")
    assert code == 0
    return db, out.getvalue()


@pytest.fixture(scope="module")
def one_participant(one_run: tuple[Path, str]) -> Path:
    return one_run[0]


def target_times(db: Path) -> list[tuple[str, str, int, int, float]]:
    with sqlite3.connect(db) as conn:
        rows = conn.execute(
            "SELECT p.label, tr.mode, tr.trial_number, tg.target_index, "
            "tg.t_reached - tg.t_shown FROM targets tg JOIN trials tr ON tg.trial_id = tr.id "
            "JOIN sessions s ON tr.session_id = s.id "
            "JOIN participants p ON s.participant_id = p.id "
            "ORDER BY p.label, tr.id, tg.target_index"
        ).fetchall()
    return [tuple(r) for r in rows]


def test_whole_protocol_is_recorded_with_every_target_reached(
    one_participant: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with Store(one_participant) as store:
        (participant,) = store.participants()
        assert participant.label == "S01" and participant.simulated
        assert (
            participant.params is not None and participant.params["questionnaires"] == "simulated"
        )
        (session,) = store.sessions()
        assert session.control_period_s == DEFAULT_CONTROL_PERIOD_S == 0.01
        assert session.sample_rate_hz == 100.0
        trials = store.trials(session.id)
        assert len(trials) == 14 and all(t.completed for t in trials)
        assert [(t.mode, t.trial_number, t.feedback) for t in trials[:7]] == [
            ("direct", n, n not in (4, 6)) for n in range(1, 8)
        ]
        assert {t.mode for t in trials[7:]} == {"wand"}
        targets = store.targets()
        assert len(targets) == 14 * TARGETS
        for target in targets:
            assert target.t_reached is not None and target.t_shown is not None
            assert target.t_reached - target.t_shown >= 1.0  # the dwell alone is 1 s
        # Samples at 100 Hz over each trial.
        for trial in (trials[0], trials[-1]):
            n = store.sample_count([trial.id])
            assert trial.t_end is not None
            assert n == pytest.approx((trial.t_end - trial.t_start) * 100, abs=2)
        kinds = {e.kind for e in store.events(session.id)}
        assert {"trial_started", "trial_ended", "target_shown", "target_reached"} <= kinds
        answers = store.questionnaires(participant.id)
        assert sorted((q.mode, q.feedback) for q in answers) == [
            ("direct", False),
            ("direct", True),
            ("wand", False),
            ("wand", True),
        ]
        assert all(-3 <= a <= 3 for q in answers for a in q.answers)


def test_default_control_period_gives_the_times_of_1_ms() -> None:
    # simulate's coarser period must not change the results: one trial of 10 targets per mode,
    # the same participant, at serve's 1 ms and at the default (benchmarks/study.py: 2 trials
    # of 30 targets, with and without feedback).
    fine = protocol_trials(0.001, [1], 10)
    coarse = protocol_trials(DEFAULT_CONTROL_PERIOD_S, [1], 10)
    for results in (fine, coarse):
        assert [(r.mode, r.target_index) for r in results] == [
            (mode, k) for mode in (Mode.DIRECT, Mode.WAND) for k in range(10)
        ]
    for mode in (Mode.DIRECT, Mode.WAND):
        a = statistics.median(r.time_s for r in fine if r.mode is mode)
        b = statistics.median(r.time_s for r in coarse if r.mode is mode)
        assert abs(b - a) / a < 0.02, (mode, a, b)


def test_a_long_wand_without_feedback_is_piloted_to_the_end(tmp_path: Path) -> None:
    """A 0.6 m wand: the feedback-removed trials put the desired pose where the Gen3's joint_6
    reaches its margin, and the clamp there once ran the robot away from it (up to 40 cm): the
    participant, seeing only the robot, retreated 25 times and trial 4 timed out. Two
    participants now finish every trial with every target reached."""
    text = paper_design_text()
    assert "params = { wand_length_m = 0.45 }" in text
    design = tmp_path / "long_wand.toml"
    design.write_text(text.replace("wand_length_m = 0.45", "wand_length_m = 0.6"), "utf-8")
    with contextlib.redirect_stdout(io.StringIO()):
        code, db = simulate(tmp_path, "--participants", "2", "--design", str(design))
    assert code == 0
    times = target_times(db)
    trials_per_participant = 14
    assert len(times) == 2 * trials_per_participant * TARGETS
    assert all(t is not None and t > 0 for *_, t in times)


def test_parallel_jobs_give_the_same_results(one_participant: Path, tmp_path: Path) -> None:
    code, db = simulate(tmp_path, "--participants", "2", "--jobs", "2")
    assert code == 0
    times = target_times(db)
    assert {r[0] for r in times} == {"S01", "S02"} and len(times) == 2 * 14 * TARGETS
    # S01 is the same simulated person whether run alone or in a worker process.
    assert [r for r in times if r[0] == "S01"] == target_times(one_participant)
    with Store(db) as store:
        assert len(store.sessions()) == 2 and all(t.completed for t in store.trials())
        assert len(store.questionnaires()) == 8


def test_summary_is_printed(one_run: tuple[Path, str]) -> None:
    out = one_run[1]
    assert "targets reached: 28/28" in out
    assert "median time per target" in out
    rows = [line for line in out.splitlines() if line.strip()[:1].isdigit() and "|" in line]
    assert [int(r.split("|")[0]) for r in rows] == [1, 2, 3, 4, 5, 6, 7]
    assert all("*" in r for r in rows if r.split("|")[0].strip() in ("4", "6"))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--participants", "0"], "--participants"),
        (["--targets", "3"], "--targets"),
        (["--robot", "kuka"], "--robot"),
        (["--jobs", "0"], "--jobs"),
        (["--control-period", "-1"], "--control-period"),
        (["--sample-rate", "1000"], "--sample-rate"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    code, db = simulate(tmp_path, *args)
    assert code == 2
    assert message in capsys.readouterr().err
    assert not db.exists()


def test_existing_participants_are_not_overwritten(
    one_participant: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["simulate", "--participants", "1", "--db", str(one_participant), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "already has participants S01" in err and "--first-index 1" in err


def test_simulated_answers_follow_the_documented_rule_and_read_no_times() -> None:
    import inspect

    # The rule takes no measured result at all: it cannot build a feedback effect in.
    assert list(inspect.signature(simulated_answers).parameters) == ["mode", "feedback", "seed"]
    for seed in range(30):
        answers = {
            (mode, fb): simulated_answers(mode, fb, seed)
            for mode in (Mode.DIRECT, Mode.WAND)
            for fb in (True, False)
        }
        assert all(-3 <= a <= 3 for values in answers.values() for a in values)
        # Every condition is the participant's attitude +-1: effort answers (q1, q2) mirror the
        # positive ones (q3-q6), and no two conditions differ by more than the noise.
        for values in answers.values():
            assert max(values[2:]) - min(values[2:]) <= 2
            assert abs(values[0] + values[2]) <= 2
        q3 = [values[2] for values in answers.values()]
        assert max(q3) - min(q3) <= 2
    assert simulated_answers(Mode.DIRECT, True, 3) == simulated_answers(Mode.DIRECT, True, 3)
    # Each mode its own noise: Scaled and Velocity answered as Direct (a third of a hybrid
    # design's comparisons read "all paired differences are zero").
    for seed in range(3):
        by_mode = {m: [simulated_answers(m, fb, seed) for fb in (True, False)] for m in Mode}
        assert len({tuple(v) for v in by_mode.values()}) == len(Mode), seed
    # The paper's two modes keep the answers they always had (their draws are unchanged).
    assert simulated_answers(Mode.WAND, False, 0) == (-1, -3, 3, 1, 2, 3)
    assert simulated_answers(Mode.DIRECT, True, 0) == (-3, -2, 1, 2, 2, 1)
    assert participant_label(0) == "S01" and participant_label(19) == "S20"


def test_merge_refuses_a_table_it_does_not_know(tmp_path: Path) -> None:
    source, target = tmp_path / "source.sqlite", tmp_path / "target.sqlite"
    Store(source).close()
    with sqlite3.connect(source) as conn:
        conn.execute("CREATE TABLE calibrations(id INTEGER PRIMARY KEY, session_id INTEGER)")
    with pytest.raises(StorageError, match="calibrations"):
        merge_database(source, target)
    with Store(target) as store:
        assert store.participants() == []  # nothing half-merged


def test_a_bad_design_exits_2_naming_the_file_and_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.experiment.design import paper_design_text

    bad = tmp_path / "bad.toml"
    bad.write_text(paper_design_text().replace("dwell_s = 1.0", "dwell = 1.0"))
    code, db = simulate(tmp_path, "--design", str(bad))
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"wand-teleop simulate: error: {bad}: tolerances.dwell: unknown key")
    assert len(err.splitlines()) == 1 and not db.exists()


def _completed(db: Path) -> dict[str, int]:
    """Completed trials per participant label, read while the pilot may be writing."""
    if not db.exists():
        return {}
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
        try:
            rows = conn.execute(
                "SELECT p.label, count(t.id) FROM participants p "
                "JOIN sessions s ON s.participant_id = p.id "
                "LEFT JOIN trials t ON t.session_id = s.id AND t.completed = 1 GROUP BY p.id"
            ).fetchall()
        except sqlite3.OperationalError:  # the schema not there yet
            return {}
    return {str(label): int(n) for label, n in rows}


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_ctrl_c_keeps_the_participants_done_and_says_so(tmp_path: Path, jobs: str) -> None:
    """Ctrl-C once a participant is in: one line (it was a traceback) saying what is kept and
    how to go on; the participants done stay, nothing is left open. With --jobs 2 the
    participants merge as they finish (all were lost: they merged only at the end)."""
    db = tmp_path / "study.sqlite"
    cmd = [
        sys.executable, "-m", "app.cli", "simulate", "--seed", "1", "--db", str(db),
        "--targets", str(TARGETS), "--participants", "6", "--jobs", jobs, "--no-progress",
    ]  # fmt: skip
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not any(n >= 14 for n in _completed(db).values()):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "no participant finished"
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, (out, err)
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"wand-teleop simulate: interrupted; {db} keeps "), err
    assert "to add the rest: --first-index" in last
    done = _completed(db)
    whole = sorted(label for label, n in done.items() if n == 14)
    assert whole and whole == [f"S{i:02d}" for i in range(1, len(whole) + 1)]
    assert f"complete ({', '.join(whole)})" in last
    with contextlib.closing(sqlite3.connect(db)) as conn:
        assert conn.execute("SELECT count(*) FROM trials WHERE t_end IS NULL").fetchone()[0] == 0
        open_sessions = "SELECT count(*) FROM sessions WHERE ended_wall IS NULL"
        assert conn.execute(open_sessions).fetchone()[0] == 0
    assert not list(tmp_path.glob("wand-simulate-*"))  # the workers' files are gone


def test_a_database_that_cannot_be_opened_is_refused_before_the_run(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """One line and exit 2 before anything runs (it was exit 1 after the targets' report)."""
    code = main(["simulate", "--db", "/proc/wand-teleop.sqlite", "--participants", "1",
                 "--targets", str(TARGETS), "--no-progress"])  # fmt: skip
    said = capsys.readouterr()
    assert code == 2 and said.out == ""
    assert said.err.strip() == (
        "wand-teleop simulate: error: /proc/wand-teleop.sqlite: cannot open the study database "
        "(unable to open database file)"
    )
