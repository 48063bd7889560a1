"""``wand-teleop sweep``: a 2-worker LocalCluster on this machine writes the same rows as the
serial run, the report is one self-contained page, bad arguments exit 2."""

from __future__ import annotations

import argparse
import os
import re
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import pytest

from app.cli import main
from app.errors import WandError
from app.experiment.design import load_design, parse_design
from app.pilot.simulate import ParticipantRun, StudyConfig
from app.sweep.report import participant_metrics, report_path
from app.sweep.run import (
    SweepConfig,
    SweepError,
    TaskFailed,
    combinations,
    parse_vary,
    run_sweep,
)

pytestmark = pytest.mark.timeout(600)

#: Two conditions, one trial each, two targets a trial: a participant is ~10 simulated s.
TINY = """
[study]
name = "tiny"

[[conditions]]
label = "Direct"
mapping = "direct"

[[conditions]]
label = "Wand"
mapping = "wand"

[trials]
per_condition = 1
without_feedback = []

[targets]
use = "paper"
"""


def tiny_config(db: Path, workers: int) -> SweepConfig:
    design = parse_design(TINY, "tiny.toml")
    varies = (
        parse_vary("wand_length=0.3:0.5:2", design),
        parse_vary("targets=paper,translation", design),
    )
    return SweepConfig(
        design=design,
        varies=varies,
        participants=1,
        seed=3,
        db=db,
        n_targets=2,
        workers=workers,
        progress=False,
    )


def table_rows(db: Path) -> dict[str, list[tuple[object, ...]]]:
    """Every table's rows without the wall-clock columns (the only ones a run may change)."""
    out = {}
    with sqlite3.connect(db) as conn:
        tables = [
            r[0]
            for r in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name"
            )
        ]
        for table in tables:
            columns = [
                r[1]
                for r in conn.execute(f"PRAGMA table_info({table})")
                if not r[1].endswith("_wall")
            ]
            out[table] = conn.execute(
                f"SELECT {', '.join(columns)} FROM {table} ORDER BY rowid"
            ).fetchall()
    return out


def dwell_sweep(tmp_path: Path) -> tuple[list[str], Path]:
    """``sweep`` of TINY over two dwells, serially, one participant of 2 targets: (argv, db)."""
    design = tmp_path / "tiny.toml"
    design.write_text(TINY)
    db = tmp_path / "out.sqlite"
    argv = ["sweep", str(design), "--vary", "dwell=0.5,1.0", "--participants", "1",
            "--targets", "2", "--workers", "0", "--db", str(db), "--no-progress"]  # fmt: skip
    return argv, db


@pytest.fixture(scope="module")
def serial_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    db = tmp_path_factory.mktemp("serial") / "sweep.sqlite"
    runs = run_sweep(tiny_config(db, workers=0))
    assert len(runs) == 4 and all(r.targets_reached == r.targets_total == 4 for r in runs)
    return db


def test_a_two_worker_local_cluster_writes_the_rows_of_the_serial_run(
    serial_db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The workers keep their scratch files in a directory of this sweep's own, under the
    # temporary directory, which is gone when the sweep is done.
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    db = tmp_path / "cluster.sqlite"
    done: list[int] = []
    scratch: list[list[Path]] = []

    def on_done(n: int, run: ParticipantRun) -> None:
        done.append(n)
        scratch.append(sorted(temp.glob("wand-sweep-dask-*/*")))

    runs = run_sweep(tiny_config(db, workers=2), on_done=on_done)
    assert done == [1, 2, 3, 4]
    assert all(scratch), scratch  # the workers' directories, while they ran
    assert not list(temp.glob("wand-sweep-dask-*"))  # removed with the cluster
    assert [r.label for r in runs] == ["c01-S01", "c02-S01", "c03-S01", "c04-S01"]
    serial, cluster = table_rows(serial_db), table_rows(db)
    assert serial.keys() == cluster.keys()
    for table in serial:
        assert cluster[table] == serial[table], table
    assert len(serial["samples"]) > 1000 and len(serial["sessions"]) == 4


def test_combinations_carry_their_values_into_the_sessions(serial_db: Path) -> None:
    with sqlite3.connect(serial_db) as conn:
        rows = conn.execute(
            "SELECT p.label, s.wand_length_m, s.design_sha256, s.config_json "
            "FROM sessions s JOIN participants p ON p.id = s.participant_id ORDER BY s.id"
        ).fetchall()
        modes = conn.execute("SELECT DISTINCT mode FROM trials ORDER BY mode").fetchall()
    assert [r[0] for r in rows] == ["c01-S01", "c02-S01", "c03-S01", "c04-S01"]
    assert [r[1] for r in rows] == [0.3, 0.3, 0.5, 0.5]
    assert {r[2] for r in rows} == {parse_design(TINY).sha256}
    assert ['"targets": "paper"' in r[3] for r in rows] == [True, False, True, False]
    assert modes == [("direct",), ("wand",)]


def test_the_sweep_report_is_one_page_with_every_metric_against_every_key(
    serial_db: Path,
) -> None:
    from app.sweep.report import write_sweep_report

    frame = participant_metrics(serial_db)
    assert len(frame) == 8  # 4 combinations x 1 participant x 2 conditions
    assert set(frame["condition"]) == {"Direct", "Wand"}
    assert frame["time_s"].notna().all()
    out = write_sweep_report(serial_db)
    assert out == report_path(serial_db) and out.parent == serial_db.parent
    page = out.read_text()
    assert "Against wand length (m)" in page and "Against targets" in page
    # The metrics by the names the figures' titles give them, not the columns' (time_s).
    assert "<td>time per target (s)</td>" in page and "<td>time_s</td>" not in page
    assert len(re.findall(r"src='data:image/png;base64,", page)) == 2
    assert "src='http" not in page and "<script" not in page  # self-contained


def test_vary_parsing() -> None:
    design = load_design()
    assert parse_vary("wand_length=0.2:0.8:7", design).values == (
        0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8,
    )  # fmt: skip
    assert parse_vary("targets=paper,translation", design).values == ("paper", "translation")
    assert len(combinations([parse_vary("wand_length=0.2:0.8:7", design),
                             parse_vary("targets=paper,translation", design)])) == 14  # fmt: skip
    for bad, message in [
        ("wand_length", "expected KEY="),
        ("wand_length=1:2", "START:STOP:N"),
        ("wand_length=0.3,0.3", "distinct"),
        ("wand_girth=1,2", "not a session parameter"),
        ("targets=paper,spiral", "no target set 'spiral'"),
        ("wand_length=-1,0.5", "wand_length_m must be a positive"),
    ]:
        with pytest.raises(ValueError, match=message):
            parse_vary(bad, design)
    with pytest.raises(SweepError, match="given twice"):
        combinations([parse_vary("targets=paper", design)] * 2)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--vary", "wand_length=0.3,0.5", "--participants", "0"], "--participants"),
        ([], "at least one --vary"),
        (["--vary", "colour=red"], "colour: not a session parameter"),
        (["--vary", "targets=paper", "--scheduler", "http://x"], "tcp://HOST:PORT"),
    ],
)
def test_bad_arguments_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    design = tmp_path / "tiny.toml"
    design.write_text(TINY)
    db = tmp_path / "out.sqlite"
    assert main(["sweep", str(design), "--db", str(db), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not db.exists()


def test_a_bad_design_file_exits_2_naming_the_file_and_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    design = tmp_path / "bad.toml"
    design.write_text(TINY.replace("per_condition = 1", "per_condition = 1\nrepeats = 2"))
    db = tmp_path / "out.sqlite"
    assert main(["sweep", str(design), "--vary", "targets=paper", "--db", str(db)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{design}: trials.repeats: unknown key" in err and len(err.splitlines()) == 1
    assert not db.exists()


def test_an_existing_database_is_refused(tmp_path: Path) -> None:
    from app.sweep.run import config_from_args

    db = tmp_path / "old.sqlite"
    db.write_bytes(b"")
    design = tmp_path / "tiny.toml"
    design.write_text(TINY)
    args = argparse.Namespace(
        design=design, vary=["targets=paper"], participants=1, seed=1, db=db, scheduler=None,
        workers=0, robot="gen3", control_period=0.01, targets=None, no_report=True,
        no_progress=True,
    )  # fmt: skip
    with pytest.raises(SweepError, match="already exists"):
        config_from_args(args)


def test_the_command_runs_the_sweep_and_writes_its_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, db = dwell_sweep(tmp_path)
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "2 combinations x 1 participants on this process" in out
    assert "targets reached: 8/8" in out and f"sweep report {report_path(db)}" in out
    assert "Against dwell (s)" in report_path(db).read_text()
    with sqlite3.connect(db) as conn:
        dwell = [r[0] for r in conn.execute("SELECT json_extract(config_json, '$.dwell_s') "
                                            "FROM sessions ORDER BY id")]  # fmt: skip
    assert dwell == [0.5, 1.0]


def test_a_sweep_of_the_hybrid_design_varies_the_velocity_gain(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The example design's four conditions, the velocity mode's gain varied: every target
    reached, the gain in each session and in each velocity trial's mapping."""
    design = Path(__file__).parents[3] / "app" / "experiment" / "designs" / "hybrid.toml"
    db = tmp_path / "hybrid.sqlite"
    argv = ["sweep", str(design), "--vary", "velocity_gain=0.5,2.5", "--participants", "1",
            "--targets", "2", "--workers", "0", "--db", str(db), "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "targets reached: 48/48" in out  # 2 combinations x 4 conditions x 3 trials x 2
    assert "Against velocity gain (1/s)" in report_path(db).read_text()
    with sqlite3.connect(db) as conn:
        query = "SELECT json_extract(config_json, '$.velocity_gain') FROM sessions ORDER BY id"
        gains = [r[0] for r in conn.execute(query)]
        trial_gains = conn.execute(
            "SELECT DISTINCT s.id, json_extract(t.mapping_json, '$.params.velocity_gain') "
            "FROM trials t JOIN sessions s ON s.id = t.session_id WHERE t.mode = 'velocity' "
            "ORDER BY s.id"
        ).fetchall()
        modes = {r[0] for r in conn.execute("SELECT DISTINCT mode FROM trials")}
    assert gains == [0.5, 2.5]
    assert [g for _, g in trial_gains] == [0.5, 2.5]
    assert modes == {"direct", "wand", "scaled", "velocity"}
    frame = participant_metrics(db)
    assert set(frame["condition"]) == {"Direct", "Wand", "Scaled", "Velocity"}


def test_a_local_cluster_sweep_shuts_down_without_a_traceback(tmp_path: Path) -> None:
    """The command as a user runs it, in its own process: a 2-worker LocalCluster starts, runs,
    and closes (client first, then the cluster: workers retired, nannies closed, the scheduler
    last) with nothing on stderr that reads as a failure, so a real worker error, which
    distributed logs at ERROR with its traceback, stands out."""
    design = tmp_path / "tiny.toml"
    design.write_text(TINY)
    db = tmp_path / "out.sqlite"
    argv = [sys.executable, "-m", "app.cli", "sweep", str(design), "--vary",
            "wand_length=0.3,0.5", "--participants", "1", "--targets", "2", "--workers", "2",
            "--db", str(db), "--no-report", "--no-progress"]  # fmt: skip
    root = Path(__file__).parents[3]
    env = {**os.environ, "PYTHONPATH": str(root)}
    done = subprocess.run(
        argv, cwd=root, env=env, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, done.stderr
    assert "on a LocalCluster of 2 workers" in done.stdout
    assert "targets reached: 8/8" in done.stdout
    for mark in ("Traceback", "CommClosedError", " - ERROR - ", " - WARNING - "):
        assert mark not in done.stderr, done.stderr
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM sessions").fetchone() == (2,)


def _failing_at(label: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulated participant ``label`` fails as a trial that never finishes does."""
    import app.sweep.run as run_module

    real = run_module.simulate_rows

    def simulate_rows(study: StudyConfig, index: int) -> tuple[ParticipantRun, bytes]:
        if study.label(index) == label:
            raise WandError(f"{label}: wand trial 4 did not finish in 240 simulated s")
        return real(study, index)

    monkeypatch.setattr(run_module, "simulate_rows", simulate_rows)


def test_a_participant_that_fails_is_left_out_and_the_sweep_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _failing_at("c02-S01", monkeypatch)
    failures: list[TaskFailed] = []
    runs = run_sweep(tiny_config(tmp_path / "a.sqlite", workers=0), failures=failures)
    assert [r.label for r in runs] == ["c01-S01", "c03-S01", "c04-S01"]
    assert failures == [
        TaskFailed("c02-S01", "c02-S01: wand trial 4 did not finish in 240 simulated s")
    ]
    with sqlite3.connect(tmp_path / "a.sqlite") as conn:
        labels = [r[0] for r in conn.execute("SELECT label FROM participants ORDER BY id")]
    assert labels == ["c01-S01", "c03-S01", "c04-S01"]
    # Without a list to collect them, the first failure is raised (benchmarks, scripts).
    with pytest.raises(WandError, match="c02-S01: wand trial 4 did not finish"):
        run_sweep(tiny_config(tmp_path / "b.sqlite", workers=0))


def test_the_command_reports_a_failed_participant_writes_the_rest_and_exits_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _failing_at("c01-S01", monkeypatch)
    argv, db = dwell_sweep(tmp_path)
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert "targets reached: 4/4" in captured.out  # the one that ran
    assert "c01-S01: wand trial 4 did not finish in 240 simulated s (left out)" in captured.err
    assert "1 of 2 simulated participants failed" in captured.err
    page = report_path(db).read_text()
    assert "1 simulated participant(s) failed and are left out" in page
    assert "c01-S01: wand trial 4 did not finish" in page


def test_a_cluster_that_fails_ends_the_command_with_one_line_and_exit_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A task whose worker died as often as distributed allows raises KilledWorker at the
    # client: the command says so in one line (no traceback) and where the finished rows are.
    from distributed import KilledWorker

    import app.sweep.run as run_module

    def run_sweep(*args: object, **kwargs: object) -> list[ParticipantRun]:
        worker = SimpleNamespace(address="tcp://127.0.0.1:40001")  # a WorkerState's address
        raise KilledWorker("sweep-task-1", worker, allowed_failures=3)  # type: ignore[arg-type]

    monkeypatch.setattr(run_module, "run_sweep", run_sweep)
    argv, db = dwell_sweep(tmp_path)
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("wand-teleop sweep: failed: KilledWorker: ")
    assert "sweep-task-1" in err and f"finished before it are in {db}" in err
    assert "Traceback" not in err and err.count("\n") == 1


def test_a_sweep_in_which_every_participant_fails_says_so_and_writes_no_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import app.sweep.run as run_module

    def simulate_rows(study: StudyConfig, index: int) -> tuple[ParticipantRun, bytes]:
        raise WandError(f"{study.label(index)}: wand trial 4 did not finish")

    monkeypatch.setattr(run_module, "simulate_rows", simulate_rows)
    argv, db = dwell_sweep(tmp_path)
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("did not finish (left out)") == 2
    assert "no simulated participant finished: no database, no report" in err
    assert not report_path(db).exists()
