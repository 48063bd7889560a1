"""A real ``serve`` killed, restarted, refused: what a crash keeps (the rows up to ~100 ms, the
protocol's place), what a full disk does mid-session, and the start-up errors (a second serve on
one database, a port in use, a read-only database), each one line and exit status 2.

Loopback only; the tmpfs cases mount a small tmpfs (root) and unmount it after."""

from __future__ import annotations

import functools
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.data.storage import Store
from app.experiment.protocol import Protocol
from tests.conftest import (
    REPO,
    ServeProcess,
    free_port,
    mounted_tmpfs,
    seed_participant,
    start_serve,
)
from tests.conftest import wait_for as shared_wait_for

pytestmark = pytest.mark.e2e

WAIT_S = 30.0


_wait_for = functools.partial(shared_wait_for, timeout_s=WAIT_S)


def _state(serve: ServeProcess) -> dict[str, Any]:
    response = httpx.get(f"{serve.api_url}/api/state", timeout=10.0)
    assert response.status_code == 200, response.text
    result: dict[str, Any] = response.json()
    return result


def _serve_once(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run a serve that is expected to refuse to start; its exit status and output."""
    cmd = [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 4 MiB tmpfs mounted for this test (unmounted after)."""
    with mounted_tmpfs(tmp_path, "4m") as mount_point:
        yield mount_point


# -- a crash -----------------------------------------------------------------------------------


def test_kill_9_mid_trial_loses_at_most_100_ms_and_never_the_protocol_place(
    tmp_path: Path,
) -> None:
    db = tmp_path / "study.sqlite"
    steps = Protocol.for_participant(0).trials
    seed_participant(db, "P01", 0, steps=3)
    seed_participant(db, "P03", 2, steps=14, questionnaires=4)

    # The flag: P01 continues at the 4th step, from the database.
    (tmp_path / "a").mkdir()
    first = start_serve(tmp_path / "a", "--db", str(db), "--participant", "P01")
    try:
        state = _state(first)
        assert state["participant"] == "P01" and state["step_index"] == 3
        assert state["next_step"] == {
            "mode": steps[3].mode.value,
            "number": steps[3].number,
            "feedback": steps[3].feedback,
        }
        started = httpx.post(f"{first.api_url}/api/trial/start", json={"force": True}, timeout=10)
        assert started.status_code == 200, started.text
        assert _wait_for(lambda: _state(first)["trial_running"])
        time.sleep(1.0)
        t_before_kill = _state(first)["t_s"]
        first.process.send_signal(signal.SIGKILL)
        first.process.wait(timeout=30)
    finally:
        first.stop(signal.SIGKILL)

    conn = sqlite3.connect(db)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        trial_id, t_end = conn.execute(
            "SELECT id, t_end FROM trials WHERE trial_number = ? AND completed = 0",
            (steps[3].number,),
        ).fetchone()
        assert t_end is None  # left open by the kill
        last_t = conn.execute("SELECT max(t) FROM samples WHERE trial_id = ?", (trial_id,))
        last_sample_t = last_t.fetchone()[0]
    finally:
        conn.close()
    # Committed at least every 100 ms: the last sample is within 100 ms of a moment before the
    # kill (the kill came later still, so the loss measured here is a lower bound's complement).
    assert last_sample_t >= t_before_kill - 0.1, (last_sample_t, t_before_kill)

    # No flag: the participant of the interrupted session, at the same step (the killed trial
    # did not complete), with the trial and session closed as interrupted.
    (tmp_path / "b").mkdir()
    second = start_serve(tmp_path / "b", "--db", str(db))
    try:
        state = _state(second)
        assert state["participant"] == "P01" and state["step_index"] == 3
        assert state["storage"]["ok"] is True
        assert state["storage"]["interrupted_at_start"]["trials"] == [trial_id]
        assert len(state["storage"]["interrupted_at_start"]["sessions"]) == 1
        assert "closed as interrupted" in second.output()

        # Switching participant (the API; the console's button calls the same runtime method)
        # and back: the place is kept and nothing is recorded twice.
        api = f"{second.api_url}/api/participant"
        assert httpx.put(api, json={"label": "P02"}, timeout=10).status_code == 200
        assert _state(second)["step_index"] == 0
        assert httpx.put(api, json={"label": "P01"}, timeout=10).status_code == 200
        state = _state(second)
        assert state["participant"] == "P01" and state["step_index"] == 3
        # A participant who finished is shown finished, not offered trial 1.
        switched = httpx.put(api, json={"label": "P03"}, timeout=10)
        assert switched.status_code == 200, switched.text
        state = _state(second)
        assert state["state"] == "finished" and state["next_step"] is None
        refused = httpx.post(f"{second.api_url}/api/trial/start", json={}, timeout=10)
        assert refused.status_code == 409
    finally:
        assert second.stop() == 0

    with Store(db) as store:
        trial = next(t for t in store.trials() if t.id == trial_id)
        assert not trial.completed and trial.t_end == pytest.approx(last_sample_t)
        kinds = [e.kind for e in store.events(trial_id=trial_id)]
        assert kinds[-1] == "trial_interrupted"
        assert all(s.ended_wall is not None for s in store.sessions())
        interrupted_sessions = [e for e in store.events() if e.kind == "session_interrupted"]
        assert len(interrupted_sessions) == 1
        labels = [p.label for p in store.participants()]
        assert sorted(labels) == ["P01", "P02", "P03"]
        p01 = store.participant("P01").id
        p01_sessions = {s.id for s in store.sessions(p01)}
        numbers = [(t.mode, t.trial_number) for t in store.trials() if t.session_id in p01_sessions]
        # Trials 1-3 once each, and the killed trial 4 once: no duplicate.
        assert sorted(numbers) == sorted([(s.mode.value, s.number) for s in steps[:4]]), numbers


# -- storage faults mid-session ----------------------------------------------------------------


def test_a_full_disk_mid_trial_is_reported_and_no_sample_is_lost(tmpfs: Path) -> None:
    db = tmpfs / "study.sqlite"
    serve = start_serve(tmpfs.parent, "--db", str(db), "--participant", "P01")
    try:
        assert _state(serve)["storage"]["ok"] is True
        started = httpx.post(f"{serve.api_url}/api/trial/start", json={"force": True}, timeout=10)
        assert started.status_code == 200
        assert _wait_for(lambda: _state(serve)["trial_running"])
        time.sleep(0.5)  # samples of the running trial, before the disk fills
        filler = tmpfs / "filler"
        with filler.open("wb", buffering=0) as f, pytest.raises(OSError):
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        assert _wait_for(lambda: not _state(serve)["storage"]["ok"])
        state = _state(serve)
        assert "full" in state["storage"]["error"]
        assert state["storage"]["held_rows"] > 0
        # The arm is stopped in the fault state, which says why; the trial stopped with it.
        assert _wait_for(lambda: _state(serve)["fault"] is not None)
        state = _state(serve)
        assert "database writes failing" in state["fault"]["reason"]
        assert not state["trial_running"]
        time.sleep(0.3)
        np.testing.assert_array_equal(_state(serve)["q_rad"], state["q_rad"])  # the arm is still
        hand = state["start_hand"]
        body = {"t_s": 0.0, "position_m": hand["position_m"], "wxyz": hand["wxyz"]}
        pose = httpx.post(f"{serve.api_url}/api/pose", json=body, timeout=10)
        assert pose.status_code == 503 and "database writes failing" in pose.json()["detail"]
        # Clearing while the file still refuses rows keeps the fault.
        refused = httpx.post(f"{serve.api_url}/api/fault/clear", timeout=10)
        assert refused.status_code == 409 and "still cannot be written" in refused.json()["detail"]
        # What needs the file at once is refused with a message, and changes nothing.
        switched = httpx.put(f"{serve.api_url}/api/participant", json={"label": "P02"}, timeout=10)
        assert switched.status_code == 503 and "full" in switched.json()["detail"]
        assert _state(serve)["participant"] == "P01"
        filler.unlink()
        assert _wait_for(
            lambda: _state(serve)["storage"]["ok"] and _state(serve)["storage"]["held_rows"] == 0
        )
        storage = _state(serve)["storage"]
        assert storage["ok"] and storage["held_rows"] == 0 and storage["dropped_rows"] == 0
        recorded = storage["recorded_rows"]
        # Back: the experimenter clears the fault and the console takes poses again.
        assert httpx.post(f"{serve.api_url}/api/fault/clear", timeout=10).status_code == 200
        assert _state(serve)["fault"] is None
    finally:
        assert serve.stop() == 0, serve.output()
    with Store(db) as store:
        (trial,) = store.trials()
        (chunk,) = list(store.iter_samples([trial.id]))
        assert len(chunk["t"]) == recorded > 10  # every sample recorded reached the file
        assert np.all(np.diff(chunk["t"]) > 0)


# -- start-up errors ---------------------------------------------------------------------------


def test_a_second_serve_on_the_same_database_is_refused(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    first = start_serve(tmp_path / "a")
    try:
        result = _serve_once(
            "--db",
            str(first.db_path),
            "--port",
            str(free_port()),
        )
        assert result.returncode == 2, result.stdout + result.stderr
        line = _one_line(result.stderr)
        assert "already being written" in line and f"pid {first.process.pid}" in line
        assert _state(first)["participant"]  # the first goes on
    finally:
        assert first.stop() == 0


def test_a_port_in_use_is_named_in_one_line(tmp_path: Path) -> None:
    # serve opens one TCP port (the view is relayed through it): taken, serve says so and stops.
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    try:
        result = _serve_once("--db", str(tmp_path / "s.sqlite"), "--port", str(port))
    finally:
        taken.close()
    assert result.returncode == 2, result.stdout + result.stderr
    line = _one_line(result.stderr)
    assert f"port {port} (--port)" in line and "in use" in line
    assert "console:" not in result.stdout


def test_a_read_only_database_at_start_is_one_line_and_exit_2(tmpfs: Path) -> None:
    db = tmpfs / "study.sqlite"
    with Store(db) as store:
        store.ensure_participant("P01", 0)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    result = _serve_once("--db", str(db), "--port", str(free_port()))
    assert result.returncode == 2, result.stdout + result.stderr
    line = _one_line(result.stderr)
    assert "read-only" in line and str(db) in line
