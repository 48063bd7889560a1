"""The drag gizmo as the hand (app.console.gizmo) on a real viser server: its handles along the
world axes, the hand's rotation kept apart, and why the hand's own axes misled a drag."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pinocchio as pin
import pytest
import viser

from app.console.gizmo import HandGizmo
from app.experiment.frames import position_wxyz_from_se3
from app.experiment.layout import default_layout
from tests.conftest import free_port


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        yield s
    finally:
        s.stop()


def test_world_axes_keep_the_node_upright_and_the_hand_where_it_is(
    server: viser.ViserServer,
) -> None:
    T_hand = default_layout("gen3").T_world_hand_start
    handle = server.scene.add_transform_controls("/g")
    gizmo = HandGizmo(handle, T_hand)
    assert np.allclose(handle.wxyz, (1.0, 0.0, 0.0, 0.0))
    assert np.allclose(handle.position, T_hand.translation)
    assert gizmo.hand().isApprox(T_hand, 1e-12)
    # A ring drag turns the node 30 deg about world z: the hand turns with it.
    turn = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.radians(30.0)])), np.zeros(3))
    _, wxyz = position_wxyz_from_se3(turn)
    T_dragged = gizmo.hand_of(handle.position, wxyz)
    expected = pin.SE3(turn.rotation @ T_hand.rotation, T_hand.translation)
    assert T_dragged.isApprox(expected, 1e-12)
    handle.wxyz = wxyz  # what the client's drag leaves in the handle
    assert gizmo.hand().isApprox(expected, 1e-12)
    # At the drag's end the node is upright again and the hand stays turned.
    gizmo.drag_ended()
    assert np.allclose(handle.wxyz, (1.0, 0.0, 0.0, 0.0))
    assert gizmo.hand().isApprox(expected, 1e-12)
    # A drag along the world z arrow moves the hand along world z only.
    moved = gizmo.hand_of(handle.position + np.array([0.0, 0.0, 0.05]), handle.wxyz)
    assert np.allclose(moved.translation - expected.translation, (0.0, 0.0, 0.05))
    assert np.allclose(moved.rotation, expected.rotation)


def test_the_switch_to_the_hands_axes_keeps_the_hand(server: viser.ViserServer) -> None:
    T_hand = default_layout("gen3").T_world_hand_start
    handle = server.scene.add_transform_controls("/g")
    gizmo = HandGizmo(handle, T_hand)
    gizmo.set_world_axes(False)
    assert not gizmo.world_axes
    _, wxyz = position_wxyz_from_se3(T_hand)
    assert np.allclose(handle.wxyz, wxyz) and gizmo.hand().isApprox(T_hand, 1e-12)
    gizmo.set_world_axes(True)
    assert np.allclose(handle.wxyz, (1.0, 0.0, 0.0, 0.0)) and gizmo.hand().isApprox(T_hand, 1e-12)


def _angle_to_view_deg(direction: np.ndarray, point: np.ndarray, eye: np.ndarray) -> float:
    ray = (point - eye) / np.linalg.norm(point - eye)
    return float(np.degrees(np.arccos(abs(np.dot(direction, ray)))))


def test_the_hands_red_arrow_points_along_the_view_and_the_world_arrows_less() -> None:
    """Why a drag on the hand-aligned red arrow moved the hand 2-3x what it looked like: the
    drag itself is exact (in Chromium the grabbed point stays under the cursor, and the hand
    moves by the gizmo's displacement), but at the start pose the hand's +x axis (the wand's
    direction) lies 28 deg from the console camera's line of sight, so on screen it is
    foreshortened by 1 / sin(28 deg), 2.1x (2.7x at the arrow's grip, measured in Chromium: 5
    cm along it shows as 14 px, 5 cm across the view as 39 px): a drag that looks like 1 cm
    moves the hand 2-3 cm, mostly away from the viewer. Of the world's arrows, sideways (y)
    stands square to the line of sight and up (z) at 38 deg (1.6x, the camera looks down on
    the table); only the world x arrow points into the scene, which is how it looks."""
    layout = default_layout("gen3")
    T_hand = layout.T_world_hand_start
    eye = np.array(layout.eye_position_world)
    p = T_hand.translation

    def foreshortening(direction: np.ndarray) -> float:
        return float(1.0 / np.sin(np.radians(_angle_to_view_deg(direction, p, eye))))

    hand_red = foreshortening(T_hand.rotation[:, 0])
    assert hand_red > 2.0
    world_y = foreshortening(np.array([0.0, 1.0, 0.0]))
    world_z = foreshortening(np.array([0.0, 0.0, 1.0]))
    assert world_y < 1.05 and world_z < 1.7
    assert world_z < hand_red
