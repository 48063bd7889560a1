"""The collision envelope (robot/collision.py) and its step in the servo: the Gen3's own geometry
and the table stay at least 1 cm apart whatever the desired pose, motion that closes a distance
is slowed from 2 cm and stopped at 1 cm, and the rest of the motion goes on; the reduced speed."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot import ArmController, ResolvedRateServo, ServoConfig, SimulatedArm, load_robot
from robot.collision import TABLE, CollisionEnvelope, EnvelopeConfig
from robot.errors import InvalidServoConfig

TABLE_Z = -0.30  # the Gen3's table in its base frame (app/experiment/layout.py)
DT = 0.001


@pytest.fixture(scope="module")
def gen3() -> Any:
    return load_robot("gen3")


@pytest.fixture(scope="module")
def envelope_config() -> EnvelopeConfig:
    return EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z)


@pytest.fixture(scope="module")
def envelope(gen3: Any, envelope_config: EnvelopeConfig) -> CollisionEnvelope:
    return CollisionEnvelope(gen3, envelope_config)


def _table_distance(envelope: CollisionEnvelope, q: np.ndarray) -> float:
    return min(d.distance_m for d in envelope.distances(q) if d.second == TABLE)


def _run(gen3: Any, config: ServoConfig, T_desired: pin.SE3, steps: int, q0: Any = None) -> Any:
    """Servo the simulated Gen3 towards T_desired; yields (q, dq) per step."""
    sim = SimulatedArm(gen3, q0=q0)
    controller = ArmController(gen3, sim, config)
    t = 0.0
    for _ in range(steps):
        controller.set_desired(T_desired, t)
        controller.step(t)
        sim.step(DT)
        t += DT
        state = sim.read_state()
        yield state.q, state.dq


def test_the_gen3s_pairs_and_the_home_pose(gen3: Any, envelope: CollisionEnvelope) -> None:
    names = {(d.first, d.second) for d in envelope.distances(gen3.q_home)}
    # Neighbours (one joint apart) are never checked; the two pairs across the spherical wrist
    # are 2.6 cm apart at every pose (the primitives', not the arm's) and are left out too.
    assert ("half_arm_1_link", "half_arm_2_link") not in names
    assert ("forearm_link", "spherical_wrist_2_link") not in names
    assert ("half_arm_1_link", "forearm_link") in names  # the elbow folding on itself
    assert ("end_effector_link", TABLE) in names and ("base_link", TABLE) not in names
    assert envelope.min_distance(gen3.q_home) > 0.05
    retract = np.radians([0.0, -20.0, 180.0, -146.0, 0.0, -50.0, 90.0])
    assert envelope.min_distance(retract) > 0.02


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7))
def test_gradients_are_the_distances_derivatives(gen3: Any, offsets: list[float]) -> None:
    envelope = CollisionEnvelope(gen3, EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    q = gen3.q_home + np.array(offsets)
    envelope._check(q, np.zeros(7), every=True)
    results = envelope._geom_data.distanceResults
    d0 = [d.distance_m for d in envelope.distances(q)]
    # Differences at 0.1 mrad: the cylinder and box distances come from GJK, whose
    # tolerance (~1e-7 m) a smaller step would amplify.
    h = 1e-4
    for k in np.argsort(d0)[:3]:
        grad = envelope._gradient(int(k), results[int(k)])
        plus = np.array([envelope.distances(q + h * e)[k].distance_m for e in np.eye(7)])
        minus = np.array([envelope.distances(q - h * e)[k].distance_m for e in np.eye(7)])
        # The distance has kinks (a box's lowest vertex changing; a face of the tool's box
        # parallel to the table, where any point of the face is nearest): the gradient is then
        # a one-sided derivative or between the two (GJK's nearest point inside the face gives
        # their mean), never outside them.
        forward, backward = (plus - d0[k]) / h, (d0[k] - minus) / h
        low, high = np.minimum(forward, backward), np.maximum(forward, backward)
        ok = (grad >= low - 2e-3) & (grad <= high + 2e-3)
        assert ok.all(), (grad, forward, backward)


def test_closing_motion_is_slowed_from_2_cm_and_stopped_at_1_cm(gen3: Any) -> None:
    """Scripted: the tool pushed straight down onto the table, far below it."""
    config = ServoConfig(envelope=EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    probe = CollisionEnvelope(gen3, config.envelope)
    T = gen3.forward(gen3.q_home)
    T.translation = np.array([0.55, 0.1, TABLE_Z - 0.5])
    distances, speeds = [], []
    # 5 s: with a clamped joint's motion solved again (never away from the pose), the arm
    # reaches the band sooner and settles in it over the last second (1.4 mm/s at 4 s).
    for q, dq in _run(gen3, config, T, 5000):
        distances.append(_table_distance(probe, q))
        J = pin.computeFrameJacobian(
            gen3.model, gen3.new_data(), q, gen3.ee_frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        speeds.append(J.dot(dq)[2])
    d = np.array(distances)
    vz = np.array(speeds)
    assert d.min() >= 0.01 - 1e-4  # never closer than the stop distance
    assert 0.01 - 1e-4 <= d[-1] <= 0.02  # it came down to the band and stayed there
    assert abs(vz[-1]) < 1e-3  # and is not pushing on
    # Slowed only inside the band: above 2 cm the descent ran at the servo's own pace.
    above = vz[(d > 0.05)]
    inside = vz[(d < 0.015)]
    assert above.min() < -0.1 and np.abs(inside).max() < 0.5 * abs(above.min())


def test_motion_along_the_table_goes_on_at_the_stop_distance(gen3: Any) -> None:
    config = ServoConfig(envelope=EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    probe = CollisionEnvelope(gen3, config.envelope)
    T = gen3.forward(gen3.q_home)
    T.translation = np.array([0.5, 0.0, TABLE_Z - 0.3])
    q_low = None
    for q, _ in _run(gen3, config, T, 4000):
        q_low = q
    # From there, a target sideways and below: it slides along, never closer than 1 cm.
    T2 = gen3.forward(q_low)
    x0 = T2.translation.copy()
    T2.translation = x0 + np.array([0.0, 0.25, -0.1])
    last = None
    for q, _ in _run(gen3, config, T2, 4000, q0=q_low):
        assert _table_distance(probe, q) >= 0.01 - 1e-4
        last = q
    moved = gen3.forward(last).translation - x0
    assert moved[1] > 0.15  # it went sideways


_NEAR = {  # where a desired effector position pulls the arm into the table or itself
    "table": ((0.35, 0.75), (TABLE_Z - 0.3, TABLE_Z + 0.1)),  # (radius from the base axis, z)
    "self": ((0.0, 0.25), (-0.3, 0.4)),  # around the base column and the shoulder
}


def _near_target(gen3: Any, kind: str, azimuth: float, u: float, w: float, tilt: Any) -> pin.SE3:
    (r0, r1), (z0, z1) = _NEAR[kind]
    radius, z = r0 + u * (r1 - r0), z0 + w * (z1 - z0)
    R = gen3.forward(gen3.q_home).rotation.dot(pin.exp3(np.array(tilt)))  # tool down, tilted
    return pin.SE3(R, np.array([radius * math.cos(azimuth), radius * math.sin(azimuth), z]))


_targets = st.tuples(
    st.sampled_from(sorted(_NEAR)),
    st.floats(-math.pi, math.pi),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.tuples(*[st.floats(-0.8, 0.8)] * 3),
)


def _closest(gen3: Any, config: ServoConfig, target: tuple[Any, ...], steps: int = 2000) -> Any:
    probe = CollisionEnvelope(gen3, EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    T = _near_target(gen3, *target)
    closest = None
    for i, (q, _) in enumerate(_run(gen3, config, T, steps)):
        if i % 2 == 0:  # every 2 ms: at most 1 mm of motion in between at the caps
            d = min(probe.distances(q), key=lambda d: d.distance_m)
            if closest is None or d.distance_m < closest.distance_m:
                closest = d
    return closest


@settings(max_examples=20, deadline=None)
@given(target=_targets)
def test_random_desired_poses_never_bring_the_gen3_within_1_cm(
    gen3: Any, target: tuple[Any, ...]
) -> None:
    """Desired poses drawn where they pull the arm into the table or itself (a fast servo,
    2 s each): the envelope keeps every pair at 1 cm or more."""
    config = ServoConfig(gain=2.0, envelope=EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    closest = _closest(gen3, config, target)
    assert closest.distance_m >= 0.01 - 5e-4, closest


def test_those_desired_poses_do_collide_without_the_envelope(gen3: Any) -> None:
    """The property above can fail: the same draws, the servo without the envelope."""
    rng = np.random.default_rng(5)
    hits = 0
    for i in range(6):
        kind = sorted(_NEAR)[i % 2]
        target = (
            kind,
            rng.uniform(-math.pi, math.pi),
            *rng.uniform(0, 1, 2),
            rng.uniform(-0.8, 0.8, 3),
        )
        hits += _closest(gen3, ServoConfig(gain=2.0), target).distance_m < 0.0
    assert hits >= 2


def test_without_the_envelope_the_same_push_reaches_the_table(gen3: Any) -> None:
    """The scripted approach is a real one: the bare servo goes through the table."""
    probe = CollisionEnvelope(gen3, EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    T = gen3.forward(gen3.q_home)
    T.translation = np.array([0.55, 0.1, TABLE_Z - 0.5])
    last = None
    for q, _ in _run(gen3, ServoConfig(), T, 4000):
        last = q
    assert _table_distance(probe, last) < 0.0


def test_the_watchdog_ramp_keeps_the_envelope(gen3: Any) -> None:
    config = ServoConfig(
        envelope=EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z),
        stop_deceleration_rps2=0.2,  # a long ramp, still moving when it reaches the table
    )
    probe = CollisionEnvelope(gen3, config.envelope)
    sim = SimulatedArm(gen3)
    controller = ArmController(gen3, sim, config, watchdog_timeout_s=0.1)
    T = gen3.forward(gen3.q_home)
    T.translation = np.array([0.55, 0.1, TABLE_Z - 1.0])
    t = 0.0
    tripped = False
    for i in range(6000):
        if i < 300:
            controller.set_desired(T, t)
        state = controller.step(t)
        tripped |= state.watchdog_tripped
        sim.step(DT)
        t += DT
        assert _table_distance(probe, sim.read_state().q) >= 0.01 - 1e-4
    assert tripped


def test_reduced_speed_caps_the_effector_at_250_mm_per_s(gen3: Any) -> None:
    T = gen3.forward(gen3.q_home)
    T.translation = T.translation + np.array([0.0, 0.3, 0.2])
    full = ResolvedRateServo(gen3, ServoConfig(gain=5.0)).compute(gen3.q_home, T)
    assert float(np.linalg.norm(full.twist[:3])) > 0.3  # the joints' limits bind, not 0.5 m/s
    reduced = ResolvedRateServo(gen3, ServoConfig(gain=5.0, reduced_speed_mps=0.25))
    command = reduced.compute(gen3.q_home, T)
    assert math.isclose(float(np.linalg.norm(command.twist[:3])), 0.25, rel_tol=1e-9)
    peak = 0.0
    config = ServoConfig(gain=5.0, reduced_speed_mps=0.25)
    for q, dq in _run(gen3, config, T, 1500):
        J = pin.computeFrameJacobian(gen3.model, gen3.new_data(), q, gen3.ee_frame_id, pin.LOCAL)
        peak = max(peak, float(np.linalg.norm(J.dot(dq)[:3])))
    assert 0.2 < peak <= 0.25 * (1 + 1e-3)  # measured after the step: 1e-3 of discretisation


def test_reduced_speed_with_a_tool_caps_the_tool_point(gen3: Any) -> None:
    """A target turned 60 deg and moved 20 cm: with a 15 cm tool the reduced speed holds at the
    tool's farthest point, |v| + |w| * 0.15 <= 0.25 m/s (without it, only the flange is capped
    and that point goes faster)."""
    T = gen3.forward(gen3.q_home)
    T = pin.SE3(T.rotation @ pin.exp3(np.array([0.0, math.radians(60.0), 0.0])), T.translation)
    T.translation = T.translation + np.array([0.0, 0.2, 0.0])

    def tip_peak(config: ServoConfig) -> float:
        peak = 0.0
        data = gen3.new_data()
        for q, dq in _run(gen3, config, T, 800):
            J = pin.computeFrameJacobian(gen3.model, data, q, gen3.ee_frame_id, pin.LOCAL)
            twist = J.dot(dq)
            peak = max(peak, float(np.linalg.norm(twist[:3]) + 0.15 * np.linalg.norm(twist[3:])))
        return peak

    flange = ServoConfig(gain=5.0, reduced_speed_mps=0.25)
    assert tip_peak(flange) > 0.3
    tool = ServoConfig(gain=5.0, reduced_speed_mps=0.25, tool_length_m=0.15)
    assert 0.2 < tip_peak(tool) <= 0.25 * (1 + 1e-3)
    with pytest.raises(InvalidServoConfig, match="tool_length_m"):
        ServoConfig(reduced_speed_mps=0.25, tool_length_m=-0.1)


def test_a_far_configuration_costs_no_full_check(gen3: Any) -> None:
    """Between checks the bound on the distances' change decides: far away and slow, most
    steps compute no distance."""
    envelope = CollisionEnvelope(gen3, EnvelopeConfig.with_table(pin.SE3.Identity(), TABLE_Z))
    q = gen3.q_home.copy()
    dq = np.full(7, 0.1)
    for _ in range(100):
        out, changed = envelope.limit(q, dq)
        assert out is dq and not changed
        q = q + dq * DT
    assert envelope.checks < 20


def test_config_is_validated() -> None:
    with pytest.raises(InvalidServoConfig):
        EnvelopeConfig(slow_distance_m=0.01, stop_distance_m=0.02)
    with pytest.raises(InvalidServoConfig):
        EnvelopeConfig(table_normal=(0.0, 0.0, 0.0))
    with pytest.raises(InvalidServoConfig):
        ServoConfig(reduced_speed_mps=0.0)
