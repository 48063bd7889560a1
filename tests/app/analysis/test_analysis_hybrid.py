"""``wand-teleop report`` on a study with protocol trials in the hybrid modes and a practice
trial switched between modes: it analyses the hybrid modes' trials beside the paper's, and
leaves the switched one out with a note and a row of the trials left out."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pandas as pd

from app.analysis.synthetic import write_synthetic_study
from app.cli import main

_COPY_SAMPLES = """INSERT INTO samples SELECT ?, t, target_index, feedback, ?, hand_px, hand_py,
    hand_pz, hand_qw, hand_qx, hand_qy, hand_qz, des_px, des_py, des_pz, des_qw, des_qx, des_qy,
    des_qz, rob_px, rob_py, rob_pz, rob_qw, rob_qx, rob_qy, rob_qz, q FROM samples
    WHERE trial_id = ?"""


def _copy_trial(conn: sqlite3.Connection, trial_id: int, mode: str, number: int) -> int:
    """A copy of a trial (targets and samples) recorded as ``mode``, numbered ``number`` (0:
    practice)."""
    cur = conn.execute(
        "INSERT INTO trials(session_id, mode, trial_number, feedback, t_start, t_end, completed,"
        " mapping_json) SELECT session_id, ?, ?, feedback, t_start + 1000, t_end + 1000,"
        " completed, ? FROM trials WHERE id = ?",
        (mode, number, json.dumps({"mode": mode, "params": {}}), trial_id),
    )
    new = int(cur.lastrowid or 0)
    columns = [r[1] for r in conn.execute("PRAGMA table_info(targets)") if r[1] not in ("id",)]
    rest = ", ".join(c for c in columns if c != "trial_id")
    conn.execute(
        f"INSERT INTO targets(trial_id, {rest}) SELECT ?, {rest} FROM targets WHERE trial_id = ?",
        (new, trial_id),
    )
    conn.execute(_COPY_SAMPLES, (new, mode, trial_id))
    return new


def test_the_report_analyses_hybrid_trials_and_leaves_out_switched_ones(tmp_path: Path) -> None:
    study = write_synthetic_study(
        tmp_path / "s.sqlite", participants=2, trial_numbers=(1,), targets_per_trial=4
    )
    conn = sqlite3.connect(study.path)
    [(first, session)] = conn.execute(
        "SELECT id, session_id FROM trials WHERE mode = 'direct' ORDER BY id LIMIT 1"
    ).fetchall()
    velocity = _copy_trial(conn, first, "velocity", 1)
    scaled = _copy_trial(conn, first, "scaled", 1)
    switched = _copy_trial(conn, first, "direct", 0)
    conn.execute(
        "INSERT INTO events(session_id, trial_id, t, kind, detail_json) VALUES (?, ?, 1001.0,"
        " 'mode_changed', ?)",
        (session, switched, json.dumps({"from": "direct", "to": "velocity"})),
    )
    conn.commit()
    conn.close()
    out = tmp_path / "report"
    assert main(["report", "--db", str(study.path), "--out", str(out), "--no-progress"]) == 0
    html = (out / "index.html").read_text(encoding="utf-8")
    assert "not analysed (" not in html
    assert "1 trial(s) are left out of every metric" in html
    assert "practice: 1, mode changed: 1" in html
    excluded = pd.read_csv(out / "excluded_trials.csv")
    assert list(excluded["trial_id"]) == [switched]
    assert list(excluded["reason"]) == ["practice; mode changed"]
    targets = pd.read_csv(out / "targets.csv")
    assert {velocity, scaled, first} <= set(targets["trial_id"])
    assert switched not in set(targets["trial_id"])
    assert set(targets["mode"]) == {"direct", "wand", "scaled", "velocity"}
    # The paper's four conditions, then the hybrids' (trials with feedback).
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["mode"])[:6] == ["direct", "direct", "wand", "wand", "scaled", "velocity"]
    assert (summary["targets"][4:6] == 4).all()
    assert (out / "profiles_scaled.png").is_file() and (out / "profiles_velocity.png").is_file()
