"""The viewer's gizmo as a hand source (real viser server, real runtime, no browser): it never
takes over by itself, and only a connected tab that claimed the hand drives it."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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
