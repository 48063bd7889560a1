"""The console's registration step on a real Runtime (its loop stepped by hand)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from app.console.registration_panel import status_markdown
from app.console.registration_step import POSE_OFFSETS_M, SETTLED_M
from app.console.runtime import Runtime
from app.data.storage import Store
from app.errors import RegistrationError, SessionStateError, SourceConflict

T_WORLD_TRACKER = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.2, -0.3), np.array([0.2, 0.5, 0.1]))
WORLD = np.array([[0.4, 0.0, 0.1], [0.6, 0.1, 0.1], [0.5, 0.3, 0.2], [0.4, 0.2, 0.35]])


def _tracker(world: np.ndarray) -> np.ndarray:
    return np.array([T_WORLD_TRACKER.inverse().act(w) for w in world])


def test_the_arm_goes_to_each_pose_and_the_tool_is_read_there(runtime: Runtime) -> None:
    step = runtime.registration
    status = step.start(points=3)
    centre = runtime.layout.T_world_effector_start.translation
    np.testing.assert_allclose(status["procedure"]["pose_m"], centre + POSE_OFFSETS_M[0])
    with pytest.raises(SessionStateError, match="not at the registration pose"):
        step.record()
    for k in range(3):
        for _ in range(40):
            runtime.loop.step_n(500)
            if step.status()["procedure"]["arm_settled"]:
                break
        procedure = step.status()["procedure"]
        assert procedure["arm_settled"] and procedure["arm_error_m"] <= SETTLED_M
        eff = runtime.snapshot().T_world_effector
        assert eff is not None
        tip = T_WORLD_TRACKER.inverse().act(eff.translation)
        # No tracked frame yet (or too old): refused, nothing recorded.
        if k == 0:
            with pytest.raises(RegistrationError, match="no tracked frame"):
                step.record()
            # A tool that moves 5 mm while the point is read (2.5 mm from the mean) is refused.
            step.observe(pin.SE3(np.eye(3), tip), runtime.clock())
            step.observe(pin.SE3(np.eye(3), tip + np.array([0.005, 0, 0])), runtime.clock())
            with pytest.raises(RegistrationError, match=r"moved 2\.5 mm"):
                step.record()
            step._frames.clear()
        # The tool held still at this pose: the previous pose's frames leave the recording's
        # window (runtime.clock() is the wall clock; the loop steps much faster than real time).
        time.sleep(0.35)
        step.observe(pin.SE3(np.eye(3), tip), runtime.clock())
        status = step.record()
        assert status["procedure"]["points"] == k + 1
    fit = status["procedure"]["fit"]
    np.testing.assert_allclose(fit["matrix"], T_WORLD_TRACKER.homogeneous, atol=1e-6)
    # A trial waits for the accept (or a cancel).
    with pytest.raises(SessionStateError, match="in progress") as refused:
        runtime.start_trial(force=True)
    # The procedure refuses, whatever the session's state: the message names none (it ended
    # in an empty "(session state: )").
    assert "session state" not in str(refused.value)
    step.accept()
    assert runtime.registry.registration("tracker") is not None
    with pytest.raises(SessionStateError) as refused:
        step.acknowledge()
    assert str(refused.value) == "the tracker registration is not flagged"
    runtime.start_trial(force=True)
    # No procedure during a trial: the arm follows the trial.
    with pytest.raises(SessionStateError, match="stop the trial first"):
        step.start()


def test_a_point_pairs_the_tool_and_the_effector_over_the_same_frames(runtime: Runtime) -> None:
    """The arm still creeps inside its settled band (the servo's time constant is 2 s): the
    world point is where the effector was as each tracked frame arrived, averaged like the
    frames, not where it is at the click (which put a corner 1.2 mm off in the e2e test)."""
    step = runtime.registration
    step.start(points=3)
    while not step.status()["procedure"]["arm_settled"]:
        runtime.loop.step_n(20)
    # A perfect tracker on the effector: each frame is the effector's tip as it arrives.
    seen = []
    for _ in range(15):  # 0.3 s of the arm, all inside the recording's window (wall clock)
        runtime.loop.step_n(20)
        eff = runtime.snapshot().T_world_effector
        assert eff is not None
        seen.append(eff.translation.copy())
        body = T_WORLD_TRACKER.inverse() * pin.SE3(np.eye(3), eff.translation)
        step.observe(body, runtime.clock())
    crept = np.linalg.norm(seen[-1] - seen[0])
    assert crept > 1e-4, crept  # moving: the click's effector would be off the frames' mean
    step.record()
    tracker, world = step._tracker_pts[0], step._world_pts[0]
    np.testing.assert_allclose(world, np.mean(seen, axis=0), atol=1e-9)
    np.testing.assert_allclose(T_WORLD_TRACKER.act(tracker), world, atol=1e-9)


def test_bad_points_are_refused_with_a_reason(runtime: Runtime) -> None:
    step = runtime.registration
    with pytest.raises(SessionStateError, match="no registration in progress"):
        step.record(world_m=[0, 0, 0], tracker_m=[0, 0, 0])
    with pytest.raises(RegistrationError, match="3 to 6 poses"):
        step.start(points=2)
    with pytest.raises(RegistrationError, match="tracker or headset"):
        step.start(frame="robot_base")
    step.start()
    with pytest.raises(RegistrationError, match="3 finite numbers"):
        step.record(world_m=[0.0, float("nan"), 0.0], tracker_m=[0, 0, 0])
    line = np.array([[0.4, 0.0, 0.1], [0.5, 0.0, 0.1], [0.6, 0.0, 0.1]])
    for w in line:
        step.record(world_m=w, tracker_m=w)
    with pytest.raises(RegistrationError, match="collinear"):
        step.fit()
    with pytest.raises(SessionStateError, match="nothing to accept"):
        step.accept()
    assert step.redo()["procedure"]["points"] == 0
    assert runtime.registry.registration("tracker") is None  # nothing changed


def test_the_registration_is_stored_with_every_session(runtime: Runtime, tmp_path: Path) -> None:
    step = runtime.registration
    step.start()
    for w, p in zip(WORLD, _tracker(WORLD), strict=True):
        step.record(world_m=w, tracker_m=p)
    step.fit()
    status = step.accept()
    tracker = status["in_force"]["tracker"]
    assert tracker["n_points"] == 4 and not tracker["flagged"]
    # The panel shows its date, point count and residuals.
    text = status_markdown(status)
    assert "**tracker:**" in text and "4 points, RMS 0.00 mm, worst 0.00 mm" in text
    runtime.set_participant("P02")
    runtime.recorder.flush()
    with Store(tmp_path / "study.sqlite") as store:
        sessions = sorted(r.session_id for r in store.registrations() if r.frame == "tracker")
    assert sessions == [1, 2]


def test_a_point_that_makes_the_fit_fail_is_not_kept(runtime: Runtime) -> None:
    """The last pose's point refused (the points all coincide): the procedure is where it was
    before it, and the point can be measured again (it was kept, leaving no pose and no fit)."""
    step = runtime.registration
    step.start(points=3)
    for _ in range(2):
        step.record(world_m=WORLD[0], tracker_m=[0.0, 0.0, 0.0])
    with pytest.raises(RegistrationError, match="all coincide"):
        step.record(world_m=WORLD[0], tracker_m=[0.0, 0.0, 0.0])
    assert step.status()["procedure"]["points"] == 2
    with pytest.raises(RegistrationError, match="at least 3"):
        runtime.registration.fit()
    assert step.status()["procedure"]["points"] == 2


def test_a_fit_of_too_few_points_says_how_many_it_needs() -> None:
    from app.experiment.registration import register_points

    for n in (0, 1, 2):
        with pytest.raises(RegistrationError, match=f"^{n} corresponding points; .* at least 3"):
            register_points(WORLD[:n].tolist(), WORLD[:n].tolist())


def test_a_tracker_streaming_over_the_api_is_read_as_natnets_is(runtime: Runtime) -> None:
    """The default input (the API): the tool's tracker-frame poses are the frames a point is
    read from (only NatNet's were, so "Record point" always said no tracked frame)."""
    step = runtime.registration
    step.start(points=3, tip_m=[0.0, 0.0, 0.12])
    for _ in range(40):
        runtime.loop.step_n(500)
        if step.status()["procedure"]["arm_settled"]:
            break
    eff = runtime.snapshot().T_world_effector
    assert eff is not None and step.status()["procedure"]["arm_settled"]
    # The tool's body 12 cm from its tip, the tip on the effector, in the tracker's frame.
    R = pin.utils.rpyToMatrix(0.3, -0.2, 0.5)
    tip_tracker = T_WORLD_TRACKER.inverse().act(eff.translation)
    T_tracker_tool = pin.SE3(R, tip_tracker - R @ np.array([0.0, 0.0, 0.12]))
    headset = runtime.layout.T_world_hand_start  # a pose in another frame: not read
    runtime.submit_hand_poses([("headset", headset, 0.0)], "tracker")
    with pytest.raises(RegistrationError, match="no tracked frame"):
        step.record()
    for k in range(5):
        runtime.submit_hand_poses([("tracker", T_tracker_tool, 0.01 * k)], "tracker")
    status = step.record()
    assert status["procedure"]["points"] == 1
    np.testing.assert_allclose(step._tracker_pts[0], tip_tracker, atol=1e-9)
    # Another source than the one driving the hand feeds nothing.
    with pytest.raises(SourceConflict):
        runtime.submit_hand_poses([("tracker", T_tracker_tool, 0.1)], "someone-else")
