"""Fidelity: the paper's results beside a simulated study's, with a pass/fail column.

Runs ``wand-teleop simulate`` (20 participants, seed 1, 30 targets, ``--jobs 2`` by default)
into a study database under ``--cache`` (reused when it exists; ``--rebuild`` to redo it), or
reads ``--db``, then the report's own analysis (:func:`app.analysis.report.analyse`, nothing
tuned here) and prints one row per result of the paper's Results and Discussion sections:

    result | paper | simulation | check | pass

The checks are the paper's words turned into thresholds (the paper gives no tables, only
figures and sentences): each threshold is written in the "paper" column. Statistics: medians
for times (the paper's box plots show medians); means for overshoot (most targets have none,
so a median is 0 whatever the tail); a coordination curve's side of ``y = x`` is the mean of
``rotation - position`` along it (:func:`app.analysis.metrics.coordination_side`).

Usage: ``python benchmarks/fidelity.py [--participants 20] [--targets 30] [--seed 1]
[--jobs 2] [--db FILE] [--rebuild]``; exit status 0 whether or not rows fail (it is a
measurement); ``--strict`` exits 1 when any row fails.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.analysis.data import open_study  # noqa: E402
from app.analysis.metrics import coordination_side  # noqa: E402
from app.analysis.report import StudyAnalysis, analyse  # noqa: E402

CACHE = Path("/tmp/wand_teleop_bench")
MODES = ("direct", "wand")


class Row(NamedTuple):
    result: str
    paper: str
    simulation: str
    passed: bool
    #: Printed under the table (why a row cannot pass, or how to read it); empty: none.
    note: str = ""


#: Why the simulation cannot meet "Wand: effector coordination above y = x" (the numbers come
#: from ``benchmarks/wand_coordination.py``, which moves a hand through the paper's targets with
#: every timing below and reads the curves with the report's functions).
WAND_EFFECTOR_NOTE = (
    "A rigid wand cannot put the tip above y = x while the hand is below. The tip's rotation "
    "error is the hand's; its position error is the hand's remaining translation plus the "
    "45 cm lever times the remaining rotation, so to first order its normalised curve lies "
    "between the hand's translation and rotation curves: on the hand's side of y = x, about "
    "half as far. benchmarks/wand_coordination.py (20 target seeds, the paper's targets, "
    "minimum-jerk translation and rotation, each with its own timing): rotation ending at 90 % "
    "of the translation gives hand -0.049 (20 of 20 below), tip -0.028 (0 of 20 above); at "
    "70 %: -0.147 / -0.087 (0 above); at 50 %: -0.245 / -0.156 (0 above); rotation starting "
    "late (10 %): hand +0.049 (0 below), tip +0.021 (20 above); the tip on a straight path: "
    "the same signs. Only on the line itself do they differ (synchronous: hand -0.000, tip "
    "+0.000 with 11 of 20 above, chance). Crossing would need the hand's translation to point "
    "against the tip's displacement on most targets, which the paper's targets (15 cm "
    "translations, 0-45 deg rotations) do not give. Not met by the geometry, not by the model."
)


def _study(args: argparse.Namespace) -> Path:
    if args.db is not None:
        return Path(args.db)
    path = args.cache / f"fidelity_{args.participants}p_{args.targets}t_seed{args.seed}.sqlite"
    if path.exists() and not args.rebuild:
        return path
    for suffix in ("", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "app.cli",
            "simulate",
            "--participants",
            str(args.participants),
            "--targets",
            str(args.targets),
            "--seed",
            str(args.seed),
            "--jobs",
            str(args.jobs),
            "--no-progress",
            "--db",
            str(path),
        ],
        cwd=REPO,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    print(f"simulated study written to {path} in {time.perf_counter() - start:.0f} s")
    return path


def _sel(t: pd.DataFrame, mode: str, **where: object) -> pd.DataFrame:
    sel = t[t["mode"] == mode]
    for column, value in where.items():
        sel = sel[sel[column] == value]
    return sel


def _per_trial(
    t: pd.DataFrame, mode: str, column: str, stat: Callable[[pd.Series], float]
) -> dict[int, float]:
    sel = _sel(t, mode)
    return {
        int(n): float(stat(g[column].dropna())) if g[column].notna().any() else math.nan
        for n, g in sel.groupby("trial_number")
    }


def _mean(s: pd.Series) -> float:
    return float(s.mean())


def _median(s: pd.Series) -> float:
    return float(s.median())


def _fmt_trials(values: dict[int, float], fmt: str = "{:.2f}") -> str:
    return " ".join(f"{n}:{fmt.format(v)}" for n, v in sorted(values.items()))


def rows_of(a: StudyAnalysis) -> list[Row]:
    """Every fidelity row of one analysed study."""
    t = a.targets
    t = t[t["trial_number"] > 0]
    rows: list[Row] = []
    n_part = len(a.participants)

    # -- success
    for mode in MODES:
        for fb in (True, False):
            sel = _sel(t, mode, feedback=fb)
            share = float(sel["reached"].mean()) if len(sel) else math.nan
            rows.append(
                Row(
                    f"success, {mode}, {'with' if fb else 'without'} feedback",
                    "100 %",
                    f"{share:.1%} of {len(sel)}",
                    share == 1.0,
                )
            )
    # -- times
    for mode in MODES:
        med = _per_trial(t, mode, "time_s", _median)
        fb_trials = [med[n] for n in (1, 2, 3, 5, 7) if n in med]
        spread = max(fb_trials) / min(fb_trials) if fb_trials else math.nan
        rows.append(
            Row(
                f"time per target, {mode}: flat over trials with feedback",
                "max/min of trial medians <= 1.25",
                f"{spread:.2f} ({_fmt_trials(med)} s)",
                spread <= 1.25,
            )
        )
        with_fb = _sel(t, mode, feedback=True)["time_s"].median()
        without = _sel(t, mode, feedback=False)["time_s"].median()
        ratio = without / with_fb
        rows.append(
            Row(
                f"time per target, {mode}: higher without feedback",
                "median without / with > 1.05",
                f"x{ratio:.2f}",
                ratio > 1.05,
            )
        )
    ratio = (
        _sel(t, "wand", feedback=True)["time_s"].median()
        / _sel(t, "direct", feedback=True)["time_s"].median()
    )
    rows.append(
        Row(
            "time per target: Wand and Direct close (with feedback)",
            "median Wand / Direct in [0.8, 1.25]",
            f"{ratio:.2f}",
            0.8 <= ratio <= 1.25,
        )
    )
    # -- the ballistic / adjustment split
    shares = {}
    for mode in MODES:
        for component in ("position", "angle"):
            split = a.splits[mode][component]
            shares[mode, component] = split.time_fraction
            ok = 0.4 <= split.time_fraction <= 0.6 and 0.8 <= split.amplitude_fraction <= 0.95
            sim = (
                f"{split.time_fraction:.0%} of the time, {split.amplitude_fraction:.0%} of "
                "the amplitude"
                if math.isfinite(split.time_fraction)
                else split.method
            )
            rows.append(
                Row(
                    f"ballistic phase, {mode} {component} (desired effector)",
                    "time 40-60 %, amplitude 80-95 %",
                    sim,
                    bool(ok),
                )
            )
    diff = max(abs(shares["direct", c] - shares["wand", c]) for c in ("position", "angle"))
    rows.append(
        Row(
            "ballistic time share the same in both modes",
            "|Direct - Wand| <= 10 points",
            f"{diff * 100:.0f} points" if math.isfinite(diff) else "n/a",
            bool(diff <= 0.1),
        )
    )
    # -- overshoot
    for component, column in (
        ("translation", "overshoot_position_pct"),
        ("rotation", "overshoot_angle_pct"),
    ):
        for mode in MODES:
            fb = _sel(t, mode, feedback=True)[column].dropna()
            nofb = _sel(t, mode, feedback=False)[column].dropna()
            m_fb, m_nofb = float(fb.mean()), float(nofb.mean())
            present = float((fb > 0).mean())
            rows.append(
                Row(
                    f"overshoot {component}, {mode}, with feedback: present, within about 10 %",
                    "mean in (0, 10] %, > 0 on >= 5 % of targets",
                    f"mean {m_fb:.1f} %, > 0 on {present:.0%}",
                    0.0 < m_fb <= 10.0 and present >= 0.05,
                )
            )
            rows.append(
                Row(
                    f"overshoot {component}, {mode}: higher without feedback",
                    "mean without > mean with",
                    f"{m_nofb:.1f} % vs {m_fb:.1f} %",
                    m_nofb > m_fb,
                )
            )
    for mode in MODES:
        ov = _per_trial(t, mode, "overshoot_position_pct", _mean)
        rows.append(
            Row(
                f"overshoot translation, {mode}: spike at trial 2, drop at 3",
                "mean: trial 2 > trials 1 and 3",
                _fmt_trials(ov, "{:.1f}"),
                ov.get(2, math.nan) > max(ov.get(1, math.nan), ov.get(3, math.nan)),
            )
        )
        rows.append(
            Row(
                f"overshoot translation, {mode}: trial 6 below trial 4 (learning)",
                "mean: trial 6 < trial 4",
                f"{ov.get(6, math.nan):.1f} vs {ov.get(4, math.nan):.1f}",
                ov.get(6, math.nan) < ov.get(4, math.nan),
            )
        )
    # -- 80 % response time of the desired effector
    for mode in MODES:
        rt = _per_trial(t, mode, "response80_des_position_s", _median)
        robot = _per_trial(t, mode, "response80_robot_position_s", _median)
        rows.append(
            Row(
                f"80 % response time (desired effector), {mode}: higher at trials 2 and 4",
                "median: trial 2 > 1 and 3; trial 4 > 3",
                f"{_fmt_trials(rt)} s (robot: {_fmt_trials(robot, '{:.1f}')})",
                rt.get(2, math.nan) > max(rt.get(1, math.nan), rt.get(3, math.nan))
                and rt.get(4, math.nan) > rt.get(3, math.nan),
            )
        )
        rows.append(
            Row(
                f"80 % response time (desired effector), {mode}: lower at 6 than at 4",
                "median: trial 6 < trial 4",
                f"{rt.get(6, math.nan):.2f} vs {rt.get(4, math.nan):.2f} s",
                rt.get(6, math.nan) < rt.get(4, math.nan),
            )
        )

    # -- spatial coordination
    def sides(stream: str, mode: str) -> tuple[float, int, int, int]:
        per = [coordination_side(c) for c in a.coordination[stream][mode].values()]
        per = [v for v in per if math.isfinite(v)]
        return (
            coordination_side(a.coordination_median[stream][mode]),
            sum(v > 0 for v in per),
            sum(v < 0 for v in per),
            len(per),
        )

    def text(s: tuple[float, int, int, int]) -> str:
        return f"median {s[0]:+.3f}; {s[1]} above, {s[2]} below of {s[3]}"

    need = math.ceil(0.9 * n_part)
    eff = sides("des", "wand")
    hand = sides("hand", "wand")
    rows.append(
        Row(
            "Wand: effector coordination above y = x (average and each participant)",
            f"median > 0; >= {need} of {n_part} above",
            text(eff),
            eff[0] > 0 and eff[1] >= need,
            WAND_EFFECTOR_NOTE,
        )
    )
    rows.append(
        Row(
            "Wand: hand coordination below y = x (average and each participant)",
            f"median < 0; >= {need} of {n_part} below",
            text(hand),
            hand[0] < 0 and hand[2] >= need,
        )
    )
    hd, hw = sides("hand", "direct"), hand
    for mode, s in (("direct", hd), ("wand", hw)):
        rows.append(
            Row(
                f"hand coordination slightly below y = x, {mode}",
                "median in [-0.10, 0)",
                text(s),
                -0.10 <= s[0] < 0,
            )
        )
    rows.append(
        Row(
            "hand coordination: both modes almost superimposed",
            "|median Direct - median Wand| <= 0.03",
            f"{abs(hd[0] - hw[0]):.3f}",
            abs(hd[0] - hw[0]) <= 0.03,
        )
    )
    ed = sides("des", "direct")
    rows.append(
        Row(
            "Direct: effector coordination identical to the hand's",
            "|median effector - median hand| <= 0.01",
            f"{abs(ed[0] - hd[0]):.3f}",
            abs(ed[0] - hd[0]) <= 0.01,
        )
    )
    # -- the hand ballistic figure exists (computed and drawn by the report)
    n_hand = min(p.n_targets for m in MODES for p in a.hand_ballistic[m].values())
    rows.append(
        Row(
            "hand trajectories and velocities in the ballistic phase (figure)",
            "drawn, both modes",
            f"{n_hand} targets in the smallest curve",
            n_hand > 0,
        )
    )
    return rows


def print_table(rows: list[Row]) -> None:
    headers = ("result", "paper", "simulation", "pass")
    cells = [(r.result, r.paper, r.simulation, "PASS" if r.passed else "FAIL") for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(headers)]
    line = " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
    print(line)
    print("-+-".join("-" * w for w in widths))
    for c in cells:
        print(" | ".join(v.ljust(w) for v, w in zip(c, widths, strict=True)))
    passed = sum(r.passed for r in rows)
    print(f"\n{passed} of {len(rows)} rows pass")
    for r in rows:
        if r.note:
            print(f'\nNote on "{r.result}" ({"PASS" if r.passed else "FAIL"}): {r.note}')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=20)
    parser.add_argument("--targets", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--db", type=Path, default=None, help="analyse this study instead")
    parser.add_argument("--cache", type=Path, default=CACHE)
    parser.add_argument("--rebuild", action="store_true")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a row fails")
    args = parser.parse_args()
    path = _study(args)
    conn = open_study(path)
    try:
        analysis = analyse(conn, path, progress=False)
    finally:
        conn.close()
    if not analysis.paper_design:
        # The rows are the paper's results for its protocol (Direct and Wand, trial 4 and 7
        # without feedback): on another design they compare other trials (a hybrid design's
        # trial 3 without feedback was counted as with) and fail on empty conditions.
        print(
            f"fidelity.py: {path} ran another study design than the paper's "
            f"({', '.join(analysis.label(m) for m in analysis.modes)}); the fidelity rows are "
            "the paper's and are not computed for it (its report compares its conditions)",
            file=sys.stderr,
        )
        return 2
    print(
        f"study {path}: {len(analysis.participants)} participants, {len(analysis.targets)} targets"
    )
    rows = rows_of(analysis)
    print_table(rows)
    return 1 if args.strict and not all(r.passed for r in rows) else 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
