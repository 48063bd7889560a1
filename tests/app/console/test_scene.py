"""The scene drawn into a real viser server from real view states (a Runtime on a SQLite file):
what removing feedback hides (the blue cube's drop-line and footprint too), the flash where a
target was reached, the participant's edges-only held cube, and the console's top/side view."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import viser

from app.console.participant_view import depth_map_svg, estop_banner_html
from app.console.runtime import Runtime, RuntimeConfig
from app.console.scene import FLASH_S, Scene
from tests.conftest import free_port


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[Runtime, viser.ViserServer]]:
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="S01"))
    runtime.tick(0.0)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        yield runtime, server
    finally:
        runtime.close()
        server.stop()


def _view(runtime: Runtime, **changes: Any) -> Any:
    view = runtime.view_state()
    assert view is not None
    T = view.T_world_effector * pin.SE3(np.eye(3), np.array([0.0, 0.05, 0.1]))
    defaults = {"T_world_desired": T, "T_world_target": T, "trial_number": 1, "target_index": 0}
    return dataclasses.replace(view, **{**defaults, **changes})


def _links(scene: Scene) -> list[pin.SE3]:
    return [pin.SE3.Identity() for _ in scene.visuals]


def test_removing_feedback_hides_the_blue_cube_its_drop_line_and_footprint(rig: Any) -> None:
    runtime, server = rig
    scene = Scene(server, runtime.robot, runtime.layout)
    shown = _view(runtime, feedback=True)
    scene.draw(shown, _links(scene))
    assert scene.desired.visible and scene.footprints["desired"].visible
    line = np.asarray(scene.drop_lines.points)[0]
    assert np.linalg.norm(line[0] - line[1]) > 0.3, "a drop-line from the blue cube to the table"
    table_z = runtime.layout.box.table_z_m
    assert abs(float(line[1][2]) - table_z) < 0.01

    scene.draw(dataclasses.replace(shown, feedback=False), _links(scene))
    assert not scene.desired.visible and not scene.footprints["desired"].visible
    line = np.asarray(scene.drop_lines.points)[0]
    assert np.allclose(line[0], line[1]), "no drop-line for a hidden blue cube"
    # The rest stays: the current effector's and the target's cues.
    assert scene.footprints["effector"].visible and scene.footprints["target"].visible
    assert scene.effector.visible and scene.target.visible


def test_a_reached_target_flashes_green_where_it_was(rig: Any, monkeypatch: Any) -> None:
    runtime, server = rig
    scene = Scene(server, runtime.robot, runtime.layout)
    first = _view(runtime, in_tolerance=True)
    scene.draw(first, _links(scene))
    assert scene.target_ok.visible and not scene.target.visible
    assert scene.footprints["target_ok"].visible and not scene.footprints["target"].visible
    assert not scene.flash.visible
    elsewhere = first.T_world_effector * pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0]))
    nxt = dataclasses.replace(first, in_tolerance=False, target_index=1, T_world_target=elsewhere)
    scene.draw(nxt, _links(scene))
    assert scene.flash.visible, "the reached target flashes"
    assert np.allclose(scene.flash.position, first.T_world_target.translation)
    assert scene.target.visible and not scene.target_ok.visible
    import app.console.scene as scene_module

    later = scene_module.time.monotonic() + FLASH_S + 0.1
    monkeypatch.setattr(scene_module.time, "monotonic", lambda: later)
    scene.draw(nxt, _links(scene))
    assert not scene.flash.visible, "the flash ends"


def test_the_participant_sees_the_held_cube_as_edges_only(rig: Any) -> None:
    runtime, server = rig
    participant = Scene(server, runtime.robot, runtime.layout, participant=True)
    view = _view(runtime, mode="direct", T_world_hand=runtime.layout.T_world_hand_start)
    participant.draw(view, _links(participant))
    assert participant.held_cube.visible
    assert isinstance(participant.held_cube, viser.LineSegmentsHandle)


def test_the_depth_map_and_the_banner_say_what_is_shown(rig: Any) -> None:
    runtime, _ = rig
    shown = _view(runtime, feedback=True)
    svg = depth_map_svg(shown, runtime.layout)
    assert svg.count("<svg") == 1 and "top" in svg and "side" in svg
    assert "rgb(10, 30, 140)" in svg, "the blue cube is drawn while feedback is shown"
    assert "rgb(10, 30, 140)" not in depth_map_svg(
        dataclasses.replace(shown, feedback=False), runtime.layout
    )
    assert estop_banner_html(False, None, participant=True) == ""
    assert "E-STOPPED" in estop_banner_html(True, None, participant=True)
    assert "E-STOPPED" in estop_banner_html(True, None, participant=False)
    # A fault stops the arm: the participant sees it stopped (the console has the fault banner).
    assert "STOPPED" in estop_banner_html(False, "disk full", participant=True)
    assert estop_banner_html(False, "disk full", participant=False) == ""
    # A running trial's lost hand: the participant reads why the arm waits (the page showed
    # nothing), in amber; the stops win over it; the console says it in its panel instead.
    lost = estop_banner_html(False, None, participant=True, input_lost=True)
    assert "TRACKING LOST: the arm waits" in lost and "#b35c00" in lost
    assert "E-STOPPED" in estop_banner_html(True, None, participant=True, input_lost=True)
    assert estop_banner_html(False, None, participant=False, input_lost=True) == ""


def test_poses_go_through_the_fast_path_and_small_moves_send_nothing(rig: Any) -> None:
    from app.console.scene import MIN_MOVE_M, MIN_TURN_RAD, PoseQueue, Sent, place

    _, server = rig
    box = server.scene.add_box("/probe", dimensions=(0.1, 0.1, 0.1), color=(1, 2, 3))
    queue = PoseQueue(box)
    assert queue.direct, "this viser's node internals changed: the public setters are used"
    sent: Sent = {}
    T = pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.array([0.4, -0.1, 0.5]))
    place(box, T, sent, queue)
    assert np.allclose(box.position, T.translation, atol=0, rtol=0)
    R = pin.Quaternion(box.wxyz[0], *box.wxyz[1:]).toRotationMatrix()
    assert np.allclose(R, T.rotation, atol=1e-12)
    # Below both thresholds: the node keeps what was sent.
    tiny = pin.SE3(pin.exp3(np.array([0.0, 0.0, MIN_TURN_RAD / 3])), np.zeros(3))
    nudged = pin.SE3(T.rotation, T.translation + np.array([MIN_MOVE_M / 3, 0.0, 0.0])) * tiny
    place(box, nudged, sent, queue)
    assert np.array_equal(box.position, T.translation)
    # Past the position threshold only: the position is sent, the orientation kept.
    moved = pin.SE3(T.rotation, T.translation + np.array([3 * MIN_MOVE_M, 0.0, 0.0])) * tiny
    wxyz = box.wxyz.copy()
    place(box, moved, sent, queue)
    assert np.allclose(box.position, moved.translation, atol=0, rtol=0)
    assert np.array_equal(box.wxyz, wxyz)
    # A turn past its threshold is sent.
    turned = moved * pin.SE3(pin.exp3(np.array([0.0, 0.0, 3 * MIN_TURN_RAD])), np.zeros(3))
    place(box, turned, sent, queue)
    R = pin.Quaternion(box.wxyz[0], *box.wxyz[1:]).toRotationMatrix()
    assert np.allclose(R, turned.rotation, atol=1e-12)


def test_the_fast_path_reaches_a_client_as_the_setter_would(rig: Any) -> None:
    """What a connected client receives for a node moved through the fast path: the same
    SetPositionMessage viser's own setter queues (decoded from the wire)."""
    import asyncio

    from app.console.scene import PoseQueue
    from tests.viser_client import SceneFrames, viewer

    _, server = rig
    box = server.scene.add_box("/probe", dimensions=(0.1, 0.1, 0.1), color=(1, 2, 3))
    queue = PoseQueue(box)
    port = server.get_port()

    async def receive() -> list[tuple[str, tuple[float, ...]]]:
        got: list[tuple[str, tuple[float, ...]]] = []
        frames = SceneFrames()
        async with viewer(f"ws://127.0.0.1:{port}/") as ws:
            await asyncio.sleep(0.5)  # the backlog

            async def until(n: int) -> None:
                deadline = asyncio.get_running_loop().time() + 10.0
                while len(got) < n and asyncio.get_running_loop().time() < deadline:
                    data = await asyncio.wait_for(ws.recv(), 10.0)
                    assert isinstance(data, bytes)
                    for m in frames.positions(data, "/probe"):
                        got.append((m["owner"], tuple(m["position"])))

            # One at a time: two pending updates of one node coalesce into the last.
            queue.position(box, (0.25, 0.5, 0.75))
            await until(1)
            box.position = (0.5, 0.25, 0.125)  # viser's own setter, for comparison
            await until(2)
        return got

    got = asyncio.run(receive())
    assert [p for _, p in got] == [(0.25, 0.5, 0.75), (0.5, 0.25, 0.125)]
    assert got[0][0] == got[1][0], "stamped with the same owner as the setter's"
