"""The session state machine: transitions, commands, dwell, samples, events, e-stop."""

from __future__ import annotations

import dataclasses
import math
import pickle
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from app.errors import Faulted, SessionStateError
from app.experiment.frames import se3_from_row
from app.experiment.loop import ControlLoop
from app.experiment.mapping import Mode, make_mapping
from app.experiment.protocol import Protocol
from app.experiment.session import (
    Session,
    SessionConfig,
    SessionState,
    TargetResult,
    default_questionnaires,
    with_workspace,
)
from app.experiment.targets import solve_ik
from robot.backends.base import RobotState
from robot.backends.sim import SimulatedArm
from robot.servo import ServoConfig, WorkspaceBox

DT = 0.001


def snap_of(session: Session) -> Any:
    """The snapshot, typed loosely: the tests know which optional fields are set."""
    return session.snapshot()


class FakeRecorder:
    """Records every call the session makes, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.mappings: list[dict[str, Any] | None] = []  # start_trial's mapping, per trial
        self._trial = 0

    def start_trial(
        self,
        session_id: int,
        mode: Any,
        number: int,
        feedback: bool,
        t: float,
        mapping: dict[str, Any] | None = None,
    ) -> int:
        self._trial += 1
        self.calls.append(("start_trial", (session_id, mode, number, feedback, t)))
        self.mappings.append(mapping)
        return self._trial

    def __getattr__(self, name: str) -> Any:
        def record(*args: Any, **kwargs: Any) -> None:
            self.calls.append((name, args))

        return record

    def events(self, kind: str | None = None) -> list[tuple[Any, ...]]:
        """(t, kind, target_index, detail) of the events, optionally of one kind."""
        out = [(a[2], a[3], a[4], a[5]) for n, a in self.calls if n == "event"]
        return [e for e in out if kind is None or e[1] == kind]

    def samples(self) -> list[tuple[Any, ...]]:
        return [a for n, a in self.calls if n == "sample"]


class TeleportArm:
    """A backend whose effector is wherever the test puts it (servo commands are ignored)."""

    def __init__(self, robot: Any, T_base_ee: pin.SE3) -> None:
        self.q = np.array(robot.q_home, dtype=np.float64)
        self.T_base_ee = T_base_ee.copy()
        self.commands = 0

    def read_state(self) -> RobotState:
        return RobotState(0.0, self.q.copy(), np.zeros_like(self.q), self.T_base_ee.copy())

    def command_joint_velocities(self, dq: Any) -> None:
        self.commands += 1

    def stop(self) -> None:
        pass


@pytest.fixture(scope="module")
def q_start(robot: Any, layout: Any) -> Any:
    ik = solve_ik(robot, layout.T_base_effector_start, robot.q_home)
    assert ik.converged
    return ik.q


class Rig:
    """A session on a teleport arm, ticked at the config's period (1 ms by default); the test
    moves the 'robot' itself."""

    def __init__(
        self,
        robot: Any,
        layout: Any,
        config: SessionConfig | None = None,
        protocol: Protocol | None = None,
    ) -> None:
        self.layout = layout
        self.arm = TeleportArm(robot, layout.T_base_effector_start)
        self.rec = FakeRecorder()
        self.config = config or SessionConfig(control_period_s=DT, n_targets=4)
        self.session = Session(
            robot,
            self.arm,
            layout,
            protocol or Protocol.for_participant(0),
            config=self.config,
            recorder=self.rec,
            session_id=7,
            participant_label="T01",
        )
        self.k = 0
        self.dt = self.config.control_period_s

    @property
    def t(self) -> float:
        return self.k * self.dt

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.session.submit_hand_pose(self.layout.T_world_hand_start, self.t)
            self.session.tick(self.t)
            self.k += 1

    def start(self, practice: bool = False) -> None:
        self.session.start_trial(practice=practice)
        self.tick()
        assert self.session.state is SessionState.TARGET_ACTIVE

    def put_robot_on_target(self, offset_m: float = 0.0) -> None:
        snap = snap_of(self.session)
        assert snap.T_world_target is not None
        T_world = snap.T_world_target * pin.SE3(np.eye(3), np.array([offset_m, 0.0, 0.0]))
        self.arm.T_base_ee = self.layout.T_world_base.inverse() * T_world


@pytest.fixture
def rig(robot: Any, layout: Any) -> Rig:
    return Rig(robot, layout)


def test_trial_waits_for_the_hand_at_the_start_point(robot: Any, layout: Any) -> None:
    rig = Rig(robot, layout)
    s = rig.session
    assert s.state is SessionState.IDLE
    spec = s.start_trial()
    assert spec == Protocol.for_participant(0).trials[0]
    far = layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([0.0, 0.1, 0.0]))
    for k in range(50):
        s.submit_hand_pose(far, k * DT)
        s.tick(k * DT)
    snap = snap_of(s)
    assert snap.state is SessionState.WAITING_FOR_START and not snap.hand_at_start
    # The desired effector is held at the start pose so the robot goes back there.
    assert s.controller.step(0.05).T_base_desired.isApprox(layout.T_base_effector_start)
    near = layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([0.02, 0.0, 0.0]))
    s.submit_hand_pose(near, 0.05)
    s.tick(0.05)
    snap = snap_of(s)
    assert snap.state is SessionState.TARGET_ACTIVE and snap.target_index == 0
    started = rig.rec.events("trial_started")
    assert len(started) == 1 and started[0][0] == pytest.approx(0.05)
    assert rig.rec.events("target_shown")[0][:3] == (0.05, "target_shown", 0)
    assert ("start_trial", (7, Mode.DIRECT, 1, True, 0.05)) in rig.rec.calls


@pytest.mark.parametrize("mode", [Mode.DIRECT, Mode.WAND])
def test_stored_hand_targets_are_those_of_the_trials_actual_anchor(
    robot: Any, layout: Any, mode: Mode
) -> None:
    rig = Rig(robot, layout)
    s = rig.session
    s.start_trial(mode=mode, feedback=True, practice=True)
    # The hand starts 2 cm and 10 deg off the nominal start: within the start tolerance.
    off = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.radians(10.0)])), np.array([0.0, 0.02, 0.0]))
    hand0 = layout.T_world_hand_start * off
    s.submit_hand_pose(hand0, 0.0)
    s.tick(0.0)
    assert s.state is SessionState.TARGET_ACTIVE
    stored = next(a for n, a in rig.rec.calls if n == "add_targets")[1]
    mapping = s.view().mapping
    assert mapping is not None
    shifts = []
    for _, _, hand_row, eff_row in stored:
        T_hand, T_eff = se3_from_row(hand_row), se3_from_row(eff_row)
        # The stored hand target is the one that puts this trial's desired effector on target,
        assert mapping.desired(T_hand).isApprox(T_eff, 1e-9)
        shifts.append(np.linalg.norm(T_hand.translation - hand_for_nominal(layout, mode, T_eff)))
    # ... which is not the nominal one (that belongs to the nominal start).
    assert min(shifts) > 0.01


def hand_for_nominal(layout: Any, mode: Mode, T_world_eff: pin.SE3) -> np.ndarray:
    mapping = make_mapping(mode)
    mapping.anchor(layout.T_world_hand_start, layout.T_world_effector_start)
    return np.asarray(mapping.hand_for(T_world_eff).translation)


def test_force_start_begins_wherever_the_hand_is(rig: Rig) -> None:
    s = rig.session
    s.start_trial(force=True)
    far = rig.layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([0.0, 0.2, 0.0]))
    s.submit_hand_pose(far, 0.0)
    s.tick(0.0)
    assert s.state is SessionState.TARGET_ACTIVE


def test_nothing_moves_when_a_trial_starts(robot: Any, layout: Any, q_start: Any) -> None:
    arm = SimulatedArm(robot, q0=q_start, control_period_s=DT)
    s = Session(robot, arm, layout, Protocol.for_participant(1), SessionConfig(control_period_s=DT))
    hand = layout.T_world_hand_start * pin.SE3(pin.exp3(np.array([0.0, 0.1, 0.0])), np.zeros(3))
    s.submit_hand_pose(hand, 0.0)  # 5.7 deg off the start: within the start tolerance
    s.start_trial()
    ControlLoop(s, arm, DT).step_n(1)
    snap = snap_of(s)
    assert snap.state is SessionState.TARGET_ACTIVE and snap.mode is Mode.WAND
    assert snap.T_world_desired.isApprox(snap.T_world_effector, 1e-12)
    assert snap.position_error_to_desired_m == pytest.approx(0.0, abs=1e-12)


def test_commands_in_the_wrong_state_raise(rig: Rig) -> None:
    s = rig.session
    for command in (s.stop_trial, s.reanchor, s.rearm, s.acknowledge_questionnaire, s.force_start):
        with pytest.raises(SessionStateError) as info:
            command()
        assert info.value.state == "idle"
    s.start_trial()
    with pytest.raises(SessionStateError, match="waiting_for_start"):
        s.start_trial()
    with pytest.raises(SessionStateError):
        s.set_mode("wand")
    s.stop_trial()
    assert s.state is SessionState.IDLE
    rig.start()
    with pytest.raises(SessionStateError, match="target_active"):
        s.start_trial(mode="wand")


def test_dwell_is_exactly_one_second_and_leaving_restarts_it(rig: Rig) -> None:
    rig.start()
    rig.put_robot_on_target(offset_m=0.019)  # inside the 2 cm tolerance
    t_enter = rig.t
    rig.tick(500)
    assert rig.session.state is SessionState.IN_TOLERANCE
    assert snap_of(rig.session).dwell_progress == pytest.approx(0.499, abs=1e-9)
    rig.put_robot_on_target(offset_m=0.021)  # out, for one tick
    t_left = rig.t
    rig.tick()
    assert rig.session.state is SessionState.TARGET_ACTIVE
    rig.put_robot_on_target()
    t_reenter = rig.t
    rig.tick(1000)  # 0.999 s after re-entering: not yet
    assert snap_of(rig.session).target_index == 0
    rig.tick()  # exactly 1 s
    snap = snap_of(rig.session)
    assert snap.target_index == 1 and snap.recent_target_times_s == (
        pytest.approx(t_reenter + 1.0 - 0.0),
    )
    events = [(t, kind, k) for t, kind, k, _ in rig.rec.events() if k == 0]
    assert events == [
        (pytest.approx(0.0), "target_shown", 0),
        (pytest.approx(t_enter), "entered_tolerance", 0),
        (pytest.approx(t_left), "left_tolerance", 0),
        (pytest.approx(t_reenter), "entered_tolerance", 0),
        (pytest.approx(t_reenter + 1.0), "target_reached", 0),
    ]
    assert rig.rec.events("target_shown")[1][:3] == (
        pytest.approx(t_reenter + 1.0),
        "target_shown",
        1,
    )


def test_rotation_outside_the_angle_tolerance_does_not_count(rig: Rig) -> None:
    rig.start()
    snap = snap_of(rig.session)
    tilted = snap.T_world_target * pin.SE3(
        pin.exp3(np.array([math.radians(10.5), 0, 0])), np.zeros(3)
    )
    rig.arm.T_base_ee = rig.layout.T_world_base.inverse() * tilted
    rig.tick(1500)
    assert rig.session.state is SessionState.TARGET_ACTIVE
    assert math.degrees(snap_of(rig.session).angle_error_to_target_rad) == pytest.approx(10.5)
    tilted = snap.T_world_target * pin.SE3(
        pin.exp3(np.array([math.radians(9.5), 0, 0])), np.zeros(3)
    )
    rig.arm.T_base_ee = rig.layout.T_world_base.inverse() * tilted
    rig.tick(1001)
    assert snap_of(rig.session).target_index == 1


@pytest.mark.parametrize("period", [0.001, 0.004, 0.01])
def test_samples_are_logged_at_100_hz_of_session_time(
    robot: Any, layout: Any, period: float
) -> None:
    rig = Rig(robot, layout, SessionConfig(control_period_s=period, n_targets=4))
    s = rig.session
    s.start_trial()
    n = round(2.0 / period)
    for k in range(n):
        s.submit_hand_pose(layout.T_world_hand_start, k * period)
        s.tick(k * period)
    times = np.array([a[1] for a in rig.rec.samples()])
    assert len(times) == 200  # slots 0, 10, ..., 1990 ms: one sample each
    slots = np.floor(times / 0.01 + 1e-6)
    assert np.array_equal(slots, np.arange(200))
    assert np.all(times - slots * 0.01 < period)  # the first tick in its slot
    trial_id, _, target_index, feedback, mode, hand, des, rob, q = rig.rec.samples()[0]
    assert (trial_id, target_index, feedback, mode) == (1, 0, True, "direct")
    assert len(hand) == len(des) == len(rob) == 7 and len(q) == robot.nq


def test_a_whole_trial_is_bookkept(rig: Rig) -> None:
    rig.start()
    for k in range(4):
        rig.put_robot_on_target()
        rig.tick(1001)
        if k < 3:
            assert snap_of(rig.session).target_index == k + 1
    s = rig.session
    snap = snap_of(s)
    assert snap.state is SessionState.TRIAL_DONE and snap.step_index == 1
    assert snap.next_step == Protocol.for_participant(0).trials[1]
    names = [n for n, _ in rig.rec.calls]
    assert names.count("target_reached") == 4 and names.count("target_shown") == 4
    end = [a for n, a in rig.rec.calls if n == "end_trial"]
    assert end == [(1, pytest.approx(4 * 1.001), True)]
    assert [e[1] for e in rig.rec.events()][-1] == "trial_ended"
    assert [r.target_index for r in s.target_results()] == [0, 1, 2, 3]


def test_stop_trial_records_an_incomplete_trial_and_repeats_the_step(rig: Rig) -> None:
    rig.start()
    rig.tick(10)
    rig.session.stop_trial()
    assert rig.session.state is SessionState.IDLE
    assert [a for n, a in rig.rec.calls if n == "end_trial"] == [(1, pytest.approx(0.010), False)]
    assert rig.rec.events()[-1][1] == "trial_stopped"
    assert rig.session.start_trial() == Protocol.for_participant(0).trials[0]


def test_practice_trial_does_not_advance_the_protocol(rig: Rig) -> None:
    assert rig.session.start_trial(mode="wand", feedback=False, practice=True) is None
    rig.tick()
    snap = snap_of(rig.session)
    assert snap.practice and snap.trial_number == 0 and snap.mode is Mode.WAND
    for _ in range(4):
        rig.put_robot_on_target()
        rig.tick(1001)
    snap = snap_of(rig.session)
    assert snap.state is SessionState.TRIAL_DONE and snap.step_index == 0


@pytest.mark.parametrize("timing", ["session", "mode"])
def test_protocol_runs_to_the_end_with_its_questionnaires(
    robot: Any, layout: Any, timing: str
) -> None:
    config = SessionConfig(control_period_s=DT, n_targets=2, dwell_s=0.0)
    protocol = Protocol.for_participant(0, questionnaires=timing)  # type: ignore[arg-type]
    rig = Rig(robot, layout, config, protocol=protocol)
    s = rig.session
    seen_due = []
    for i, spec in enumerate(protocol.trials):
        assert s.start_trial() == spec
        rig.tick()
        for _ in range(2):
            rig.put_robot_on_target()
            rig.tick()
        if spec.number == 7 and (timing == "mode" or i == 13):
            assert s.state is SessionState.QUESTIONNAIRE_DUE
            with pytest.raises(SessionStateError, match="questionnaire"):
                s.start_trial()
            if timing == "mode":  # the other mode's questionnaires are not due yet
                with pytest.raises(SessionStateError, match="not due"):
                    s.acknowledge_questionnaire(
                        mode=Mode.WAND if spec.mode is Mode.DIRECT else "direct"
                    )
            while s.state is SessionState.QUESTIONNAIRE_DUE:
                seen_due.append(s.acknowledge_questionnaire())
        expected = SessionState.FINISHED if i == 13 else SessionState.TRIAL_DONE
        assert s.state is expected
    assert [(d.mode, d.feedback) for d in seen_due] == [
        (Mode.DIRECT, True),
        (Mode.DIRECT, False),
        (Mode.WAND, True),
        (Mode.WAND, False),
    ]
    # A bare list of steps gives the same questionnaires as the Protocol.
    expected_due = (
        {13: tuple(q.condition for q in protocol.questionnaires_due)}
        if timing == "session"
        else {
            6: tuple(q.condition for q in protocol.questionnaires_due[:2]),
            13: tuple(q.condition for q in protocol.questionnaires_due[2:]),
        }
    )
    assert default_questionnaires(protocol.trials, timing) == expected_due
    with pytest.raises(SessionStateError, match="finished"):
        s.start_trial()


def test_mode_switch_and_reanchor_never_jump(robot: Any, layout: Any, q_start: Any) -> None:
    arm = SimulatedArm(robot, q0=q_start, control_period_s=DT)
    rec = FakeRecorder()
    s = Session(robot, arm, layout, Protocol.for_participant(0), SessionConfig(), rec, 1)
    loop = ControlLoop(s, arm, DT)
    hand = layout.T_world_hand_start
    s.submit_hand_pose(hand, 0.0)
    s.start_trial(practice=True)  # a protocol trial's mode is fixed
    loop.step_n(1)
    # Move the hand: a rotation of 20 deg about the palm (Direct: the desired rotates in place).
    moved = hand * pin.SE3(pin.exp3(np.array([0.0, 0.0, math.radians(20)])), np.zeros(3))
    s.submit_hand_pose(moved, loop.t)
    loop.step_n(200)
    before = snap_of(s).T_world_desired
    s.set_mode("wand")
    after = snap_of(s)
    assert after.mode is Mode.WAND and after.T_world_desired.isApprox(before, 1e-12)
    s.submit_hand_pose(moved, loop.t)
    loop.step_n(5)
    assert snap_of(s).T_world_desired.isApprox(before, 1e-12)
    # Now a hand rotation swings the wand tip: 2 L sin(a / 2) for a rotation a about the palm.
    a = math.radians(10)
    swung = moved * pin.SE3(pin.exp3(np.array([0.0, 0.0, a])), np.zeros(3))
    s.submit_hand_pose(swung, loop.t)
    loop.step_n(1)
    moved_by = np.linalg.norm(snap_of(s).T_world_desired.translation - before.translation)
    length = np.linalg.norm(before.translation - moved.translation)  # the wand: 45 cm
    assert length == pytest.approx(0.45, abs=1e-3)
    assert moved_by == pytest.approx(2 * length * math.sin(a / 2), rel=1e-9)
    before = snap_of(s).T_world_desired
    s.reanchor()
    s.submit_hand_pose(hand, loop.t)  # the clutch: the hand goes back, the desired stays...
    loop.step_n(1)
    # ...as the wand re-anchored on (swung hand, desired): desired = hand * inv(swung) * before.
    assert snap_of(s).T_world_desired.isApprox(hand * swung.inverse() * before, 1e-12)
    kinds = [e[1] for e in rec.events()]
    assert "mode_changed" in kinds and "reanchored" in kinds


def test_emergency_stop_freezes_the_robot_and_rearm_does_not_jump(
    robot: Any, layout: Any, q_start: Any
) -> None:
    arm = SimulatedArm(robot, q0=q_start, control_period_s=DT)
    rec = FakeRecorder()
    s = Session(robot, arm, layout, Protocol.for_participant(0), SessionConfig(), rec, 1)
    loop = ControlLoop(s, arm, DT)
    s.submit_hand_pose(layout.T_world_hand_start, 0.0)
    s.start_trial()
    loop.step_n(1)
    target_hand = snap_of(s).T_world_hand_target
    s.submit_hand_pose(target_hand, loop.t)
    loop.step_n(300)
    s.emergency_stop()
    s.emergency_stop()  # idempotent, never refused
    q0 = arm.read_state().q
    for _ in range(100):
        s.submit_hand_pose(target_hand, loop.t)
        loop.step_n(1)
    assert np.array_equal(arm.read_state().q, q0)
    snap = snap_of(s)
    assert snap.estopped and snap.state is SessionState.TARGET_ACTIVE
    s.rearm()
    snap = snap_of(s)
    assert not snap.estopped and snap.T_world_desired.isApprox(snap.T_world_effector, 1e-12)
    assert snap.awaiting_hand  # re-anchored on the next (fresh) hand pose, not a stale one
    loop.step_n(50)  # no pose yet: the robot stays
    assert np.allclose(arm.read_state().q, q0, atol=1e-9)
    s.submit_hand_pose(target_hand, loop.t)  # fresh: anchored on it and where the robot stopped
    loop.step_n(50)
    assert np.allclose(arm.read_state().q, q0, atol=1e-9)
    assert not snap_of(s).awaiting_hand
    assert [e[1] for e in rec.events() if e[1] in ("estop", "rearmed", "reanchored")] == [
        "estop",
        "rearmed",
        "reanchored",
    ]
    with pytest.raises(SessionStateError):
        s.rearm()


def test_a_wand_trial_gets_its_stick_back_after_a_rearm_and_the_jump_guard(
    robot: Any, layout: Any, q_start: Any
) -> None:
    """The wand is the condition. After an e-stop (the hand moved on meanwhile) the session
    re-anchors without a jump, then the tip slides back along the stick to the trial's 45 cm;
    the events record both lengths (the stick was rebuilt 0.45 -> 0.52 m and kept so, with no
    record, in a trial stored and analysed as the 45 cm wand). A 10 deg jump held by the jump
    guard re-anchors without moving the desired effector."""
    arm = SimulatedArm(robot, q0=q_start, control_period_s=DT)
    rec = FakeRecorder()
    s = Session(robot, arm, layout, Protocol.for_participant(1), SessionConfig(), rec, 1)
    loop = ControlLoop(s, arm, DT)
    hand = layout.T_world_hand_start
    s.submit_hand_pose(hand, 0.0)
    s.start_trial()
    loop.step_n(1)
    snap = snap_of(s)
    assert snap.mode is Mode.WAND and snap.trial_running
    length = float(np.linalg.norm(snap.T_world_desired.translation - hand.translation))
    assert length == pytest.approx(0.45, abs=1e-3)
    s.emergency_stop()
    moved = pin.SE3(hand.rotation, hand.translation + np.array([0.0, 0.0, -0.07]))
    s.submit_hand_pose(moved, loop.t)  # while stopped: recorded, moves nothing
    loop.step_n(10)
    s.rearm()
    before = snap_of(s).T_world_desired
    s.submit_hand_pose(moved, loop.t)  # the fresh hand after the re-arm
    loop.step_n(1)
    # No jump: one tick of sliding (0.1 mm at 0.1 m/s) from where it was.
    assert np.linalg.norm(snap_of(s).T_world_desired.translation - before.translation) < 1e-3
    rebuilt = float(np.linalg.norm(before.translation - moved.translation))
    assert abs(rebuilt - length) > 0.02  # the hand moved 7 cm: a shorter stick
    for _ in range(300):  # the tip slides back at 0.1 m/s
        s.submit_hand_pose(moved, loop.t)
        loop.step_n(10)
    now = snap_of(s).T_world_desired
    assert float(np.linalg.norm(now.translation - moved.translation)) == pytest.approx(
        length, abs=1e-6
    )
    desired1 = snap_of(s).T_world_desired
    swung = moved * pin.SE3(pin.exp3(np.array([0.0, 0.0, math.radians(10)])), np.zeros(3))
    s.submit_hand_pose(swung, loop.t, reanchor=True)  # the jump guard held poses before it
    loop.step_n(1)
    assert snap_of(s).T_world_desired.isApprox(desired1, 1e-9)
    s.reanchor()  # the experimenter's clutch: the same re-anchor, the same record
    events = [e[3] for e in rec.events("reanchored")]
    assert [d["why"] for d in events] == ["fresh_hand", "jump_guard", "clutch"]
    assert events[0]["wand_length_m"] == pytest.approx(rebuilt, abs=1e-6)
    assert all(d["wand_length_to_m"] == pytest.approx(length, abs=1e-9) for d in events)


def test_watchdog_trips_when_the_hand_stream_stops(rig: Rig) -> None:
    rig.start()
    s = rig.session
    for _ in range(200):  # no hand pose for 200 ms
        s.tick(rig.t)
        rig.k += 1
    assert snap_of(s).watchdog_tripped
    rig.tick()
    assert not snap_of(s).watchdog_tripped
    kinds = [(round(t, 3), kind) for t, kind, _, _ in rig.rec.events() if "watchdog" in kind]
    assert kinds == [(0.101, "watchdog_tripped"), (0.201, "watchdog_cleared")]


@pytest.mark.parametrize("period", [0.001, 0.01])
def test_dwell_and_watchdog_are_faithful_at_a_coarse_period(
    robot: Any, layout: Any, period: float
) -> None:
    # simulate runs coarser than 1 ms (10 ms; --control-period up to 20 ms): at 10 ms the dwell
    # is still 1 s measured on ticks (the entry is seen at
    # most one period late) and the watchdog still trips 0.1 s after the last hand pose.
    rig = Rig(robot, layout, SessionConfig(control_period_s=period, n_targets=4))
    rig.start()
    rig.tick(7)
    rig.put_robot_on_target(offset_m=0.01)
    t_enter = rig.t
    rig.tick(round(1.0 / period))  # ticks t_enter .. t_enter + 1 s - period
    assert snap_of(rig.session).target_index == 0
    rig.tick()
    reached = rig.rec.events("target_reached")
    assert [(e[0], e[2]) for e in reached] == [(pytest.approx(t_enter + 1.0, abs=1e-9), 0)]
    t_last_pose = rig.t - period
    s = rig.session
    while not snap_of(s).watchdog_tripped:
        s.tick(rig.t)  # no hand pose any more
        rig.k += 1
    (tripped,) = rig.rec.events("watchdog_tripped")
    assert 0.1 - 1e-9 < tripped[0] - t_last_pose <= 0.1 + period + 1e-9


def test_snapshot_has_every_field_and_is_frozen(rig: Rig) -> None:
    rig.start()
    snap = rig.session.snapshot()
    names = [f.name for f in dataclasses.fields(snap)]
    assert type(snap)(**{n: getattr(snap, n) for n in names}) == snap
    assert snap.T_world_target is not None and snap.target_index == 0
    # Frozen (a FrozenInstanceError is an AttributeError).
    with pytest.raises(AttributeError):
        snap.t = 1.0  # type: ignore[misc]


def test_feedback_switch_is_recorded_and_shown(rig: Rig) -> None:
    rig.start(practice=True)
    rig.session.set_feedback(False)
    rig.session.set_feedback(False)
    snap = snap_of(rig.session)
    assert not snap.feedback_visible
    assert [e[1] for e in rig.rec.events("feedback_changed")] == ["feedback_changed"]
    rig.tick(10)
    assert rig.rec.samples()[-1][3] is False


def test_headset_view_shows_what_the_snapshot_shows_and_hides_the_blue_cube(rig: Rig) -> None:
    s = rig.session
    idle = s.view()
    assert idle.state is SessionState.IDLE and idle.target_index is None
    assert idle.T_world_target is None and idle.T_world_desired is None and idle.mapping is None
    rig.start(practice=True)
    rig.tick(5)
    view, snap = s.view(), snap_of(s)
    assert (view.t, view.state, view.target_index, view.in_tolerance) == (
        snap.t,
        snap.state,
        snap.target_index,
        snap.in_tolerance,
    )
    assert view.trials_started == snap.trials_started == 1 and view.feedback_visible
    for a, b in [
        (view.T_world_target, snap.T_world_target),
        (view.T_world_effector, snap.T_world_effector),
        (view.T_world_desired, snap.T_world_desired),
    ]:
        assert a is not None and b is not None and a.isApprox(b, 1e-12)
    assert view.mapping is snap.mapping is not None
    # Copies: changing what the view holds changes nothing in the session.
    view.T_world_target.translation = np.zeros(3)
    assert s.view().T_world_target.isApprox(snap.T_world_target, 1e-12)
    s.set_feedback(False)
    hidden = s.view()
    assert not hidden.feedback_visible and hidden.T_world_desired is None
    assert hidden.T_world_effector is not None and hidden.T_world_target is not None


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="n_targets"):
        SessionConfig(n_targets=3)
    with pytest.raises(ValueError, match="position_tolerance_m"):
        SessionConfig(position_tolerance_m=0.0)


def test_no_trial_starts_while_emergency_stopped(rig: Rig) -> None:
    s = rig.session
    s.emergency_stop()
    with pytest.raises(SessionStateError, match="emergency-stopped"):
        s.start_trial()
    s.rearm()
    s.start_trial()
    s.emergency_stop()  # stopped while the trial waits for its start
    with pytest.raises(SessionStateError, match="emergency-stopped"):
        s.force_start()
    rig.tick(20)  # the hand is at the start point, but the robot is stopped
    assert s.state is SessionState.WAITING_FOR_START
    s.rearm()
    rig.tick()
    assert s.state is SessionState.TARGET_ACTIVE


def test_snapshot_errors_are_robot_vs_target_and_desired(rig: Rig) -> None:
    rig.start()
    rig.put_robot_on_target(offset_m=0.015)
    rig.tick()
    snap = snap_of(rig.session)
    assert snap.position_error_to_target_m == pytest.approx(0.015)
    assert snap.angle_error_to_target_rad == pytest.approx(0.0, abs=1e-7)
    assert snap.position_error_to_desired_m == pytest.approx(
        np.linalg.norm(snap.T_world_effector.translation - snap.T_world_desired.translation)
    )
    assert snap.hand_at_start and snap.trial_running and snap.trials_started == 1
    assert snap.T_world_wand_tip is None  # participant 0 starts in Direct mode


def test_a_target_result_survives_pickling_between_processes() -> None:
    # simulate --jobs sends these from worker processes.
    result = TargetResult(Mode.WAND, 3, False, 7, 4.25, 812.5)
    assert pickle.loads(pickle.dumps(result)) == result


def _resumed(robot: Any, layout: Any, completed: Any, answered: Any = ()) -> Session:
    arm = TeleportArm(robot, layout.T_base_effector_start)
    return Session(
        robot,
        arm,
        layout,
        Protocol.for_participant(0, questionnaires="mode"),
        config=SessionConfig(control_period_s=DT, n_targets=2, dwell_s=0.0),
        recorder=FakeRecorder(),
        session_id=7,
        completed=completed,
        answered=answered,
    )


def test_a_resumed_session_starts_at_the_first_step_not_completed(robot: Any, layout: Any) -> None:
    steps = Protocol.for_participant(0).trials
    # Steps 1-3 done, and 5 (done in some earlier order): the next is 4, then 6.
    s = _resumed(robot, layout, [steps[0], steps[1], steps[2], steps[4]])
    snap = snap_of(s)
    assert snap.state is SessionState.IDLE
    assert snap.step_index == 3 and snap.next_step == steps[3]
    assert snap.mode is steps[3].mode and snap.trial_number == steps[3].number
    assert s.start_trial() == steps[3]


def test_a_resumed_session_owes_the_questionnaires_not_answered(robot: Any, layout: Any) -> None:
    steps = Protocol.for_participant(0).trials
    first_mode = list(steps[:7])
    s = _resumed(robot, layout, first_mode, answered=[(Mode.DIRECT, True)])
    snap = snap_of(s)
    assert snap.state is SessionState.QUESTIONNAIRE_DUE
    assert (snap.questionnaire_due.mode, snap.questionnaire_due.feedback) == (Mode.DIRECT, False)
    with pytest.raises(SessionStateError, match="questionnaire"):
        s.start_trial()
    s.acknowledge_questionnaire()
    assert s.start_trial() == steps[7]


def test_a_participant_who_completed_everything_is_finished(robot: Any, layout: Any) -> None:
    steps = Protocol.for_participant(0).trials
    conditions = [(Mode.DIRECT, True), (Mode.DIRECT, False), (Mode.WAND, True), (Mode.WAND, False)]
    s = _resumed(robot, layout, steps, answered=conditions)
    snap = snap_of(s)
    assert snap.state is SessionState.FINISHED and snap.next_step is None
    with pytest.raises(SessionStateError, match="finished"):
        s.start_trial()
    assert (
        s.start_trial(mode="wand", feedback=True, practice=True) is None
    )  # practice is still allowed


def test_lost_input_rests_the_arm_pauses_the_dwell_and_re_anchors_without_a_jump(
    robot: Any, layout: Any, q_start: Any
) -> None:
    arm = SimulatedArm(robot, q0=q_start, control_period_s=DT)
    rec = FakeRecorder()
    s = Session(robot, arm, layout, Protocol.for_participant(0), SessionConfig(), rec, 1)
    loop = ControlLoop(s, arm, DT)
    hand = layout.T_world_hand_start
    s.submit_hand_pose(hand, 0.0)
    s.start_trial()
    loop.step_n(1)
    moved = hand * pin.SE3(np.eye(3), np.array([0.0, 0.05, 0.0]))
    s.submit_hand_pose(moved, loop.t)
    loop.step_n(20)
    desired_before = snap_of(s).T_world_desired
    loop.step_n(300)  # the stream stops: the watchdog trips after 0.1 s, the arm comes to rest
    snap = snap_of(s)
    assert snap.input_lost and snap.awaiting_hand and snap.watchdog_tripped
    q_rest = arm.read_state().q.copy()
    loop.step_n(500)  # and stays at rest: nothing takes over by itself
    assert np.array_equal(arm.read_state().q, q_rest)
    assert [e[1] for e in rec.events() if e[1].startswith("input")] == ["input_lost"]
    # The hand is back somewhere else: the mapping re-anchors, the desired does not jump.
    back = moved * pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.08]))
    s.submit_hand_pose(back, loop.t)
    snap = snap_of(s)
    assert not snap.input_lost and not snap.awaiting_hand
    assert snap.T_world_desired.isApprox(desired_before, 1e-12)
    restored = rec.events("input_restored")
    assert len(restored) == 1 and restored[0][3]["lost_s"] == pytest.approx(0.82 - 0.102, abs=0.002)
    # Following again from the new anchor: a 1 cm hand move moves the desired 1 cm.
    s.submit_hand_pose(back * pin.SE3(np.eye(3), np.array([0.0, 0.01, 0.0])), loop.t)
    moved_by = snap_of(s).T_world_desired.translation - desired_before.translation
    assert np.linalg.norm(moved_by) == pytest.approx(0.01, rel=1e-6)


def test_the_dwell_does_not_count_a_lost_input_interval(rig: Rig) -> None:
    rig.start()
    s = rig.session
    rig.put_robot_on_target()
    rig.tick(400)  # 0.4 s of the 1 s dwell
    assert s.state is SessionState.IN_TOLERANCE
    for _ in range(2000):  # 2 s without a hand pose: lost after 0.1 s; the dwell is paused
        s.tick(rig.t)
        rig.k += 1
    assert snap_of(s).input_lost and snap_of(s).targets_reached == 0
    rig.tick(450)  # back: 0.4 + 0.1 (before the trip) + 0.45 s < 1 s
    assert snap_of(s).targets_reached == 0
    rig.tick(100)
    assert snap_of(s).targets_reached == 1
    (detail,) = [d for _, kind, _, d in rig.rec.events() if kind == "target_reached"]
    assert detail["paused_s"] == pytest.approx(1.9, abs=0.002)  # 2 s less the 0.1 s to trip


def test_the_dwell_does_not_count_an_emergency_stop(rig: Rig) -> None:
    """Held in tolerance through an e-stop, a target is not reached at the re-arm: the dwell
    goes on from where the stop found it once the hand is back."""
    rig.start()
    s = rig.session
    rig.put_robot_on_target()
    rig.tick(400)  # 0.4 s of the 1 s dwell
    assert s.state is SessionState.IN_TOLERANCE
    s.emergency_stop()
    rig.tick(3000)  # 3 s stopped, the hand streaming, the effector still in tolerance
    assert s.state is SessionState.IN_TOLERANCE and snap_of(s).targets_reached == 0
    s.rearm()
    rig.tick(550)  # the hand back at once: 0.4 + 0.55 s < 1 s
    assert snap_of(s).targets_reached == 0
    rig.tick(100)
    assert snap_of(s).targets_reached == 1
    # The target's time counts the stop; its event says how long the stop was.
    (detail,) = [d for _, kind, _, d in rig.rec.events() if kind == "target_reached"]
    assert detail["paused_s"] == pytest.approx(3.0, abs=0.002)
    assert detail["time_s"] > detail["paused_s"] + 0.95


def test_a_trial_stopped_while_its_input_is_lost_leaves_nothing_to_the_next(rig: Rig) -> None:
    rig.start()
    s = rig.session
    for _ in range(300):  # no hand: the input is lost after 0.1 s
        s.tick(rig.t)
        rig.k += 1
    assert snap_of(s).input_lost
    s.stop_trial()
    rig.tick()
    rig.start()
    snap = snap_of(s)
    assert not snap.input_lost and not snap.awaiting_hand
    for _ in range(300):  # lost again in the new trial: its own loss, reported as one
        s.tick(rig.t)
        rig.k += 1
    kinds = [kind for _, kind, _, _ in rig.rec.events() if kind in ("input_lost", "trial_stopped")]
    assert kinds == ["input_lost", "trial_stopped", "input_lost"]


def test_the_desired_effector_is_kept_in_the_workspace(rig: Rig, layout: Any) -> None:
    rig.start()
    s = rig.session
    box = layout.box
    for offset in ([0.0, 0.0, -2.0], [3.0, 0.0, 0.0], [0.0, -5.0, 5.0]):
        far = layout.T_world_hand_start * pin.SE3(np.eye(3), np.array(offset))
        s.submit_hand_pose(far, rig.t)
        desired = snap_of(s).T_world_desired
        assert box.contains(desired.translation)
        assert desired.translation[2] >= box.table_z_m + box.clearance_m - 1e-12


def test_a_fault_stops_the_trial_keeps_the_protocol_place_and_is_cleared_by_the_experimenter(
    rig: Rig,
) -> None:
    rig.start()
    s = rig.session
    assert s.enter_fault("OSError: disk full", rig.t)
    assert not s.enter_fault("a second failure", rig.t)  # latched: the first reason is kept
    snap = snap_of(s)
    assert snap.state is SessionState.IDLE and snap.estopped is False
    assert snap.fault is not None and snap.fault.reason == "OSError: disk full"
    assert snap.step_index == 0  # the protocol's place is kept
    with pytest.raises(Faulted):
        s.submit_hand_pose(rig.layout.T_world_hand_start, rig.t)
    with pytest.raises(Faulted):
        s.start_trial()
    commands = rig.arm.commands
    for _ in range(20):
        s.tick(rig.t)
        rig.k += 1
    assert rig.arm.commands == commands  # nothing commanded in the fault state
    s.clear_fault()
    with pytest.raises(SessionStateError, match="no fault"):
        s.clear_fault()
    kinds = [e[1] for e in rig.rec.events()]
    assert kinds[-3:] == ["fault", "trial_stopped", "fault_cleared"]
    # The trial's rows say a fault ended it: the fault event carries the trial's id and the
    # stop says why (it read as the experimenter's Stop, the fault on the session alone).
    (fault_call,) = [a for n, a in rig.rec.calls if n == "event" and a[3] == "fault"]
    assert fault_call[1] == rig.rec._trial
    assert rig.rec.events("trial_stopped")[-1][3]["ended_by"] == "fault"
    assert snap.last_trial is not None and snap.last_trial.ended_by == "fault"
    rig.start()
    assert snap_of(s).trial_number == 1


def test_an_experimenter_estop_stays_latched_when_a_fault_is_cleared(rig: Rig) -> None:
    s = rig.session
    s.emergency_stop()
    s.enter_fault("RuntimeError: x", rig.t)
    s.clear_fault()
    assert snap_of(s).estopped and s.controller.last_command is None
    with pytest.raises(SessionStateError, match="emergency-stopped"):
        s.start_trial()


def test_the_arm_stops_at_the_table_clearance_when_the_hand_goes_down_through_it(
    robot: Any, layout: Any, q_start: Any
) -> None:
    arm = SimulatedArm(robot, q0=q_start, control_period_s=DT)
    s = Session(robot, arm, layout, Protocol.for_participant(0), SessionConfig(), None)
    loop = ControlLoop(s, arm, DT)
    hand = layout.T_world_hand_start
    s.submit_hand_pose(hand, 0.0)
    s.start_trial(force=True)
    loop.step_n(2)
    floor = layout.box.floor_z_m
    lowest = math.inf
    for k in range(1, 1101):  # down 50 cm in 5 mm steps, one every 10 ms, then held 10 s
        down = hand * pin.SE3(np.eye(3), np.zeros(3))
        down.translation = hand.translation - np.array([0.0, 0.0, 0.005 * min(k, 100)])
        s.submit_hand_pose(down, loop.t)
        for _ in range(10):
            loop.step_n(1)
            T_world_ee = layout.T_world_base * arm.read_state().T_base_ee
            lowest = min(lowest, float(T_world_ee.translation[2]))
    assert snap_of(s).T_world_desired.translation[2] == pytest.approx(floor)
    assert lowest >= floor - 1e-3, (lowest, floor)  # it went down to the clearance, not through
    assert lowest < floor + 0.05


def test_a_practice_trial_of_the_next_steps_condition_is_stored_as_practice(
    robot: Any, layout: Any, tmp_path: Any
) -> None:
    from app.data.storage import Recorder, Store

    db = tmp_path / "study.sqlite"
    steps = Protocol.for_participant(0).trials
    with Recorder(db) as recorder:
        pid = recorder.ensure_participant("T01", 0)
        sid = recorder.create_session(pid, "gen3", 0.45, DT, 100.0)
        arm = TeleportArm(robot, layout.T_base_effector_start)
        config = SessionConfig(control_period_s=DT, n_targets=2)
        s = Session(robot, arm, layout, steps, config, recorder, sid, "T01")
        k = 0

        def run(n: int) -> None:
            nonlocal k
            for _ in range(n):
                s.submit_hand_pose(layout.T_world_hand_start, k * DT)
                s.tick(k * DT)
                k += 1

        def finish_trial() -> None:
            run(1)
            while s.state in (SessionState.TARGET_ACTIVE, SessionState.IN_TOLERANCE):
                target = snap_of(s).T_world_target
                arm.T_base_ee = layout.T_world_base.inverse() * target
                run(1100)

        # The next step is direct trial 1 with feedback; a practice of that very condition
        # stays practice, and the protocol does not move.
        assert (steps[0].mode, steps[0].feedback) == (Mode.DIRECT, True)
        assert s.start_trial(mode="direct", feedback=True, practice=True) is None
        finish_trial()
        snap = snap_of(s)
        assert snap.step_index == 0 and snap.next_step == steps[0]
        assert snap.last_trial.practice and snap.last_trial.completed
        assert snap.last_trial.targets_reached == 2
        # The protocol's step: trial 1, then its following step is the next one.
        assert s.start_trial() == steps[0]
        run(1)
        assert snap_of(s).after_step == steps[1]
        finish_trial()
        assert snap_of(s).step_index == 1
        # Without practice, another condition than the next step's is refused, saying why.
        with pytest.raises(SessionStateError, match="next step is direct trial 2 of 7"):
            s.start_trial(mode="wand")
    with Store(db) as store:
        rows = [(t.mode, t.trial_number, t.feedback, t.completed) for t in store.trials()]
    assert rows == [("direct", 0, True, True), ("direct", 1, True, True)]


def test_the_condition_is_fixed_during_a_protocol_trial_and_free_in_practice(rig: Rig) -> None:
    s = rig.session
    s.start_trial()
    for change in (lambda: s.set_mode("wand"), lambda: s.set_feedback(False)):
        with pytest.raises(SessionStateError, match="fixed by the protocol during direct trial 1"):
            change()
    assert s.protocol_lock() is not None
    rig.tick()
    assert s.state is SessionState.TARGET_ACTIVE
    with pytest.raises(SessionStateError, match="fixed by the protocol"):
        s.set_feedback(False)
    s.set_feedback(True)  # no change: not refused
    snap = snap_of(s)
    assert snap.mode is Mode.DIRECT and snap.feedback_visible
    assert not [e for e in rig.rec.events() if e[1] in ("mode_changed", "feedback_changed")]
    s.stop_trial()
    assert s.protocol_lock() is None
    s.set_feedback(False)
    s.set_mode("wand")
    s.start_trial(practice=True)
    rig.tick()
    snap = snap_of(s)
    assert snap.practice and snap.mode is Mode.WAND and not snap.feedback_visible
    s.set_feedback(True)
    s.set_mode("direct")
    assert snap_of(s).mode is Mode.DIRECT


def test_the_hand_target_is_where_the_hand_must_go_for_the_mapping_as_anchored(
    rig: Rig, layout: Any
) -> None:
    s = rig.session
    # The trial starts with the hand 2 cm off the nominal start (within the start tolerance).
    off = layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([0.0, 0.02, 0.0]))
    s.start_trial()
    s.submit_hand_pose(off, 0.0)
    s.tick(0.0)
    snap = snap_of(s)
    assert snap.state is SessionState.TARGET_ACTIVE
    hand_target = snap.T_world_hand_target
    nominal = snap.T_world_hand_target_nominal
    assert np.linalg.norm(hand_target.translation - nominal.translation) == pytest.approx(
        0.02, abs=1e-9
    )
    # A hand at the hand target puts the desired effector on the target.
    s.submit_hand_pose(hand_target, 0.001)
    assert snap_of(s).T_world_desired.isApprox(snap.T_world_target, 1e-9)


def test_a_trial_that_ends_leaves_its_summary(rig: Rig) -> None:
    rig.start()
    rig.put_robot_on_target()
    rig.tick(1001)
    rig.tick(500)
    rig.put_robot_on_target()
    rig.tick(1001)
    rig.tick(300)
    rig.session.stop_trial()
    summary = snap_of(rig.session).last_trial
    assert (summary.mode, summary.number, summary.practice, summary.completed) == (
        Mode.DIRECT,
        1,
        False,
        False,
    )
    assert summary.targets_reached == 2 and summary.n_targets == 4
    assert summary.target_times_s == pytest.approx((1.0, 1.5), abs=0.002)
    assert summary.median_time_s == pytest.approx(1.25, abs=0.002)


def test_the_servo_keeps_the_effector_in_the_layouts_workspace(robot: Any, layout: Any) -> None:
    """The session gives its servo the box it keeps the desired pose in (floor at the table's
    clearance), so a desired pose out of reach cannot take the arm out of it either; a servo
    config with a box of its own keeps it."""
    session = Rig(robot, layout).session
    box = session._controller.servo.config.workspace
    assert box is not None
    ws = layout.box
    assert box.lower_m == (ws.lower_m[0], ws.lower_m[1], ws.floor_z_m)
    assert box.upper_m == ws.upper_m
    assert box.T_frame_base.isApprox(layout.T_world_base)
    # A base-frame point just inside the world box is inside the servo's, and one below the
    # table's clearance is not.
    inside = layout.T_world_base.actInv(np.array([ws.lower_m[0] + 0.01, 0.0, ws.floor_z_m + 0.01]))
    below = layout.T_world_base.actInv(np.array([ws.lower_m[0] + 0.01, 0.0, ws.floor_z_m - 0.01]))
    assert box.contains(inside) and not box.contains(below)
    own = WorkspaceBox(pin.SE3.Identity(), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    assert with_workspace(ServoConfig(workspace=own), layout).workspace is own
