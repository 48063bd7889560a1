"""HandInput: conversion to W at the edge, all-or-nothing batches, one source at a time, the
plausibility bound and the jump guard."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import InvalidPose, SourceConflict, UnknownFrame
from app.experiment.frames import pose_error
from app.experiment.registration import FrameRegistry, Registration
from app.inputs.hand import HandInput, HandLimits

START = pin.SE3(np.eye(3), np.array([0.9, 0.2, 0.25]))


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


class Sink:
    """Records what the session would receive."""

    def __init__(self) -> None:
        self.received: list[tuple[pin.SE3, float, bool]] = []
        self.estopped = False

    def __call__(self, T: pin.SE3, t: float, reanchor: bool) -> bool:
        self.received.append((T.copy(), t, reanchor))
        return self.estopped


@pytest.fixture
def rig() -> tuple[HandInput, Sink, Clock, pin.SE3]:
    T_world_tracker = pin.SE3(pin.rpy.rpyToMatrix(0.1, -0.2, 0.3), np.array([0.5, -0.1, 0.2]))
    registry = FrameRegistry([Registration.from_transform("tracker", T_world_tracker)])
    sink = Sink()
    clock = Clock()
    hand = HandInput(registry, sink, clock, T_world_start_hand=START)
    return hand, sink, clock, T_world_tracker


def at(x: float, y: float = 0.2, z: float = 0.25) -> pin.SE3:
    return pin.SE3(np.eye(3), np.array([x, y, z]))


def test_a_tracker_pose_reaches_the_session_in_world_coordinates(rig) -> None:
    hand, sink, clock, T_world_tracker = rig
    T_tracker_hand = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.4, 0.0), np.array([0.1, 0.2, 0.3]))
    ack = hand.submit_stream([("tracker", T_tracker_hand, 0.0)])
    assert ack.t == clock.t and ack.followed == 1 and not ack.estopped
    (T_world_hand, t_session, reanchor), *_ = sink.received
    assert T_world_hand.isApprox(T_world_tracker * T_tracker_hand, 1e-12)
    assert t_session == clock.t and not reanchor
    assert hand.streamed_hand() is not None
    assert hand.streamed_hand().isApprox(T_world_hand, 1e-12)


def test_a_batch_with_one_bad_frame_changes_nothing(rig) -> None:
    hand, sink, _, _ = rig
    good = ("world", START, 0.0)
    with pytest.raises(UnknownFrame):
        hand.submit_stream([good, ("camera", pin.SE3.Identity(), 0.0)])
    assert sink.received == []
    assert hand.streamed_hand() is None
    assert not hand.external_stream_active()
    assert hand.active_source is None  # a refused batch claims nothing


def test_a_hand_far_from_the_start_is_refused_and_a_batch_with_one_changes_nothing(rig) -> None:
    hand, sink, _, _ = rig
    for far in (at(100.0), at(1e308), at(5e307), at(0.9, 0.2, 0.25 + 1.51)):
        with pytest.raises(InvalidPose, match=r"farther than 1\.5 m"):
            hand.submit_stream([("world", START, 0.0), ("world", far, 0.0)])
    assert sink.received == []
    hand.submit_stream([("world", at(0.9, 0.2, 0.25 + 1.49), 0.0)])  # just inside: accepted
    assert len(sink.received) == 1


def test_one_source_at_a_time_until_the_experimenter_switches(rig) -> None:
    hand, sink, clock, _ = rig
    hand.submit_stream([("world", START, 0.0)], source="tracker-a")
    assert hand.active_source == "tracker-a"
    with pytest.raises(SourceConflict, match="tracker-a"):
        hand.submit_stream([("world", at(0.95), 0.0)], source="tracker-b")
    with pytest.raises(SourceConflict):
        hand.submit_gizmo(at(0.95), client=3)
    clock.t += 10.0  # the active stream went quiet long ago: still nothing takes over
    with pytest.raises(SourceConflict):
        hand.submit_gizmo(at(0.95), client=3)
    assert len(sink.received) == 1 and hand.refused_sources == 3
    hand.set_active_source("gizmo:3")
    hand.submit_gizmo(at(0.95), client=3)
    with pytest.raises(SourceConflict):  # another tab's gizmo
        hand.submit_gizmo(at(0.95), client=4)
    assert len(sink.received) == 2
    hand.set_active_source(None)  # whoever sends next
    hand.submit_stream([("world", START, 0.0)], source="tracker-b")
    assert hand.active_source == "tracker-b"


def test_a_jump_is_held_then_re_anchored_when_the_stream_is_consistent_again(rig) -> None:
    hand, sink, clock, _ = rig
    hand.submit_stream([("world", START, 0.0)])
    clock.t += 0.01
    ack = hand.submit_stream([("world", at(0.9 + 0.10), 0.0)])  # 10 cm in 10 ms: held
    assert (ack.followed, ack.held) == (0, 1) and len(sink.received) == 1
    clock.t += 0.01
    ack = hand.submit_stream([("world", at(0.9 + 0.101), 0.0)])  # consistent with the held one
    assert (ack.followed, ack.held) == (1, 0)
    T, _, reanchor = sink.received[-1]
    assert reanchor and T.translation[0] == pytest.approx(1.001)
    clock.t += 0.01
    hand.submit_stream([("world", at(0.9 + 0.102), 0.0)])  # following again, no re-anchor
    assert sink.received[-1][2] is False
    # A rotation jump of 40 deg is held too.
    turned = at(1.002) * pin.SE3(pin.exp3(np.array([0.0, 0.0, math.radians(40)])), np.zeros(3))
    clock.t += 0.01
    assert hand.submit_stream([("world", turned, 0.0)]).held == 1


def test_after_a_pause_a_moved_hand_re_anchors_instead_of_jumping(rig) -> None:
    hand, sink, clock, _ = rig
    hand.submit_stream([("world", START, 0.0)])
    clock.t += 0.5  # longer than the jump window: the hand may have moved meanwhile
    hand.submit_stream([("world", at(1.0), 0.0)])
    assert sink.received[-1][2] is True


poses = st.tuples(
    st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-1.5, 1.5)
)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(poses, st.floats(0.001, 0.2)), min_size=2, max_size=40))
def test_no_pose_within_the_window_is_followed_past_the_jump_bound(stream) -> None:
    """Property: a pose the session follows without re-anchoring is within the jump bound of
    the previous one followed; every other one was held or re-anchors the mapping."""
    sink, clock = Sink(), Clock()
    limits = HandLimits()
    hand = HandInput(FrameRegistry(), sink, clock, T_world_start_hand=START, limits=limits)
    followed: list[pin.SE3] = []
    for (dx, dy, dz, angle), dt in stream:
        clock.t += dt
        T = START * pin.SE3(pin.exp3(np.array([0.0, 0.0, angle])), np.array([dx, dy, dz]))
        n = len(sink.received)
        hand.submit_stream([("world", T, 0.0)])
        if len(sink.received) > n:
            _, _, reanchor = sink.received[-1]
            if followed and not reanchor:
                e = pose_error(T, followed[-1])
                assert e.position_m <= limits.jump_m + 1e-12
                assert math.degrees(e.angle_rad) <= limits.jump_deg + 1e-9
            followed.append(T)


def test_another_source_is_refused_before_its_poses_are_looked_at(rig) -> None:
    # A second tracker streaming at full rate is refused at once (409), whatever it sends:
    # its poses are not converted or checked, so it costs the server next to nothing, and an
    # implausible pose from it is a conflict, not a pose error.
    hand, sink, _, _ = rig
    hand.submit_stream([("world", START, 0.0)], source="tracker-a")
    for poses in ([("world", at(100.0), 0.0)], [("moon", START, 0.0)], [("world", START, 0.0)]):
        with pytest.raises(SourceConflict, match="tracker-a"):
            hand.submit_stream(poses, source="tracker-b")
    with pytest.raises(SourceConflict):
        hand.check_source("tracker-b")
    hand.check_source("tracker-a")  # the active one passes
    assert len(sink.received) == 1 and hand.refused_sources == 4
    # Nobody active: nothing is refused, and an implausible first pose claims nothing.
    hand.set_active_source(None)
    hand.check_source("tracker-b")
    with pytest.raises(InvalidPose):
        hand.submit_stream([("world", at(100.0), 0.0)], source="tracker-b")
    assert hand.active_source is None
