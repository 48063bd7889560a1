"""Can a rigid wand put the tip's spatial coordination above y = x while the hand's is below?

The fidelity row "Wand: effector coordination above y = x" (paper, Results "Analysis of hand
motions during ballistic phase": the Wand curve "switches from below the y=x curve for the
hand, to above the y=x axis for the effector", for the average and for each participant)
against the geometry of a rigid wand. This script moves a hand through the paper's targets
(:func:`app.experiment.targets.generate_hand_targets`: 15 cm along 15 Fibonacci directions,
0-45 deg about a random axis; one target seed per participant) with a minimum-jerk translation
and a minimum-jerk rotation, each with its own timing, maps it through the Wand mapping (45 cm),
and reads the coordination curves with the report's own functions
(:func:`app.analysis.metrics.coordination_curve`, :func:`median_curve`,
:func:`coordination_side`: mean of rotation minus position error along the curve, > 0 above
y = x).

The argument. The tip's rotation error is the hand's (rigid wand: ``R_tip = R_hand R_ht``).
Its position error is ``e_tip = e_hand + (R_goal - R(t)) l``: the hand's remaining translation
plus the lever ``l`` times the remaining rotation. To first order the normalised ``|e_tip|`` is
a weighted mix of the hand's normalised translation error and its normalised rotation error,
``x_tip = w x_hand + (1 - w) y`` with ``0 <= w <= 1``, so ``y - x_tip = w (y - x_hand)``: whatever
the timing, the tip's curve is on the hand's side of y = x, nearer to it. It can cross only
where the hand's translation points against the tip's displacement (``d_hand . d_tip < 0``), or
through the norm's convexity when the end-point error leaves the approach direction; with the
paper's targets those are a minority of the targets and do not move the median. The table
prints each timing scenario: the tip's side has the hand's sign in every row (about half its
size when the hand's path is straight; about the same when the tip's is), except on the line
itself (synchronous: both within 0.001 of it).

Usage: ``python benchmarks/wand_coordination.py [--participants 20]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.analysis.metrics import (  # noqa: E402
    CoordinationCurve,
    coordination_curve,
    coordination_side,
    median_curve,
)
from app.experiment.layout import DEFAULT_WAND_LENGTH_M  # noqa: E402
from app.experiment.targets import generate_hand_targets  # noqa: E402

FloatArray = npt.NDArray[np.float64]

#: Samples along one primary movement.
STEPS = 201
#: The analysis keeps a target's profile only when its initial error exceeds the tolerance.
TOLERANCE_RAD = math.radians(10.0)


class Scenario(NamedTuple):
    """A primary movement: the rotation starts ``rot_onset`` and lasts ``rot_duration`` (both
    as fractions of the translation's duration); ``tip_planned``: the tip, not the hand, moves
    on a straight minimum-jerk path (the hand follows from the rotation); ``noise``: end-point
    sd as a fraction of each component's amplitude (Schmidt et al. 1979)."""

    name: str
    rot_duration: float
    rot_onset: float = 0.0
    tip_planned: bool = False
    noise: float = 0.0


SCENARIOS = (
    Scenario("synchronous", 1.0),
    Scenario("rotation ends at 90 % (the model's 0.85-0.95)", 0.9),
    Scenario("rotation ends at 90 %, 6 % end-point noise", 0.9, noise=0.06),
    Scenario("rotation ends at 70 %", 0.7),
    Scenario("rotation ends at 50 %", 0.5),
    Scenario("rotation starts at 10 %, ends at 100 %", 0.9, rot_onset=0.1),
    Scenario("rotation starts at 20 %, lasts 80 %", 0.8, rot_onset=0.2),
    Scenario("tip on a straight path, synchronous", 1.0, tip_planned=True),
    Scenario("tip on a straight path, rotation ends at 80 %", 0.8, tip_planned=True),
    Scenario("tip on a straight path, rotation starts at 10 %", 0.9, 0.1, tip_planned=True),
)


def _min_jerk(s: FloatArray) -> FloatArray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def _normalised(errors: list[FloatArray]) -> FloatArray:
    e = np.array(errors)
    return (e - e[:, -1:]) / (e[:, :1] - e[:, -1:])


def participant_curves(
    scenario: Scenario, seed: int, lever_m: float
) -> tuple[CoordinationCurve, CoordinationCurve]:
    """(hand, tip) coordination curves of one participant's 15 outer targets."""
    rng = np.random.default_rng([seed, 0xC0])
    start = pin.SE3.Identity()
    lever = np.array([lever_m, 0.0, 0.0])
    s = np.linspace(0.0, 1.0, STEPS)
    f = _min_jerk(s)
    g = _min_jerk((s - scenario.rot_onset) / scenario.rot_duration)
    hand_p, rot, tip_p = [], [], []
    for goal in generate_hand_targets(start, seed):
        dp_goal = goal.translation.copy()
        th_goal = pin.log3(goal.rotation)
        tip_goal = dp_goal + goal.rotation @ lever
        th = th_goal + rng.normal(0.0, scenario.noise * np.linalg.norm(th_goal) / math.sqrt(3), 3)
        rotations = [pin.exp3(gi * th) for gi in g]
        if scenario.tip_planned:
            tip_end = tip_goal + rng.normal(0.0, scenario.noise * 0.15 / math.sqrt(3), 3)
            tips = [lever + fi * (tip_end - lever) for fi in f]
            hands = [x - R @ lever for x, R in zip(tips, rotations, strict=True)]
        else:
            dp = dp_goal + rng.normal(0.0, scenario.noise * 0.15 / math.sqrt(3), 3)
            hands = [fi * dp for fi in f]
            tips = [h + R @ lever for h, R in zip(hands, rotations, strict=True)]
        hand_p.append(np.array([np.linalg.norm(dp_goal - h) for h in hands]))
        rot.append(np.array([np.linalg.norm(pin.log3(goal.rotation @ R.T)) for R in rotations]))
        tip_p.append(np.array([np.linalg.norm(tip_goal - x) for x in tips]))
    keep = np.array([r[0] > TOLERANCE_RAD for r in rot])
    H, A, T = _normalised(hand_p)[keep], _normalised(rot)[keep], _normalised(tip_p)[keep]
    # The primary movement is the ballistic phase here: the split at its end.
    return coordination_curve(H, A, 1.0), coordination_curve(T, A, 1.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=20)
    parser.add_argument("--wand-length", type=float, default=DEFAULT_WAND_LENGTH_M)
    args = parser.parse_args()
    n = args.participants
    print(f"{n} participants (target seeds 1..{n}), wand {args.wand_length:.2f} m")
    headers = ("primary movement", "hand: median side, below", "tip: median side, above")
    rows = []
    for scenario in SCENARIOS:
        hands, tips = zip(
            *(participant_curves(scenario, seed, args.wand_length) for seed in range(1, n + 1)),
            strict=True,
        )
        h_sides = [coordination_side(c) for c in hands]
        t_sides = [coordination_side(c) for c in tips]
        rows.append(
            (
                scenario.name,
                f"{coordination_side(median_curve(list(hands))):+.3f}, "
                f"{sum(v < 0 for v in h_sides)} of {n}",
                f"{coordination_side(median_curve(list(tips))):+.3f}, "
                f"{sum(v > 0 for v in t_sides)} of {n}",
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print(" | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)))
    print("-+-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
