"""Speed of the headless study, and the 1 ms vs default control period check, in one run.

Table 1 (cost per control tick at simulate's default period, microseconds; ratio against the
baseline's median, all interleaved tick by tick so machine load affects them alike):

- baseline: the bare resolved-rate step (``baseline.make_bare_step``: forward kinematics,
  updateFramePlacement, log6, LOCAL Jacobian, 6x6 damped least squares), nothing else;
- session tick + arm step: ``Session.tick`` in a running trial with a fresh hand pose each tick
  (mapping, base-frame conversion, ``ArmController.step``, target and dwell check, a 100 Hz
  sample held for a real Recorder, as under ``simulate``) + ``SimulatedArm.step``;
- simulated tick: the same plus the simulated participant (``on_tick``: looking at the
  snapshot at 30 Hz, moving the hand, submitting it at 240 Hz);
- simulated tick, no recorder: the same without a database (what building the rows costs);
- the held rows' insert into the database after the timed ticks, per tick.

Table 2: one simulated participant's whole protocol (both modes, 14 trials of ``--targets``
targets) at the default control period, written to a temporary study database: simulated
seconds per wall second. Goal: >= 200x real time on one core (the ~45 simulated minutes in
under 15 s), ``--repeats`` times, each in a fresh child process (so no run inherits another's
caches or heap), with their median.

Table 3: the same participant seed at 1 ms (serve's period) and at the default, trials 1 (with
feedback) and 4 (without) of each mode, all targets, compared target by target (the same targets
in the same order at both periods): the mean time per target and the median of the per-target
differences; goal: both under 2 % in every condition. The medians of the two periods are printed
too, but not judged: a target's time is bimodal (one corrective sub-movement or two, about 6.5
or 10.5 s without feedback), so a median over 30 targets jumps by seconds when one target near
the middle takes the other branch (two of 30 did in a run of 2026-12-21: medians 10.14 against
8.75 s, means 8.92 against 8.90 s). The last column counts the targets more than 10 % apart.

Table 4: ``run_study`` (what ``wand-teleop simulate`` runs) with ``--jobs-participants``
participants, ``--jobs 1`` and ``--jobs 2``: simulated seconds per wall second overall.

Run: ``.venv/bin/python benchmarks/study.py [--targets 30] [--ticks 5000] [--compare-trials 2]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
from baseline import make_bare_step

from app.data.recording import TrialDeferredRecorder
from app.data.storage import Recorder
from app.errors import WandError
from app.experiment.layout import default_layout
from app.experiment.mapping import Mode
from app.experiment.participant import ParticipantParams, SimulatedParticipant
from app.experiment.protocol import Protocol
from app.experiment.session import Session, SessionConfig, TargetResult
from app.pilot.simulate import (
    DEFAULT_CONTROL_PERIOD_S,
    StudyConfig,
    _start_configuration,
    protocol_trials,
    run_study,
    simulate_participant,
)
from robot.backends.sim import SimulatedArm
from robot.model import load_robot
from robot.servo import ServoConfig

DT = DEFAULT_CONTROL_PERIOD_S


def tick_costs(n: int) -> None:
    robot = load_robot("gen3")
    layout = default_layout("gen3")
    q0 = _start_configuration(robot, layout)
    baseline = make_bare_step(robot, ServoConfig().damping, ServoConfig().gain)

    with tempfile.TemporaryDirectory() as tmp:
        recorder = Recorder(Path(tmp) / "bench.sqlite")
        pid = recorder.ensure_participant("B01", 0, simulated=True)
        sid = recorder.create_session(pid, "gen3", 0.45, DT, 100.0)
        # As under simulate: the rows are held and written after the timed ticks (a writer
        # thread inserting meanwhile would take the GIL from whatever tick runs at that moment).
        deferred = TrialDeferredRecorder(recorder)
        config = SessionConfig(control_period_s=DT)
        # Three identical rigs: a scripted hand, the participant, the participant without a
        # database.
        rigs = []
        for rec in (deferred, deferred, None):
            arm = SimulatedArm(robot, q0=q0, control_period_s=DT)
            s = Session(
                robot,
                arm,
                layout,
                Protocol.for_participant(0),
                config,
                rec,
                sid if rec is not None else None,
            )
            s.submit_hand_pose(layout.T_world_hand_start, 0.0)
            s.start_trial(force=True)
            rigs.append((s, arm))
        (s1, arm1), (s2, arm2), (s3, arm3) = rigs
        person = SimulatedParticipant(s2, ParticipantParams.from_seed(1), 1)
        person3 = SimulatedParticipant(s3, ParticipantParams.from_seed(1), 1)
        # A slow hand circle: a fresh pose every tick, the robot always moving.
        start = layout.T_world_hand_start
        hands = [
            start * pin.SE3(np.eye(3), 0.05 * np.array([np.cos(a), np.sin(a), 0.0]))
            for a in np.linspace(0, 2 * np.pi, 500)
        ]
        q_probe = np.array(q0)
        T_probe = layout.T_base_effector_start
        samples = np.empty((4, n))
        clock = time.perf_counter_ns
        for i in range(n):
            t = i * DT
            a = clock()
            baseline(q_probe, T_probe)
            b = clock()
            s1.submit_hand_pose(hands[i % len(hands)], t)
            s1.tick(t)
            arm1.step(DT)
            c = clock()
            person.on_tick(t)
            s2.tick(t)
            arm2.step(DT)
            d = clock()
            person3.on_tick(t)
            s3.tick(t)
            arm3.step(DT)
            e = clock()
            samples[:, i] = (b - a, c - b, d - c, e - d)
        w0 = clock()
        deferred.write()
        write_ns = (clock() - w0) / (2 * n)  # two rigs recorded: per tick of one
        recorder.close()
    ref = float(np.median(samples[0])) / 1000.0

    def row(name: str, ns: np.ndarray) -> str:
        us = ns / 1000.0
        med, p99 = float(np.median(us)), float(np.percentile(us, 99))
        return f"| {name:<38} | {n:>7} | {med:>9.1f} | {p99:>9.1f} | {med / ref:>6.2f} |"

    print(f"Table 1: cost per control tick (Gen3, {DT * 1e3:.0f} ms ticks, running trial)")
    print("| tick                                   | samples | median us |    p99 us | x base |")
    print("|----------------------------------------|---------|-----------|-----------|--------|")
    print(row("baseline (bare servo step)", samples[0]))
    print(row("session tick + arm step", samples[1]))
    print(row("simulated tick (+ participant)", samples[2]))
    print(row("simulated tick, no recorder", samples[3]))
    print(
        f"the held rows written after the ticks: {write_ns / 1000.0:.1f} us per tick of one rig "
        f"({write_ns / 1000.0 / ref:.2f} x base)"
    )
    budget = 1e6 / 200.0 * DT  # us of wall time per tick for 200x real time
    print(f"200x real time at {DT * 1e3:.0f} ms ticks allows {budget:.1f} us per tick")
    print()


def _study_config(tmp: Path, participants: int, n_targets: int, jobs: int) -> StudyConfig:
    """The benchmark's study: seed 1, Gen3, the default period, 100 Hz samples, no progress bar."""
    return StudyConfig(
        participants=participants,
        seed=1,
        db=tmp / "study.sqlite",
        robot="gen3",
        control_period_s=DT,
        sample_rate_hz=100.0,
        n_targets=n_targets,
        jobs=jobs,
        progress=False,
    )


def _one_protocol(n_targets: int) -> dict[str, float]:
    """One participant's whole protocol into a temporary database: the figures of table 2."""
    with tempfile.TemporaryDirectory() as tmp:
        config = _study_config(Path(tmp), 1, n_targets, jobs=1)
        cpu0 = time.process_time()  # this process: the loop, and the Recorder's thread
        run = simulate_participant(config, 0, config.db)
        cpu = time.process_time() - cpu0
    return {
        "reached": run.targets_reached,
        "total": run.targets_total,
        "simulated_s": run.simulated_s,
        "wall_s": run.wall_s,
        "cpu_s": cpu,
    }


def whole_protocol(n_targets: int, repeats: int) -> None:
    rows = []
    for _ in range(repeats):
        # Each run in a child process of its own: the same start for every repeat.
        out = subprocess.run(
            [sys.executable, __file__, "--protocol-json", str(n_targets)],
            capture_output=True,
            text=True,
            check=True,
        )
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(
        f"Table 2: one participant's whole protocol ({n_targets} targets x 14 trials, "
        f"{DT * 1e3:.0f} ms, with its database); CPU s: that process's"
    )
    print(
        "| run    | targets reached | simulated s | wall s | CPU s | simulated s per wall s | "
        "per CPU s | goal         |"
    )
    print(
        "|--------|-----------------|-------------|--------|-------|------------------------|"
        "-----------|--------------|"
    )
    for i, r in enumerate(rows, 1):
        speed = r["simulated_s"] / r["wall_s"]
        verdict = "met" if speed >= 200 else "NOT met"
        print(
            f"| {i:<6} | {r['reached']:>7.0f}/{r['total']:<7.0f} | {r['simulated_s']:>11.0f} | "
            f"{r['wall_s']:>6.1f} | {r['cpu_s']:>5.1f} | {speed:>22.1f} | "
            f"{r['simulated_s'] / r['cpu_s']:>9.1f} | 200x {verdict:<7} |"
        )
    if rows:
        median = statistics.median(r["simulated_s"] / r["wall_s"] for r in rows)
        print(f"median: {median:.1f}x real time ({'met' if median >= 200 else 'NOT met'})")
    print()


def _check_paired(a: list[TargetResult], b: list[TargetResult]) -> None:
    """Both periods' results name the same targets in the same order (the pairing)."""
    keys_a = [(r.mode, r.trial_number, r.feedback, r.target_index) for r in a]
    keys_b = [(r.mode, r.trial_number, r.feedback, r.target_index) for r in b]
    if keys_a != keys_b:
        raise SystemExit("table 3: the two periods' runs did not reach the same targets in order")


def compare_periods(
    n_trials_per_mode: int, n_targets: int, extra_periods: tuple[float, ...] = ()
) -> None:
    # Trial 1 has the feedback, trial 4 does not: both conditions with 2 trials per mode.
    numbers = [1, 4, 2, 3, 5, 6, 7][:n_trials_per_mode]
    if not numbers:
        print("Table 3: skipped (--compare-trials 0)\n")
        return
    fine = protocol_trials(0.001, numbers, n_targets)
    coarse = protocol_trials(DT, numbers, n_targets)
    _check_paired(fine, coarse)
    ms = f"{DT * 1e3:.0f} ms"
    print(
        f"Table 3: 1 ms vs {ms} control period, participant 0 (seed 1), trials {numbers} per "
        f"mode x {n_targets} targets"
    )
    print(
        f"| mode   | feedback | targets | median 1 ms / {ms} (s) | mean 1 ms (s) | "
        f"mean {ms} (s) | mean diff | median paired diff | > 10 % apart |"
    )
    print(
        "|--------|----------|---------|-------------------------|---------------|"
        "----------------|-----------|--------------------|--------------|"
    )
    worst = 0.0
    groups = [(m, fb) for m in (Mode.DIRECT, Mode.WAND) for fb in (True, False)] + [
        (m, None) for m in (Mode.DIRECT, Mode.WAND)
    ]
    for mode, fb in groups:
        pairs = [
            (r.time_s, s.time_s)
            for r, s in zip(fine, coarse, strict=True)
            if r.mode is mode and (fb is None or r.feedback == fb)
        ]
        if not pairs:
            continue
        a = [x for x, _ in pairs]
        b = [y for _, y in pairs]
        mean_a, mean_b = statistics.fmean(a), statistics.fmean(b)
        mean_diff = (mean_b - mean_a) / mean_a
        paired = statistics.median((y - x) / x for x, y in pairs)
        # Targets that took the other branch (one more or one fewer correction) at one period.
        apart = sum(1 for x, y in pairs if abs(y - x) > 0.1 * x)
        worst = max(worst, abs(mean_diff), abs(paired))
        label = "all" if fb is None else ("yes" if fb else "no")
        medians = f"{statistics.median(a):.3f} / {statistics.median(b):.3f}"
        print(
            f"| {mode.value:<6} | {label:<8} | {len(pairs):>7} | {medians:>23} | "
            f"{mean_a:>13.3f} | {mean_b:>14.3f} | {mean_diff * 100:>+8.2f}% | "
            f"{paired * 100:>+17.2f}% | {apart:>12} |"
        )
    verdict = "met" if worst < 0.02 else "NOT met"
    print(f"largest mean or paired difference {worst * 100:.2f}%; goal < 2 %: {verdict}")
    for period in extra_periods:
        try:
            other = protocol_trials(period, numbers, n_targets)
        except WandError as exc:
            print(f"at {period * 1e3:.0f} ms: {exc}")
            continue
        _check_paired(fine, other)
        diffs = []
        for mode in (Mode.DIRECT, Mode.WAND):
            m_fine = statistics.fmean(r.time_s for r in fine if r.mode is mode)
            m_other = statistics.fmean(r.time_s for r in other if r.mode is mode)
            diffs.append(f"{mode.value} {(m_other - m_fine) / m_fine * 100:+.2f}%")
        print(
            f"at {period * 1e3:.0f} ms: every target reached; mean time per target vs 1 ms: "
            f"{', '.join(diffs)}"
        )
    print()


def parallel_jobs(participants: int, n_targets: int) -> None:
    print(
        f"Table 4: run_study, {participants} participants x 14 trials x {n_targets} targets, "
        f"{DT * 1e3:.0f} ms (the machine's other load shares its cores)"
    )
    print("| jobs | targets reached | simulated s | wall s | simulated s per wall s |")
    print("|------|-----------------|-------------|--------|------------------------|")
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            config = _study_config(Path(tmp), participants, n_targets, jobs)
            wall0 = time.perf_counter()
            runs = run_study(config)
            wall = time.perf_counter() - wall0
        sim = sum(r.simulated_s for r in runs)
        reached = sum(r.targets_reached for r in runs)
        total = sum(r.targets_total for r in runs)
        print(
            f"| {jobs:>4} | {reached:>7}/{total:<7} | {sim:>11.0f} | {wall:>6.1f} | "
            f"{sim / wall:>22.1f} |"
        )
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000, help="ticks timed in table 1")
    parser.add_argument("--targets", type=int, default=30, help="targets per trial, table 2")
    parser.add_argument("--repeats", type=int, default=1, help="runs of table 2")
    parser.add_argument("--compare-trials", type=int, default=2, help="trials per mode, table 3")
    parser.add_argument("--compare-targets", type=int, default=30, help="targets, table 3")
    parser.add_argument(
        "--extra-period",
        type=float,
        action="append",
        default=[],
        help="also run table 3's trials at this period (s; repeatable), e.g. 0.01",
    )
    parser.add_argument(
        "--jobs-participants", type=int, default=2, help="participants in table 4 (0: skip)"
    )
    parser.add_argument("--protocol-json", type=int, help=argparse.SUPPRESS)  # the child run
    args = parser.parse_args()
    if args.protocol_json is not None:
        print(json.dumps(_one_protocol(args.protocol_json)))
        return
    tick_costs(args.ticks)
    if args.repeats > 0:
        whole_protocol(args.targets, args.repeats)
    compare_periods(args.compare_trials, args.compare_targets, tuple(args.extra_period))
    if args.jobs_participants > 0:
        parallel_jobs(args.jobs_participants, args.targets)


if __name__ == "__main__":
    main()
