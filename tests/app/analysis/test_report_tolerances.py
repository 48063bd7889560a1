"""The report measures each trial with the success rule its session ran with (a design's
``[tolerances]``: position tolerance, angle tolerance, dwell) and states that rule; it used the
paper's 2 cm, 10 deg and 1 s whatever the study ran."""

from __future__ import annotations

import contextlib
import io
import math
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from app.analysis.data import load_targets, load_trial_samples, open_study
from app.analysis.metrics import quat_from_rotvec, quat_multiply, reduce_trial
from app.analysis.report import analyse
from app.analysis.synthetic import (
    CENTRE_M,
    CENTRE_WXYZ,
    HAND_OFFSET_M,
    write_synthetic_study,
)
from app.cli import main
from app.data.storage import Recorder
from app.experiment.session import SessionConfig

#: The study's own rule, looser than the paper's in all three.
WIDE = {"position_tolerance_m": 0.04, "angle_tolerance_deg": 20.0, "dwell_s": 0.5}
WIDE_TEXT = "within 4 cm and 20° of the target for 0.5 s"
PAPER_TEXT = "within 2 cm and 10° of the target for 1 s"
#: The per-target metrics the synthetic study knows in closed form.
KNOWN = (
    "time_s",
    "overshoot_position_pct",
    "overshoot_angle_pct",
    "response80_robot_position_s",
    "response80_robot_angle_s",
)
KEY = ["participant", "mode", "trial_number", "target_index"]


def _report(db: Path, out: Path) -> str:
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["report", "--db", str(db), "--out", str(out), "--no-progress"]) == 0
    return (out / "index.html").read_text(encoding="utf-8")


def _assert_known(targets: pd.DataFrame, known: pd.DataFrame) -> None:
    merged = targets.merge(known, on=KEY, suffixes=("", "_known"))
    assert len(merged) == len(known) > 0
    for column in KNOWN:
        got, want = merged[column].to_numpy(), merged[f"{column}_known"].to_numpy()
        assert np.array_equal(np.isnan(got), np.isnan(want)), column
        ok = ~np.isnan(want)
        assert np.allclose(got[ok], want[ok], atol=0.05), column


def test_a_trial_is_measured_with_its_sessions_rule(tmp_path: Path) -> None:
    """One target 15 cm away and turned 15 deg: the desired effector goes 3 cm past it and
    turns straight to it; the robot stops 3 cm short, turned onto it by 2 s, and the session
    (4 cm / 20 deg / 0.5 s) records it reached 0.5 s later. Under the study's rule the 3 cm
    excursion is inside the tolerance (0 %) and the 15 deg turn starts within it (no angle
    overshoot or angle response time); under the paper's 2 cm / 10 deg it would be 6.7 %, 0 %
    and 1.6 s."""
    db = tmp_path / "wide.sqlite"
    rate, t_entered, dwell = 100.0, 2.0, WIDE["dwell_s"]
    u = np.array([1.0, 0.0, 0.0])
    p_target = CENTRE_M + 0.15 * u
    w_target = np.array([0.0, 0.0, math.radians(15.0)])
    q_target = quat_multiply(CENTRE_WXYZ, quat_from_rotvec(w_target))
    t = np.arange(round((t_entered + dwell) * rate) + 1) / rate
    des_s = np.minimum(t / 1.0, 1.0)  # 1 s to 3 cm past, then still
    rob_s = np.minimum(t / t_entered, 1.0)  # 2 s to 3 cm short, then still
    des = np.hstack(
        (
            CENTRE_M + des_s[:, None] * 0.18 * u,
            quat_multiply(CENTRE_WXYZ, quat_from_rotvec(des_s[:, None] * w_target)),
        )
    )
    rob = np.hstack(
        (
            CENTRE_M + rob_s[:, None] * 0.12 * u,
            quat_multiply(CENTRE_WXYZ, quat_from_rotvec(rob_s[:, None] * w_target)),
        )
    )
    hand = des.copy()
    hand[:, :3] += HAND_OFFSET_M
    config = SessionConfig(**WIDE).as_dict()  # the keys a real session stores
    with Recorder(db) as recorder:
        pid = recorder.ensure_participant("P01", 0)
        sid = recorder.create_session(pid, "gen3", 0.45, 0.001, rate, seed=0, config=config)
        trial_id = recorder.start_trial(sid, "direct", 1, True, 0.0)
        eff = np.hstack((p_target, q_target))
        hand_target = eff.copy()
        hand_target[:3] += HAND_OFFSET_M
        recorder.add_targets(trial_id, [(0, "outer", hand_target, eff)])
        recorder.target_shown(trial_id, 0, 0.0)
        for i in range(len(t)):
            recorder.sample(trial_id, t[i], 0, True, "direct", hand[i], des[i], rob[i], np.zeros(7))
        recorder.target_reached(trial_id, 0, t_entered + dwell)
        recorder.end_trial(trial_id, t_entered + dwell, completed=True)
        recorder.end_session(sid)
    conn = open_study(db)
    try:
        analysis = analyse(conn, db, progress=False)
        paper = reduce_trial(load_trial_samples(conn, trial_id), load_targets(conn, trial_id))
    finally:
        conn.close()
    (row,) = analysis.targets.to_dict("records")
    # Reached when the session said, after its 0.5 s dwell (the paper's 1 s had not elapsed).
    assert row["reached"] and row["time_s"] == pytest.approx(t_entered + dwell)
    assert row["overshoot_position_pct"] == 0.0
    assert math.isnan(row["overshoot_angle_pct"])
    assert math.isnan(row["response80_des_angle_s"])
    assert math.isnan(row["response80_robot_angle_s"])
    # 80 % of the 15 cm, 12 cm, is covered when the robot stops at 2 s (either rule).
    assert row["response80_robot_position_s"] == pytest.approx(t_entered)
    # What the paper's rule makes of the same samples: the numbers the report gave.
    (m,) = paper.metrics
    assert m.overshoot_position_pct == pytest.approx(1.0 / 15.0 * 100.0)
    assert m.overshoot_angle_pct == 0.0 and m.response80_robot_angle_s == pytest.approx(1.6)
    assert list(analysis.success_rules) == [(0.04, 20.0, 0.5)]


def test_a_study_of_its_own_rule_is_measured_and_described_with_it(tmp_path: Path) -> None:
    """A whole (synthetic) study run with 4 cm / 20 deg / 0.5 s: every target's metrics are the
    ones that rule gives, and the page states that rule, not the paper's."""
    study = write_synthetic_study(
        tmp_path / "wide.sqlite",
        participants=2,
        trial_numbers=(1, 4),
        targets_per_trial=8,
        seed=7,
        position_tolerance_m=0.04,
        angle_tolerance_deg=20.0,
        dwell_s=0.5,
    )
    page = _report(study.path, tmp_path / "report")
    targets = pd.read_csv(tmp_path / "report" / "targets.csv")
    _assert_known(targets, study.known)
    # Outer targets are 0 to 45 deg away: some start between 10 and 20 deg, whose angle
    # overshoot and response times the two rules tell apart (n/a here).
    angle = np.degrees(targets["initial_angle_rad"])
    assert ((angle > 10.0) & (angle <= 20.0)).any()
    definitions = page[page.index("<h2>Definitions</h2>") :]
    assert f"held {WIDE_TEXT})" in definitions
    assert "tolerance 4 cm" in definitions and "tolerance 20°" in definitions
    assert PAPER_TEXT not in page and "2 cm" not in page and "10°" not in page
    assert "stored no success rule" not in page and "Mixed settings" not in page


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pd.DataFrame, str]:
    """One file: S01 ran 4 cm / 20 deg / 0.5 s, S02 the paper's rule, and S03 the paper's in a
    session that stored no rule (as an older file's). The file, the known metrics, the page."""
    tmp = tmp_path_factory.mktemp("mixed-rules")
    db = tmp / "study.sqlite"
    wide = write_synthetic_study(
        db, 1, (1, 4), 8, seed=7, position_tolerance_m=0.04, angle_tolerance_deg=20.0, dwell_s=0.5
    )
    paper = write_synthetic_study(db, 2, (1, 4), 8, seed=7, first_index=1)
    with sqlite3.connect(db) as conn:
        conn.execute(
            "UPDATE sessions SET config_json = NULL WHERE participant_id = "
            "(SELECT id FROM participants WHERE label = 'S03')"
        )
    known = pd.concat([wide.known, paper.known], ignore_index=True)
    return db, known, _report(db, tmp / "report")


def test_each_session_is_measured_with_its_own_rule(mixed: tuple[Path, pd.DataFrame, str]):
    db, known, _ = mixed
    _assert_known(pd.read_csv(db.parent / "report" / "targets.csv"), known)


def test_sessions_of_different_rules_get_each_rule_with_who_ran_it(
    mixed: tuple[Path, pd.DataFrame, str],
) -> None:
    _, _, page = mixed
    definitions = page[page.index("<h2>Definitions</h2>") :]
    # No single rule for all: each one, with its participants, and the Mixed settings note.
    assert f"{WIDE_TEXT} (S01); {PAPER_TEXT} (S02, S03)" in definitions
    assert "the sessions&#x27; rules differ (Mixed settings, above)" in definitions
    assert f"held {PAPER_TEXT})" not in page and f"held {WIDE_TEXT})" not in page
    assert "tolerance the session's position tolerance" in definitions
    assert "Mixed settings." in page and "position tolerance (m) 0.04 (S01)" in page


def test_a_session_that_stored_no_rule_is_measured_with_the_papers_said_once(
    mixed: tuple[Path, pd.DataFrame, str],
) -> None:
    _, _, page = mixed
    note = (
        "1 session(s) (S03) stored no success rule of their own (position tolerance, angle "
        "tolerance, dwell;"
    )
    assert page.count(note) == 1 and page.count("stored no success rule") == 1
    assert f"use the paper&#x27;s, {PAPER_TEXT}." in page
    # The Mixed settings note names the missing value as such (it printed "None (S03)").
    assert "not stored (S03)" in page and "None (S03)" not in page


def _design(tolerances: str) -> str:
    return f"""
[study]
name = "wide tolerances"

[[conditions]]
label = "Direct"
mapping = "direct"

[[conditions]]
label = "Wand"
mapping = "wand"

[trials]
per_condition = 2
without_feedback = [2]
counterbalancing = "none"

[tolerances]
{tolerances}
"""


def test_a_simulated_study_of_a_design_is_measured_with_the_designs_tolerances(
    tmp_path: Path,
) -> None:
    """``simulate --design`` with 4 cm / 20 deg / 0.5 s: the sessions store the design's rule,
    the report's overshoots and response times are the readable definition's with it, and the
    page says it."""
    design = tmp_path / "wide.toml"
    design.write_text(_design("position_m = 0.04\nangle_deg = 20.0\ndwell_s = 0.5"))
    db = tmp_path / "study.sqlite"
    args = ["simulate", "--design", str(design), "--participants", "1", "--targets", "4"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*args, "--seed", "3", "--db", str(db), "--no-progress"]) == 0
    page = _report(db, tmp_path / "report")
    assert f"held {WIDE_TEXT})" in page and PAPER_TEXT not in page
    got = pd.read_csv(tmp_path / "report" / "targets.csv")
    conn = open_study(db)
    try:
        trial_ids = sorted(set(got["trial_id"]))
        expected = [
            m
            for trial_id in trial_ids
            for m in reduce_trial(
                load_trial_samples(conn, trial_id),
                load_targets(conn, trial_id),
                tolerance_m=0.04,
                tolerance_rad=math.radians(20.0),
            ).metrics
        ]
    finally:
        conn.close()
    want = pd.DataFrame(expected)
    got = got.sort_values(["trial_id", "target_index"]).reset_index(drop=True)
    for column in ("overshoot_position_pct", "overshoot_angle_pct", "response80_des_angle_s"):
        assert np.allclose(got[column], want[column], equal_nan=True, rtol=1e-9), column
