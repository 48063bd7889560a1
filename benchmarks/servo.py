"""Cost of one control step of the Gen3 servo, against a bare baseline measured in the same run.

Rows (times per step, microseconds; ratios against the baseline's median):

- baseline: the bare resolved-rate step, ``baseline.make_bare_step``: Pinocchio forward
  kinematics, updateFramePlacement, log6 of the pose error, computeFrameJacobian (LOCAL) and a
  6x6 damped least-squares solve (the same LAPACK routine the servo uses), nothing else;
- full step: ArmController.step (backend read, servo with every limit and the workspace box the
  session gives it, the default layout's; watchdog bookkeeping, command) + SimulatedArm.step
  (1 ms);
- servo only: ResolvedRateServo.compute at the same configurations, with the same box;
- full with envelope: the full step with the collision envelope (robot/collision.py: the
  Gen3's self and table distances, the table 30 cm below the base) and the reduced speed on,
  on an arm of its own driven to the same targets. The envelope computes a pair's distance only
  when a bound on how far it can have closed since it was last computed reaches the margin it
  had (robot/collision.py); "envelope check (forced)" is every pair's distance (and the
  correction) every step, at the same configurations: more than a step near an obstacle adds;
  "full with envelope, on the table" is the full step with the envelope of an arm held at the
  stop distance above the table by a target below it (its pairs near the table computed, and
  the motion corrected, every step);
- set_desired: ArmController.set_desired (validation and copy of the pose), which the session
  calls once per tick too;
- pink: pink.solve_ik with one FrameTask (Configuration.update + set_target + solve_ik) on the
  same configurations and targets, with the first installed QP solver.

The first table's rows are interleaved sample by sample, so machine load affects them alike;
the envelope's rows are a second pass, interleaved with the baseline again.
Goals: the full step within 2x the baseline; the full step with the envelope within 3x.

With ``--parts``, a second table (a second run of the same steps, so the first table's numbers
are not disturbed) says where the full step's time goes: the baseline and each part of the full
step timed alone at the same configuration, interleaved sample by sample: the backend's read,
the servo as the controller calls it (with the backend's pose) and its pieces (the Jacobian, the
pose error, the 6x6 algebra and its condition number, the joint limits), the command and the
simulated arm's step. "controller's own" is the full step minus its four top-level parts (the
watchdog and e-stop bookkeeping, the lock, the records).

Run: ``.venv/bin/python benchmarks/servo.py [--steps N] [--parts]`` from the repository root; in
a git worktree put the worktree first on the path (``PYTHONPATH=.``) if the venv's editable
install points at another checkout.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import pinocchio as pin
from baseline import make_bare_step

from app.experiment.layout import default_layout
from app.experiment.session import with_workspace
from robot import (
    ArmController,
    ResolvedRateServo,
    RobotModel,
    ServoConfig,
    SimulatedArm,
    load_robot,
)
from robot.collision import CollisionEnvelope, EnvelopeConfig


def make_targets(n: int, seed: int) -> list[pin.SE3]:
    """Reachable targets: the effector at random configurations near home."""
    robot = load_robot("gen3")
    rng = np.random.default_rng(seed)
    return [robot.forward(robot.q_home + rng.uniform(-0.4, 0.4, robot.nq)) for _ in range(n)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="control steps to time")
    parser.add_argument("--pink-every", type=int, default=10, help="time pink every N steps")
    parser.add_argument("--parts", action="store_true", help="also time the full step's parts")
    args = parser.parse_args()

    robot = load_robot("gen3")
    sim = SimulatedArm(robot)
    # The servo as the session configures it: with its layout's workspace box.
    session_servo = with_workspace(None, default_layout())
    controller = ArmController(robot, sim, session_servo)
    servo = ResolvedRateServo(robot, session_servo)
    sim_env = SimulatedArm(robot)
    enveloped = ArmController(
        robot,
        sim_env,
        ServoConfig(
            envelope=EnvelopeConfig.with_table(pin.SE3.Identity(), -0.30), reduced_speed_mps=0.25
        ),
    )
    targets = make_targets(20, seed=0)
    dt = 0.001
    # An arm pushed onto the table: brought into the envelope's band before timing starts.
    sim_low = SimulatedArm(robot)
    pressed = ArmController(robot, sim_low, enveloped.servo.config)
    T_below = robot.forward(robot.q_home)
    T_below.translation = np.array([0.5, 0.0, -0.4])
    for k in range(4000):
        pressed.set_desired(T_below, k * dt)
        pressed.step(k * dt)
        sim_low.step(dt)

    model = robot.model
    baseline = make_bare_step(robot, servo.config.damping, servo.config.gain)

    pink_step: Callable[[np.ndarray, pin.SE3], np.ndarray] | None = None
    pink_note = ""
    try:
        import pink
        import qpsolvers

        solvers = list(qpsolvers.available_solvers)
        if solvers:
            qp = "daqp" if "daqp" in solvers else solvers[0]
            configuration = pink.Configuration(model, robot.new_data(), robot.q_home.copy())
            # pink's task gain is per step (J v = -gain e / dt): gain k dt is our servo's k.
            task = pink.tasks.FrameTask(
                robot.ee_frame,
                position_cost=1.0,
                orientation_cost=1.0,
                gain=servo.config.gain * dt,
            )

            def pink_step(q: np.ndarray, T_des: pin.SE3) -> np.ndarray:
                configuration.update(q)
                task.set_target(T_des)
                return pink.solve_ik(configuration, [task], dt, solver=qp)

            pink_note = f"pink {pink.__version__}, QP solver {qp}"
        else:
            pink_note = "pink: no QP solver installed (qpsolvers.available_solvers is empty)"
    except ImportError:
        pink_note = "pink not installed (pip install pin-pink)"

    n = args.steps
    t_full = np.empty(n)
    t_base = np.empty(n)
    t_servo = np.empty(n)
    t_set = np.empty(n)
    t_env = np.empty(n)
    t_check = np.empty(n)
    t_low = np.empty(n)
    assert enveloped.servo.envelope is not None
    probe = CollisionEnvelope(robot, enveloped.servo.envelope.config)  # its own bookkeeping
    t_pink: list[float] = []
    clock = time.perf_counter_ns
    t = 0.0
    retarget = 2000  # a new target every 2 s of simulated time
    for i in range(n):
        T_des = targets[(i // retarget) % len(targets)]
        z = clock()
        controller.set_desired(T_des, t)
        t_set[i] = clock() - z
        q = sim.read_state().q
        a = clock()
        baseline(q, T_des)
        b = clock()
        servo.compute(q, T_des)
        c = clock()
        controller.step(t)
        sim.step(dt)
        d = clock()
        t_base[i], t_servo[i], t_full[i] = b - a, c - b, d - c
        if pink_step is not None and i % args.pink_every == 0:
            e = clock()
            pink_step(q, T_des)
            t_pink.append(clock() - e)
        t += dt
    # The envelope's rows in a second pass of their own, interleaved with the baseline again:
    # three more arms stepped in the first pass would evict the caches the first table's
    # steps run in, and slow its baseline more than its full step (the first table's ratio
    # would then flatter the full step).
    t_base2 = np.empty(n)
    t = 0.0
    for i in range(n):
        T_des = targets[(i // retarget) % len(targets)]
        q_env = sim_env.read_state().q
        a = clock()
        baseline(q_env, T_des)
        t_base2[i] = clock() - a
        enveloped.set_desired(T_des, t)
        e = clock()
        enveloped.step(t)
        sim_env.step(dt)
        t_env[i] = clock() - e
        q_env = sim_env.read_state().q
        f = clock()
        probe._check(q_env, q_env, every=True)
        t_check[i] = clock() - f
        pressed.set_desired(T_below, 4.0 + t)
        g = clock()
        pressed.step(4.0 + t)
        sim_low.step(dt)
        t_low[i] = clock() - g
        t += dt

    def row(name: str, samples: np.ndarray, ref: float) -> str:
        us = samples / 1000.0
        med, p99 = float(np.median(us)), float(np.percentile(us, 99))
        return f"| {name:<36} | {len(us):>7} | {med:>9.1f} | {p99:>9.1f} | {med / ref:>6.2f} |"

    ref = float(np.median(t_base)) / 1000.0
    print(f"Gen3 control step, {n} steps at 1 ms, targets changed every 2 s. {pink_note}")
    print("| step                                 | samples | median us |    p99 us | x base |")
    print("|--------------------------------------|---------|-----------|-----------|--------|")
    print(row("baseline (FK+frame+log6+J+DLS)", t_base, ref))
    print(row("full (ArmController + SimulatedArm)", t_full, ref))
    print(row("servo only (compute)", t_servo, ref))
    print(row("set_desired", t_set, ref))
    if t_pink:
        print(row("pink solve_ik (update+target+solve)", np.asarray(t_pink), ref))
    ratio = float(np.median(t_full)) / float(np.median(t_base))
    verdict = "met" if ratio <= 2.0 else "NOT met"
    print(f"full / baseline (median) = {ratio:.2f}; goal <= 2.0: {verdict}")
    print()
    ref2 = float(np.median(t_base2)) / 1000.0
    print("The collision envelope (second pass, interleaved with the baseline again):")
    print("| step                                 | samples | median us |    p99 us | x base |")
    print("|--------------------------------------|---------|-----------|-----------|--------|")
    print(row("baseline (FK+frame+log6+J+DLS)", t_base2, ref2))
    print(row("full with envelope + reduced speed", t_env, ref2))
    print(row("full with envelope, on the table", t_low, ref2))
    print(row("envelope check (forced)", t_check, ref2))
    ratio_env = float(np.median(t_env)) / float(np.median(t_base2))
    verdict = "met" if ratio_env <= 3.0 else "NOT met"
    checks = enveloped.servo.envelope.checks
    print(
        f"full with envelope / baseline (median) = {ratio_env:.2f}; goal <= 3.0: {verdict} "
        f"({checks} steps of {n} computed distances)"
    )
    if args.parts:
        print()
        print_parts(robot, targets, n, baseline, row, session_servo)


def print_parts(
    robot: RobotModel,
    targets: list[pin.SE3],
    n: int,
    baseline: Callable[[np.ndarray, pin.SE3], np.ndarray],
    row: Callable[[str, np.ndarray, float], str],
    config: ServoConfig,
) -> None:
    """Where the full step's time goes: each part timed alone, interleaved with the baseline."""
    sim = SimulatedArm(robot)
    controller = ArmController(robot, sim, config)
    # A second arm given the same commands follows the same trajectory: the backend's parts
    # are timed on it, at the configuration the controller's step started from.
    other = SimulatedArm(robot)
    servo = controller.servo
    model, data, fid = robot.model, robot.new_data(), robot.ee_frame_id
    dt = 0.001
    names = [
        "baseline (FK+frame+log6+J+DLS)",
        "full (ArmController + SimulatedArm)",
        "sim.read_state",
        "servo.compute(q, T, state.T_base_ee)",
        "  computeFrameJacobian (LOCAL)",
        "  pose error (actInv + log6)",
        "  _damped_least_squares",
        "    _condition_number (dsyev)",
        "    _sigma_bounds (dtrtri)",
        "  _joint_limits (refresh + exact pass)",
        "  _box_step (workspace box)",
        "sim.command_joint_velocities",
        "sim.step",
    ]
    samples = {name: np.empty(n) for name in names}
    clock = time.perf_counter_ns
    t = 0.0
    for i in range(n):
        T_des = targets[(i // 2000) % len(targets)]
        controller.set_desired(T_des, t)
        state = sim.read_state()
        q, T_ee = state.q, state.T_base_ee
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        err = pin.log6(T_ee.actInv(T_des)).vector.copy()  # the 6x6 solve overwrites it
        JJt = J.dot(J.T)
        U = np.asfortranarray(np.triu(np.linalg.cholesky(JJt).T))
        ticks = [clock()]
        baseline(q, T_des)
        ticks.append(clock())
        controller.step(t)
        sim.step(dt)
        ticks.append(clock())
        other.read_state()
        ticks.append(clock())
        command = servo.compute(q, T_des, T_ee)
        ticks.append(clock())
        pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        ticks.append(clock())
        pin.log6(T_ee.actInv(T_des))
        ticks.append(clock())
        servo._damped_least_squares(J, err)
        ticks.append(clock())
        servo._condition_number(JJt, 0.0)
        ticks.append(clock())
        servo._sigma_bounds(U, 0.0)
        ticks.append(clock())
        d = command.dq.tolist()
        servo._joint_limits(q.tolist(), command.dq, d, max(map(abs, d)))
        ticks.append(clock())
        servo._box_step(q, J, T_ee, command.dq, command.twist, command.scale)
        ticks.append(clock())
        other.command_joint_velocities(command.dq)
        ticks.append(clock())
        other.step(dt)
        ticks.append(clock())
        for name, a, b in zip(names, ticks[:-1], ticks[1:], strict=True):
            samples[name][i] = b - a
        t += dt
    ref = float(np.median(samples[names[0]])) / 1000.0
    print("Where the full step's time goes (each part timed alone, interleaved):")
    print("| part                                 | samples | median us |    p99 us | x base |")
    print("|--------------------------------------|---------|-----------|-----------|--------|")
    for name in names:
        print(row(name, samples[name], ref))
    top = ["sim.read_state", names[3], "sim.command_joint_velocities", "sim.step"]
    own = float(np.median(samples[names[1]])) - sum(float(np.median(samples[k])) for k in top)
    label = "controller's own (full - 4 parts)"
    print(f"| {label:<36} |         | {own / 1000:>9.1f} |           | {own / 1000 / ref:>6.2f} |")


if __name__ == "__main__":
    main()
