"""Targets: the Fibonacci lattice, the hand targets, each mode's effector targets, reachability."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import InvalidPose
from app.experiment.frames import pose_error
from app.experiment.layout import Layout, default_layout
from app.experiment.mapping import PAPER_MODES, Mode, make_mapping
from app.experiment.targets import (
    ReachabilityCriteria,
    Target,
    UnreachableLayout,
    check_reachability,
    effector_targets,
    fibonacci_sphere,
    generate_hand_targets,
    reachable_targets,
    solve_ik,
    targets_by_mode,
    trial_targets,
)
from robot.model import RobotModel, load_robot

TOL = 1e-9


@pytest.fixture(scope="module")
def gen3(robot: RobotModel) -> RobotModel:
    return robot  # tests/app/conftest.py's Gen3, named for what the tests here compare


@pytest.mark.parametrize("n", [1, 2, 15, 16, 101])
def test_fibonacci_directions_are_unit_and_spread(n: int) -> None:
    d = fibonacci_sphere(n)
    assert d.shape == (n, 3)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    if n >= 15:
        # evenly spread: the mean is near the centre, and no two points nearly coincide
        assert np.linalg.norm(d.mean(axis=0)) < 0.1
        gaps = np.linalg.norm(d[:, None] - d[None], axis=2) + 10 * np.eye(n)
        assert gaps.min() > 0.5 * math.sqrt(4 * math.pi / n)


def test_fibonacci_odd_n_is_gonzalez_lattice() -> None:
    # Gonzalez 2010: N = 2n + 1 points, lat_i = asin(2i/N), lon_i = 2 pi i / phi, i = -n..n.
    phi = (1 + math.sqrt(5)) / 2
    d = fibonacci_sphere(15)
    for k, i in enumerate(range(-7, 8)):
        lat, lon = math.asin(2 * i / 15), 2 * math.pi * i / phi
        expected = [math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)]
        assert np.allclose(d[k], expected, atol=1e-12)


def test_fibonacci_refuses_zero() -> None:
    with pytest.raises(ValueError, match="n >= 1"):
        fibonacci_sphere(0)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_hand_targets_are_15cm_away_rotated_at_most_45deg(seed: int) -> None:
    T_start = pin.SE3(pin.exp3(np.array([0.1, 2.0, -0.3])), np.array([0.9, 0.1, 0.5]))
    targets = generate_hand_targets(T_start, seed)
    assert len(targets) == 15
    directions = fibonacci_sphere(15)
    for T, direction in zip(targets, directions, strict=True):
        error = pose_error(T_start, T)
        assert error.position_m == pytest.approx(0.15, abs=TOL)
        assert np.allclose((T.translation - T_start.translation) / 0.15, direction, atol=1e-9)
        assert error.angle_rad <= math.radians(45.0) + TOL


def test_hand_rotations_cover_0_to_45_deg_about_varied_axes() -> None:
    angles, axes = [], []
    T_start = pin.SE3.Identity()
    for seed in range(20):
        for T in generate_hand_targets(T_start, seed):
            w = pin.log3(T.rotation)
            angles.append(np.linalg.norm(w))
            axes.append(w / np.linalg.norm(w))
    angles_deg = np.degrees(angles)
    assert angles_deg.min() < 5 and angles_deg.max() > 40
    assert abs(np.median(angles_deg) - 22.5) < 5  # uniform angle
    assert np.linalg.norm(np.mean(axes, axis=0)) < 0.15  # no preferred axis


def test_hand_targets_are_seeded_and_reproducible() -> None:
    T_start = pin.SE3.Identity()
    a = generate_hand_targets(T_start, 42)
    b = generate_hand_targets(T_start, 42)
    c = generate_hand_targets(T_start, 43)
    assert all(np.array_equal(x.homogeneous, y.homogeneous) for x, y in zip(a, b, strict=True))
    assert not all(np.allclose(x.rotation, y.rotation) for x, y in zip(a, c, strict=True))


def test_hand_target_parameters_are_validated() -> None:
    with pytest.raises(ValueError, match="n_outer"):
        generate_hand_targets(pin.SE3.Identity(), 0, n_outer=0)
    with pytest.raises(ValueError, match="distance_m"):
        generate_hand_targets(pin.SE3.Identity(), 0, distance_m=-0.1)
    with pytest.raises(ValueError, match="max_rotation_deg"):
        generate_hand_targets(pin.SE3.Identity(), 0, max_rotation_deg=200)


@pytest.mark.parametrize("mode", list(Mode))
def test_trial_targets_alternate_outer_and_centre(layout: Layout, mode: Mode) -> None:
    targets = trial_targets(mode, layout, seed=3)
    assert len(targets) == 30
    assert [t.index for t in targets] == list(range(30))
    assert [t.kind for t in targets] == ["outer", "centre"] * 15
    hands = generate_hand_targets(layout.T_world_hand_start, 3)
    for k, target in enumerate(targets):
        if target.kind == "centre":
            assert np.allclose(
                target.T_world_hand.homogeneous, layout.T_world_hand_start.homogeneous
            )
            assert np.allclose(
                target.T_world_effector.homogeneous, layout.T_world_effector_start.homogeneous
            )
        else:
            assert np.allclose(target.T_world_hand.homogeneous, hands[k // 2].homogeneous)


def test_both_modes_share_the_hand_targets_and_map_them(layout: Layout) -> None:
    by_mode = targets_by_mode(layout, seed=5)
    direct, wand = by_mode[Mode.DIRECT], by_mode[Mode.WAND]
    for d, w in zip(direct, wand, strict=True):
        assert np.array_equal(d.T_world_hand.homogeneous, w.T_world_hand.homogeneous)
    for mode, targets in by_mode.items():
        mapping = make_mapping(mode)
        mapping.anchor(layout.T_world_hand_start, layout.T_world_effector_start)
        for t in targets:
            expected = mapping.desired(t.T_world_hand)
            assert np.allclose(t.T_world_effector.homogeneous, expected.homogeneous, atol=TOL)
            # the simulated participant finds the hand pose back from the effector target
            back = mapping.hand_for(t.T_world_effector)
            assert np.allclose(back.homogeneous, t.T_world_hand.homogeneous, atol=TOL)
    # same hand motion, different effector targets: the wand swings the tip on its lever
    outer = [k for k, t in enumerate(direct) if t.kind == "outer"]
    assert any(
        pose_error(direct[k].T_world_effector, wand[k].T_world_effector).position_m > 0.05
        for k in outer
    )


def test_effector_targets_are_the_mapping_of_the_start_onto_the_start(layout: Layout) -> None:
    for mode in PAPER_MODES:
        [T] = effector_targets(
            mode,
            [layout.T_world_hand_start],
            layout.T_world_hand_start,
            layout.T_world_effector_start,
        )
        assert np.allclose(T.homogeneous, layout.T_world_effector_start.homogeneous, atol=TOL)


def test_every_trial_has_the_same_targets_in_the_same_order(layout: Layout) -> None:
    first = trial_targets(Mode.WAND, layout, seed=11)
    again = trial_targets("wand", layout, seed=11)
    for a, b in zip(first, again, strict=True):
        assert (a.index, a.kind) == (b.index, b.kind)
        assert np.array_equal(a.T_world_effector.homogeneous, b.T_world_effector.homogeneous)


# --------------------------------------------------------------------------- reachability


def test_ik_reaches_a_forward_kinematics_pose(gen3: RobotModel) -> None:
    q_goal = gen3.q_home + np.radians([10, -10, 5, 15, -10, -10, 20])
    T_goal = gen3.forward(q_goal)
    result = solve_ik(gen3, T_goal, gen3.q_home)
    assert result.converged
    error = pose_error(gen3.forward(result.q), T_goal)
    assert error.position_m < 1e-4 and error.angle_rad < math.radians(0.05)


def test_ik_reports_an_unreachable_pose(gen3: RobotModel) -> None:
    result = solve_ik(gen3, pin.SE3(np.eye(3), np.array([2.0, 0.0, 0.5])), gen3.q_home)
    assert not result.converged
    assert result.position_error_m > 0.5
    assert np.all(result.q >= gen3.q_lower) and np.all(result.q <= gen3.q_upper)


# Seeds 0 and 1 are the session's default and `make simulate`'s. Not every seed's raw draws pass:
# with the Gen3's joint limits, 13 of seeds 0..19 do (99.25 % of their targets pass; see
# app/experiment/layout.py); `reachable_targets` redraws the others (tested below).
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_default_layout_reaches_every_target_of_both_modes_with_margins(
    gen3,
    layout: Layout,
    seed: int,
) -> None:
    criteria = ReachabilityCriteria()
    report = check_reachability(gen3, layout, targets_by_mode(layout, seed), criteria)
    assert len(report.results) == 60
    assert report.ok, report.summary()
    assert report.worst_limit_margin_rad > math.radians(criteria.min_limit_margin_deg)
    assert report.worst_condition_number < criteria.max_condition_number
    for result in report.results:
        T = gen3.forward(result.q)
        target = targets_by_mode(layout, seed)[result.mode][result.index]
        assert pose_error(layout.T_world_base * T, target.T_world_effector).position_m < 1e-3


def test_reachability_report_names_failing_targets_and_why(
    gen3: RobotModel, layout: Layout
) -> None:
    # A 1 m wand puts the Wand-mode targets out of the arm's reach.
    long_wand = Layout(layout.T_world_effector_start, wand_length_m=1.2)
    strict = ReachabilityCriteria(max_condition_number=1.0)
    report = check_reachability(gen3, long_wand, targets_by_mode(long_wand, 0), strict)
    assert not report.ok
    failing_modes = {r.mode for r in report.failures}
    assert Mode.WAND in failing_modes
    assert any("condition number" in p for r in report.failures for p in r.problems)
    text = report.summary()
    assert "failing" in text and "wand target" in text


def test_unreachable_centre_is_refused_with_advice(gen3: RobotModel) -> None:
    far = Layout(pin.SE3(np.eye(3), np.array([3.0, 0.0, 0.3])))
    with pytest.raises(UnreachableLayout, match="move T_world_effector_start"):
        check_reachability(gen3, far, targets_by_mode(far, 0))


def test_reachability_is_computed_in_the_robot_base_frame(gen3: RobotModel, layout: Layout) -> None:
    # Translating the robot and the whole workspace together changes nothing. (A rotation would:
    # the target directions and axes are drawn in W, the room frame.)
    T_world_base = pin.SE3(np.eye(3), np.array([1.0, -2.0, 0.8]))
    moved = Layout(
        T_world_base * layout.T_world_effector_start,
        wand_length_m=layout.wand_length_m,
        T_world_base=T_world_base,
    )
    a = check_reachability(gen3, layout, targets_by_mode(layout, 0))
    b = check_reachability(gen3, moved, targets_by_mode(moved, 0))
    assert b.ok
    for ra, rb in zip(a.results, b.results, strict=True):
        assert np.allclose(ra.q, rb.q, atol=1e-6)


# --------------------------------------------------------------------------- reachable targets

# SHA-256 of the 15 hand targets' 4x4 matrices (float64 rounded to 1e-9, in order) of the default
# Gen3 layout, captured from `generate_hand_targets` before `reachable_targets` existed: the
# redraw must leave the targets of seeds whose draws already pass unchanged.
HAND_TARGETS_SHA256 = {
    0: "57de94fcf5703d51e1649848b171fc4bdcb714c3a58fef605fcf3c02ad171540",
    1: "9d3b893750841c7ca6ac8f75e7dfe0ccbc11f6858486c06b14a5231d2bd9b7d9",
}
#: Seeds of 0..19 whose raw draws fail for the default Gen3 layout.
GEN3_FAILING_SEEDS = (7, 10, 12, 14, 16, 17, 19)


def _digest(hands: list[pin.SE3]) -> str:
    # Rounded to 1e-9 so that the last bits of a different BLAS or CPU do not matter; a changed
    # draw moves the poses by far more than that.
    data = b"".join(
        np.ascontiguousarray(np.round(T.homogeneous, 9) + 0.0, dtype="<f8").tobytes() for T in hands
    )
    return hashlib.sha256(data).hexdigest()


def _outer_hands(targets: tuple[Target, ...]) -> list[pin.SE3]:
    return [t.T_world_hand for t in targets if t.kind == "outer"]


@pytest.mark.parametrize("seed", [0, 1])
def test_reachable_targets_keep_the_draws_of_seeds_that_already_pass(
    gen3: RobotModel, layout: Layout, seed: int
) -> None:
    assert (
        _digest(generate_hand_targets(layout.T_world_hand_start, seed))
        == (HAND_TARGETS_SHA256[seed])
    )
    result = reachable_targets(gen3, layout, seed)
    assert result.report.ok, result.report.summary()
    assert result.report.redrawn == ()
    for mode in PAPER_MODES:
        assert _digest(_outer_hands(result.targets[mode])) == HAND_TARGETS_SHA256[seed]
        raw = trial_targets(mode, layout, seed)
        for a, b in zip(result.targets[mode], raw, strict=True):
            assert np.array_equal(a.T_world_effector.homogeneous, b.T_world_effector.homogeneous)


@pytest.mark.parametrize("seed", range(40))
def test_every_seed_gives_targets_reachable_in_both_modes(
    gen3: RobotModel, layout: Layout, seed: int
) -> None:
    targets, report = reachable_targets(gen3, layout, seed)
    assert report.ok, report.summary()
    # An independent check of the returned targets agrees, target by target.
    again = check_reachability(gen3, layout, targets)
    assert again.ok, again.summary()
    assert [(r.mode, r.index, r.kind) for r in again.results] == [
        (r.mode, r.index, r.kind) for r in report.results
    ]
    for a, b in zip(again.results, report.results, strict=True):
        assert np.array_equal(a.q, b.q)
        assert a.condition_number == b.condition_number
    # Still the paper's targets: 30 alternating, shared hand targets, 15 cm along the
    # Fibonacci directions, at most 45 deg; an unchanged target is exactly the raw draw.
    raw = generate_hand_targets(layout.T_world_hand_start, seed)
    start = layout.T_world_hand_start
    hands = _outer_hands(targets[Mode.DIRECT])
    assert len(report.adjustments) == 15
    for mode in PAPER_MODES:
        assert [t.kind for t in targets[mode]] == ["outer", "centre"] * 15
        for h, t in zip(hands, _outer_hands(targets[mode]), strict=True):
            assert np.array_equal(h.homogeneous, t.homogeneous)
    for k, (hand, drawn, adj) in enumerate(zip(hands, raw, report.adjustments, strict=True)):
        assert adj.outer == k and adj.ok
        assert np.array_equal(hand.translation, drawn.translation)
        assert pose_error(start, hand).angle_rad <= math.radians(45.0) + TOL
        assert pose_error(start, hand).angle_rad == pytest.approx(
            math.radians(adj.angle_deg), abs=1e-9
        )
        if not adj.changed:
            assert np.array_equal(hand.homogeneous, drawn.homogeneous)


@pytest.mark.parametrize("seed", GEN3_FAILING_SEEDS)
def test_only_the_failing_draws_are_redrawn_and_the_count_is_recorded(
    gen3: RobotModel, layout: Layout, seed: int
) -> None:
    raw_report = check_reachability(gen3, layout, targets_by_mode(layout, seed))
    assert not raw_report.ok
    failing = {r.index for r in raw_report.failures}
    targets, report = reachable_targets(gen3, layout, seed)
    assert report.ok, report.summary()
    assert {a.index for a in report.redrawn} == failing
    assert all(1 <= a.redraws <= 12 and a.shrink_steps == 0 for a in report.redrawn)
    raw = generate_hand_targets(layout.T_world_hand_start, seed)
    for hand, drawn, adj in zip(
        _outer_hands(targets[Mode.WAND]), raw, report.adjustments, strict=True
    ):
        assert np.array_equal(hand.homogeneous, drawn.homogeneous) == (adj.index not in failing)


def test_reachable_targets_are_deterministic(gen3: RobotModel, layout: Layout) -> None:
    a = reachable_targets(gen3, layout, 7)
    b = reachable_targets(gen3, layout, 7)
    assert a.report.adjustments == b.report.adjustments
    for mode in PAPER_MODES:
        for x, y in zip(a.targets[mode], b.targets[mode], strict=True):
            assert np.array_equal(x.T_world_hand.homogeneous, y.T_world_hand.homogeneous)
            assert np.array_equal(x.T_world_effector.homogeneous, y.T_world_effector.homogeneous)
    c = reachable_targets(gen3, layout, 8)
    assert not np.array_equal(
        a.targets[Mode.WAND][0].T_world_hand.rotation, c.targets[Mode.WAND][0].T_world_hand.rotation
    )


def test_seed_7_report_says_what_was_redrawn(gen3: RobotModel, layout: Layout) -> None:
    report = reachable_targets(gen3, layout, 7).report
    assert [(a.index, a.redraws) for a in report.redrawn] == [(8, 1), (16, 5)]
    text = report.summary()
    assert "0 failing: all reachable with margins" in text
    assert "worst joint-limit margin" in text and "worst condition number" in text
    assert "targets redrawn: 2 of 15" in text and "target 16: 5 redraws" in text


def test_without_redraws_the_angle_is_shrunk_and_the_direction_kept(
    gen3: RobotModel, layout: Layout
) -> None:
    targets, report = reachable_targets(gen3, layout, 7, max_redraws=0)
    assert report.ok, report.summary()
    shrunk = [a for a in report.adjustments if a.shrink_steps > 0]
    assert [a.index for a in shrunk] == [8, 16]
    raw = generate_hand_targets(layout.T_world_hand_start, 7)
    for adj in shrunk:
        assert adj.redraws == 0 and adj.angle_deg < adj.drawn_angle_deg
        hand = targets[Mode.DIRECT][adj.index].T_world_hand
        drawn = raw[adj.outer]
        assert np.array_equal(hand.translation, drawn.translation)
        # same axis as the first draw, smaller angle
        w_hand, w_drawn = (
            pin.log3(hand.rotation @ layout.T_world_hand_start.rotation.T),
            pin.log3(drawn.rotation @ layout.T_world_hand_start.rotation.T),
        )
        assert np.allclose(
            w_hand / np.linalg.norm(w_hand), w_drawn / np.linalg.norm(w_drawn), atol=1e-9
        )
    # with neither redraws nor shrinking nothing changes, and the report says the draws fail
    _, unchanged = reachable_targets(gen3, layout, 7, max_redraws=0, shrink_steps=0)
    assert not unchanged.ok and unchanged.redrawn == ()
    assert {a.index for a in unchanged.adjustments if not a.ok} == {8, 16}


def test_a_direction_out_of_reach_is_reported_not_hidden(gen3: RobotModel, layout: Layout) -> None:
    # 30 cm away some Fibonacci directions leave the Gen3's margins whatever the rotation.
    targets, report = reachable_targets(gen3, layout, 0, distance_m=0.3, max_redraws=2)
    assert not report.ok
    stuck = [a for a in report.adjustments if not a.ok]
    assert stuck and {a.index for a in stuck} == {r.index for r in report.failures}
    for adj in stuck:
        assert (adj.redraws, adj.shrink_steps, adj.angle_deg) == (2, 4, 0.0)
        hand = targets[Mode.DIRECT][adj.index].T_world_hand
        assert np.allclose(hand.rotation, layout.T_world_hand_start.rotation, atol=TOL)
    assert "out of reach" in report.summary() and "NOT all reachable" in report.summary()


@pytest.mark.parametrize("name", ["panda", "ur5"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_other_arms_get_reachable_targets(name: str, seed: int) -> None:
    robot = load_robot(name)
    layout = default_layout(name)
    targets, report = reachable_targets(robot, layout, seed)
    assert report.ok, report.summary()
    assert check_reachability(robot, layout, targets).ok
    assert report.robot_name == name


def test_reachable_targets_parameters_are_validated(gen3: RobotModel, layout: Layout) -> None:
    with pytest.raises(ValueError, match="max_redraws"):
        reachable_targets(gen3, layout, 0, max_redraws=-1)
    with pytest.raises(ValueError, match="n_outer"):
        reachable_targets(gen3, layout, 0, n_outer=0)
    far = Layout(pin.SE3(np.eye(3), np.array([3.0, 0.0, 0.3])))
    with pytest.raises(UnreachableLayout, match="move T_world_effector_start"):
        reachable_targets(gen3, far, 0)


# --------------------------------------------------------------------------- layout


@pytest.mark.parametrize("wand_length_m", [0.3, 0.45, 0.6])
def test_layout_hand_starts_a_wand_length_behind_the_effector(wand_length_m: float) -> None:
    layout = default_layout(wand_length_m=wand_length_m)
    T_eff, T_hand = layout.T_world_effector_start, layout.T_world_hand_start
    assert layout.wand_length_m == wand_length_m
    assert np.allclose(T_hand.rotation, T_eff.rotation, atol=TOL)  # the Direct illusion
    assert np.allclose((T_hand * layout.T_hand_tip).homogeneous, T_eff.homogeneous, atol=TOL)
    # the stick along the hand's +x points at the effector, L away
    to_effector = T_eff.translation - T_hand.translation
    assert np.linalg.norm(to_effector) == pytest.approx(wand_length_m, abs=TOL)
    assert np.allclose(to_effector / wand_length_m, T_hand.rotation[:, 0], atol=TOL)
    # the operator stands in front of the arm: the hand is further from the base, by roughly L
    base = layout.T_world_base.translation
    farther = np.linalg.norm((T_hand.translation - base)[:2]) - np.linalg.norm(
        (T_eff.translation - base)[:2]
    )
    assert 0.7 * wand_length_m < farther <= wand_length_m


def test_layout_camera_is_behind_the_hand_looking_at_the_workspace(layout: Layout) -> None:
    eye = np.array(layout.eye_position_world)
    hand = layout.T_world_hand_start.translation
    effector = layout.T_world_effector_start.translation
    assert np.allclose(layout.look_at_world, effector)
    assert np.linalg.norm(eye[:2]) > np.linalg.norm(hand[:2])  # further out than the hand
    assert eye[2] > hand[2] + 0.3  # head above the hand


def test_layout_refuses_a_bad_wand_length() -> None:
    with pytest.raises(InvalidPose, match="wand_length_m"):
        Layout(pin.SE3.Identity(), wand_length_m=0.0)
    with pytest.raises(InvalidPose, match="wand_length_m"):
        Layout(pin.SE3.Identity(), wand_length_m=math.nan)


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_other_arms_start_at_their_home_position_facing_the_operator(name: str) -> None:
    robot = load_robot(name)
    layout = default_layout(name)
    T_home = robot.forward(robot.q_home)
    T_eff = layout.T_world_effector_start
    assert np.allclose(T_eff.translation, T_home.translation, atol=TOL)
    x_axis = T_eff.rotation[:, 0]
    towards_base = -np.array([*T_eff.translation[:2], 0.0])
    assert np.allclose(x_axis, towards_base / np.linalg.norm(towards_base), atol=1e-9)
    assert layout.robot_name == name
