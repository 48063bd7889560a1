"""The hybrid mappings (Scaled Direct, Velocity, the live wand length): their invariants, exact
to 1e-9 on random poses, as test_mapping.py has them for Direct and Wand."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from app.experiment.mapping import (
    MAX_WAND_LENGTH_M,
    MIN_WAND_LENGTH_M,
    DirectMapping,
    Mapping,
    MappingParams,
    Mode,
    ScaledDirectMapping,
    VelocityMapping,
    WandMapping,
    make_mapping,
    mapping_from_params,
    shrink,
)

TOL = 1e-9
SETTINGS = settings(max_examples=60, deadline=None)

unit = st.floats(-1.0, 1.0, allow_nan=False)
coord = st.floats(-2.0, 2.0, allow_nan=False)
gains = st.floats(0.1, 5.0, allow_nan=False)
times = st.floats(0.0, 100.0, allow_nan=False)


def _axis(draw: st.DrawFn) -> np.ndarray:
    axis = np.array([draw(unit), draw(unit), draw(unit)])
    norm = float(np.linalg.norm(axis))
    return np.array([1.0, 0.0, 0.0]) if norm < 1e-3 else axis / norm


@st.composite
def poses(draw: st.DrawFn) -> pin.SE3:
    angle = draw(st.floats(0.0, math.pi, allow_nan=False))
    t = np.array([draw(coord), draw(coord), draw(coord)])
    return pin.SE3(pin.exp3(angle * _axis(draw)), t)


@st.composite
def displacements(draw: st.DrawFn, max_angle: float = 3.0, max_m: float = 0.5) -> pin.SE3:
    """A hand displacement from its anchor (rotation below pi: log3 is unique)."""
    angle = draw(st.floats(0.0, max_angle, allow_nan=False))
    t = _axis(draw) * draw(st.floats(0.0, max_m, allow_nan=False))
    return pin.SE3(pin.exp3(angle * _axis(draw)), t)


def assert_se3_close(T_a: pin.SE3, T_b: pin.SE3, tol: float = TOL) -> None:
    assert np.allclose(T_a.homogeneous, T_b.homogeneous, atol=tol, rtol=0), (T_a, T_b)


def anchored(mode: Mode, T_hand0: pin.SE3, T_des0: pin.SE3, t: float = 0.0, **kw: float) -> Mapping:
    mapping = make_mapping(mode, **kw)
    mapping.anchor(T_hand0, T_des0, t)
    return mapping


# ------------------------------------------------------------------ anchoring identity


@SETTINGS
@given(st.sampled_from(list(Mode)), poses(), poses(), times, st.floats(0.0, 5.0))
def test_every_mode_gives_the_anchor_desired_at_the_anchor_hand_and_stays_there(
    mode: Mode, T_hand0: pin.SE3, T_des0: pin.SE3, t0: float, dt: float
) -> None:
    mapping = anchored(mode, T_hand0, T_des0, t0)
    assert_se3_close(mapping.follow(T_hand0), T_des0)
    assert mapping.advance(t0 + dt) is None  # the hand at its anchor moves nothing
    assert_se3_close(mapping.follow(T_hand0), T_des0)


# ------------------------------------------------------------------ scaled Direct


@SETTINGS
@given(poses(), poses(), displacements(), gains, gains)
def test_scaled_direct_scales_the_translation_and_the_rotation_angle(
    T_hand0: pin.SE3, T_des0: pin.SE3, D: pin.SE3, k_p: float, k_r: float
) -> None:
    r = pin.log3(D.rotation)
    angle = float(np.linalg.norm(r))
    # the scaled (and unscaled, for hand_for) angles stay principal: log3 gives them back
    assume(max(k_r, 1 / k_r) * angle < math.pi - 1e-3)
    mapping = anchored(Mode.SCALED, T_hand0, T_des0, scaled_gain=k_p, scaled_rotation_gain=k_r)
    S = T_des0.inverse() * mapping.follow(T_hand0 * D)
    assert np.allclose(S.translation, k_p * D.translation, atol=TOL, rtol=0)
    assert np.allclose(pin.log3(S.rotation), k_r * r, atol=1e-8, rtol=0)
    # and hand_for inverts it both ways
    assert isinstance(mapping, ScaledDirectMapping)
    assert_se3_close(mapping.hand_for(mapping.desired(T_hand0 * D)), T_hand0 * D, 1e-8)
    assert_se3_close(mapping.desired(mapping.hand_for(T_des0 * D)), T_des0 * D, 1e-8)


@SETTINGS
@given(poses(), poses(), poses())
def test_scaled_direct_with_unit_gains_is_direct(
    T_hand0: pin.SE3, T_des0: pin.SE3, T_hand: pin.SE3
) -> None:
    direct = anchored(Mode.DIRECT, T_hand0, T_des0)
    scaled = anchored(Mode.SCALED, T_hand0, T_des0, scaled_gain=1.0, scaled_rotation_gain=1.0)
    D = T_hand0.inverse() * T_hand
    assume(float(np.linalg.norm(pin.log3(D.rotation))) < math.pi - 1e-3)
    assert_se3_close(scaled.follow(T_hand), direct.follow(T_hand), 1e-8)


@SETTINGS
@given(poses(), poses(), displacements(max_angle=0.0), gains, st.floats(1.0, 4.0))
def test_scaled_direct_translation_is_linear_in_its_gain(
    T_hand0: pin.SE3, T_des0: pin.SE3, D: pin.SE3, k: float, factor: float
) -> None:
    one = anchored(Mode.SCALED, T_hand0, T_des0, scaled_gain=k).follow(T_hand0 * D)
    more = anchored(Mode.SCALED, T_hand0, T_des0, scaled_gain=k * factor).follow(T_hand0 * D)
    step_one = one.translation - T_des0.translation
    step_more = more.translation - T_des0.translation
    assert np.allclose(step_more, factor * step_one, atol=TOL, rtol=0)


# ------------------------------------------------------------------ velocity


def velocity(
    T_hand0: pin.SE3,
    T_des0: pin.SE3,
    t0: float = 0.0,
    gain: float = 2.0,
    rotation_gain: float = 1.0,
    deadband_m: float = 0.01,
    deadband_deg: float = 5.0,
) -> VelocityMapping:
    mapping = make_mapping(
        Mode.VELOCITY,
        velocity_gain=gain,
        velocity_rotation_gain=rotation_gain,
        velocity_deadband_m=deadband_m,
        velocity_deadband_deg=deadband_deg,
    )
    assert isinstance(mapping, VelocityMapping)
    mapping.anchor(T_hand0, T_des0, t0)
    return mapping


@SETTINGS
@given(
    poses(),
    poses(),
    st.floats(1e-4, 0.05),  # the inverse's rounding (1e-16) is inside any deadband
    st.floats(0.01, 20.0),
    st.floats(0.0, 0.999),
    st.floats(0.0, 0.999),
    times,
    st.floats(0.001, 10.0),
)
def test_velocity_inside_the_deadband_commands_nothing(
    T_hand0: pin.SE3,
    T_des0: pin.SE3,
    db_m: float,
    db_deg: float,
    frac_p: float,
    frac_r: float,
    t0: float,
    dt: float,
) -> None:
    mapping = velocity(T_hand0, T_des0, t0, deadband_m=db_m, deadband_deg=db_deg)
    D = pin.SE3(
        pin.exp3(np.array([0.0, 1.0, 0.0]) * frac_r * math.radians(db_deg)),
        np.array([0.6, 0.0, 0.8]) * frac_p * db_m,
    )
    assert_se3_close(mapping.follow(T_hand0 * D), T_des0)
    assert not mapping.twist.any()
    assert mapping.advance(t0 + dt) is None
    assert_se3_close(mapping.T_world_desired, T_des0)


@SETTINGS
@given(poses(), displacements(), st.floats(0.0, 0.05), st.floats(0.0, 20.0), gains, gains)
def test_velocity_twist_is_the_gain_times_the_displacement_past_the_deadband(
    T_hand0: pin.SE3, D: pin.SE3, db_m: float, db_deg: float, k_v: float, k_w: float
) -> None:
    mapping = velocity(T_hand0, pin.SE3.Identity(), 0.0, k_v, k_w, db_m, db_deg)
    xi = mapping.twist_for(T_hand0 * D)
    p, r = D.translation, pin.log3(D.rotation)
    # v and w point along the displacement, shortened by the deadband, times the gain
    for got, x, k, db in ((xi[:3], p, k_v, db_m), (xi[3:], r, k_w, math.radians(db_deg))):
        n = float(np.linalg.norm(x))
        expected = np.zeros(3) if n <= db else k * (n - db) * x / n
        assert np.allclose(got, expected, atol=TOL, rtol=0)
    # doubling a gain doubles its half of the twist and leaves the other
    doubled = velocity(T_hand0, pin.SE3.Identity(), 0.0, 2 * k_v, k_w, db_m, db_deg)
    xi2 = doubled.twist_for(T_hand0 * D)
    assert np.allclose(xi2[:3], 2 * xi[:3], atol=TOL, rtol=0)
    assert np.allclose(xi2[3:], xi[3:], atol=TOL, rtol=0)


@SETTINGS
@given(st.floats(1e-5, 0.1), st.floats(-1e-6, 1e-6))
def test_the_deadband_edge_is_continuous(deadband: float, eps: float) -> None:
    x = np.array([0.0, 0.0, deadband + eps])
    assert float(np.linalg.norm(shrink(x, deadband))) <= max(0.0, eps) + TOL


@SETTINGS
@given(
    poses(),
    poses(),
    displacements(),
    times,
    st.lists(st.floats(0.0, 0.05), min_size=1, max_size=30),
)
def test_velocity_integrates_one_screw_whatever_the_ticks(
    T_hand0: pin.SE3, T_des0: pin.SE3, D: pin.SE3, t0: float, steps: list[float]
) -> None:
    mapping = velocity(T_hand0, T_des0, t0)
    mapping.follow(T_hand0 * D)
    xi = mapping.twist
    t = t0
    previous = T_des0
    for dt in steps:
        t += dt
        moved = mapping.advance(t)
        now = mapping.T_world_desired
        # each tick moves the pose by exactly the twist times the tick: no jump
        step = pin.log6(previous.inverse() * now).vector
        assert np.allclose(step, xi * dt, atol=1e-8, rtol=0) or np.linalg.norm(xi * dt) > 3.0
        if moved is not None:
            assert_se3_close(moved, now)
        previous = now
    expected = T_des0 * pin.exp6(pin.Motion(xi * (t - t0)))
    assert_se3_close(mapping.T_world_desired, expected, 1e-8)


@SETTINGS
@given(poses(), poses(), displacements(), times, st.floats(0.0, 5.0), st.floats(0.0, 1.0))
def test_velocity_hold_moves_nothing_and_advance_never_goes_back_in_time(
    T_hand0: pin.SE3, T_des0: pin.SE3, D: pin.SE3, t0: float, held: float, back: float
) -> None:
    mapping = velocity(T_hand0, T_des0, t0)
    mapping.follow(T_hand0 * D)
    mapping.hold(t0 + held)  # no fresh hand meanwhile: the pose stays
    assert_se3_close(mapping.T_world_desired, T_des0)
    assert mapping.advance(t0 + held - back) is None
    assert_se3_close(mapping.T_world_desired, T_des0)


@SETTINGS
@given(poses(), poses(), displacements(max_angle=1.0, max_m=0.3), poses())
def test_velocity_limit_is_where_it_goes_on_from(
    T_hand0: pin.SE3, T_des0: pin.SE3, D: pin.SE3, T_box: pin.SE3
) -> None:
    mapping = velocity(T_hand0, T_des0)
    mapping.follow(T_hand0 * D)
    mapping.advance(0.5)
    mapping.limit(T_box)  # the session's workspace clamp: no wind-up
    mapping.advance(0.75)
    assert_se3_close(
        mapping.T_world_desired, T_box * pin.exp6(pin.Motion(mapping.twist * 0.25)), 1e-8
    )


@SETTINGS
@given(poses(), poses(), displacements(max_angle=1.0, max_m=0.2), gains, gains)
def test_velocity_hand_for_brings_the_desired_pose_to_the_goal_in_its_horizon(
    T_hand0: pin.SE3, T_des0: pin.SE3, S: pin.SE3, k_v: float, k_w: float
) -> None:
    mapping = velocity(T_hand0, T_des0, 3.0, k_v, k_w)
    goal = T_des0 * S
    # the hand's rotation stays below pi (the twist's angle over its gain, plus the deadband)
    w = pin.log6(S).vector[3:] / VelocityMapping.HORIZON_S
    assume(float(np.linalg.norm(w)) / k_w + math.radians(5.0) < 3.0)
    hand = mapping.hand_for(goal)
    mapping.follow(hand)
    mapping.advance(3.0 + VelocityMapping.HORIZON_S)
    assert_se3_close(mapping.T_world_desired, goal, 1e-8)


# ------------------------------------------------------------------ the wand's live length


def wand(T_hand0: pin.SE3, length_m: float, rate: float, t0: float = 0.0) -> WandMapping:
    mapping = make_mapping(Mode.WAND, wand_length_rate_m_s=rate)
    assert isinstance(mapping, WandMapping)
    mapping.anchor(T_hand0, T_hand0 * pin.SE3(np.eye(3), np.array([length_m, 0.0, 0.0])), t0)
    return mapping


@SETTINGS
@given(
    poses(),
    st.floats(MIN_WAND_LENGTH_M, MAX_WAND_LENGTH_M),
    st.floats(MIN_WAND_LENGTH_M, MAX_WAND_LENGTH_M),
    st.floats(0.01, 1.0),
    poses(),
    times,
    st.lists(st.floats(0.0, 0.2), min_size=1, max_size=40),
)
def test_a_length_change_slides_the_tip_along_the_wand_at_the_rate_limit(
    T_hand0: pin.SE3,
    L0: float,
    L1: float,
    rate: float,
    T_hand: pin.SE3,
    t0: float,
    steps: list[float],
) -> None:
    mapping = wand(T_hand0, L0, rate, t0)
    R_tip = mapping.T_hand_tip.rotation
    previous = mapping.follow(T_hand)
    mapping.set_length(L1)
    t = t0
    for dt in steps:
        t += dt
        moved = mapping.advance(t)
        now = moved if moved is not None else previous
        # the tip moves at most rate * dt (no jump), on the wand's line, its rotation kept
        assert float(np.linalg.norm(now.translation - previous.translation)) <= rate * dt + TOL
        tip = T_hand.inverse() * now
        assert np.allclose(tip.rotation, R_tip, atol=TOL, rtol=0)
        assert np.allclose(tip.translation[1:], 0.0, atol=TOL)
        expected = L0 + math.copysign(min(abs(L1 - L0), rate * (t - t0)), L1 - L0)
        assert tip.translation[0] == pytest.approx(expected, abs=1e-9)
        previous = now
    assert mapping.target_length_m == L1
    mapping.advance(t + abs(L1 - L0) / rate + 1.0)
    assert mapping.length_m == pytest.approx(L1, abs=TOL)


@pytest.mark.parametrize("bad", [0.0, MIN_WAND_LENGTH_M / 2, MAX_WAND_LENGTH_M + 0.1, math.nan])
def test_a_wand_length_out_of_its_limits_is_refused(bad: float) -> None:
    mapping = wand(pin.SE3.Identity(), 0.45, 0.1)
    with pytest.raises(ValueError, match="wand's length must be within"):
        mapping.set_length(bad)
    assert mapping.target_length_m == pytest.approx(0.45)


# ------------------------------------------------------------------ switching


def drive(mapping: Mapping, T_hand: pin.SE3, t: float) -> pin.SE3:
    """The session's use: a hand pose, then the clock; the desired pose now."""
    desired = mapping.follow(T_hand)
    moved = mapping.advance(t)
    return moved if moved is not None else desired


@SETTINGS
@given(
    st.sampled_from(list(Mode)),
    st.sampled_from(list(Mode)),
    poses(),
    poses(),
    displacements(max_angle=1.0, max_m=0.2),
    poses(),
    st.floats(0.01, 2.0),
)
def test_switching_between_any_two_modes_never_makes_the_desired_pose_jump(
    first: Mode,
    second: Mode,
    T_hand0: pin.SE3,
    T_des0: pin.SE3,
    D: pin.SE3,
    T_hand2: pin.SE3,
    t1: float,
) -> None:
    mapping = anchored(first, T_hand0, T_des0)
    if isinstance(mapping, WandMapping):
        mapping.set_length(0.3)  # mid-slide at the switch
    T_hand1 = T_hand0 * D
    T_des1 = drive(mapping, T_hand1, t1)
    switched = anchored(second, T_hand1, T_des1, t1)
    # at the switch: the same desired pose, and nothing moves until the hand does
    assert_se3_close(switched.follow(T_hand1), T_des1)
    assert switched.advance(t1 + 0.5) is None
    assert_se3_close(switched.hand_for(T_des1), T_hand1, 1e-8)
    # and after it the new mode's rule, anchored on the switch
    after = switched.follow(T_hand2)
    if second is Mode.DIRECT:
        assert_se3_close(after, T_des1 * T_hand1.inverse() * T_hand2)
    elif second is Mode.WAND:
        assert_se3_close(after, T_hand2 * T_hand1.inverse() * T_des1)
    elif second is Mode.VELOCITY:
        assert_se3_close(after, T_des1)  # a rate: the pose moves with the clock only


# ------------------------------------------------------------------ parameters


def test_make_mapping_reads_each_modes_own_parameters() -> None:
    scaled = make_mapping("scaled", scaled_gain=3.0, scaled_rotation_gain=0.5)
    assert isinstance(scaled, ScaledDirectMapping)
    assert (scaled.gain, scaled.rotation_gain) == (3.0, 0.5)
    vel = make_mapping("velocity", velocity_gain=4.0, velocity_deadband_deg=90.0)
    assert isinstance(vel, VelocityMapping)
    assert vel.gain == 4.0
    assert vel.deadband_rad == pytest.approx(math.pi / 2)
    w = make_mapping("wand", wand_length_rate_m_s=0.3)
    assert isinstance(w, WandMapping)
    assert w.length_rate_m_s == 0.3
    assert isinstance(make_mapping("direct", scaled_gain=9.0), DirectMapping)
    params = MappingParams(velocity_gain=0.5)
    made = mapping_from_params("velocity", params)
    assert isinstance(made, VelocityMapping)
    assert made.gain == 0.5
    assert params.for_mode("direct") == {}
    assert set(params.for_mode("velocity")) == {
        "velocity_gain",
        "velocity_rotation_gain",
        "velocity_deadband_m",
        "velocity_deadband_deg",
    }


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scaled_gain": 0.0}, "scaled_gain must be a positive number"),
        ({"velocity_gain": math.nan}, "velocity_gain must be a positive number"),
        ({"velocity_deadband_m": -0.01}, "velocity_deadband_m must be a number >= 0"),
        ({"velocity_deadband_deg": 180.0}, "below 180"),
        ({"wand_length_rate_m_s": math.inf}, "wand_length_rate_m_s must be a positive"),
    ],
)
def test_out_of_range_parameters_are_refused(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MappingParams(**kwargs)
    mode = "wand" if "wand" in next(iter(kwargs)) else next(iter(kwargs)).split("_")[0]
    with pytest.raises(ValueError, match=match):
        make_mapping(mode, **kwargs)
