"""HandInput: conversion to W at the edge, all-or-nothing batches, one source at a time."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from app.errors import UnknownFrame
from app.experiment.registration import FrameRegistry, Registration
from app.inputs.hand import EXTERNAL_STREAM_TIMEOUT_S, HandInput


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def rig() -> tuple[HandInput, list[tuple[pin.SE3, float]], Clock, pin.SE3]:
    T_world_tracker = pin.SE3(pin.rpy.rpyToMatrix(0.1, -0.2, 0.3), np.array([0.5, -0.1, 0.2]))
    registry = FrameRegistry([Registration.from_transform("tracker", T_world_tracker)])
    received: list[tuple[pin.SE3, float]] = []
    clock = Clock()
    hand = HandInput(registry, lambda T, t: received.append((T, t)), clock)
    return hand, received, clock, T_world_tracker


def test_a_tracker_pose_reaches_the_session_in_world_coordinates(rig) -> None:
    hand, received, clock, T_world_tracker = rig
    T_tracker_hand = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.4, 0.0), np.array([0.1, 0.2, 0.3]))
    t = hand.submit_stream([("tracker", T_tracker_hand, 0.0)])
    assert t == clock.t
    (T_world_hand, t_session), *_ = received
    assert T_world_hand.isApprox(T_world_tracker * T_tracker_hand, 1e-12)
    assert t_session == clock.t
    assert hand.streamed_hand() is not None
    assert hand.streamed_hand().isApprox(T_world_hand, 1e-12)


def test_a_batch_with_one_bad_frame_changes_nothing(rig) -> None:
    hand, received, _, _ = rig
    good = ("world", pin.SE3.Identity(), 0.0)
    with pytest.raises(UnknownFrame):
        hand.submit_stream([good, ("camera", pin.SE3.Identity(), 0.0)])
    assert received == []
    assert hand.streamed_hand() is None
    assert not hand.external_stream_active()


def test_the_gizmo_drives_only_while_no_stream_is_active(rig) -> None:
    hand, received, clock, _ = rig
    gizmo = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.5]))
    hand.submit_gizmo(gizmo)
    assert len(received) == 1  # no stream yet: the gizmo is the hand
    hand.submit_stream([("world", pin.SE3.Identity(), 0.0)])
    assert hand.external_stream_active()
    hand.submit_gizmo(gizmo)
    assert len(received) == 2  # the stream's pose only; the gizmo was ignored
    clock.t += EXTERNAL_STREAM_TIMEOUT_S + 0.01
    assert not hand.external_stream_active()
    hand.submit_gizmo(gizmo)
    assert len(received) == 3 and received[-1][0].isApprox(gizmo, 1e-12)
