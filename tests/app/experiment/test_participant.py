"""The simulated participant reaches every target, with and without feedback, deterministically."""

from __future__ import annotations

import statistics
from typing import Any

import pytest

from app.experiment.loop import ControlLoop
from app.experiment.mapping import Mode
from app.experiment.participant import ParticipantParams, SimulatedParticipant
from app.experiment.protocol import Protocol
from app.experiment.session import Session, SessionConfig, SessionState, TargetResult
from app.experiment.targets import check_reachability, solve_ik, targets_by_mode
from app.pilot.simulate import DEFAULT_CONTROL_PERIOD_S
from robot.backends.sim import SimulatedArm

DT = DEFAULT_CONTROL_PERIOD_S  # what simulate runs at


def run_trial(
    robot: Any,
    layout: Any,
    mode: Mode,
    feedback: bool,
    n_targets: int,
    seed: int = 0,
    target_seed: int = 1,
) -> tuple[list[TargetResult], SimulatedParticipant]:
    """One trial of a fresh session driven by participant ``seed``; returns its target times."""
    # A precondition: a target out of the arm's reach cannot be reached by anyone.
    targets = targets_by_mode(layout, target_seed, n_outer=n_targets // 2)
    report = check_reachability(robot, layout, targets)
    assert report.ok, report.summary()
    config = SessionConfig(control_period_s=DT, n_targets=n_targets, seed=target_seed)
    q0 = solve_ik(robot, layout.T_base_effector_start, robot.q_home).q
    arm = SimulatedArm(robot, q0=q0, control_period_s=DT)
    session = Session(robot, arm, layout, Protocol.for_participant(0), config)
    person = SimulatedParticipant(session, ParticipantParams.from_seed(seed), seed)
    loop = ControlLoop(session, arm, DT)
    session.start_trial(mode=mode, feedback=feedback, practice=True)
    finished = loop.run_until(
        lambda: session.state is SessionState.TRIAL_DONE,
        max_duration_s=30.0 * n_targets,
        on_tick=person.on_tick,
    )
    snap = session.snapshot()
    assert finished, f"stuck on target {snap.target_index} of {mode.value} (feedback={feedback})"
    return session.target_results(), person


@pytest.mark.parametrize("mode", [Mode.DIRECT, Mode.WAND])
def test_reaches_all_30_targets_with_feedback(robot: Any, layout: Any, mode: Mode) -> None:
    results, person = run_trial(robot, layout, mode, True, 30)
    assert [r.target_index for r in results] == list(range(30))
    times = [r.time_s for r in results]
    # Each target needs at least the 1 s dwell plus the robot's travel (k = 0.5 1/s).
    assert min(times) > 1.0
    assert person.corrections > 0  # the ballistic movement alone does not suffice


@pytest.mark.parametrize("mode", [Mode.DIRECT, Mode.WAND])
def test_reaches_targets_without_feedback_but_slower(robot: Any, layout: Any, mode: Mode) -> None:
    with_fb, _ = run_trial(robot, layout, mode, True, 8, seed=3)
    without, _ = run_trial(robot, layout, mode, False, 8, seed=3)
    assert [r.target_index for r in without] == list(range(8))
    assert all(not r.feedback for r in without)
    # Only the lagging robot is visible: the participant over-corrects and takes longer.
    assert statistics.median(r.time_s for r in without) > statistics.median(
        r.time_s for r in with_fb
    )


def test_same_seed_same_run_different_seed_different_person(robot: Any, layout: Any) -> None:
    first, _ = run_trial(robot, layout, Mode.DIRECT, True, 4, seed=5)
    again, _ = run_trial(robot, layout, Mode.DIRECT, True, 4, seed=5)
    other, _ = run_trial(robot, layout, Mode.DIRECT, True, 4, seed=6)
    assert [r.time_s for r in first] == [r.time_s for r in again]
    assert [r.time_s for r in first] != [r.time_s for r in other]
    assert ParticipantParams.from_seed(5) == ParticipantParams.from_seed(5)
    assert ParticipantParams.from_seed(5) != ParticipantParams.from_seed(6)


def test_params_stay_in_their_documented_ranges() -> None:
    for seed in range(20):
        p = ParticipantParams.from_seed(seed)
        assert 0.85 <= p.ballistic_fraction <= 0.95
        assert 0.90 <= p.rotation_timing < 1.0  # the rotation ends a little before the translation
        assert 5.6 <= p.pacing <= 6.8  # the primary paced to the slow robot (see the test below)
        assert p.lag_learning > 1.0 and p.repeat_overreach > 0.0
        assert 0.06 <= p.settle_speed_mps <= 0.12
        # Predicting less than the robot's 2 s lag is what makes it overshoot without feedback.
        assert p.lag_prediction_s < 2.0
        assert p.satisfied_fraction < 1.0  # it aims inside the tolerance, never at its edge


def test_poses_go_through_submit_hand_pose_at_tracker_rate(robot: Any, layout: Any) -> None:
    config = SessionConfig(control_period_s=0.001)
    arm = SimulatedArm(robot, control_period_s=0.001)
    session = Session(robot, arm, layout, Protocol.for_participant(0), config)
    person = SimulatedParticipant(session, ParticipantParams.from_seed(0), 0)
    loop = ControlLoop(session, arm, 0.001)
    calls: list[float] = []  # the ticks at which a new pose arrived
    for _ in range(1000):
        before = session.hand_poses_received
        loop.step_n(1, person.on_tick)
        calls.extend([loop.t] * (session.hand_poses_received - before))
    assert 235 <= len(calls) <= 241  # 240 Hz, quantised to 1 ms ticks


def test_learns_across_the_trials_of_a_mode(robot: Any, layout: Any) -> None:
    """Trial 2 (told the targets repeat) over-reaches, trial 3 is careful again; the second
    trial without feedback predicts the robot's lag further ahead than the first."""
    n_targets = 2
    config = SessionConfig(control_period_s=DT, n_targets=n_targets, seed=1)
    q0 = solve_ik(robot, layout.T_base_effector_start, robot.q_home).q
    arm = SimulatedArm(robot, q0=q0, control_period_s=DT)
    session = Session(robot, arm, layout, Protocol.for_participant(0), config)
    params = ParticipantParams.from_seed(4)
    person = SimulatedParticipant(session, params, 4)
    loop = ControlLoop(session, arm, DT)
    plans = []
    for feedback in (True, True, True, False, True, False):
        session.start_trial(mode=Mode.DIRECT, feedback=feedback, practice=True)
        assert loop.run_until(
            lambda: session.state is SessionState.TRIAL_DONE,
            max_duration_s=60.0 * n_targets,
            on_tick=person.on_tick,
        )
        plans.append(person.plan)
    first, repeat, careful, no_fb_1, _, no_fb_2 = plans
    assert first.overreach == 0.0 and careful.overreach == 0.0
    assert repeat.overreach == params.repeat_overreach > 0.0
    assert repeat.noise > first.noise > careful.noise
    assert no_fb_1.noise > no_fb_2.noise > first.noise
    assert no_fb_1.lag_prediction_s == params.lag_prediction_s
    assert no_fb_2.lag_prediction_s == pytest.approx(params.lag_prediction_s * params.lag_learning)
    # The other mode starts from scratch: its own trial count.
    session.start_trial(mode=Mode.WAND, feedback=True, practice=True)
    loop.run_until(
        lambda: session.view().target_index is not None, max_duration_s=20.0, on_tick=person.on_tick
    )
    loop.step_n(20, person.on_tick)
    assert person.plan.overreach == 0.0 and person.plan.noise == 1.0


def _first(person: SimulatedParticipant, kind: str, target: int) -> Any:
    return next(m for m in person.movements if m.kind == kind and m.target == target)


def test_primary_movement_fills_about_half_of_a_targets_time(robot: Any, layout: Any) -> None:
    """Paced to the slow robot, the primary movement (with the feedback) ends near the middle of
    a target's time, where the paper's speed-sd curve ends the ballistic phase."""
    results, person = run_trial(robot, layout, Mode.DIRECT, True, 6, seed=2)
    shares = []
    for r in results:
        primary = _first(person, "primary", r.target_index)
        t_shown = r.t_reached - r.time_s
        assert t_shown < primary.t_start < primary.t_end < r.t_reached
        shares.append((primary.t_end - t_shown) / r.time_s)
    assert 0.4 <= statistics.median(shares) <= 0.65, shares
    assert [m.kind for m in person.movements].count("primary") >= len(results)
