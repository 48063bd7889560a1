"""The session in the hybrid modes: the velocity mode on the session clock, the wand's live
length, switches between any two modes, and what storage is told."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from app.errors import SessionStateError
from app.experiment.mapping import Mode, VelocityMapping
from app.experiment.protocol import Protocol
from app.experiment.session import Session, SessionConfig, SessionState
from robot.backends.base import RobotState

DT = 0.001


class Recorder:
    """Every call the session makes, in order (a stand-in for the database's Recorder)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []
        self._trial = 0

    def start_trial(self, *args: Any, **kwargs: Any) -> int:
        self._trial += 1
        self.calls.append(("start_trial", args, kwargs))
        return self._trial

    def __getattr__(self, name: str) -> Any:
        def record(*args: Any, **kwargs: Any) -> None:
            self.calls.append((name, args, kwargs))

        return record

    def events(self, kind: str) -> list[dict[str, Any]]:
        return [a[5] for n, a, _ in self.calls if n == "event" and a[3] == kind]


class TeleportArm:
    """An arm whose effector stays where the test puts it (commands are counted, not run)."""

    def __init__(self, robot: Any, T_base_ee: pin.SE3) -> None:
        self.q = np.array(robot.q_home, dtype=np.float64)
        self.T_base_ee = T_base_ee.copy()

    def read_state(self) -> RobotState:
        return RobotState(0.0, self.q.copy(), np.zeros_like(self.q), self.T_base_ee.copy())

    def command_joint_velocities(self, dq: Any) -> None:
        pass

    def stop(self) -> None:
        pass


class Rig:
    def __init__(self, robot: Any, layout: Any, **config: Any) -> None:
        self.layout = layout
        self.rec = Recorder()
        self.config = SessionConfig(control_period_s=DT, n_targets=4, **config)
        self.session = Session(
            robot,
            TeleportArm(robot, layout.T_base_effector_start),
            layout,
            Protocol.for_participant(0),
            config=self.config,
            recorder=self.rec,
            session_id=1,
        )
        self.k = 0
        self.hand = layout.T_world_hand_start

    @property
    def t(self) -> float:
        return self.k * DT

    def tick(self, n: int = 1, hand: pin.SE3 | None = None, send: bool = True) -> None:
        if hand is not None:
            self.hand = hand
        for _ in range(n):
            if send:
                self.session.submit_hand_pose(self.hand, self.t)
            self.session.tick(self.t)
            self.k += 1

    def practice(self, mode: str) -> None:
        self.session.start_trial(mode=mode, practice=True)
        self.tick()
        assert self.session.state is SessionState.TARGET_ACTIVE

    @property
    def desired(self) -> pin.SE3:
        T = self.session.snapshot().T_world_desired
        assert T is not None
        return T


def _hand_moved(layout: Any, dx: float, angle: float = 0.0) -> pin.SE3:
    start = layout.T_world_hand_start
    return start * pin.SE3(pin.exp3(np.array([0.0, 0.0, angle])), np.array([dx, 0.0, 0.0]))


def test_the_velocity_mode_integrates_the_twist_over_the_session_clock(
    robot: Any, layout: Any
) -> None:
    rig = Rig(robot, layout, velocity_gain=1.5, velocity_deadband_m=0.01)
    rig.practice("velocity")
    T0 = rig.desired
    # 3 cm: 2 past the deadband. The twist applies from the tick before the pose came (the
    # tick advances the clock from there), so 200 ticks integrate 200 periods.
    rig.tick(200, hand=_hand_moved(layout, 0.03))
    # v = 1.5 * (0.03 - 0.01) along the hand's x, in the effector's frame
    xi = np.array([1.5 * 0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    expected = T0 * pin.exp6(pin.Motion(xi * 200 * DT))
    assert rig.desired.isApprox(expected, 1e-12)
    assert np.linalg.norm(rig.desired.translation - T0.translation) == pytest.approx(
        0.03 * 0.2, rel=1e-9
    )
    # back inside the deadband: it stops where it is
    rig.tick(hand=_hand_moved(layout, 0.005))
    here = rig.desired
    rig.tick(100)
    assert rig.desired.isApprox(here, 1e-12)


def test_the_velocity_mode_stops_when_the_hand_stream_stops_and_resumes_without_a_jump(
    robot: Any, layout: Any
) -> None:
    rig = Rig(robot, layout)
    rig.practice("velocity")
    rig.tick(10, hand=_hand_moved(layout, 0.05))
    rig.tick(int(rig.config.watchdog_timeout_s / DT) + 1, send=False)
    stopped = rig.desired
    rig.tick(300, send=False)  # no hand: nothing integrates, the watchdog rests the arm
    snap = rig.session.snapshot()
    assert snap.T_world_desired is not None and snap.T_world_desired.isApprox(stopped, 1e-12)
    assert snap.watchdog_tripped and snap.input_lost
    rig.tick(50, hand=_hand_moved(layout, 0.08))  # a fresh hand re-anchors: at rest, no jump
    assert rig.desired.isApprox(stopped, 1e-12)
    assert rig.rec.events("reanchored")[-1] == {"why": "fresh_hand"}


@pytest.mark.parametrize(("first", "second"), list(itertools.permutations(list(Mode), 2)))
def test_switching_between_any_two_modes_mid_run_never_makes_the_desired_pose_jump(
    robot: Any, layout: Any, first: Mode, second: Mode
) -> None:
    rig = Rig(robot, layout)
    rig.session.set_mode(first)
    rig.practice(first.value)
    rig.tick(100, hand=_hand_moved(layout, 0.04, math.radians(15)))
    before = rig.desired
    rig.session.set_mode(second)
    assert rig.desired.isApprox(before, 1e-12)
    rig.tick(20)  # the hand held still: still nothing moves (the velocity mode starts at rest)
    assert rig.desired.isApprox(before, 1e-12)
    detail = rig.rec.events("mode_changed")[-1]
    assert detail["from"] == first.value and detail["to"] == second.value
    assert detail["mapping"]["mode"] == second.value


def test_a_wand_length_change_slides_the_tip_at_the_rate_limit(robot: Any, layout: Any) -> None:
    rate = 0.2
    rig = Rig(robot, layout, wand_length_rate_m_s=rate)
    rig.session.set_mode("wand")
    rig.practice("wand")
    hand = rig.hand
    assert rig.session.snapshot().wand_length_m == pytest.approx(0.45, abs=1e-3)
    L0 = rig.session.snapshot().wand_length_m
    assert rig.session.set_wand_length(0.6) == 0.6
    previous = rig.desired
    for _ in range(1000):
        rig.tick()
        now = rig.desired
        assert np.linalg.norm(now.translation - previous.translation) <= rate * DT + 1e-12
        previous = now
    snap = rig.session.snapshot()
    assert snap.wand_length_target_m == 0.6
    assert snap.wand_length_m == pytest.approx(0.6, abs=1e-9)  # 0.15 m at 0.2 m/s: 0.75 s
    assert np.linalg.norm(rig.desired.translation - hand.translation) == pytest.approx(0.6)
    assert rig.rec.events("wand_length_changed") == [{"from_m": L0, "to_m": 0.6}]
    # the next practice trial in the Wand slides to the length set, from the anchored one
    rig.session.stop_trial()
    rig.tick(hand=layout.T_world_hand_start)
    rig.practice("wand")
    assert rig.session.snapshot().wand_length_m == pytest.approx(L0, abs=1e-3)
    rig.tick(1000)
    assert rig.session.snapshot().wand_length_m == pytest.approx(0.6, abs=1e-9)


def test_the_wand_length_is_fixed_in_a_protocol_trial_and_checked(robot: Any, layout: Any) -> None:
    rig = Rig(robot, layout)
    rig.session.set_wand_length(0.3)  # for practice: allowed between trials
    rig.session.start_trial()  # the protocol's direct trial 1
    with pytest.raises(SessionStateError, match="wand length is fixed by the protocol"):
        rig.session.set_wand_length(0.6)
    for bad in (0.0, 2.0, math.nan):
        with pytest.raises(ValueError, match="wand's length must be within"):
            rig.session.set_wand_length(bad)


def test_a_protocol_wand_trial_keeps_the_layouts_wand(robot: Any, layout: Any) -> None:
    protocol = Protocol.for_participant(1)  # starts with the Wand
    rig = Rig(robot, layout)
    rig.session = Session(
        robot,
        TeleportArm(robot, layout.T_base_effector_start),
        layout,
        protocol,
        config=rig.config,
        recorder=rig.rec,
        session_id=1,
    )
    rig.session.set_wand_length(0.3)
    rig.session.start_trial()
    # Waiting for the start, it shows the length it will run with (it showed the practice's).
    waiting = rig.session.snapshot()
    assert waiting.state is SessionState.WAITING_FOR_START
    assert waiting.wand_length_m == waiting.wand_length_target_m == 0.45
    rig.tick(500)
    snap = rig.session.snapshot()
    assert snap.mode is Mode.WAND and not snap.practice
    assert snap.wand_length_m == pytest.approx(0.45, abs=1e-3)


def test_a_wand_trial_begun_off_the_start_records_the_stick_it_runs(
    robot: Any, layout: Any
) -> None:
    """ "Begin now" anchors the wand wherever the hand is: the stick is then not the layout's
    0.45 m, and what storage and the event record is the stick the trial runs with."""
    rig = Rig(robot, layout)
    rig.session = Session(
        robot,
        TeleportArm(robot, layout.T_base_effector_start),
        layout,
        Protocol.for_participant(1),  # starts with the Wand
        config=rig.config,
        recorder=rig.rec,
        session_id=1,
    )
    off = layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([-0.15, 0.0, 0.10]))
    rig.tick(5, hand=off)
    rig.session.start_trial()
    rig.session.force_start()
    rig.tick(5)
    snap = rig.session.snapshot()
    assert snap.state is SessionState.TARGET_ACTIVE and snap.mode is Mode.WAND
    assert abs(snap.wand_length_m - 0.45) > 0.05  # the stick runs from the hand as it was
    (start,) = [kw for n, _, kw in rig.rec.calls if n == "start_trial"]
    assert start["mapping"]["params"]["wand_length_m"] == pytest.approx(snap.wand_length_m)
    assert "wand_length_to_m" not in start["mapping"]["params"]
    (event,) = rig.rec.events("trial_started")
    assert event["mapping"] == start["mapping"]


def test_a_practice_wand_records_the_stick_anchored_and_the_length_it_slides_to(
    robot: Any, layout: Any
) -> None:
    rig = Rig(robot, layout)
    rig.session.set_wand_length(0.3)
    rig.practice("wand")
    (start,) = [kw for n, _, kw in rig.rec.calls if n == "start_trial"]
    assert start["mapping"]["params"]["wand_length_m"] == pytest.approx(0.45, abs=1e-3)
    assert start["mapping"]["params"]["wand_length_to_m"] == 0.3


def test_every_trial_records_its_mapping_and_parameters(robot: Any, layout: Any) -> None:
    rig = Rig(robot, layout, velocity_gain=3.0, scaled_gain=1.5)
    rig.practice("velocity")
    rig.session.stop_trial()
    rig.tick()
    rig.session.set_mode("scaled")
    rig.practice("scaled")
    starts = [(a, kw) for n, a, kw in rig.rec.calls if n == "start_trial"]
    assert [a[1] for a, _ in starts] == [Mode.VELOCITY, Mode.SCALED]
    velocity = starts[0][1]["mapping"]
    assert velocity["mode"] == "velocity"
    assert velocity["params"]["velocity_gain"] == 3.0
    assert set(velocity["params"]) == {
        "velocity_gain",
        "velocity_rotation_gain",
        "velocity_deadband_m",
        "velocity_deadband_deg",
    }
    assert starts[1][1]["mapping"] == {
        "mode": "scaled",
        "params": {"scaled_gain": 1.5, "scaled_rotation_gain": 1.0},
    }
    started = rig.rec.events("trial_started")
    assert [d["mapping"]["mode"] for d in started] == ["velocity", "scaled"]
    assert rig.session.snapshot().mapping is not None
    # and the samples carry the mode
    modes = {a[4] for n, a, _ in rig.rec.calls if n == "sample"}
    assert modes == {"velocity", "scaled"}


def test_the_hybrid_modes_use_directs_targets(robot: Any, layout: Any) -> None:
    rig = Rig(robot, layout)
    rig.practice("direct")
    direct = rig.session.snapshot().T_world_target
    rig.session.stop_trial()
    rig.tick()
    for mode in ("scaled", "velocity"):
        rig.session.set_mode(mode)
        rig.practice(mode)
        target = rig.session.snapshot().T_world_target
        assert target is not None and direct is not None and target.isApprox(direct, 1e-12)
        rig.session.stop_trial()
        rig.tick()


def test_the_velocity_hand_target_commands_the_motion_onto_the_target(
    robot: Any, layout: Any
) -> None:
    rig = Rig(robot, layout)
    rig.practice("velocity")
    snap = rig.session.snapshot()
    assert isinstance(snap.mapping, VelocityMapping)
    assert snap.T_world_hand_target is not None and snap.T_world_target is not None
    rig.tick(hand=snap.T_world_hand_target)
    rig.tick(int(VelocityMapping.HORIZON_S / DT) - 1)
    assert rig.desired.isApprox(snap.T_world_target, 1e-9)


def test_hybrid_parameters_are_validated() -> None:
    with pytest.raises(ValueError, match=r"SessionConfig\.velocity_gain must be a positive"):
        SessionConfig(velocity_gain=0.0)
    with pytest.raises(ValueError, match=r"SessionConfig\.velocity_deadband_m"):
        SessionConfig(velocity_deadband_m=-1.0)
    assert SessionConfig().as_dict()["velocity_deadband_deg"] == 5.0
