"""The viewer's gizmo as a hand source (real viser server, real runtime, no browser): it never
takes over by itself, and only a connected tab that claimed the hand drives it."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import viser

from app.console.runtime import Runtime, RuntimeConfig
from app.console.viewer import ConsoleViewer
from tests.conftest import free_port


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[Runtime, ConsoleViewer]]:
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "study.sqlite", participant="V01"))
    runtime.loop.step_n(3)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    viewer = ConsoleViewer(server, runtime)
    try:
        yield runtime, viewer
    finally:
        runtime.close()
        server.stop()


def test_the_gizmo_never_takes_over_a_quiet_stream(rig: Any) -> None:
    runtime, viewer = rig
    for _ in range(5):
        viewer._gizmo_as_hand()  # nobody claimed the hand: the gizmo submits nothing
    assert runtime.session.hand_poses_received == 0
    runtime.submit_hand_poses([("world", runtime.layout.T_world_hand_start, 0.0)])
    assert runtime.session.hand_poses_received == 1
    time.sleep(0.6)  # the stream has gone quiet (the old rule handed the hand to the gizmo)
    for _ in range(5):
        viewer._gizmo_as_hand()
    assert runtime.session.hand_poses_received == 1
    assert runtime.state()["hand_source"] == "api"


def test_a_gizmo_whose_tab_is_gone_drives_nothing(rig: Any) -> None:
    runtime, viewer = rig
    runtime.set_hand_source("gizmo:4242")  # a tab id that is not connected
    assert runtime.gizmo_client() == "4242"
    for _ in range(5):
        viewer._gizmo_as_hand()
    assert runtime.session.hand_poses_received == 0


def _drive(runtime: Runtime, viewer: ConsoleViewer, ticks: int) -> None:
    """The viewer's per-frame gizmo step and a control tick, ``ticks`` times."""
    for _ in range(ticks):
        viewer._gizmo_as_hand()
        runtime.loop.step_n(1)


@pytest.mark.parametrize("mode", ["direct", "wand", "scaled", "velocity"])
def test_the_gizmo_drives_every_mode(rig: Any, monkeypatch: Any, mode: str) -> None:
    """The claimed gizmo is the hand in each mapping, as the API's stream is (issue 17: every
    mode with every input): a 3 cm drag along the hand's x moves the desired effector 3 cm in
    Direct and Wand (a translation of the hand translates the tip), 2 x 3 cm in Scaled (its
    default gain), and at the velocity mode's rate while the gizmo is held off its anchor
    (2 /s x (3 - 1) cm past the 1 cm deadband), then not at all once it is back; never turned."""
    runtime, viewer = rig
    monkeypatch.setattr(viewer.server, "get_clients", lambda: {7: object()})  # the tab is open
    runtime.set_hand_source("gizmo:7")
    start = runtime.layout.T_world_hand_start
    viewer.hand_gizmo.place(start)
    _drive(runtime, viewer, 5)
    runtime.start_trial(mode=mode, practice=True, force=True)
    _drive(runtime, viewer, 5)
    snap = runtime.snapshot()
    assert snap.mapping is not None and snap.mapping.mode.value == mode
    assert runtime.state()["hand_source"] == "gizmo:7"
    before = snap.T_world_desired
    assert before is not None
    dragged = start * pin.SE3(np.eye(3), np.array([0.03, 0.0, 0.0]))  # along the hand's x
    viewer.hand_gizmo.place(dragged)
    _drive(runtime, viewer, 1)
    t1 = runtime.snapshot().t
    _drive(runtime, viewer, 50)
    snap = runtime.snapshot()
    assert snap.T_world_desired is not None
    moved = float(np.linalg.norm(snap.T_world_desired.translation - before.translation))
    assert np.allclose(snap.T_world_desired.rotation, before.rotation, atol=1e-9)
    if mode == "velocity":
        expected = 2.0 * (0.03 - 0.01) * (snap.t - t1)  # m/s times the time held off
        assert abs(moved - expected) < 0.2 * expected, (moved, expected)
        viewer.hand_gizmo.place(start)  # back inside the deadband: the effector stays
        _drive(runtime, viewer, 1)
        held = runtime.snapshot().T_world_desired
        _drive(runtime, viewer, 30)
        assert held is not None
        assert runtime.snapshot().T_world_desired.isApprox(held, 1e-9)
    else:
        gain = 2.0 if mode == "scaled" else 1.0
        assert moved == pytest.approx(gain * 0.03, abs=1e-9)
    assert runtime.session.hand_poses_received > 50  # every frame submitted the gizmo
