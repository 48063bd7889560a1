"""Schema version 3: trials in the hybrid modes, with their mapping, and the upgrade of older
files (trials rebuilt, rows and references kept)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from app.data import storage
from app.data.storage import SCHEMA_VERSION, Recorder, Store
from app.errors import InvalidAnswer

# The trials table as schema versions 1 and 2 wrote it.
_OLD_TRIALS = """CREATE TABLE trials(
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id),
    mode TEXT NOT NULL CHECK(mode IN ('direct','wand')), trial_number INTEGER NOT NULL,
    feedback INTEGER NOT NULL, t_start REAL NOT NULL, t_end REAL,
    completed INTEGER NOT NULL DEFAULT 0)"""


def _session(store: Store | Recorder) -> int:
    pid = store.ensure_participant("P01", 0, simulated=True, params=None)
    return store.create_session(pid, "gen3", 0.45, 0.001, 100.0, seed=0, config=None)


def test_a_trial_in_a_hybrid_mode_is_stored_with_its_mapping(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    mapping = {"mode": "velocity", "params": {"velocity_gain": 2.0, "velocity_deadband_m": 0.01}}
    with Recorder(path) as rec:
        sid = _session(rec)
        a = rec.start_trial(sid, "velocity", 0, True, 1.0, mapping=mapping)
        b = rec.start_trial(sid, "direct", 1, True, 2.0)
        rec.end_trial(a, 1.5, False)
    with Store(path) as store:
        trials = {t.id: t for t in store.trials(sid)}
    assert trials[a].mode == "velocity" and trials[a].mapping == mapping
    assert trials[b].mode == "direct" and trials[b].mapping is None
    with Recorder(path) as rec, pytest.raises(InvalidAnswer, match="mode must be one of"):
        rec.start_trial(sid, "joystick", 0, True, 3.0)


def _make_version_2(path: Path) -> tuple[int, int]:
    """A file as version 2 wrote it (the old trials table), with a trial and its targets."""
    with Recorder(path) as rec:
        sid = _session(rec)
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE trials")
    conn.execute(_OLD_TRIALS)
    conn.execute("CREATE INDEX trials_session ON trials(session_id)")
    conn.execute(
        "INSERT INTO trials(id, session_id, mode, trial_number, feedback, t_start, t_end,"
        " completed) VALUES (5, ?, 'wand', 3, 0, 1.0, 9.0, 1)",
        (sid,),
    )
    pose = [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]
    conn.execute(
        "INSERT INTO targets(trial_id, target_index, kind, hand_px, hand_py, hand_pz, hand_qw,"
        " hand_qx, hand_qy, hand_qz, eff_px, eff_py, eff_pz, eff_qw, eff_qx, eff_qy, eff_qz)"
        " VALUES (5, 0, 'outer', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        pose + pose,
    )
    conn.execute("UPDATE schema_version SET version = 2")
    conn.commit()
    conn.close()
    return sid, 5


def test_a_version_2_file_is_upgraded_keeping_its_trials_and_their_targets(
    tmp_path: Path,
) -> None:
    path = tmp_path / "v2.sqlite"
    sid, trial_id = _make_version_2(path)
    with Store(path) as store:
        conn = store.connection
        assert conn.execute("SELECT version FROM schema_version").fetchone()[0] == SCHEMA_VERSION
        [trial] = store.trials(sid)
        kept = (trial.id, trial.mode, trial.trial_number, trial.completed)
        assert kept == (trial_id, "wand", 3, True)
        assert trial.mapping is None
        assert [t.trial_id for t in store.targets(trial_id)] == [trial_id]
        assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        indexes = {r[1] for r in conn.execute("PRAGMA index_list(trials)")}
        assert "trials_session" in indexes
    with Recorder(path) as rec:  # and it takes the new modes now
        new = rec.start_trial(sid, "scaled", 0, True, 10.0, mapping={"mode": "scaled"})
    with Store(path) as store:
        assert [t.mode for t in store.trials(sid)] == ["wand", "scaled"]
        assert store.trials(sid)[1].id == new


def test_a_version_2_file_not_upgraded_is_read_as_it_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # As a read-only file is (root here writes any file, so the check is made to say so).
    path = tmp_path / "v2.sqlite"
    sid, _ = _make_version_2(path)
    monkeypatch.setattr(storage, "_read_only", lambda file: True)
    with Store(path) as store:
        [trial] = store.trials(sid)
        assert trial.mapping is None and trial.mode == "wand"
        version = store.connection.execute("SELECT version FROM schema_version").fetchone()
        assert version[0] == 2
