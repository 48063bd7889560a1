"""The study database under faults: one writer per file, what a killed writer left open, a disk
that fills, a file locked by another program, a read-only file. Real files; the disk-full and
read-only cases on a small tmpfs this test mounts (root, loopback nothing: no network)."""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import json
import os
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.data.storage import CLOCK_AT_START_KEY, Recorder, StorageHealth, Store, being_written
from app.errors import StorageError
from tests.conftest import mounted_tmpfs
from tests.conftest import wait_for as shared_wait_for

POSE = np.array([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
REPO = Path(__file__).resolve().parents[3]


_wait_for = functools.partial(shared_wait_for, timeout_s=20.0)


def _sample(rec: Recorder, trial: int, i: int) -> None:
    rec.sample(trial, i * 0.01, 0, True, "wand", POSE, POSE, POSE, np.zeros(7))


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs mounted for this test (unmounted after)."""
    with mounted_tmpfs(tmp_path, "1m") as mount_point:
        yield mount_point


def _remount(mount_point: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(mount_point)], check=True)


# -- one writer per file -----------------------------------------------------------------------


def test_a_second_recorder_on_the_same_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with Recorder(path) as first:
        with pytest.raises(StorageError, match="already being written by pid") as info:
            Recorder(path)
        assert str(os.getpid()) in str(info.value)
        assert "\n" not in str(info.value)
        # The refused one took nothing: the first still writes, a reader still reads.
        pid = first.ensure_participant("P01", 0)
        with Store(path) as store:
            assert store.participant("P01").id == pid
    with Recorder(path) as again:  # closed: the lock is free
        assert again.ensure_participant("P01", 0) == pid


def test_a_reader_can_tell_whether_the_file_is_being_written(tmp_path: Path) -> None:
    """The report says whether a trial with no end may still run (a writer holds the file) or
    was left open by a process that stopped; asking takes nothing from the writer."""
    path = tmp_path / "s.db"
    assert not being_written(path)  # no file yet
    with Recorder(path) as recorder:
        assert being_written(path)
        assert being_written(path)  # asking twice took no lock of its own
        recorder.ensure_participant("P01", 0)
    assert not being_written(path)
    with Recorder(path):  # the question left the lock free
        pass


def test_the_lock_of_a_killed_writer_is_free(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    script = f"""
        import os, signal
        from app.data.storage import Recorder
        rec = Recorder({str(path)!r})
        rec.ensure_participant("P01", 0)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO, timeout=120)
    assert result.returncode == -9
    with Recorder(path) as rec:
        assert rec.ensure_participant("P01", 0) == 1


# -- what a killed writer left open ------------------------------------------------------------


def test_trials_and_sessions_left_open_are_closed_as_interrupted(tmp_path: Path) -> None:
    """A writer killed mid-trial: at the next open the trial ends at its last sample, not
    completed, the session at its last sample's wall time, each with an event saying so."""
    path = tmp_path / "s.db"
    script = f"""
        import os, signal
        import numpy as np
        from app.data.storage import Recorder
        rec = Recorder({str(path)!r})
        pid = rec.ensure_participant("P01", 0)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0,
                                 config={{{CLOCK_AT_START_KEY!r}: 100.0}})
        done = rec.start_trial(sid, "direct", 1, True, 101.0)
        rec.end_trial(done, 102.0, True)
        trial = rec.start_trial(sid, "direct", 2, True, 103.0)
        pose = np.array([0, 0, 0, 1, 0, 0, 0.0])
        for i in range(50):
            rec.sample(trial, 103.0 + i * 0.01, 0, True, "direct", pose, pose, pose, np.zeros(7))
        rec.event(sid, trial, 103.2, "target_shown", 0)
        rec.flush()
        os.kill(os.getpid(), signal.SIGKILL)
        """
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO, timeout=120)
    assert result.returncode == -9
    with Store(path) as store:
        (session,) = store.sessions()
        assert session.ended_wall is None
        started_wall = session.started_wall

    with Recorder(path) as rec:
        assert rec.interrupted.trials == (2,)
        assert rec.interrupted.sessions == (session.id,)
        assert rec.interrupted.participants == ("P01",)
    with Store(path) as store:
        trials = {t.trial_number: t for t in store.trials()}
        assert trials[1].completed and trials[1].t_end == 102.0  # untouched
        assert not trials[2].completed
        assert trials[2].t_end == pytest.approx(103.49)  # the last sample
        (session,) = store.sessions()
        assert session.ended_wall == pytest.approx(started_wall + 3.49)
        events = [e for e in store.events() if e.kind.endswith("_interrupted")]
        assert [(e.kind, e.trial_id) for e in events] == [
            ("trial_interrupted", 2),
            ("session_interrupted", None),
        ]
        assert events[0].t == pytest.approx(103.49) and events[1].t == pytest.approx(103.49)
        assert "crash" in json.dumps(events[0].detail)
    with Recorder(path) as rec:  # nothing left open: nothing closed twice
        assert rec.interrupted.trials == () and rec.interrupted.sessions == ()


def test_progress_counts_completed_protocol_trials_of_every_session(tmp_path: Path) -> None:
    with Recorder(tmp_path / "s.db") as rec:
        pid = rec.ensure_participant("P01", 0)
        first = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        for number, completed in ((1, True), (2, False), (0, True)):  # stopped, practice
            trial = rec.start_trial(first, "direct", number, True, 0.0)
            rec.end_trial(trial, 1.0, completed)
        second = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        trial = rec.start_trial(second, "direct", 2, True, 0.0)
        rec.end_trial(trial, 1.0, True)
        other = rec.create_session(rec.ensure_participant("P02", 1), "gen3", 0.45, 0.001, 100.0)
        rec.end_trial(rec.start_trial(other, "wand", 1, True, 0.0), 1.0, True)
        progress = rec.progress(pid)  # read after the queued writes: no flush needed
    assert progress.completed == (("direct", 1, True), ("direct", 2, True))
    assert progress.answered == ()


# -- the file cannot be written mid-session ----------------------------------------------------


def test_disk_full_holds_rows_and_writes_them_when_space_returns(tmpfs: Path) -> None:
    health: list[StorageHealth] = []
    rec = Recorder(tmpfs / "s.db", retry_interval_s=0.05, on_health=health.append)
    try:
        pid = rec.ensure_participant("P01", 0)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        n = 0
        while rec.health().ok and n < 200_000:  # a few thousand rows fill 1 MiB
            for _ in range(100):
                _sample(rec, trial, n)
                n += 1
            time.sleep(0.005)
        failing = rec.health()
        assert not failing.ok, "the tmpfs never filled"
        assert "full" in str(failing.error)
        assert failing.failing_since_wall is not None
        for _ in range(500):  # recording goes on, into memory, without raising
            _sample(rec, trial, n)
            n += 1
        rec.event(sid, trial, n * 0.01, "target_shown", 0)
        assert rec.health().held_rows > 500
        with pytest.raises(StorageError, match="full"):
            rec.flush()  # a caller that needs the rows on disk learns it at once
        _remount(tmpfs, "size=64m")
        assert _wait_for(lambda: rec.health().ok and rec.health().held_rows == 0)
        rec.flush()
        assert rec.health().recorded_rows == n and rec.health().dropped_rows == 0
    finally:
        rec.close()
    assert [h.ok for h in health] == [False, True]
    with Store(tmpfs / "s.db") as store:
        assert store.connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert store.sample_count([trial]) == n  # nothing lost
        assert [e.kind for e in store.events()] == ["target_shown"]


def test_held_rows_are_bounded_and_events_always_kept(tmpfs: Path) -> None:
    rec = Recorder(tmpfs / "s.db", retry_interval_s=0.05, max_held_rows=1000)
    try:
        pid = rec.ensure_participant("P01", 0)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        filler = tmpfs / "filler"
        # The disk is full before the first sample.
        with filler.open("wb", buffering=0) as f, pytest.raises(OSError):
            while True:
                f.write(b"\0" * 65536)
        n = 0
        for _ in range(30):  # 3000 rows over ~0.3 s: three times the bound
            for _ in range(100):
                _sample(rec, trial, n)
                n += 1
            time.sleep(0.01)
        rec.event(sid, trial, 1.0, "target_reached", 0)
        assert _wait_for(lambda: rec.health().dropped_rows > 0)
        held = rec.health()
        assert not held.ok and held.max_held_rows == 1000
        assert _wait_for(lambda: rec.health().held_rows <= 1000)
        filler.unlink()
        assert _wait_for(lambda: rec.health().ok and rec.health().held_rows == 0)
        dropped = rec.health().dropped_rows
    finally:
        rec.close()
    with Store(tmpfs / "s.db") as store:
        assert store.sample_count([trial]) == n - dropped
        assert n - dropped >= 1000
        # The oldest rows were kept: they are the first ones recorded, in order.
        (times,) = [c["t"] for c in store.iter_samples([trial])]
        np.testing.assert_allclose(times[:100], np.arange(100) * 0.01)
        assert [e.kind for e in store.events()] == ["target_reached"]


def test_a_database_locked_by_another_program_holds_rows_until_released(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    rec = Recorder(path, busy_timeout_s=0.1, retry_interval_s=0.05)
    other = sqlite3.connect(path, isolation_level=None)
    try:
        pid = rec.ensure_participant("P01", 0)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        rec.flush()
        other.execute("BEGIN EXCLUSIVE")  # e.g. a DB browser holding a write transaction
        for i in range(300):
            _sample(rec, trial, i)
        assert _wait_for(lambda: not rec.health().ok)
        assert "locked" in str(rec.health().error)
        assert rec.health().held_rows == 300
        with pytest.raises(StorageError, match="locked"):
            rec.ensure_participant("P02", 1)  # a caller waiting on the file fails at once
        other.execute("ROLLBACK")
        assert _wait_for(lambda: rec.health().ok and rec.health().held_rows == 0)
    finally:
        other.close()
        rec.close()
    with Store(path) as store:
        assert store.sample_count([trial]) == 300


def test_close_gives_up_on_a_file_that_stays_unwritable_and_says_so(tmpfs: Path) -> None:
    rec = Recorder(tmpfs / "s.db", retry_interval_s=0.05)
    pid = rec.ensure_participant("P01", 0)
    sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
    trial = rec.start_trial(sid, "wand", 1, True, 0.0)
    with (tmpfs / "filler").open("wb", buffering=0) as f, pytest.raises(OSError):
        while True:
            f.write(b"\0" * 65536)
            f.flush()
    for i in range(200):
        _sample(rec, trial, i)
    assert _wait_for(lambda: not rec.health().ok)
    with pytest.raises(StorageError, match=r"full.*200 sample rows could not be written"):
        rec.close(timeout_s=0.5)
    assert not rec._thread.is_alive()


# -- a read-only file at start -----------------------------------------------------------------


def test_a_read_only_database_is_refused_with_one_line(tmpfs: Path) -> None:
    path = tmpfs / "s.db"
    with Recorder(path) as rec:
        rec.ensure_participant("P01", 0)
    _remount(tmpfs, "ro")
    with pytest.raises(StorageError, match="read-only") as info:
        Recorder(path)
    assert "\n" not in str(info.value)
    assert str(path) in str(info.value)


def _answered(call: Callable[[], Any], timeout_s: float = 20.0) -> Any:
    """``call()``'s answer, from a daemon thread: a call that waits for ever (on a writer
    that stopped) fails the test after ``timeout_s`` instead of hanging it."""
    answer: concurrent.futures.Future[Any] = concurrent.futures.Future()

    def run() -> None:
        try:
            answer.set_result(call())
        except BaseException as exc:  # the top of the thread: raised in the test
            answer.set_exception(exc)

    threading.Thread(target=run, daemon=True).start()
    return answer.result(timeout=timeout_s)


def test_a_failing_health_callback_does_not_end_the_writer(tmpfs: Path) -> None:
    """``on_health`` raises when the file fails (a console's handler with a bug): the writer
    goes on, writes the held rows when the file is back, and answers its callers (it ended,
    and the next call waited for ever)."""
    calls: list[bool] = []

    def on_health(health: StorageHealth) -> None:
        calls.append(health.ok)
        raise RuntimeError("the handler has a bug")

    rec = Recorder(tmpfs / "s.db", retry_interval_s=0.05, on_health=on_health)
    try:
        pid = rec.ensure_participant("P01", 0)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        rec.flush()
        filler = tmpfs / "filler"
        with filler.open("wb", buffering=0) as f, contextlib.suppress(OSError):
            while True:  # the disk full to the last byte
                f.write(b"\0" * 4096)
        trial = rec.start_trial(sid, "wand", 1, True, 0.0)
        for i in range(2000):  # enough rows to need new pages of the file
            _sample(rec, trial, i)
        rec.event(sid, None, 0.5, "target_shown", 0)
        assert _wait_for(lambda: not rec.health().ok)
        filler.unlink()
        assert _wait_for(lambda: rec.health().ok)
        assert _answered(lambda: rec.ensure_participant("P02", 1)) != pid
        rec.flush()
        assert rec.health().recorded_rows == 2000 and rec.health().dropped_rows == 0
    finally:
        rec.close()
    assert calls == [False, True]
    with Store(tmpfs / "s.db") as store:
        assert [e.kind for e in store.events(sid)] == ["target_shown"]


def test_a_writer_that_stops_fails_its_callers_and_reports_it(tmp_path: Path) -> None:
    """Whatever ends the writer thread outside a statement: the health says so (the console's
    fault state) and a caller waiting for an answer gets a StorageError, not a hang."""
    health: list[StorageHealth] = []
    rec = Recorder(tmp_path / "s.db", on_health=health.append)

    def broken(batch: list[Any]) -> list[Any]:
        raise MemoryError("no memory for the batch")

    rec._write = broken  # type: ignore[method-assign]  # a failure outside any statement
    try:
        with pytest.raises(StorageError, match="MemoryError: no memory"):
            _answered(lambda: rec.ensure_participant("P01", 0))
        assert not rec.health().ok and "writer thread stopped" in str(rec.health().error)
        assert health and not health[-1].ok
    finally:
        with pytest.raises(StorageError):  # close says the rows were not written
            rec.close()
