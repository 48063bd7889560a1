"""The viewer's drawing thread: an exception in a frame is logged and drawing goes on; the
heartbeat that keeps "view stale" away is renewed only by frames drawn whole. A real Runtime
(SQLite file), a real viser server on loopback and the real drawing code."""

from __future__ import annotations

import dataclasses
import functools
import logging
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import viser

from app.console.participant_view import ParticipantView
from app.console.runtime import Runtime, RuntimeConfig
from app.console.viewer import STALE_AFTER_S, ConsoleViewer, stale_overlay_html
from tests.app.console.conftest import drawn
from tests.conftest import free_port
from tests.conftest import wait_for as shared_wait_for

_wait_for = functools.partial(shared_wait_for, timeout_s=30.0)


@pytest.fixture
def viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[ConsoleViewer]:
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="V01"))
    runtime.tick(0.0)  # one control tick: there is a robot state to draw
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    # As if a browser were connected: the thread draws only for someone looking.
    monkeypatch.setattr(server, "get_clients", lambda: {0: object()})
    view = ConsoleViewer(server, runtime)
    try:
        yield view
    finally:
        view.stop()
        runtime.close()
        server.stop()


def test_an_exception_in_a_frame_is_logged_and_drawing_goes_on(
    viewer: ConsoleViewer, caplog: pytest.LogCaptureFixture
) -> None:
    real_draw = viewer.draw
    failures = 3

    def flaky_draw(view: Any) -> None:
        nonlocal failures
        if failures:
            failures -= 1
            raise RuntimeError("deque mutated during iteration")
        real_draw(view)

    viewer.draw = flaky_draw  # type: ignore[method-assign]
    caplog.set_level(logging.ERROR, logger="wand_teleop.viewer")
    viewer.start()
    assert _wait_for(lambda: viewer.frames_drawn >= 5)
    assert viewer._thread is not None and viewer._thread.is_alive()
    assert viewer.frame_errors == 3
    assert viewer.last_frame_error == "RuntimeError: deque mutated during iteration"
    # Logged with its traceback, once (the next ones within ERROR_LOG_PERIOD_S only counted).
    records = [r for r in caplog.records if r.name == "wand_teleop.viewer"]
    assert len(records) == 1 and records[0].exc_info is not None
    assert "drawing goes on" in records[0].getMessage()
    # The heartbeat is renewed by the frames drawn since.
    assert _wait_for(lambda: viewer._beat >= 2)
    assert viewer.stale_overlay.content == stale_overlay_html(viewer._beat)
    # And a failed frame is the session's fault state: the arm stops until the experimenter
    # clears it, and the state, the banner and the database say why.
    runtime = viewer.runtime
    reason = "ViewFailed: view: RuntimeError: deque mutated during iteration"
    assert runtime.state()["fault"]["reason"] == reason
    assert _wait_for(lambda: viewer.fault_banner.visible)
    assert "deque mutated during iteration" in viewer.fault_banner.content
    runtime.recorder.flush()
    assert [e.kind for e in runtime.store.events()].count("fault") == 1  # latched once


def test_a_fast_lane_that_keeps_failing_stops_no_frame(viewer: ConsoleViewer) -> None:
    """The desired cube's fast lane and the frame fail apart: a broken fast lane is counted and
    every frame is still drawn (and the heartbeat renewed)."""

    def broken_fast_lane() -> None:
        raise RuntimeError("fast lane broken")

    viewer._send_desired = broken_fast_lane  # type: ignore[method-assign]
    viewer.start()
    assert _wait_for(lambda: viewer.frames_drawn >= 5)
    assert viewer.frame_errors >= 5
    assert viewer.last_frame_error == "RuntimeError: fast lane broken"
    assert viewer._thread is not None and viewer._thread.is_alive()
    assert (
        viewer.runtime.state()["fault"]["reason"]
        == "ViewFailed: view: RuntimeError: fast lane broken"
    )


def test_frames_that_keep_failing_let_the_view_go_stale(viewer: ConsoleViewer) -> None:
    def broken_draw(view: Any) -> None:
        raise RuntimeError("deque mutated during iteration")

    viewer.draw = broken_draw  # type: ignore[method-assign]
    before = viewer.stale_overlay.content
    viewer.start()
    assert _wait_for(lambda: viewer.frame_errors >= 20)
    assert viewer._thread is not None and viewer._thread.is_alive()
    assert viewer._beat == 0 and viewer.stale_overlay.content == before
    assert viewer.runtime.snapshot().fault is not None  # the arm stopped at the first one


def test_the_overlay_shows_itself_after_the_stale_delay_unless_replaced() -> None:
    html = stale_overlay_html(7)
    assert f"{STALE_AFTER_S}s forwards" in html and "visibility:hidden" in html
    assert 'data-beat="7"' in html and "view stale" in html
    assert stale_overlay_html(8) != html  # each beat is new content: the delay restarts


def test_the_status_says_when_the_database_cannot_be_written(
    viewer: ConsoleViewer, tmp_path: Path
) -> None:
    runtime = viewer.runtime
    runtime.start()
    runtime.start_trial(force=True)
    assert _wait_for(lambda: runtime.snapshot().trial_running)
    other = sqlite3.connect(runtime.config.db_path, isolation_level=None)
    try:
        other.execute("BEGIN EXCLUSIVE")  # another program holds the database
        assert _wait_for(lambda: not runtime.recorder.health().ok)
        view = runtime.view_state()
        assert view is not None and view.storage_problem is not None
        viewer.draw(view)
        assert "STORAGE: database writes failing: database is locked" in viewer.status.content
        # The message is shown as text (escaped markdown: it holds a file's error and path).
        assert r"rows held in memory \(at most 120000\)" in viewer.status.content
        other.execute("ROLLBACK")
        assert _wait_for(lambda: runtime.recorder.health().ok)
    finally:
        other.close()
    view = runtime.view_state()
    assert view is not None and view.storage_problem is None
    viewer.draw(view)
    assert "STORAGE" not in viewer.status.content


@pytest.fixture
def viewer_with_participant(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[ConsoleViewer]:
    """A viewer drawing the console's server and the participant's (both watched)."""
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="V01"))
    runtime.tick(0.0)
    servers = [
        viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False) for _ in range(2)
    ]
    for server in servers:
        monkeypatch.setattr(server, "get_clients", lambda: {0: object()})
    participant = ParticipantView(servers[1], runtime.robot, runtime.layout)
    view = ConsoleViewer(servers[0], runtime, participant=participant)
    try:
        yield view
    finally:
        view.stop()
        runtime.close()
        for server in servers:
            server.stop()


def test_the_desired_cube_is_sent_alone_between_frames_to_the_participant(
    viewer_with_participant: ConsoleViewer,
) -> None:
    """The fast lane: the desired cube's new pose reaches the participant's scene without a
    frame (nothing else moves, and the console's scene waits for its frame), and not while
    feedback hides it."""
    viewer = viewer_with_participant
    assert viewer.participant is not None
    participant = viewer.participant.scene
    rt = viewer.runtime
    rt.start_trial(force=True)
    rt.loop.step_n(3)
    view = drawn(viewer)
    assert view.T_world_desired is not None and participant.desired.visible
    frames, effector = viewer.frames_drawn, np.array(participant.effector.position)
    console_desired = np.array(viewer.scene.desired.position)

    def hand_moved(dy: float) -> pin.SE3:
        T_hand = rt.layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([0.0, dy, 0.0]))
        rt.submit_gizmo_pose(T_hand, 0)
        rt.loop.step_n(2)
        T = rt.desired_pose()
        assert T is not None
        return T

    T = hand_moved(0.005)
    assert not np.allclose(participant.desired.position, T.translation)
    viewer._send_desired()
    assert np.allclose(participant.desired.position, T.translation, atol=1e-6)
    assert viewer.frames_drawn == frames
    assert np.array_equal(participant.effector.position, effector), "only the desired cube"
    assert np.array_equal(viewer.scene.desired.position, console_desired), "the console waits"
    drawn(viewer)
    assert np.allclose(viewer.scene.desired.position, T.translation, atol=1e-6)

    current = rt.view_state()
    assert current is not None
    viewer.draw(dataclasses.replace(current, feedback=False))
    assert not participant.desired.visible
    before = np.array(participant.desired.position)
    hand_moved(0.01)
    viewer._send_desired()
    assert np.array_equal(participant.desired.position, before), "a hidden cube is not moved"


def test_the_runtime_gives_the_desired_pose_only_while_a_target_runs(
    viewer: ConsoleViewer,
) -> None:
    rt = viewer.runtime
    assert rt.desired_pose() is None
    rt.start_trial(force=True)
    rt.loop.step_n(3)
    snap = rt.snapshot()
    T = rt.desired_pose()
    assert snap.T_world_desired is not None and T is not None
    assert np.allclose(T.homogeneous, snap.T_world_desired.homogeneous)
