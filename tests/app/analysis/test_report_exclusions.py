"""``wand-teleop report`` analyses the protocol trials that ran to completion: practice,
stopped, interrupted, unended and mode-switched trials are in no metric, table or figure, and
the report lists them with their reasons (``excluded_trials.csv`` and its page)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from app.analysis.data import TrialInfo, open_study
from app.analysis.figures import box_stats
from app.analysis.report import analyse, exclusion_reasons
from app.analysis.synthetic import (
    HAND_OFFSET_M,
    SyntheticStudy,
    target_poses,
    trial_motions,
    write_synthetic_study,
)
from app.cli import main
from app.data.storage import Recorder, Store

N_TARGETS = 4
#: The practice target's extra time (s): the 83 s target of the walkthrough, 78 s e-stopped.
SLOW_PRACTICE_S = 80.0


def _record_trial(
    recorder: Recorder,
    session_id: int,
    mode: str,
    number: int,
    t0: float,
    reached: int,
    completed: bool | None,
    slow_last_s: float = 0.0,
) -> int:
    """A trial of ``N_TARGETS`` whose first ``reached`` targets are reached (samples logged,
    as the synthetic study's); the next one shown and never reached. ``completed``: the end
    recorded (None: left open, as by a process that stopped)."""
    kinds, positions, quats = target_poses(N_TARGETS, seed=11)
    trial_id = recorder.start_trial(session_id, mode, number, True, t0)
    recorder.add_targets(
        trial_id,
        [
            (
                k,
                kinds[k],
                np.hstack((positions[k] + HAND_OFFSET_M, quats[k])),
                np.hstack((positions[k], quats[k])),
            )
            for k in range(N_TARGETS)
        ],
    )
    motions = trial_motions(kinds, positions, quats, np.random.default_rng(number), t0)
    if slow_last_s:
        motions[-1] = dataclasses.replace(
            motions[-1], t_reached=motions[-1].t_reached + slow_last_s
        )
    t = t0
    for k, motion in enumerate(motions[:reached]):
        recorder.target_shown(trial_id, k, motion.t_shown)
        ts, hand, des, rob = motion.samples(100.0)
        for i in range(len(ts)):
            recorder.sample(trial_id, ts[i], k, True, mode, hand[i], des[i], rob[i], np.zeros(7))
        recorder.target_reached(trial_id, k, motion.t_reached)
        t = motion.t_reached
    if reached < N_TARGETS:
        recorder.target_shown(trial_id, reached, t)
    if completed is not None:
        recorder.end_trial(trial_id, t + 1.0, completed=completed)
        kind = "trial_ended" if completed else "trial_stopped"
        recorder.event(session_id, trial_id, t + 1.0, kind, detail={"targets_reached": reached})
    return trial_id


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[SyntheticStudy, dict[str, int]]:
    """S01 and S02: trials 1 and 2 of both modes, complete (the known answers); beside them a
    practice-only P03, a practice run of S01 switched between modes, a stopped trial, one
    closed as interrupted at the next open, one left open (no end)."""
    path = tmp_path_factory.mktemp("exclusions") / "study.sqlite"
    known = write_synthetic_study(
        path, participants=2, trial_numbers=(1, 2), targets_per_trial=N_TARGETS, seed=5
    )
    ids: dict[str, int] = {}
    with Recorder(path) as recorder:
        p03 = recorder.ensure_participant("P03", 2, simulated=True)
        s03 = recorder.create_session(p03, "gen3", 0.45, 0.01, 100.0)
        ids["practice"] = _record_trial(
            recorder, s03, "direct", 0, 0.0, N_TARGETS, True, slow_last_s=SLOW_PRACTICE_S
        )
        s01 = recorder.create_session(
            recorder.ensure_participant("S01", 0), "gen3", 0.45, 0.01, 100.0
        )
        ids["switched"] = _record_trial(recorder, s01, "direct", 0, 0.0, N_TARGETS, True)
        recorder.event(s01, ids["switched"], 1.0, "mode_changed", detail={"to": "wand"})
        ids["stopped"] = _record_trial(recorder, s01, "wand", 3, 100.0, 2, False)
        s02 = recorder.create_session(
            recorder.ensure_participant("S02", 1), "gen3", 0.45, 0.01, 100.0
        )
        ids["interrupted"] = _record_trial(recorder, s02, "wand", 3, 0.0, 1, None)
    # The next open closes the trial left open as interrupted (as serve's restart does).
    with Recorder(path) as recorder:
        assert recorder.interrupted.trials == (ids["interrupted"],)
        s02b = recorder.create_session(
            recorder.ensure_participant("S02", 1), "gen3", 0.45, 0.01, 100.0
        )
        ids["open"] = _record_trial(recorder, s02b, "direct", 3, 0.0, 2, None)
    return known, ids


@pytest.fixture(scope="module")
def report(
    study: tuple[SyntheticStudy, dict[str, int]], tmp_path_factory: pytest.TempPathFactory
) -> Path:
    out = tmp_path_factory.mktemp("exclusions-report")
    assert main(["report", "--db", str(study[0].path), "--out", str(out), "--no-progress"]) == 0
    return out


def test_only_complete_protocol_trials_are_in_the_metrics(
    report: Path, study: tuple[SyntheticStudy, dict[str, int]]
) -> None:
    known, ids = study
    targets = pd.read_csv(report / "targets.csv")
    assert not set(ids.values()) & set(targets["trial_id"])
    assert set(targets["participant"]) == {"S01", "S02"}
    assert set(targets["trial_number"]) == {1, 2}
    merged = targets.merge(known.known, on=["participant", "mode", "trial_number", "target_index"])
    assert len(merged) == len(targets) == len(known.known) == 2 * 2 * 2 * N_TARGETS
    assert np.allclose(merged["time_s_x"], merged["time_s_y"], atol=0.05)
    summary = pd.read_csv(report / "summary.csv")
    for mode in ("direct", "wand"):
        row = summary[(summary["mode"] == mode) & (summary["feedback"] == "with")].iloc[0]
        sel = known.known[known.known["mode"] == mode]
        assert row["participants"] == 2  # not P03, who ran only a practice trial
        assert row["trials"] == 4 and row["targets"] == row["targets reached"] == len(sel)
        assert row["median time per target (s)"] == pytest.approx(sel["time_s"].median(), abs=0.05)
    total = summary[summary["mode"] == "all"].iloc[0]
    assert (total["participants"], total["trials"], total["targets"]) == (2, 8, len(known.known))
    learning = pd.read_csv(report / "learning.csv")
    assert sorted(learning["trial"]) == [1, 1, 2, 2]  # no practice "trial 0", no trial 3
    assert (learning["participants"] == 2).all()
    medians = pd.read_csv(report / "participant_medians.csv")
    assert set(medians["participant"]) == {"S01", "S02"}
    assert targets["time_s"].max() < SLOW_PRACTICE_S  # the slow practice target is not in


def test_the_left_out_trials_are_listed_with_their_reasons(
    report: Path, study: tuple[SyntheticStudy, dict[str, int]]
) -> None:
    _, ids = study
    excluded = pd.read_csv(report / "excluded_trials.csv", keep_default_na=False)
    got = {
        int(r["trial_id"]): (
            r["participant"],
            r["mode"],
            int(r["trial_number"]),
            r["reason"],
            r["targets reached"],
        )
        for r in excluded.to_dict("records")
    }
    assert got == {
        ids["practice"]: ("P03", "direct", 0, "practice", f"{N_TARGETS}/{N_TARGETS}"),
        ids["switched"]: ("S01", "direct", 0, "practice; mode changed", f"{N_TARGETS}/{N_TARGETS}"),
        ids["stopped"]: ("S01", "wand", 3, "stopped", f"2/{N_TARGETS}"),
        ids["interrupted"]: ("S02", "wand", 3, "interrupted", f"1/{N_TARGETS}"),
        ids["open"]: ("S02", "direct", 3, "not ended", f"2/{N_TARGETS}"),
    }
    page = (report / "index.html").read_text(encoding="utf-8")
    assert "<h2 id='excluded'>Trials left out</h2>" in page
    section = page[page.index("<h2 id='excluded'>") :]
    section = section[: section.index("<h2>")]
    for reason in ("practice; mode changed", "stopped", "interrupted", "not ended"):
        assert f"<td>{reason}</td>" in section
    assert "5 trial(s) are left out of every metric" in page
    assert "practice: 2, stopped: 1, interrupted: 1, not ended: 1, mode changed: 1" in page
    # Nothing writes the file: its trial with no end was left open, not still running.
    assert "No wand-teleop process writes the file now: the trials with no end were" in page
    assert "8 trial(s) analysed" in page and "href='excluded_trials.csv'" in page


def test_a_report_of_complete_trials_says_none_was_left_out(
    small_study: SyntheticStudy, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    assert main(["report", "--db", str(small_study.path), "--out", str(out), "--no-progress"]) == 0
    assert pd.read_csv(out / "excluded_trials.csv").empty
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "None: every trial in the database is a protocol trial that ran to completion" in page


def test_a_sweep_combination_lists_only_its_participants_exclusions(
    study: tuple[SyntheticStudy, dict[str, int]],
) -> None:
    known, ids = study
    conn = open_study(known.path)
    try:
        analysis = analyse(conn, known.path, progress=False, participants_only=["S02"])
    finally:
        conn.close()
    assert set(analysis.excluded["trial_id"]) == {ids["interrupted"], ids["open"]}
    assert {t.participant for t in analysis.trials} == {"S02"}
    assert all(t.completed and t.trial_number >= 1 for t in analysis.trials)


def test_each_box_says_how_many_targets_it_holds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A box of 3 targets looked like a box of 300: each trial number's tick says n."""
    from app.analysis import figures

    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: drawn.append(fig) or path)
    targets = pd.DataFrame(
        {
            "mode": ["direct"] * 5 + ["wand"] * 3,
            "trial_number": [1, 1, 1, 2, 2, 1, 1, 1],
            "feedback": [True] * 8,
            "time_s": [5.0, 6.0, np.nan, 7.0, 8.0, 4.0, 5.0, 6.0],
        }
    )
    figures.trial_boxplots(targets, "time_s", "s", "time", tmp_path / "t.png")
    (fig,) = drawn
    direct, wand = fig.axes[:2]
    assert [t.get_text() for t in direct.get_xticklabels()] == ["1\nn=2", "2\nn=2"]
    assert [t.get_text() for t in wand.get_xticklabels()] == ["1\nn=3"]


def test_box_whiskers_end_on_the_data_not_below_zero() -> None:
    # Nine quick targets and one slow one: mean - 1.96 sd is about -41 s.
    times = np.array([4.0, 4.5, 5.0, 5.0, 5.5, 6.0, 6.0, 6.5, 7.0, 83.0])
    assert times.mean() - 1.96 * times.std(ddof=1) < 0
    st = box_stats(times)
    assert st is not None
    assert st["whislo"] == 4.0  # the smallest value, inside the band
    assert st["whishi"] == 7.0  # the largest inside mean + 1.96 sd (about 56 s)
    assert list(st["fliers"]) == [83.0]  # type: ignore[call-overload]
    assert st["q1"] == pytest.approx(np.percentile(times, 25))
    # A single value: everything on it.
    one = box_stats(np.array([3.0]))
    assert one is not None and one["whislo"] == one["whishi"] == one["med"] == 3.0


def test_a_replayed_trial_the_recorded_hand_ended_is_analysed_not_stopped() -> None:
    """A replay answers "what would this hand have done": a trial the recorded hand ended
    before its last target is that answer; a trial cut short in a live session is not."""
    cut = TrialInfo(1, 1, 1, "S01", "wand", 2, True, False, 100.0, t_end=40.0)
    assert exclusion_reasons(cut, ()) == ("stopped",)
    assert exclusion_reasons(cut, (), replayed=True) == ()
    open_ = dataclasses.replace(cut, t_end=None)
    assert exclusion_reasons(open_, (), replayed=True) == ("not ended",)
    assert exclusion_reasons(cut, ("trial_interrupted",), replayed=True) == ("interrupted",)
    practice = dataclasses.replace(cut, trial_number=0)
    assert exclusion_reasons(practice, (), replayed=True) == ("practice",)


def test_a_targets_paused_time_is_in_its_row_and_counted_in_a_note(tmp_path: Path) -> None:
    """A target reached after an e-stop or a lost input: the session's target_reached event
    says how long the pause was, targets.csv carries it and the page counts such targets."""
    path = tmp_path / "study.sqlite"
    write_synthetic_study(path, participants=1, trial_numbers=(1,), targets_per_trial=N_TARGETS)
    with Store(path) as store:
        trial = store.trials()[0]
    with Recorder(path) as recorder:
        recorder.event(
            trial.session_id, trial.id, 5.0, "target_reached", 1, {"time_s": 6.0, "paused_s": 2.5}
        )
        recorder.event(  # no pause: not counted
            trial.session_id, trial.id, 9.0, "target_reached", 2, {"time_s": 3.0, "paused_s": 0.0}
        )
    out = tmp_path / "r"
    assert main(["report", "--db", str(path), "--out", str(out), "--no-progress"]) == 0
    targets = pd.read_csv(out / "targets.csv")
    paused = {
        (int(r.trial_id), int(r.target_index)): float(r.paused_s) for r in targets.itertuples()
    }
    assert len(paused) == 2 * N_TARGETS  # a direct and a wand trial
    assert paused.pop((trial.id, 1)) == 2.5
    assert set(paused.values()) == {0.0}
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "1 target(s) were reached after the arm was e-stopped" in page
