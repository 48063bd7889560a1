"""Cost and outcome of making every seed's targets reachable.

What ``app.experiment.targets.reachable_targets`` does.

For each arm and each seed of ``--seeds`` (0..N-1) with the arm's default layout, timed in the
same run:

- baseline: the raw draws of both modes checked once (``targets_by_mode`` + ``check_reachability``,
  one IK per effector target), what a study cost before the redraw existed;
- reachable: ``reachable_targets`` (the same IK per target, plus one per redraw).

Printed per arm: seeds whose raw draws fail, seeds still failing after the redraw (goal: none),
targets redrawn, largest redraw count, targets shrunk, worst joint-limit margin and condition
number over all seeds, and the median / max time per seed with its ratio to the baseline's median
(goal: well under 1 s per seed).

Run: ``.venv/bin/python benchmarks/targets.py [--seeds 100] [--robots gen3 panda ur5]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from app.experiment.layout import default_layout
from app.experiment.targets import check_reachability, reachable_targets, targets_by_mode
from robot.model import load_robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100, help="seeds 0..N-1")
    parser.add_argument("--robots", nargs="+", default=["gen3", "panda", "ur5"])
    args = parser.parse_args()
    header = (
        f"{'robot':6} {'seeds':>5} {'raw fail':>8} {'still fail':>10} {'redrawn':>7} "
        f"{'max redraws':>11} {'shrunk':>6} {'margin deg':>10} {'cond':>6} "
        f"{'base ms':>8} {'reach ms':>8} {'max ms':>7} {'ratio':>6}"
    )
    print(header)
    print("-" * len(header))
    for name in args.robots:
        robot = load_robot(name)
        layout = default_layout(name)
        base_s: list[float] = []
        reach_s: list[float] = []
        raw_fail = still_fail = redrawn = shrunk = max_redraws = 0
        margin, cond = math.inf, 0.0
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            raw = check_reachability(robot, layout, targets_by_mode(layout, seed))
            t1 = time.perf_counter()
            report = reachable_targets(robot, layout, seed).report
            t2 = time.perf_counter()
            base_s.append(t1 - t0)
            reach_s.append(t2 - t1)
            raw_fail += not raw.ok
            still_fail += not report.ok
            redrawn += len(report.redrawn)
            shrunk += sum(a.shrink_steps > 0 for a in report.adjustments)
            max_redraws = max([max_redraws, *(a.redraws for a in report.adjustments)])
            margin = min(margin, report.worst_limit_margin_rad)
            cond = max(cond, report.worst_condition_number)
        base_ms = statistics.median(base_s) * 1e3
        reach_ms = statistics.median(reach_s) * 1e3
        print(
            f"{name:6} {args.seeds:>5} {raw_fail:>8} {still_fail:>10} {redrawn:>7} "
            f"{max_redraws:>11} {shrunk:>6} {math.degrees(margin):>10.1f} {cond:>6.2f} "
            f"{base_ms:>8.1f} {reach_ms:>8.1f} {max(reach_s) * 1e3:>7.1f} "
            f"{reach_ms / base_ms:>6.2f}"
        )


if __name__ == "__main__":
    main()
