"""The study database: schema, Store, Recorder, streaming reads. Real files in tmp_path."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from app.data.storage import SCHEMA_VERSION, Recorder, Store, decode_q, encode_q, sample_row
from app.errors import DuplicateAnswer, InvalidAnswer, InvalidPose, NotFound, StorageError

POSE = np.array([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])


def _session(store: Store | Recorder, label: str = "P01") -> tuple[int, int]:
    pid = store.ensure_participant(label, 0, simulated=True, params={"speed": 1.5})
    sid = store.create_session(pid, "gen3", 0.45, 0.002, 100.0, seed=7, config={"k": 0.5})
    return pid, sid


# -- schema and file checks --------------------------------------------------------------------


def test_creates_schema_in_a_new_file_with_parent_dirs(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "study.db"
    with Store(path) as store:
        tables = {
            r[0]
            for r in store.connection.execute("SELECT name FROM sqlite_master WHERE type='table'")
        }
        version = store.connection.execute("SELECT version FROM schema_version").fetchall()
    assert path.is_file()
    assert {
        "schema_version",
        "participants",
        "sessions",
        "registrations",
        "trials",
        "targets",
        "events",
        "samples",
        "questionnaires",
    } <= tables
    assert [tuple(r) for r in version] == [(SCHEMA_VERSION,)]


def test_wal_mode_and_foreign_keys_are_on(tmp_path: Path) -> None:
    with Store(tmp_path / "s.db") as store:
        assert store.connection.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert store.connection.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    # WAL is persistent: a plain sqlite3 connection sees it too.
    conn = sqlite3.connect(tmp_path / "s.db")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()


def test_reopening_keeps_the_data(tmp_path: Path) -> None:
    with Store(tmp_path / "s.db") as store:
        store.ensure_participant("P01", 0)
    with Store.open(tmp_path / "s.db") as store:
        assert [p.label for p in store.participants()] == ["P01"]


def test_refuses_a_foreign_sqlite_file(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE things(x)")
    conn.commit()
    conn.close()
    with pytest.raises(StorageError, match="not a wand-teleop study database"):
        Store(path)
    with pytest.raises(StorageError, match="not a wand-teleop"):
        Recorder(path)


def test_refuses_a_file_that_is_not_sqlite(tmp_path: Path) -> None:
    path = tmp_path / "notes.db"
    path.write_text("this is a text file, not a database\n" * 50)
    with pytest.raises(StorageError, match="not a wand-teleop study database"):
        Store(path)


def test_refuses_another_schema_version(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    Store(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE schema_version SET version = 99")
    conn.commit()
    conn.close()
    with pytest.raises(StorageError, match="schema version \\[99\\]"):
        Store(path)


# -- participants, sessions, registrations -------------------------------------------------------


def test_ensure_participant_is_idempotent(tmp_path: Path) -> None:
    with Store(tmp_path / "s.db") as store:
        first = store.ensure_participant("P01", 0, simulated=True, params={"gain": 2})
        again = store.ensure_participant("P01", 5)
        other = store.ensure_participant("P02", 1)
        assert first == again != other
        p = store.participant("P01")
        assert (p.id, p.participant_index, p.simulated, p.params) == (first, 0, True, {"gain": 2})
        assert store.participant(other).label == "P02"
        assert [p.label for p in store.participants()] == ["P01", "P02"]
        with pytest.raises(NotFound):
            store.participant("nobody")
        with pytest.raises(NotFound):
            store.participant(999)


def test_sessions_and_registrations(tmp_path: Path) -> None:
    with Store(tmp_path / "s.db") as store:
        pid, sid = _session(store)
        matrix = np.eye(4)
        matrix[:3, 3] = [0.5, -0.25, 1.0]
        store.add_registration(sid, "mocap", matrix, 0.001, 0.002, 6)
        store.end_session(sid)
        (session,) = store.sessions()
        assert (session.participant_id, session.robot, session.seed) == (pid, "gen3", 7)
        assert session.config == {"k": 0.5}
        assert session.ended_wall is not None and session.ended_wall >= session.started_wall
        (reg,) = store.registrations(sid)
        np.testing.assert_array_equal(np.array(reg.matrix), matrix)
        assert (reg.frame, reg.rms_m, reg.worst_m, reg.n_points) == ("mocap", 0.001, 0.002, 6)
        with pytest.raises(NotFound):
            store.create_session(999, "gen3", 0.45, 0.002, 100.0)
        with pytest.raises(NotFound):
            store.end_session(999)
        with pytest.raises(InvalidPose):
            store.add_registration(sid, "mocap", np.eye(3), None, None, None)


# -- questionnaires ---------------------------------------------------------------------------


def test_questionnaire_round_trip_and_duplicates(tmp_path: Path) -> None:
    with Store(tmp_path / "s.db") as store:
        pid = store.ensure_participant("P01", 0)
        qid = store.add_questionnaire(pid, "wand", True, [-3, -2, 0, 1, 2, 3])
        store.add_questionnaire(pid, "wand", False, [0] * 6)
        store.add_questionnaire(pid, "direct", True, np.array([1, 1, 1, 1, 1, 1]))
        # The participant by their label (P01), not the database's id (1).
        match = "^participant P01 already answered the questionnaire for wand mode with feedback$"
        with pytest.raises(DuplicateAnswer, match=match):
            store.add_questionnaire(pid, "wand", True, [1] * 6)
        rows = store.questionnaires(pid)
        assert [(r.mode, r.feedback) for r in rows] == [
            ("wand", True),
            ("wand", False),
            ("direct", True),
        ]
        assert rows[0].id == qid and rows[0].answers == (-3, -2, 0, 1, 2, 3)
        assert len(store.questionnaires()) == 3


@pytest.mark.parametrize(
    ("mode", "answers", "match"),
    [
        ("wand", [0] * 5, "exactly 6"),
        ("wand", [0] * 7, "exactly 6"),
        ("wand", [0, 0, 0, 0, 0, 4], "question 6 must be in"),
        ("wand", [-4, 0, 0, 0, 0, 0], "question 1 must be in"),
        ("wand", [0, 0, 1.5, 0, 0, 0], "question 3 must be an integer"),
        ("wand", [0, True, 0, 0, 0, 0], "question 2 must be an integer"),
        ("stick", [0] * 6, "mode must be one of"),
    ],
)
def test_questionnaire_validation(tmp_path: Path, mode: str, answers: list, match: str) -> None:
    with Store(tmp_path / "s.db") as store:
        pid = store.ensure_participant("P01", 0)
        with pytest.raises(InvalidAnswer, match=match):
            store.add_questionnaire(pid, mode, True, answers)
        assert store.questionnaires() == []


def test_questionnaire_for_unknown_participant(tmp_path: Path) -> None:
    with Store(tmp_path / "s.db") as store, pytest.raises(NotFound):
        store.add_questionnaire(42, "direct", False, [0] * 6)


# -- Recorder ----------------------------------------------------------------------------------


def _record_trial(rec: Recorder, sid: int, n_samples: int, rng: np.random.Generator) -> tuple:
    trial = rec.start_trial(sid, "wand", 1, True, 10.0)
    hand_targets = rng.normal(size=(2, 7))
    eff_targets = rng.normal(size=(2, 7))
    rec.add_targets(
        trial,
        [
            (0, "centre", hand_targets[0], eff_targets[0]),
            (1, "outer", hand_targets[1], eff_targets[1]),
        ],
    )
    rec.event(sid, trial, 10.0, "trial_started")
    rec.target_shown(trial, 0, 10.5)
    detail = {"kind": "centre", "index": np.int64(3), "position_m": np.array([0.5, 0.25])}
    rec.event(sid, trial, 10.5, "target_shown", target_index=0, detail=detail)
    poses = rng.normal(size=(n_samples, 3, 7))
    qs = rng.normal(size=(n_samples, 7))
    for i in range(n_samples):
        hand, des, rob = poses[i]
        rec.sample(trial, 10.0 + 0.01 * i, i % 2, i % 3 != 0, "wand", hand, des, rob, qs[i])
    rec.target_reached(trial, 0, 11.5)
    rec.end_trial(trial, 12.0, completed=True)
    return trial, hand_targets, eff_targets, poses, qs


def test_recorder_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    path = tmp_path / "s.db"
    with Recorder(path, batch_rows=7) as rec:
        _, sid = _session(rec)
        rec.add_registration(sid, "headset", np.eye(4), 0.0, 0.0, 4)
        trial, hand_t, eff_t, poses, qs = _record_trial(rec, sid, 50, rng)
        rec.flush()
        # Readable by another connection while the recorder is still open (WAL).
        with Store(path) as store:
            assert store.sample_count() == 50
    with Store(path) as store:
        (t,) = store.trials(sid)
        assert (t.id, t.mode, t.trial_number, t.feedback) == (trial, "wand", 1, True)
        assert (t.t_start, t.t_end, t.completed) == (10.0, 12.0, True)
        targets = store.targets(trial)
        assert [(x.target_index, x.kind) for x in targets] == [(0, "centre"), (1, "outer")]
        np.testing.assert_array_equal(np.array([x.hand for x in targets]), hand_t)
        np.testing.assert_array_equal(np.array([x.eff for x in targets]), eff_t)
        assert (targets[0].t_shown, targets[0].t_reached) == (10.5, 11.5)
        assert targets[1].t_shown is None
        events = store.events(session_id=sid)
        assert [(e.kind, e.target_index, e.detail) for e in events] == [
            ("trial_started", None, None),
            ("target_shown", 0, {"kind": "centre", "index": 3, "position_m": [0.5, 0.25]}),
        ]
        assert len(store.registrations(sid)) == 1
        (chunk,) = list(store.iter_samples())
        np.testing.assert_array_equal(chunk["t"], 10.0 + 0.01 * np.arange(50))
        np.testing.assert_array_equal(chunk["target_index"], np.arange(50) % 2)
        np.testing.assert_array_equal(chunk["feedback"], np.arange(50) % 3 != 0)
        assert set(chunk["mode"]) == {"wand"}
        for k, prefix in enumerate(("hand", "des", "rob")):
            got = np.column_stack(
                [chunk[f"{prefix}_{c}"] for c in ("px", "py", "pz", "qw", "qx", "qy", "qz")]
            )
            np.testing.assert_array_equal(got, poses[:, k, :])
        assert chunk["q"].dtype == np.float64
        np.testing.assert_array_equal(chunk["q"], qs)  # the BLOB decodes bit for bit


def test_sample_rows_are_the_same_from_lists_arrays_and_prebuilt_rows(tmp_path: Path) -> None:
    # The session passes lists of 7 floats (app.experiment.frames.pose_values), other callers
    # arrays; simulate hands prebuilt rows over in bulk (add_sample_rows). All three store the same.
    pose = [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]
    q = np.linspace(-1.0, 1.0, 7)
    args = (0, 0.5, 3, True, "wand")
    with Recorder(tmp_path / "s.db") as rec:
        _, sid = _session(rec)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        args = (trial, *args[1:])
        rec.sample(*args, pose, pose, pose, q)
        rec.sample(*args, np.array(pose), np.array(pose), np.array(pose), q)
        rec.add_sample_rows([sample_row(*args, pose, pose, pose, q)] * 2)
        rec.event(sid, trial, 0.6, "trial_ended")  # queued after the rows: written after them
    with Store(tmp_path / "s.db") as store:
        rows = store.connection.execute("SELECT * FROM samples").fetchall()
        assert len(rows) == 4 and len({tuple(r) for r in rows}) == 1
        assert [e.kind for e in store.events(session_id=sid)] == ["trial_ended"]
    with pytest.raises(InvalidPose, match="7 values"):
        sample_row(*args, pose[:6], pose, pose, q)
    with pytest.raises(InvalidAnswer, match="mode"):
        sample_row(trial, 0.5, 3, True, "joystick", pose, pose, pose, q)


def test_q_blob_is_little_endian_float64(tmp_path: Path) -> None:
    q = np.array([0.1, -2.5, 3.0, 1e-300, -0.0, np.pi, 7.0], dtype=">f8")  # big-endian input
    with Recorder(tmp_path / "s.db") as rec:
        _, sid = _session(rec)
        trial = rec.start_trial(sid, "direct", 2, False, 0.0)
        rec.sample(trial, 0.0, 0, False, "direct", POSE, POSE, POSE, q)
    conn = sqlite3.connect(tmp_path / "s.db")
    (blob,) = conn.execute("SELECT q FROM samples").fetchone()
    conn.close()
    assert blob == np.asarray(q, dtype="<f8").tobytes() == encode_q(q)
    np.testing.assert_array_equal(decode_q(blob), q)


def test_ids_continue_after_existing_rows(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with Recorder(path) as rec:
        _, sid = _session(rec)
        first = rec.start_trial(sid, "wand", 1, True, 0.0)
    with Recorder(path) as rec:
        pid = rec.ensure_participant("P01", 0)
        sid2 = rec.create_session(pid, "gen3", 0.45, 0.002, 100.0)
        second = rec.start_trial(sid2, "direct", 1, True, 0.0)
    assert sid2 == sid + 1 and second == first + 1
    with Store(path) as store:
        assert [t.session_id for t in store.trials()] == [sid, sid2]


def test_trial_rows_come_before_their_samples(tmp_path: Path) -> None:
    """Many trials with samples interleaved: every sample's trial exists, in insertion order."""
    path = tmp_path / "s.db"
    with Recorder(path, batch_rows=3, flush_interval_s=0.001) as rec:
        _, sid = _session(rec)
        trials = []
        for n in range(1, 8):
            trial = rec.start_trial(sid, "direct", n, True, float(n))
            trials.append(trial)
            for i in range(5):
                rec.sample(trial, n + i * 0.1, 0, True, "direct", POSE, POSE, POSE, np.zeros(7))
            rec.end_trial(trial, n + 0.5, completed=True)
    conn = sqlite3.connect(path)
    # rowid order is insertion order; each trial row (by id) must exist before its samples.
    rows = conn.execute("SELECT trial_id, t FROM samples ORDER BY rowid").fetchall()
    orphans = conn.execute(
        "SELECT count(*) FROM samples WHERE trial_id NOT IN (SELECT id FROM trials)"
    ).fetchone()[0]
    done = conn.execute("SELECT count(*) FROM trials WHERE completed = 1").fetchone()[0]
    conn.close()
    assert orphans == 0 and done == 7
    assert rows == sorted(rows)
    assert [r[0] for r in rows] == [t for t in trials for _ in range(5)]


def test_start_trial_id_is_the_stored_trial_id(tmp_path: Path) -> None:
    """The id returned at once (allocated in memory) is the row's id, and its samples use it."""
    with Recorder(tmp_path / "s.db", flush_interval_s=60.0) as rec:
        _, sid = _session(rec)
        trial = rec.start_trial(sid, "wand", 3, False, 1.0)
        rec.sample(trial, 1.0, 0, False, "wand", POSE, POSE, POSE, np.ones(7))
        rec.flush()
        with Store(tmp_path / "s.db") as store:
            assert [t.id for t in store.trials()] == [trial]
            assert store.sample_count([trial]) == 1


def test_samples_reach_the_disk_without_flush(tmp_path: Path) -> None:
    """A partial batch is written by the writer after flush_interval_s, with no further call."""
    rec = Recorder(tmp_path / "s.db", batch_rows=10_000, flush_interval_s=0.05)
    try:
        _, sid = _session(rec)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        rec.sample(trial, 0.0, 0, True, "wand", POSE, POSE, POSE, np.zeros(7))
        with Store(tmp_path / "s.db") as store:
            for _ in range(200):  # polls for at most 10 s; typically returns after ~0.1 s
                if store.sample_count() == 1:
                    break
                rec._thread.join(0.05)
            assert store.sample_count() == 1
    finally:
        rec.close()


def test_close_is_idempotent_and_later_calls_fail(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "s.db")
    _, sid = _session(rec)
    rec.close()
    rec.close()
    assert not rec._thread.is_alive()
    with pytest.raises(StorageError, match="closed"):
        rec.start_trial(sid, "wand", 1, True, 0.0)
    with pytest.raises(StorageError, match="closed"):
        rec.sample(1, 0.0, 0, True, "wand", POSE, POSE, POSE, np.zeros(7))


def test_writer_error_surfaces_on_next_call_and_keeps_other_rows(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    rec = Recorder(path)
    _, sid = _session(rec)
    bad = rec.start_trial(999, "wand", 1, True, 0.0)  # no such session: foreign key fails
    good = rec.start_trial(sid, "wand", 2, True, 0.0)
    rec.sample(good, 0.0, 0, True, "wand", POSE, POSE, POSE, np.zeros(7))
    with pytest.raises(StorageError, match="FOREIGN KEY") as info:
        rec.flush()
    assert isinstance(info.value.__cause__, sqlite3.IntegrityError)
    rec.flush()  # reported once; the recorder goes on working
    rec.close()
    with Store(path) as store:
        assert [t.id for t in store.trials()] == [good] != [bad]
        assert store.sample_count() == 1


def test_writer_error_surfaces_on_close(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "s.db")
    _, sid = _session(rec)
    trial = rec.start_trial(sid, "wand", 1, True, 0.0)
    rec.add_targets(trial, [(0, "centre", POSE, POSE)])
    rec.add_targets(trial, [(0, "outer", POSE, POSE)])  # same index twice: UNIQUE fails
    with pytest.raises(StorageError, match="UNIQUE"):
        rec.close()
    assert not rec._thread.is_alive()
    rec.close()  # already closed: nothing left to report


def test_synchronous_calls_raise_directly(tmp_path: Path) -> None:
    with Recorder(tmp_path / "s.db") as rec:
        with pytest.raises(NotFound):
            rec.create_session(12345, "gen3", 0.45, 0.002, 100.0)
        _, sid = _session(rec)
        with pytest.raises(InvalidAnswer, match="mode"):
            rec.start_trial(sid, "cube", 1, True, 0.0)
        with pytest.raises(InvalidAnswer, match="mode"):
            rec.sample(1, 0.0, 0, True, "cube", POSE, POSE, POSE, np.zeros(7))
        with pytest.raises(InvalidPose):
            rec.sample(1, 0.0, 0, True, "wand", POSE[:6], POSE, POSE, np.zeros(7))
        with pytest.raises(InvalidAnswer, match="kind"):
            rec.add_targets(1, [(0, "middle", POSE, POSE)])
        with pytest.raises(StorageError, match="unknown event kind"):
            rec.event(sid, None, 0.0, "exploded")


def test_crash_in_the_caller_leaves_a_consistent_file(tmp_path: Path) -> None:
    """KeyboardInterrupt mid-trial, then close() in a finally, without any explicit flush."""
    path = tmp_path / "s.db"
    rec = Recorder(path, batch_rows=1000, flush_interval_s=60.0)
    with pytest.raises(KeyboardInterrupt):
        try:
            _, sid = _session(rec)
            trial = rec.start_trial(sid, "wand", 1, True, 0.0)
            rec.add_targets(trial, [(0, "centre", POSE, POSE)])
            for i in range(2500):
                rec.sample(trial, i * 0.01, 0, True, "wand", POSE, POSE, POSE, np.zeros(7))
            raise KeyboardInterrupt
        finally:
            rec.close()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert conn.execute("SELECT count(*) FROM samples").fetchone()[0] == 2500
    assert conn.execute("SELECT t_end, completed FROM trials").fetchone() == (None, 0)
    conn.close()


def test_process_exit_without_close_still_writes(tmp_path: Path) -> None:
    """A script that forgets close() (or dies of an exception): the atexit hook writes it all."""
    path = tmp_path / "s.db"
    script = textwrap.dedent(
        f"""
        import numpy as np
        from app.data.storage import Recorder
        rec = Recorder({str(path)!r}, flush_interval_s=60.0)
        pid = rec.ensure_participant("P01", 0)
        sid = rec.create_session(pid, "gen3", 0.45, 0.002, 100.0)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        pose = np.array([0, 0, 0, 1, 0, 0, 0.0])
        for i in range(300):
            rec.sample(trial, i * 0.01, 0, True, "wand", pose, pose, pose, np.zeros(7))
        raise SystemExit(3)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert result.returncode == 3, result.stderr.decode()
    with Store(path) as store:
        assert store.sample_count() == 300
        assert len(store.trials()) == 1


# -- streaming reads ---------------------------------------------------------------------------


def test_iter_samples_chunks_and_filters(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with Recorder(path) as rec:
        _, sid = _session(rec)
        ids = [rec.start_trial(sid, "direct", n, True, 0.0) for n in (1, 2, 3)]
        for trial, count in zip(ids, (10, 7, 5), strict=True):
            for i in range(count):
                q = np.full(7, trial * 100 + i, dtype=float)
                rec.sample(trial, float(i), 0, True, "direct", POSE, POSE, POSE, q)
    with Store(path) as store:
        chunks = list(store.iter_samples(chunk_rows=4))
        assert [len(c["t"]) for c in chunks] == [4, 4, 4, 4, 4, 2]
        trial_id = np.concatenate([c["trial_id"] for c in chunks])
        assert trial_id.tolist() == [ids[0]] * 10 + [ids[1]] * 7 + [ids[2]] * 5
        q = np.concatenate([c["q"] for c in chunks])
        assert q.shape == (22, 7)
        np.testing.assert_array_equal(
            q[:, 0], trial_id * 100 + np.concatenate([np.arange(n) for n in (10, 7, 5)])
        )
        picked = list(store.iter_samples(trial_ids=[ids[2], ids[0]], chunk_rows=100))
        assert len(picked) == 1
        assert picked[0]["trial_id"].tolist() == [ids[2]] * 5 + [ids[0]] * 10
        assert list(store.iter_samples(trial_ids=[])) == []
        with pytest.raises(ValueError):
            list(store.iter_samples(chunk_rows=0))


def test_iter_samples_splits_chunks_where_joint_count_changes(tmp_path: Path) -> None:
    with Recorder(tmp_path / "s.db") as rec:
        _, sid = _session(rec)
        trial = rec.start_trial(sid, "direct", 1, True, 0.0)
        for i, nq in enumerate((7, 7, 6, 6, 6)):
            rec.sample(trial, float(i), 0, True, "direct", POSE, POSE, POSE, np.arange(nq) + i)
    with Store(tmp_path / "s.db") as store:
        chunks = list(store.iter_samples(chunk_rows=100))
    assert [c["q"].shape for c in chunks] == [(2, 7), (3, 6)]
    np.testing.assert_array_equal(chunks[1]["q"][0], np.arange(6) + 2.0)


def test_store_is_usable_from_several_threads(tmp_path: Path) -> None:
    import threading

    with Store(tmp_path / "s.db") as store:
        errors: list[BaseException] = []

        def work(k: int) -> None:
            try:
                for i in range(20):
                    store.ensure_participant(f"T{k}-{i}", i)
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert errors == []
        assert len(store.participants()) == 80


def test_store_writes_while_the_recorder_writes(tmp_path: Path) -> None:
    """serve: the API's Store adds questionnaires while the Recorder streams samples."""
    import threading

    path = tmp_path / "s.db"
    rec = Recorder(path, batch_rows=5, flush_interval_s=0.001)
    _, sid = _session(rec)
    trial = rec.start_trial(sid, "wand", 1, True, 0.0)
    stop = threading.Event()

    def produce() -> None:
        i = 0
        while not stop.is_set():
            rec.sample(trial, i * 0.01, 0, True, "wand", POSE, POSE, POSE, np.zeros(7))
            i += 1
            stop.wait(0.0005)  # a control loop at ~2 kHz

    producer = threading.Thread(target=produce)
    producer.start()
    try:
        with Store(path) as store:
            for k in range(40):
                pid = store.ensure_participant(f"Q{k}", k)
                store.add_questionnaire(pid, "direct", True, [k % 7 - 3] * 6)
            assert len(store.questionnaires()) == 40
    finally:
        stop.set()
        producer.join()
        rec.close()
    with Store(path) as store:
        assert store.sample_count() > 0


def test_iter_samples_reads_null_poses_as_nan(tmp_path: Path) -> None:
    """Rows written by another tool may leave pose columns NULL: they read as NaN."""
    path = tmp_path / "s.db"
    with Recorder(path) as rec:
        _, sid = _session(rec)
        trial = rec.start_trial(sid, "direct", 1, True, 0.0)
        rec.sample(trial, 0.0, 0, True, "direct", POSE, POSE, POSE, np.arange(7.0))
    conn = sqlite3.connect(path)
    conn.execute(
        "INSERT INTO samples(trial_id, t, target_index, feedback, mode, q)"
        " VALUES (?, ?, ?, ?, ?, ?)",
        (trial, 1.0, 1, 0, "direct", encode_q(np.ones(7))),
    )
    conn.commit()
    conn.close()
    with Store(path) as store:
        (chunk,) = list(store.iter_samples())
    assert chunk["hand_px"][0] == POSE[0] and np.isnan(chunk["hand_px"][1])
    assert chunk["feedback"].tolist() == [True, False]
    np.testing.assert_array_equal(chunk["q"], [np.arange(7.0), np.ones(7)])


# -- tracker frames (schema version 2) ---------------------------------------------------------


def test_tracker_frames_are_logged_with_their_stamps_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    with Recorder(path) as rec:
        _, sid = _session(rec)
        rec.tracker_frame(sid, 1.25, "natnet", 41, True, (1000, 1500, 2200), 10_000_000)
        rec.tracker_frame(sid, 1.254, "natnet", 42, False, (2000, 2500, 3100), 10_000_000)
    with Store(path) as store:
        rows = store.tracker_frames(sid)
    assert [(r.frame_number, r.tracked, r.t) for r in rows] == [(41, 1, 1.25), (42, 0, 1.254)]
    assert rows[0].tracker_latency_s == pytest.approx(1200 / 10_000_000)
    assert rows[1].stamp_data_received == 2500


def test_a_version_1_file_gains_the_tracker_frames_table_and_keeps_its_rows(
    tmp_path: Path,
) -> None:
    path = tmp_path / "v1.sqlite"
    with Recorder(path) as rec:
        _, sid = _session(rec)
    # Make it a file as version 1 wrote it: no tracker_frames, version 1.
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE tracker_frames")
    conn.execute("ALTER TABLE sessions DROP COLUMN design_text")
    conn.execute("ALTER TABLE sessions DROP COLUMN design_sha256")
    conn.execute("UPDATE schema_version SET version = 1")
    conn.commit()
    conn.close()
    with Store(path) as store:
        assert [s.id for s in store.sessions()] == [sid]  # nothing lost
        assert store.tracker_frames(sid) == []
        version = store.connection.execute("SELECT version FROM schema_version").fetchall()
    assert [tuple(r) for r in version] == [(SCHEMA_VERSION,)]
    with Recorder(path) as rec:
        rec.tracker_frame(sid, 0.5, "natnet", 1, True, (1, 2, 3), 100)
    with Store(path) as store:
        assert len(store.tracker_frames(sid)) == 1


# -- study designs (schema version 3) ---------------------------------------------------------


def test_a_session_stores_its_design_and_a_version_2_file_gains_the_columns(
    tmp_path: Path,
) -> None:
    path = tmp_path / "v2.sqlite"
    with Recorder(path) as rec:
        pid = rec.ensure_participant("P01", 0)
        old = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
    conn = sqlite3.connect(path)
    conn.execute("ALTER TABLE sessions DROP COLUMN design_text")
    conn.execute("ALTER TABLE sessions DROP COLUMN design_sha256")
    conn.execute("UPDATE schema_version SET version = 2")
    conn.commit()
    conn.close()
    with Store(path) as store:  # opened writable: upgraded, the old session has no design
        assert [(s.id, s.design_text) for s in store.sessions()] == [(old, None)]
    with Recorder(path) as rec:
        new = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0, design=("[study]\n", "abc"))
    with Store(path) as store:
        rows = {s.id: s for s in store.sessions()}
        version = store.connection.execute("SELECT version FROM schema_version").fetchall()
    assert [tuple(r) for r in version] == [(SCHEMA_VERSION,)] and SCHEMA_VERSION == 3
    assert (rows[old].design_text, rows[old].design_sha256) == (None, None)
    assert (rows[new].design_text, rows[new].design_sha256) == ("[study]\n", "abc")
