"""``wand-teleop sweep`` on one Dask worker against two, in the same run.

A 2 x 5 sweep of the paper's design (``targets=paper,translation`` x ``wand_length=0.3:0.5:5``),
``--participants`` simulated participants per combination with ``--targets`` targets a trial,
each on a ``distributed.LocalCluster`` of 1 and of 2 worker processes (127.0.0.1, no
dashboard), ``--repeats`` times, alternating which goes first. "Tasks running at once" (the
tasks' own wall times summed over the sweep's wall time) tells the scheduling apart from the
machine: near 2 with two workers, a speed-up below it means each task ran slower (other
processes took the CPUs), not that the workers waited. Each cluster is started and
warmed up (every worker imports the simulator and loads the robot model) before the clock
starts, so the time is the sweep's: tasks, image transfer, and the driver merging every image
into a new database. The start-up is shown apart. Goal: two workers at least 1.7x faster (the
ideal is 2x on two cores). Other processes on the machine slow both sides; ``uptime``'s load
average is printed before and after: above ~1 on this 2-CPU machine the figure is not a quiet
measurement.

Run: ``.venv/bin/python benchmarks/sweep.py [--participants 1] [--targets 6] [--repeats 2]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from app.experiment.design import load_design
from app.sweep.cluster import local_cluster
from app.sweep.run import SweepConfig, parse_vary, run_sweep


def _warm() -> int:
    """Run on every worker before the clock starts: the imports and the model a task needs."""
    import app.pilot.simulate  # noqa: F401
    from robot.model import load_robot

    load_robot("gen3")
    return os.getpid()


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()


def timed(
    config: SweepConfig, workers: int, folder: Path, label: str
) -> tuple[float, float, float]:
    """(start-up s, sweep s, the tasks' own wall s summed) on a fresh LocalCluster."""
    from distributed import Client

    started = time.perf_counter()
    cluster = local_cluster(workers)
    try:
        with Client(cluster) as client:
            client.run(_warm)
            startup = time.perf_counter() - started
            db = folder / f"{label}.sqlite"
            t0 = time.perf_counter()
            runs = run_sweep(replace(config, db=db, workers=workers), client=client)
            elapsed = time.perf_counter() - t0
    finally:
        cluster.close()
    reached = sum(r.targets_reached for r in runs)
    total = sum(r.targets_total for r in runs)
    if reached != total:
        raise SystemExit(f"{label}: {reached}/{total} targets reached")
    return startup, elapsed, sum(r.wall_s for r in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=1)
    parser.add_argument("--targets", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    design = load_design()
    config = SweepConfig(
        design=design,
        varies=(
            parse_vary("targets=paper,translation", design),
            parse_vary("wand_length=0.3:0.5:5", design),
        ),
        participants=args.participants,
        seed=1,
        db=Path("unused.sqlite"),
        n_targets=args.targets,
        progress=False,
    )
    n_tasks = len(config.tasks())
    print(f"load before: {_uptime()}", flush=True)
    print(
        f"sweep: 2 x 5 combinations x {args.participants} participant(s) = {n_tasks} tasks, "
        f"{args.targets} targets a trial, 14 trials each",
        flush=True,
    )
    times: dict[int, list[float]] = {1: [], 2: []}
    startups: dict[int, list[float]] = {1: [], 2: []}
    busy: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory(prefix="wand-bench-sweep-") as tmp:
        for repeat in range(args.repeats):
            order = (1, 2) if repeat % 2 == 0 else (2, 1)
            for workers in order:
                startup, elapsed, tasks_s = timed(
                    config, workers, Path(tmp), f"r{repeat}-w{workers}"
                )
                startups[workers].append(startup)
                times[workers].append(elapsed)
                busy[workers].append(tasks_s / elapsed)
                print(
                    f"  repeat {repeat + 1}, {workers} worker(s): {elapsed:.1f} s, tasks "
                    f"{tasks_s:.1f} s summed (cluster start-up and warm-up {startup:.1f} s); "
                    f"{_uptime()}",
                    flush=True,
                )
    one, two = statistics.median(times[1]), statistics.median(times[2])
    print()
    print(
        f"| workers | sweep wall s (median of {args.repeats}) | tasks/min | "
        "tasks running at once (summed task s / wall s) | speed-up |"
    )
    print("|---|---|---|---|---|")
    b1, b2 = statistics.median(busy[1]), statistics.median(busy[2])
    print(f"| 1 | {one:.1f} | {60 * n_tasks / one:.2f} | {b1:.2f} | 1.00x (baseline) |")
    print(f"| 2 | {two:.1f} | {60 * n_tasks / two:.2f} | {b2:.2f} | {one / two:.2f}x |")
    print(f"goal >= 1.7x: {'met' if one / two >= 1.7 else 'NOT met'}")
    print(f"load after: {_uptime()}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
