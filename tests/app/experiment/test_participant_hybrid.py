"""The simulated participant pilots the hybrid mappings: Scaled Direct and Velocity (rate)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.experiment.loop import ControlLoop
from app.experiment.mapping import Mode, VelocityMapping
from app.experiment.participant import (
    RATE_MAX_HAND_M,
    ParticipantParams,
    SimulatedParticipant,
)
from app.experiment.protocol import Protocol
from app.experiment.session import Session, SessionConfig, SessionState, TargetResult
from app.experiment.targets import check_reachability, solve_ik, targets_by_mode
from app.pilot.simulate import DEFAULT_CONTROL_PERIOD_S
from robot.backends.sim import SimulatedArm

DT = DEFAULT_CONTROL_PERIOD_S


class Run:
    """One practice trial of a fresh session: its results, the participant, the hand's path
    (world positions at each tick) and the mapping the trial ran."""

    def __init__(
        self,
        robot: Any,
        layout: Any,
        mode: Mode,
        feedback: bool,
        n_targets: int,
        seed: int = 0,
        **params: Any,
    ) -> None:
        targets = targets_by_mode(layout, 1, n_outer=n_targets // 2)
        assert check_reachability(robot, layout, targets).ok  # a precondition
        config = SessionConfig(control_period_s=DT, n_targets=n_targets, seed=1, **params)
        q0 = solve_ik(robot, layout.T_base_effector_start, robot.q_home).q
        arm = SimulatedArm(robot, q0=q0, control_period_s=DT)
        session = Session(robot, arm, layout, Protocol.for_participant(0), config)
        person = SimulatedParticipant(session, ParticipantParams.from_seed(seed), seed)
        self.hand: list[np.ndarray] = []
        self.mapping: Any = None

        def on_tick(t: float) -> None:
            person.on_tick(t)
            if session.state in (SessionState.TARGET_ACTIVE, SessionState.IN_TOLERANCE):
                self.hand.append(np.array(person.T_world_hand.translation))
                self.mapping = session.view().mapping

        session.start_trial(mode=mode, feedback=feedback, practice=True)
        finished = ControlLoop(session, arm, DT).run_until(
            lambda: session.state is SessionState.TRIAL_DONE,
            max_duration_s=30.0 * n_targets,
            on_tick=on_tick,
        )
        snap = session.snapshot()
        assert finished, f"stuck on target {snap.target_index} of {mode.value} ({feedback=})"
        self.results: list[TargetResult] = session.target_results()
        self.person = person
        self.T_world_hand_end = person.T_world_hand


@pytest.mark.parametrize("feedback", [True, False])
def test_scaled_trial_reaches_every_target_with_half_the_hand_movement(
    robot: Any, layout: Any, feedback: bool
) -> None:
    """At gain 2 the participant aims through hand_for, which halves the hand's reach: the 15 cm
    targets are reached with the hand about 7.5 cm from the start (Direct: all 15 cm)."""
    run = Run(robot, layout, Mode.SCALED, feedback, 6, seed=1, scaled_gain=2.0)
    assert [r.target_index for r in run.results] == list(range(6))
    direct = Run(robot, layout, Mode.DIRECT, feedback, 6, seed=1)
    start = layout.T_world_hand_start.translation

    def furthest(hand: list[np.ndarray]) -> float:
        return max(float(np.linalg.norm(p - start)) for p in hand)

    assert furthest(direct.hand) > 0.13
    assert 0.05 < furthest(run.hand) < 0.75 * furthest(direct.hand)


@pytest.mark.parametrize("feedback", [True, False])
def test_velocity_trial_reaches_every_target_by_steering(
    robot: Any, layout: Any, feedback: bool
) -> None:
    """Rate control: the hand pushes away from its anchor for each target and comes back inside
    the deadband to hold the effector still on it."""
    run = Run(robot, layout, Mode.VELOCITY, feedback, 6, seed=2, velocity_gain=1.0)
    assert [r.target_index for r in run.results] == list(range(6))
    assert isinstance(run.mapping, VelocityMapping)
    anchor = run.mapping.T_world_hand0.translation
    pushes = [m for m in run.person.movements if m.kind == "push"]
    assert {m.target for m in pushes} == set(range(6))
    assert all(m.t_end > m.t_start for m in pushes)
    assert run.person.corrections == 0  # no sub-movements: it steers
    offsets = [float(np.linalg.norm(p - anchor)) for p in run.hand]
    assert max(offsets) > 2 * run.mapping.deadband_m  # it did push past the deadband
    assert max(offsets) < RATE_MAX_HAND_M + 0.02  # an arm's push (plus its noise)
    # At the end (the last target held for the dwell) the hand is back inside the deadband.
    assert np.linalg.norm(run.T_world_hand_end.translation - anchor) < run.mapping.deadband_m


def test_velocity_gain_changes_the_push_not_the_outcome(robot: Any, layout: Any) -> None:
    """A higher gain needs a smaller push for the same effector speed."""
    low = Run(robot, layout, Mode.VELOCITY, True, 2, seed=3, velocity_gain=1.0)
    high = Run(robot, layout, Mode.VELOCITY, True, 2, seed=3, velocity_gain=3.0)
    assert len(low.results) == len(high.results) == 2
    anchor = low.mapping.T_world_hand0.translation
    assert max(np.linalg.norm(p - anchor) for p in high.hand) < 0.7 * max(
        np.linalg.norm(p - anchor) for p in low.hand
    )


@pytest.mark.parametrize("mode", [Mode.SCALED, Mode.VELOCITY])
def test_same_seed_same_run(robot: Any, layout: Any, mode: Mode) -> None:
    first = Run(robot, layout, mode, True, 2, seed=5)
    again = Run(robot, layout, mode, True, 2, seed=5)
    other = Run(robot, layout, mode, True, 2, seed=6)
    assert [r.time_s for r in first.results] == [r.time_s for r in again.results]
    assert np.array_equal(np.array(first.hand), np.array(again.hand))
    assert [r.time_s for r in first.results] != [r.time_s for r in other.results]


@pytest.mark.parametrize(
    ("first", "then"), [(Mode.DIRECT, Mode.VELOCITY), (Mode.VELOCITY, Mode.SCALED)]
)
def test_a_mode_switched_during_a_target_is_piloted_from_there(
    robot: Any, layout: Any, first: Mode, then: Mode
) -> None:
    """A practice trial switched between a position mapping and the rate control while a target
    is shown: the participant drops what it was doing and goes on in the new mode."""
    config = SessionConfig(control_period_s=DT, n_targets=4, seed=1)
    q0 = solve_ik(robot, layout.T_base_effector_start, robot.q_home).q
    arm = SimulatedArm(robot, q0=q0, control_period_s=DT)
    session = Session(robot, arm, layout, Protocol.for_participant(0), config)
    person = SimulatedParticipant(session, ParticipantParams.from_seed(4), 4)
    loop = ControlLoop(session, arm, DT)
    session.start_trial(mode=first, feedback=True, practice=True)
    assert loop.run_until(
        lambda: session.view().target_index == 0, max_duration_s=20.0, on_tick=person.on_tick
    )
    loop.run_for(1.0, on_tick=person.on_tick)  # into the first movement
    session.set_mode(then)
    assert loop.run_until(
        lambda: session.state is SessionState.TRIAL_DONE,
        max_duration_s=120.0,
        on_tick=person.on_tick,
    )
    assert [r.target_index for r in session.target_results()] == list(range(4))
    kinds = {m.kind for m in person.movements}
    assert "push" in kinds and "primary" in kinds
