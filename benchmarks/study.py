"""Speed of the headless study, and the 1 ms vs 4 ms control period check, in one run.

Table 1 (cost per control tick, microseconds; ratio against the baseline's median):

- baseline: the bare servo step of ``benchmarks/servo.py`` (Pinocchio forward kinematics,
  updateFramePlacement, log6, computeFrameJacobian LOCAL, 6x6 damped least squares through the
  same LAPACK routine), timed here, interleaved with the others;
- session tick: ``Session.tick`` in a running trial with a fresh hand pose each tick (mapping,
  base-frame conversion, ``ArmController.step``, target and dwell check, a 100 Hz sample to a
  real Recorder) + ``SimulatedArm.step``;
- simulated tick: the same plus the simulated participant (``on_tick``: looking at the
  snapshot at 30 Hz, moving the hand, submitting it at 240 Hz).

Table 2: one simulated participant's whole protocol (both modes, 14 trials of ``--targets``
targets) at the simulate default control period (4 ms), written to a temporary study
database: simulated seconds per wall second. Goal: >= 200x real time on one core.

Table 3: the same participant seed at 1 ms and at 4 ms (``--compare-trials`` trials per mode,
no database): median time per target per mode; goal: they differ by less than 2 %.

Run: ``.venv/bin/python benchmarks/study.py [--targets 30] [--ticks 5000] [--compare-trials 2]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from app.layout import default_layout
from app.loop import ControlLoop
from app.mapping import Mode
from app.participant import ParticipantParams, SimulatedParticipant
from app.protocol import Protocol
from app.session import Session, SessionConfig, SessionState, TargetResult
from app.simulate import StudyConfig, _start_configuration, participant_seed, simulate_participant
from app.storage import Recorder
from robot.model import load_robot
from robot.sim import SimulatedArm


def tick_costs(n: int) -> None:
    robot = load_robot("gen3")
    layout = default_layout("gen3")
    q0 = _start_configuration(robot, layout)
    dt = 0.004
    model, fid = robot.model, robot.ee_frame_id
    base_data = robot.new_data()
    lam2_eye = np.eye(6) * 0.02**2

    def baseline(q: np.ndarray, T_des: pin.SE3) -> np.ndarray:
        pin.forwardKinematics(model, base_data, q)
        T = pin.updateFramePlacement(model, base_data, fid)
        twist = 0.5 * pin.log6(T.actInv(T_des)).vector
        J = pin.computeFrameJacobian(model, base_data, q, fid, pin.LOCAL)
        _, y, _ = lapack.dposv(J.dot(J.T) + lam2_eye, twist)
        return J.T.dot(y)

    with tempfile.TemporaryDirectory() as tmp:
        recorder = Recorder(Path(tmp) / "bench.sqlite")
        pid = recorder.ensure_participant("B01", 0, simulated=True)
        sid = recorder.create_session(pid, "gen3", 0.45, dt, 100.0)
        config = SessionConfig(control_period_s=dt)
        # Two identical rigs: one driven by a scripted hand, one by the simulated participant.
        rigs = []
        for _ in range(2):
            arm = SimulatedArm(robot, q0=q0, control_period_s=dt)
            s = Session(robot, arm, layout, Protocol.for_participant(0), config, recorder, sid)
            s.submit_hand_pose(layout.T_world_hand_start, 0.0)
            s.start_trial(force=True)
            rigs.append((s, arm))
        (s1, arm1), (s2, arm2) = rigs
        person = SimulatedParticipant(s2, ParticipantParams.from_seed(1), 1)
        # A slow hand circle: a fresh pose every tick, the robot always moving.
        start = layout.T_world_hand_start
        hands = [
            start * pin.SE3(np.eye(3), 0.05 * np.array([np.cos(a), np.sin(a), 0.0]))
            for a in np.linspace(0, 2 * np.pi, 500)
        ]
        q_probe = np.array(q0)
        T_probe = layout.T_base_effector_start
        t_base, t_tick, t_sim = np.empty(n), np.empty(n), np.empty(n)
        clock = time.perf_counter_ns
        for i in range(n):
            t = i * dt
            a = clock()
            baseline(q_probe, T_probe)
            b = clock()
            s1.submit_hand_pose(hands[i % len(hands)], t)
            s1.tick(t)
            arm1.step(dt)
            c = clock()
            person.on_tick(t)
            s2.tick(t)
            arm2.step(dt)
            d = clock()
            t_base[i], t_tick[i], t_sim[i] = b - a, c - b, d - c
        recorder.close()
    ref = float(np.median(t_base)) / 1000.0

    def row(name: str, samples: np.ndarray) -> str:
        us = samples / 1000.0
        med, p99 = float(np.median(us)), float(np.percentile(us, 99))
        return f"| {name:<38} | {n:>7} | {med:>9.1f} | {p99:>9.1f} | {med / ref:>6.2f} |"

    print(f"Table 1: cost per control tick (Gen3, {dt * 1e3:.0f} ms ticks, running trial)")
    print("| tick                                   | samples | median us |    p99 us | x base |")
    print("|----------------------------------------|---------|-----------|-----------|--------|")
    print(row("baseline (bare servo step)", t_base))
    print(row("session tick + arm step", t_tick))
    print(row("simulated tick (+ participant)", t_sim))
    budget = 1e6 / 200.0 * dt  # us of wall time per tick for 200x real time
    print(f"200x real time at {dt * 1e3:.0f} ms ticks allows {budget:.1f} us per tick")
    print()


def whole_protocol(n_targets: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        config = StudyConfig(
            participants=1,
            seed=1,
            db=Path(tmp) / "study.sqlite",
            robot="gen3",
            control_period_s=0.004,
            sample_rate_hz=100.0,
            n_targets=n_targets,
            jobs=1,
            progress=False,
        )
        run = simulate_participant(config, 0, config.db)
    speed = run.simulated_s / run.wall_s
    print(f"Table 2: one participant's whole protocol ({n_targets} targets x 14 trials, 4 ms)")
    print("| targets reached | simulated s | wall s | simulated s per wall s | goal  |")
    print("|-----------------|-------------|--------|------------------------|-------|")
    verdict = "met" if speed >= 200 else "NOT met"
    print(
        f"| {run.targets_reached:>7}/{run.targets_total:<7} | {run.simulated_s:>11.0f} | "
        f"{run.wall_s:>6.1f} | {speed:>22.1f} | 200x {verdict} |"
    )
    print()


def trials_at(period: float, n_trials_per_mode: int, n_targets: int) -> list[TargetResult]:
    """The first ``n`` protocol trials of each mode for participant 0 at ``period``; trial 4
    (no feedback) is included when n >= 2 so both conditions are compared."""
    robot = load_robot("gen3")
    layout = default_layout("gen3")
    seed = participant_seed(1, 0)
    arm = SimulatedArm(robot, q0=_start_configuration(robot, layout), control_period_s=period)
    config = SessionConfig(control_period_s=period, n_targets=n_targets, seed=1)
    session = Session(robot, arm, layout, Protocol.for_participant(0), config)
    person = SimulatedParticipant(session, ParticipantParams.from_seed(seed), seed)
    loop = ControlLoop(session, arm, period)
    numbers = [1, 4, 2, 3, 5, 6, 7][:n_trials_per_mode]
    for mode in (Mode.DIRECT, Mode.WAND):
        for number in numbers:
            session.start_trial(mode=mode, feedback=number not in (4, 6))
            done = loop.run_until(
                lambda: session.state is SessionState.TRIAL_DONE,
                120.0 * n_targets,
                person.on_tick,
            )
            if not done:
                raise RuntimeError(f"{mode.value} trial {number} did not finish at {period} s")
    return session.target_results()


def compare_periods(n_trials_per_mode: int, n_targets: int) -> None:
    fine = trials_at(0.001, n_trials_per_mode, n_targets)
    coarse = trials_at(0.004, n_trials_per_mode, n_targets)
    print(
        f"Table 3: 1 ms vs 4 ms control period, participant 0 (seed 1), {n_trials_per_mode} "
        f"trials per mode x {n_targets} targets"
    )
    print("| mode   | feedback | targets | median 1 ms (s) | median 4 ms (s) | difference |")
    print("|--------|----------|---------|-----------------|-----------------|------------|")
    worst = 0.0
    groups = [(m, fb) for m in (Mode.DIRECT, Mode.WAND) for fb in (True, False)] + [
        (m, None) for m in (Mode.DIRECT, Mode.WAND)
    ]
    for mode, fb in groups:
        a = [r.time_s for r in fine if r.mode is mode and (fb is None or r.feedback == fb)]
        b = [r.time_s for r in coarse if r.mode is mode and (fb is None or r.feedback == fb)]
        if not a or not b:
            continue
        ma, mb = statistics.median(a), statistics.median(b)
        diff = (mb - ma) / ma
        if fb is None:
            worst = max(worst, abs(diff))
        label = "all" if fb is None else ("yes" if fb else "no")
        print(
            f"| {mode.value:<6} | {label:<8} | {len(a):>7} | {ma:>15.3f} | {mb:>15.3f} | "
            f"{diff * 100:>+9.2f}% |"
        )
    verdict = "met" if worst < 0.02 else "NOT met"
    print(f"largest per-mode difference {worst * 100:.2f}%; goal < 2 %: {verdict}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000, help="ticks timed in table 1")
    parser.add_argument("--targets", type=int, default=30, help="targets per trial, table 2")
    parser.add_argument("--compare-trials", type=int, default=2, help="trials per mode, table 3")
    parser.add_argument("--compare-targets", type=int, default=30, help="targets, table 3")
    args = parser.parse_args()
    tick_costs(args.ticks)
    whole_protocol(args.targets)
    compare_periods(args.compare_trials, args.compare_targets)


if __name__ == "__main__":
    main()
