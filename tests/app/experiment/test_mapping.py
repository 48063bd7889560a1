"""The Direct and Wand mappings: the paper's invariants, exact to 1e-9 on random poses (the
hybrid modes' own invariants are in test_mapping_hybrid.py)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import InvalidPose, WandError
from app.experiment.mapping import (
    PAPER_MODES,
    DirectMapping,
    MappingNotAnchored,
    Mode,
    UnknownMode,
    WandMapping,
    make_mapping,
    parse_mode,
)

TOL = 1e-9
SETTINGS = settings(max_examples=60, deadline=None)

unit = st.floats(-1.0, 1.0, allow_nan=False)
coord = st.floats(-2.0, 2.0, allow_nan=False)


@st.composite
def poses(draw: st.DrawFn) -> pin.SE3:
    axis = np.array([draw(unit), draw(unit), draw(unit)])
    norm = float(np.linalg.norm(axis))
    axis = np.array([1.0, 0.0, 0.0]) if norm < 1e-3 else axis / norm
    angle = draw(st.floats(0.0, math.pi, allow_nan=False))
    return pin.SE3(pin.exp3(angle * axis), np.array([draw(coord), draw(coord), draw(coord)]))


@st.composite
def unit_vectors(draw: st.DrawFn) -> np.ndarray:
    v = np.array([draw(unit), draw(unit), draw(unit)])
    norm = float(np.linalg.norm(v))
    return np.array([0.0, 0.0, 1.0]) if norm < 1e-3 else v / norm


modes = st.sampled_from(list(PAPER_MODES))


def assert_se3_close(T_a: pin.SE3, T_b: pin.SE3, tol: float = TOL) -> None:
    assert np.allclose(T_a.homogeneous, T_b.homogeneous, atol=tol, rtol=0), (T_a, T_b)


def anchored(mode: Mode, T_hand0: pin.SE3, T_des0: pin.SE3) -> DirectMapping | WandMapping:
    mapping = make_mapping(mode)
    mapping.anchor(T_hand0, T_des0)
    assert isinstance(mapping, DirectMapping | WandMapping)
    return mapping


@SETTINGS
@given(modes, poses(), poses())
def test_desired_of_the_anchor_hand_is_the_anchor_desired(
    mode: Mode, T_hand0: pin.SE3, T_des0: pin.SE3
) -> None:
    assert_se3_close(anchored(mode, T_hand0, T_des0).desired(T_hand0), T_des0)


@SETTINGS
@given(modes, poses(), poses(), poses())
def test_hand_for_inverts_desired(
    mode: Mode, T_hand0: pin.SE3, T_des0: pin.SE3, T_hand: pin.SE3
) -> None:
    mapping = anchored(mode, T_hand0, T_des0)
    assert_se3_close(mapping.hand_for(mapping.desired(T_hand)), T_hand)
    assert_se3_close(mapping.desired(mapping.hand_for(T_hand)), T_hand)


@SETTINGS
@given(poses(), poses(), poses())
def test_direct_reproduces_the_hand_displacement_in_its_start_frame(
    T_hand0: pin.SE3, T_des0: pin.SE3, T_hand: pin.SE3
) -> None:
    T_des = anchored(Mode.DIRECT, T_hand0, T_des0).desired(T_hand)
    # T_E_R*(t0)->E_R*(t) == T_E_H(t0)->E_H(t)
    assert_se3_close(T_des0.inverse() * T_des, T_hand0.inverse() * T_hand)


@SETTINGS
@given(poses(), poses(), poses(), poses())
def test_direct_relative_motion_between_any_two_hand_poses_is_one_to_one(
    T_hand0: pin.SE3, T_des0: pin.SE3, T_a: pin.SE3, T_b: pin.SE3
) -> None:
    mapping = anchored(Mode.DIRECT, T_hand0, T_des0)
    hand_step = T_hand0.inverse() * T_b * (T_hand0.inverse() * T_a).inverse()
    des_step = (
        T_des0.inverse()
        * mapping.desired(T_b)
        * (T_des0.inverse() * mapping.desired(T_a)).inverse()
    )
    assert_se3_close(des_step, hand_step)


@SETTINGS
@given(poses(), poses(), poses())
def test_wand_keeps_the_tip_rigidly_fixed_in_the_hand(
    T_hand0: pin.SE3, T_des0: pin.SE3, T_hand: pin.SE3
) -> None:
    mapping = anchored(Mode.WAND, T_hand0, T_des0)
    assert_se3_close(T_hand.inverse() * mapping.desired(T_hand), T_hand0.inverse() * T_des0)


@SETTINGS
@given(poses(), st.floats(0.05, 1.0), unit_vectors(), st.floats(-math.pi, math.pi))
def test_wand_rotation_about_the_palm_moves_the_tip_by_the_chord(
    T_hand0: pin.SE3, length_m: float, axis: np.ndarray, angle: float
) -> None:
    # A wand of length L along the hand's +x, as in the layout.
    T_des0 = T_hand0 * pin.SE3(np.eye(3), np.array([length_m, 0.0, 0.0]))
    mapping = anchored(Mode.WAND, T_hand0, T_des0)
    # Rotate the hand about an axis perpendicular to the wand, through the palm (hand origin).
    wand_dir = T_hand0.rotation[:, 0]
    perp = np.cross(wand_dir, axis)
    if np.linalg.norm(perp) < 1e-3:
        perp = np.cross(wand_dir, T_hand0.rotation[:, 1])
    perp /= np.linalg.norm(perp)
    R = pin.exp3(angle * perp)
    T_hand = pin.SE3(R @ T_hand0.rotation, T_hand0.translation)
    T_des = mapping.desired(T_hand)
    moved = float(np.linalg.norm(T_des.translation - T_des0.translation))
    assert moved == pytest.approx(2 * length_m * math.sin(abs(angle) / 2), abs=TOL)
    turned = float(np.linalg.norm(pin.log3(T_des0.rotation.T @ T_des.rotation)))
    assert turned == pytest.approx(abs(angle), abs=1e-7)  # log3 near pi loses a little


@SETTINGS
@given(modes, poses(), poses(), poses(), poses())
def test_reanchoring_or_switching_mode_never_makes_the_desired_pose_jump(
    first: Mode, T_hand0: pin.SE3, T_des0: pin.SE3, T_hand1: pin.SE3, T_hand2: pin.SE3
) -> None:
    mapping = anchored(first, T_hand0, T_des0)
    T_des1 = mapping.desired(T_hand1)
    for mode in PAPER_MODES:  # re-anchor in the same mode and switch to the other one
        switched = anchored(mode, T_hand1, T_des1)
        assert_se3_close(switched.desired(T_hand1), T_des1)
        assert_se3_close(switched.hand_for(T_des1), T_hand1)
        # and it continues from there: the motion after the switch follows the new mode
        expected = (
            T_des1 * T_hand1.inverse() * T_hand2
            if mode is Mode.DIRECT
            else T_hand2 * T_hand1.inverse() * T_des1
        )
        assert_se3_close(switched.desired(T_hand2), expected)


def test_same_pure_rotation_at_the_anchor_differs_between_modes() -> None:
    """Direct turns the effector in place; Wand swings the tip on a 45 cm lever."""
    T_hand0 = pin.SE3(np.eye(3), np.array([0.9, 0.0, 0.4]))
    T_des0 = T_hand0 * pin.SE3(np.eye(3), np.array([0.45, 0.0, 0.0]))
    T_hand = pin.SE3(pin.exp3(np.array([0.0, 0.0, math.pi / 2])), T_hand0.translation)
    direct = anchored(Mode.DIRECT, T_hand0, T_des0).desired(T_hand)
    wand = anchored(Mode.WAND, T_hand0, T_des0).desired(T_hand)
    assert np.allclose(direct.translation, T_des0.translation, atol=TOL)
    assert np.allclose(wand.translation, [0.9, 0.45, 0.4], atol=TOL)
    assert np.allclose(direct.rotation, wand.rotation, atol=TOL)


def test_wand_exposes_its_geometry() -> None:
    T_hand0 = pin.SE3(pin.exp3(np.array([0.3, -0.2, 1.0])), np.array([0.1, 0.2, 0.3]))
    T_tip = pin.SE3(np.eye(3), np.array([0.45, 0.0, 0.0]))
    mapping = anchored(Mode.WAND, T_hand0, T_hand0 * T_tip)
    assert isinstance(mapping, WandMapping)
    assert_se3_close(mapping.T_hand_tip, T_tip)
    assert mapping.length_m == pytest.approx(0.45, abs=TOL)


@pytest.mark.parametrize("mode", list(Mode))
def test_unanchored_use_is_refused_with_a_clear_error(mode: Mode) -> None:
    mapping = make_mapping(mode)
    assert not mapping.anchored
    for call in (mapping.follow, mapping.hand_for):
        with pytest.raises(MappingNotAnchored, match="not anchored: call anchor"):
            call(pin.SE3.Identity())
    with pytest.raises(MappingNotAnchored):
        _ = mapping.T_world_hand0
    with pytest.raises(MappingNotAnchored):
        mapping.advance(1.0)
    assert issubclass(MappingNotAnchored, WandError)


def test_anchor_refuses_nan() -> None:
    bad = pin.SE3(np.eye(3), np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(InvalidPose, match="NaN"):
        DirectMapping().anchor(bad, pin.SE3.Identity())


def test_anchor_copies_its_inputs() -> None:
    T_hand0 = pin.SE3.Identity()
    mapping = anchored(Mode.DIRECT, T_hand0, pin.SE3.Identity())
    T_hand0.translation = np.array([1.0, 0.0, 0.0])
    assert_se3_close(mapping.T_world_hand0, pin.SE3.Identity())


def test_mode_values_and_parsing() -> None:
    assert [m.value for m in Mode] == ["direct", "wand", "scaled", "velocity"]
    assert [m for m in Mode if m.paper] == list(PAPER_MODES)
    assert parse_mode("wand") is Mode.WAND
    assert isinstance(make_mapping("direct"), DirectMapping)
    assert isinstance(make_mapping(Mode.WAND), WandMapping)
    assert make_mapping("wand").mode is Mode.WAND
    with pytest.raises(UnknownMode, match="known modes: direct, wand, scaled, velocity"):
        make_mapping("joystick")
