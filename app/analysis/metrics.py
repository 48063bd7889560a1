"""Per-target metrics of a trial: pure, vectorised functions over numpy arrays.

Conventions: positions in metres in the world frame W; orientations as unit quaternions in
**wxyz** order in W (the storage order); times in seconds on the session clock; angles in
radians. Nothing here touches the database: :mod:`app.analysis.data` reads a trial,
:func:`reduce_trial` turns it into one row of numbers per target plus fixed-size resampled
profiles, and the report aggregates those.

Definitions (the report repeats them):

* **Time per target**: ``t_reached - t_shown``, from the target's appearance to success as the
  session recorded it (the robot held within the session's tolerances for its dwell: 2 cm and
  10 deg for 1 s in the paper). NaN when the target was never reached.
* **Overshoot** of the *desired* effector, translation: with ``p0`` the desired position when
  the target appears, ``p*`` the target and ``d0 = |p* - p0|``, the progress along the approach
  direction ``u = (p* - p0) / d0`` is ``s(t) = (p(t) - p0) . u``. The excursion past the target
  is ``max_t s(t) - d0``; the overshoot is ``max(0, excursion - tolerance) / d0 * 100`` %, with
  the session's position tolerance (the paper's 2 cm by default). Rotation: the same in the
  tangent space at the initial orientation ``R0``: ``w* = log(R0^T R*)``, ``theta0 = |w*|``,
  ``a = w* / theta0``, ``s(t) = log(R0^T R(t)) . a``, excursion ``max_t s(t) - theta0``, with
  the session's angle tolerance (10 deg by default). The window is ``[t_shown, t_reached]``.
  NaN when the initial distance is within the tolerance (nothing to overshoot).
* **80 % response time** of the *desired* effector (``response80_des_*``, what the paper uses to
  time the ballistic motion): the first time after ``t_shown`` at which its position error to
  the target is at most 20 % of the error at ``t_shown`` (linear interpolation between samples);
  the same for the angle error. NaN when never reached in the window or when the initial error
  is within the tolerance. The *robot* effector's (``response80_robot_*``), shown beside it, is
  bounded by the servo (k = 0.5 1/s: ln 5 / k = 3.2 s), not by the participant.
* **Normalised profiles**: for each target, the error ``e(t)`` between a pose stream and the
  target over ``[t_shown, t_reached]`` is mapped to time ``(t - t_shown)/(t_reached - t_shown)``
  in [0, 1] and amplitude ``(e - e_end)/(e_0 - e_end)`` (1 at appearance, 0 at success), and
  resampled on ``PROFILE_POINTS`` evenly spaced points. The normalised speed is
  ``-d e_norm / d t_norm`` on that grid (1 on average over a monotone approach).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: The paper's success rule (position in m, angle in deg and rad, dwell in s): the defaults of
#: the metrics' tolerances, and what the report takes for a session that stored no rule of its
#: own. A study design may set others; the session stores the ones it ran with.
TOLERANCE_POSITION_M = 0.02
TOLERANCE_ANGLE_DEG = 10.0
TOLERANCE_ANGLE_RAD = math.radians(TOLERANCE_ANGLE_DEG)
#: The metrics never use the dwell (``t_reached`` is the session's), the report states it.
DWELL_S = 1.0
#: Fraction of the initial error covered for the response time.
RESPONSE_FRACTION = 0.8
#: Points of every resampled profile on normalised time [0, 1].
PROFILE_POINTS = 101
#: Points of a ballistic-phase coordination curve.
COORDINATION_POINTS = 51


# --------------------------------------------------------------------------------------------
# Quaternions (wxyz, vectorised). Only used on stored data; poses at interfaces go through
# app.experiment.frames. These are the array versions that keep a trial's metrics free of
# Python loops.
# --------------------------------------------------------------------------------------------


def quat_normalize(q: FloatArray) -> FloatArray:
    """Unit quaternions (wxyz, shape (..., 4))."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_conjugate(q: FloatArray) -> FloatArray:
    """Conjugate (the inverse rotation for unit quaternions), wxyz."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product ``a * b`` of wxyz quaternions, broadcasting over leading axes.

    As rotations: ``R(a * b) = R(a) @ R(b)``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def quat_from_rotvec(rotvec: FloatArray) -> FloatArray:
    """wxyz quaternions of rotation vectors (axis * angle, rad), shape (..., 3) -> (..., 4)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    # sin(x/2)/x -> 1/2 at 0; guard the division rather than special-casing rows.
    safe = np.where(angle > 1e-12, angle, 1.0)
    scale = np.where(angle > 1e-12, np.sin(angle / 2.0) / safe, 0.5)
    return np.concatenate((np.cos(angle / 2.0), rotvec * scale), axis=-1)


def rotvec_between(q_from: FloatArray, q_to: FloatArray) -> FloatArray:
    """Rotation vector (rad) of ``R_from^T R_to``, expressed in the ``from`` frame.

    The log map of the relative rotation; the shorter of the two quaternion signs is taken so
    the angle is in [0, pi]. Shapes broadcast: (4,) against (N, 4) gives (N, 3).
    """
    rel = quat_multiply(quat_conjugate(quat_normalize(q_from)), quat_normalize(q_to))
    rel = np.where(rel[..., :1] < 0.0, -rel, rel)
    v = rel[..., 1:]
    sin_half = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, rel[..., :1])
    safe = np.where(sin_half > 1e-15, sin_half, 1.0)
    return np.where(sin_half > 1e-15, v * (angle / safe), 2.0 * v)


def quat_angle(q1: FloatArray, q2: FloatArray) -> FloatArray:
    """Geodesic angle (rad, in [0, pi]) between two arrays of wxyz quaternions.

    ``2 * arccos(|<q1, q2>|)`` computed as ``2 * atan2(|v|, |w|)`` of the relative quaternion,
    which is the same angle without arccos's loss of precision near 0.
    """
    rel = quat_multiply(quat_conjugate(quat_normalize(q1)), quat_normalize(q2))
    return np.asarray(
        2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0])),
        dtype=np.float64,
    )


def row_norm(x: FloatArray) -> FloatArray:
    """Euclidean norm of every row of an (N, d) array (``np.linalg.norm(x, axis=1)``, which
    is several times slower on short rows)."""
    return np.sqrt(np.einsum("ij,ij->i", x, x))


def quat_angle_rows(q1: FloatArray, q2: FloatArray) -> FloatArray:
    """:func:`quat_angle` of (N, 4) wxyz rows, from the chord between the unit quaternions:
    with ``q2`` on the same hemisphere as ``q1``, ``|q1 - q2| = 2 sin(angle / 4)``, as precise
    near 0 as the atan2 form and a few times cheaper on long arrays."""
    q1 = q1 / row_norm(q1)[:, None]
    q2 = q2 / row_norm(q2)[:, None]
    sign = np.where(np.einsum("ij,ij->i", q1, q2) < 0.0, -1.0, 1.0)
    chord = row_norm(q1 - sign[:, None] * q2)
    return np.asarray(4.0 * np.arcsin(np.minimum(chord / 2.0, 1.0)), dtype=np.float64)


def rotvec_between_rows(q_from: FloatArray, q_to: FloatArray) -> FloatArray:
    """:func:`rotvec_between` of (N, 4) wxyz rows, column by column (no broadcasting)."""
    q_from = q_from / row_norm(q_from)[:, None]
    q_to = q_to / row_norm(q_to)[:, None]
    aw, ax, ay, az = q_from[:, 0], -q_from[:, 1], -q_from[:, 2], -q_from[:, 3]
    bw, bx, by, bz = q_to[:, 0], q_to[:, 1], q_to[:, 2], q_to[:, 3]
    w = aw * bw - ax * bx - ay * by - az * bz
    v = np.column_stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        )
    )
    flip = np.where(w < 0.0, -1.0, 1.0)
    w = w * flip
    v *= flip[:, None]
    sin_half = row_norm(v)
    angle = 2.0 * np.arctan2(sin_half, w)
    safe = np.where(sin_half > 1e-15, sin_half, 1.0)
    return np.asarray(
        np.where((sin_half > 1e-15)[:, None], v * (angle / safe)[:, None], 2.0 * v),
        dtype=np.float64,
    )


# --------------------------------------------------------------------------------------------
# Scalar metrics of one target window
# --------------------------------------------------------------------------------------------


def overshoot_position_pct(
    p: FloatArray, p_target: FloatArray, tolerance_m: float = TOLERANCE_POSITION_M
) -> float:
    """Translation overshoot (%) of a trajectory ``p`` (N, 3) towards ``p_target`` (3,).

    See the module docstring: the largest excursion past the target along the approach
    direction, minus the tolerance, relative to the initial distance ``|p_target - p[0]|``.
    NaN when the initial distance is within the tolerance or there are fewer than 2 samples.
    """
    p = np.asarray(p, dtype=np.float64)
    if len(p) < 2:
        return math.nan
    d = np.asarray(p_target, dtype=np.float64) - p[0]
    d0 = float(np.linalg.norm(d))
    if d0 <= tolerance_m:
        return math.nan
    progress = (p - p[0]) @ (d / d0)
    excursion = float(progress.max()) - d0
    return max(0.0, excursion - tolerance_m) / d0 * 100.0


def overshoot_angle_pct(
    q: FloatArray, q_target: FloatArray, tolerance_rad: float = TOLERANCE_ANGLE_RAD
) -> float:
    """Rotation overshoot (%) of an orientation trajectory ``q`` (N, 4 wxyz) towards ``q_target``.

    The rotation analogue of :func:`overshoot_position_pct`, in the tangent space at the initial
    orientation: progress is the rotation vector from ``q[0]`` projected on the axis of the
    rotation from ``q[0]`` to the target.
    """
    q = np.asarray(q, dtype=np.float64)
    if len(q) < 2:
        return math.nan
    w_target = rotvec_between(q[0], q_target)
    theta0 = float(np.linalg.norm(w_target))
    if theta0 <= tolerance_rad:
        return math.nan
    progress = rotvec_between(q[0], q) @ (w_target / theta0)
    excursion = float(progress.max()) - theta0
    return max(0.0, excursion - tolerance_rad) / theta0 * 100.0


def response_time(
    t: FloatArray,
    error: FloatArray,
    fraction: float = RESPONSE_FRACTION,
    min_initial: float = 0.0,
) -> float:
    """Time (s, from ``t[0]``) until ``error`` first falls to ``(1 - fraction) * error[0]``.

    Linear interpolation between the two samples around the crossing. NaN when the error never
    gets there, when there are fewer than 2 samples, or when ``error[0] <= min_initial``.
    """
    t = np.asarray(t, dtype=np.float64)
    error = np.asarray(error, dtype=np.float64)
    if len(t) < 2 or not error[0] > min_initial:
        return math.nan
    level = (1.0 - fraction) * error[0]
    below = np.flatnonzero(error <= level)
    if len(below) == 0:
        return math.nan
    i = int(below[0])
    if i == 0:
        return 0.0
    e_a, e_b = error[i - 1], error[i]
    alpha = (e_a - level) / (e_a - e_b) if e_a != e_b else 1.0
    return float(t[i - 1] + alpha * (t[i] - t[i - 1]) - t[0])


class Profile(NamedTuple):
    """A normalised error profile on the grid ``linspace(0, 1, n)``: error 1 -> 0 and speed."""

    error: FloatArray
    speed: FloatArray


def profile_grid(n_points: int = PROFILE_POINTS) -> FloatArray:
    """Normalised time of every resampled profile point."""
    return np.linspace(0.0, 1.0, n_points)


def normalised_profile(
    t: FloatArray, error: FloatArray, n_points: int = PROFILE_POINTS, min_amplitude: float = 0.0
) -> Profile:
    """Time- and amplitude-normalised error profile of one target, resampled.

    Time ``(t - t[0]) / (t[-1] - t[0])``, amplitude ``(e - e[-1]) / (e[0] - e[-1])``; the speed
    is ``-d e_norm / d t_norm`` on the grid. All NaN when the window is degenerate (fewer than 2
    samples, zero duration) or the amplitude ``e[0] - e[-1]`` is at most ``min_amplitude``.
    """
    t = np.asarray(t, dtype=np.float64)
    error = np.asarray(error, dtype=np.float64)
    nan = np.full(n_points, math.nan)
    if len(t) < 2 or not t[-1] > t[0]:
        return Profile(nan, nan.copy())
    amplitude = error[0] - error[-1]
    if not amplitude > max(min_amplitude, 1e-12):
        return Profile(nan, nan.copy())
    grid = profile_grid(n_points)
    tn = (t - t[0]) / (t[-1] - t[0])
    en = (error - error[-1]) / amplitude
    resampled = np.interp(grid, tn, en)
    return Profile(resampled, -np.gradient(resampled, grid))


# --------------------------------------------------------------------------------------------
# A whole trial
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialSamples:
    """The samples of one trial, ordered by time.

    ``hand``, ``des`` and ``rob`` are (N, 7) arrays: position (m) then wxyz quaternion, in W.
    """

    t: FloatArray
    target_index: IntArray
    hand: FloatArray
    des: FloatArray
    rob: FloatArray


@dataclass(frozen=True)
class TrialTargets:
    """The targets of one trial: ``hand`` and ``eff`` are (K, 7) target poses in W."""

    target_index: IntArray
    kind: tuple[str, ...]
    hand: FloatArray
    eff: FloatArray
    t_shown: FloatArray
    t_reached: FloatArray


#: Profile streams kept per target: (pose stream, component).
PROFILE_KEYS = (
    "des_position",
    "des_angle",
    "hand_position",
    "hand_angle",
)


class TargetMetrics(NamedTuple):
    """Scalar metrics of one target (see the module docstring for the definitions)."""

    target_index: int
    kind: str
    reached: bool
    time_s: float
    overshoot_position_pct: float
    overshoot_angle_pct: float
    response80_des_position_s: float
    response80_des_angle_s: float
    response80_robot_position_s: float
    response80_robot_angle_s: float
    initial_distance_m: float
    initial_angle_rad: float


class TrialReduction(NamedTuple):
    """A trial reduced to one row per target and fixed-size profiles.

    ``profiles[key]`` and ``speeds[key]`` are (K, PROFILE_POINTS) arrays, one row per target in
    the order of ``metrics``, for every key of :data:`PROFILE_KEYS`.
    """

    metrics: list[TargetMetrics]
    profiles: dict[str, FloatArray]
    speeds: dict[str, FloatArray]


def target_window(
    samples: TrialSamples, target_index: int, t_shown: float, t_reached: float
) -> npt.NDArray[np.intp]:
    """Indices of the samples of one target between its appearance and its success.

    Samples logged while the target was active (``target_index`` matches) with
    ``t_shown <= t <= t_reached``; an unreached target (NaN ``t_reached``) keeps all of its
    samples after ``t_shown``.
    """
    mask = samples.target_index == target_index
    if np.isfinite(t_shown):
        mask &= samples.t >= t_shown - 1e-9
    if np.isfinite(t_reached):
        mask &= samples.t <= t_reached + 1e-9
    return np.flatnonzero(mask)


def _segments(samples: TrialSamples, targets: TrialTargets) -> tuple[IntArray, IntArray, IntArray]:
    """Every target's window (:func:`target_window`) gathered into one index array.

    Returns ``(sel, starts, lengths)``: ``samples[sel[starts[k]:starts[k] + lengths[k]]]`` is
    target ``k``'s window. Windows are found with a binary search when a target's samples form
    one run in time (as the session logs them), with a mask otherwise.
    """
    order = np.argsort(samples.target_index, kind="stable")
    sorted_index = samples.target_index[order]
    lo = np.searchsorted(sorted_index, targets.target_index, side="left")
    hi = np.searchsorted(sorted_index, targets.target_index, side="right")
    parts: list[npt.NDArray[np.intp]] = []
    for k in range(len(targets.target_index)):
        rows = order[lo[k] : hi[k]]  # this target's samples, in time order (stable sort)
        if len(rows) == 0:
            parts.append(rows)
            continue
        t = samples.t[rows]
        a = 0
        b = len(rows)
        if np.isfinite(targets.t_shown[k]):
            a = int(np.searchsorted(t, targets.t_shown[k] - 1e-9, side="left"))
        if np.isfinite(targets.t_reached[k]):
            b = int(np.searchsorted(t, targets.t_reached[k] + 1e-9, side="right"))
        parts.append(rows[a : max(a, b)])
    lengths = np.array([len(p) for p in parts], dtype=np.int64)
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
    sel = np.concatenate(parts).astype(np.intp) if parts else np.zeros(0, dtype=np.intp)
    return sel, starts, lengths


def _reduce_windows(
    ufunc: np.ufunc,
    values: npt.NDArray[np.generic],
    starts: IntArray,
    lengths: IntArray,
    pad: float,
) -> npt.NDArray[np.generic]:
    """``ufunc`` reduced over each non-empty window ``values[start:start + length]`` (in the
    order of the windows with ``lengths > 0``)."""
    keep = lengths > 0
    bounds = np.column_stack((starts[keep], starts[keep] + lengths[keep])).ravel()
    padded = np.append(values, np.asarray(pad, dtype=values.dtype))
    return ufunc.reduceat(padded, bounds)[::2]


def reduce_trial(
    samples: TrialSamples,
    targets: TrialTargets,
    n_points: int = PROFILE_POINTS,
    tolerance_m: float = TOLERANCE_POSITION_M,
    tolerance_rad: float = TOLERANCE_ANGLE_RAD,
    fraction: float = RESPONSE_FRACTION,
) -> TrialReduction:
    """Per-target metrics and normalised profiles of one trial (pure; see the module docstring).

    Overshoot uses the desired effector against the effector target, the response times the
    desired and the robot effector against the effector target, the profiles the desired
    effector (against the effector target) and the hand (against the hand target).

    Every target of the trial at once: the targets' windows are gathered into one array and
    each metric is a few array operations over it, with per-window reductions
    (``np.maximum.reduceat``, a first-crossing search) instead of a Python loop per target;
    the numbers are those of :func:`reduce_trial_by_target`.
    """
    k = len(targets.target_index)
    profiles = {key: np.full((k, n_points), math.nan) for key in PROFILE_KEYS}
    speeds = {key: np.full((k, n_points), math.nan) for key in PROFILE_KEYS}
    if k == 0:
        return TrialReduction([], profiles, speeds)
    sel, starts, lengths = _segments(samples, targets)
    usable = lengths >= 2
    m = len(sel)
    seg = np.repeat(np.arange(k), lengths)
    ends = starts + lengths - 1  # last sample of each window (valid where lengths > 0)
    t = samples.t[sel]
    des = samples.des[sel]
    hand = samples.hand[sel]
    eff = targets.eff
    eff_s = eff[seg]
    hand_s = targets.hand[seg]
    errors = {
        "des_position": row_norm(des[:, :3] - eff_s[:, :3]),
        "des_angle": quat_angle_rows(des[:, 3:], eff_s[:, 3:]),
        "hand_position": row_norm(hand[:, :3] - hand_s[:, :3]),
        "hand_angle": quat_angle_rows(hand[:, 3:], hand_s[:, 3:]),
    }
    rob = samples.rob[sel]
    rob_position_error = row_norm(rob[:, :3] - eff_s[:, :3])
    rob_angle_error = quat_angle_rows(rob[:, 3:], eff_s[:, 3:])
    tolerances = {
        "des_position": tolerance_m,
        "des_angle": tolerance_rad,
        "hand_position": tolerance_m,
        "hand_angle": tolerance_rad,
    }
    nonempty = lengths > 0
    first = np.where(nonempty, starts, 0)
    last = np.where(nonempty, ends, 0)
    nan_k = np.full(k, math.nan)

    def seg_max(values: FloatArray) -> FloatArray:
        out = nan_k.copy()
        out[nonempty] = _reduce_windows(np.maximum, values, starts, lengths, -math.inf)
        return out

    # -- overshoot, translation
    if m:
        p0 = des[first, :3]
        d = eff[:, :3] - p0
        d0 = row_norm(d)
        u = d / np.where(d0 > 0, d0, 1.0)[:, None]
        progress = np.einsum("ij,ij->i", des[:, :3] - p0[seg], u[seg])
        excursion = seg_max(progress) - d0
        over_p = np.where(
            usable & (d0 > tolerance_m),
            np.maximum(0.0, excursion - tolerance_m) / np.where(d0 > 0, d0, 1.0) * 100.0,
            math.nan,
        )
        # -- overshoot, rotation (in the tangent space at each window's first orientation)
        q0 = des[first, 3:]
        w_target = rotvec_between_rows(q0, eff[:, 3:])
        theta0 = row_norm(w_target)
        axis = w_target / np.where(theta0 > 0, theta0, 1.0)[:, None]
        progress_r = np.einsum("ij,ij->i", rotvec_between_rows(q0[seg], des[:, 3:]), axis[seg])
        excursion_r = seg_max(progress_r) - theta0
        over_r = np.where(
            usable & (theta0 > tolerance_rad),
            np.maximum(0.0, excursion_r - tolerance_rad)
            / np.where(theta0 > 0, theta0, 1.0)
            * 100.0,
            math.nan,
        )
    else:
        over_p = over_r = nan_k.copy()

    def response(error: FloatArray, min_initial: float) -> FloatArray:
        """:func:`response_time` of every window at once."""
        out = nan_k.copy()
        if not m:
            return out
        e0 = error[first]
        level = (1.0 - fraction) * e0
        position = np.arange(m)
        crossing = np.where(error <= level[seg], position, m)
        i = np.full(k, m)
        i[nonempty] = _reduce_windows(np.minimum, crossing, starts, lengths, m)
        ok = usable & (e0 > min_initial) & (i <= ends) & (i < m)
        at_start = ok & (i == starts)
        out[at_start] = 0.0
        inner = ok & ~at_start
        j = i[inner]
        e_a, e_b = error[j - 1], error[j]
        lv = level[inner]
        same = e_a == e_b
        alpha = np.where(same, 1.0, (e_a - lv) / np.where(same, 1.0, e_a - e_b))
        out[inner] = t[j - 1] + alpha * (t[j] - t[j - 1]) - t[starts[inner]]
        return out

    # -- normalised profiles: every window resampled on the grid by one binary search
    grid = profile_grid(n_points)
    if m:
        t0, t1 = t[first], t[last]
        span = np.where(usable & (t1 > t0), t1 - t0, 1.0)
        tn = (t - t0[seg]) / span[seg]
        key = 2.0 * seg + tn  # windows never overlap on this key: each spans [2k, 2k + 1]
        query = 2.0 * np.arange(k)[:, None] + grid[None, :]
        j = np.searchsorted(key, query.ravel(), side="right").reshape(k, n_points) - 1
        j = np.clip(j, first[:, None], np.maximum(last - 1, first)[:, None])
        j_next = np.minimum(j + 1, last[:, None])
        dt = tn[j_next] - tn[j]
        w = np.where(dt > 0, (grid[None, :] - tn[j]) / np.where(dt > 0, dt, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)
        timed = usable & (t1 > t0)
        for name, error in errors.items():
            e_end = error[last]
            amplitude = error[first] - e_end
            ok = timed & (amplitude > max(tolerances[name], 1e-12))
            if not ok.any():
                continue
            en = (error - e_end[seg]) / np.where(ok, amplitude, 1.0)[seg]
            resampled = en[j] * (1.0 - w) + en[j_next] * w
            profiles[name][ok] = resampled[ok]
            speeds[name][ok] = -np.gradient(resampled[ok], grid, axis=1)

    r_des_p = response(errors["des_position"], tolerance_m)
    r_des_a = response(errors["des_angle"], tolerance_rad)
    r_rob_p = response(rob_position_error, tolerance_m)
    r_rob_a = response(rob_angle_error, tolerance_rad)
    init_p = np.where(usable, errors["des_position"][first], math.nan) if m else nan_k
    init_a = np.where(usable, errors["des_angle"][first], math.nan) if m else nan_k
    reached = np.isfinite(targets.t_reached)
    time_s = np.where(
        reached & np.isfinite(targets.t_shown), targets.t_reached - targets.t_shown, math.nan
    )
    columns = (over_p, over_r, r_des_p, r_des_a, r_rob_p, r_rob_a, init_p, init_a)
    values = np.column_stack(columns).tolist()
    metrics = [
        TargetMetrics(
            int(targets.target_index[row]),
            targets.kind[row],
            bool(reached[row]),
            float(time_s[row]),
            *values[row],
        )
        for row in range(k)
    ]
    return TrialReduction(metrics, profiles, speeds)


def reduce_trial_by_target(
    samples: TrialSamples,
    targets: TrialTargets,
    n_points: int = PROFILE_POINTS,
    tolerance_m: float = TOLERANCE_POSITION_M,
    tolerance_rad: float = TOLERANCE_ANGLE_RAD,
    fraction: float = RESPONSE_FRACTION,
) -> TrialReduction:
    """Per-target metrics and normalised profiles of one trial, one target at a time.

    The readable definition, in terms of the scalar functions above; :func:`reduce_trial`
    computes the same numbers for every target of the trial at once (the tests hold them equal).

    Overshoot uses the desired effector against the effector target, the response times the
    desired and the robot effector against the effector target, the profiles the desired
    effector (against the effector target) and the hand (against the hand target).
    """
    k = len(targets.target_index)
    profiles = {key: np.full((k, n_points), math.nan) for key in PROFILE_KEYS}
    speeds = {key: np.full((k, n_points), math.nan) for key in PROFILE_KEYS}
    metrics: list[TargetMetrics] = []
    if k == 0:
        return TrialReduction(metrics, profiles, speeds)
    # Every sample's errors against its own target, for the whole trial at once (a few array
    # operations per trial instead of per target); samples of unknown targets are never used.
    order = np.argsort(targets.target_index, kind="stable")
    sorted_index = targets.target_index[order]
    pos = np.clip(np.searchsorted(sorted_index, samples.target_index), 0, k - 1)
    eff_s = targets.eff[order[pos]]
    hand_s = targets.hand[order[pos]]
    errors = {
        "des_position": np.linalg.norm(samples.des[:, :3] - eff_s[:, :3], axis=1),
        "des_angle": quat_angle(samples.des[:, 3:], eff_s[:, 3:]),
        "hand_position": np.linalg.norm(samples.hand[:, :3] - hand_s[:, :3], axis=1),
        "hand_angle": quat_angle(samples.hand[:, 3:], hand_s[:, 3:]),
    }
    tolerances = {
        "des_position": tolerance_m,
        "des_angle": tolerance_rad,
        "hand_position": tolerance_m,
        "hand_angle": tolerance_rad,
    }
    rob_position_error = np.linalg.norm(samples.rob[:, :3] - eff_s[:, :3], axis=1)
    rob_angle_error = quat_angle(samples.rob[:, 3:], eff_s[:, 3:])
    for row in range(k):
        index = int(targets.target_index[row])
        t_shown = float(targets.t_shown[row])
        t_reached = float(targets.t_reached[row])
        reached = bool(np.isfinite(t_reached))
        time_s = t_reached - t_shown if reached and np.isfinite(t_shown) else math.nan
        window = target_window(samples, index, t_shown, t_reached)
        eff = targets.eff[row]
        if len(window) < 2:
            metrics.append(
                TargetMetrics(index, targets.kind[row], reached, time_s, *([math.nan] * 8))
            )
            continue
        t = samples.t[window]
        des = samples.des[window]
        for key, error in errors.items():
            profile = normalised_profile(t, error[window], n_points, min_amplitude=tolerances[key])
            profiles[key][row] = profile.error
            speeds[key][row] = profile.speed
        metrics.append(
            TargetMetrics(
                target_index=index,
                kind=targets.kind[row],
                reached=reached,
                time_s=time_s,
                overshoot_position_pct=overshoot_position_pct(des[:, :3], eff[:3], tolerance_m),
                overshoot_angle_pct=overshoot_angle_pct(des[:, 3:], eff[3:], tolerance_rad),
                response80_des_position_s=response_time(
                    t, errors["des_position"][window], fraction, min_initial=tolerance_m
                ),
                response80_des_angle_s=response_time(
                    t, errors["des_angle"][window], fraction, min_initial=tolerance_rad
                ),
                response80_robot_position_s=response_time(
                    t, rob_position_error[window], fraction, min_initial=tolerance_m
                ),
                response80_robot_angle_s=response_time(
                    t, rob_angle_error[window], fraction, min_initial=tolerance_rad
                ),
                initial_distance_m=float(errors["des_position"][window[0]]),
                initial_angle_rad=float(errors["des_angle"][window[0]]),
            )
        )
    return TrialReduction(metrics, profiles, speeds)


# --------------------------------------------------------------------------------------------
# Aggregates over targets
# --------------------------------------------------------------------------------------------


class ProfileSummary(NamedTuple):
    """Median and standard deviation across targets of normalised profiles (NaN rows ignored)."""

    grid: FloatArray
    error_median: FloatArray
    error_sd: FloatArray
    speed_median: FloatArray
    speed_sd: FloatArray
    n_targets: int


def summarise_profiles(errors: FloatArray, speeds: FloatArray) -> ProfileSummary:
    """Median and sd at each normalised time of (M, n) profile rows; all-NaN rows are dropped."""
    errors = np.asarray(errors, dtype=np.float64)
    speeds = np.asarray(speeds, dtype=np.float64)
    n = errors.shape[1]
    keep = np.all(np.isfinite(errors), axis=1) & np.all(np.isfinite(speeds), axis=1)
    errors, speeds = errors[keep], speeds[keep]
    if len(errors) == 0:
        nan = np.full(n, math.nan)
        return ProfileSummary(profile_grid(n), nan, nan, nan, nan, 0)
    return ProfileSummary(
        profile_grid(n),
        np.median(errors, axis=0),
        errors.std(axis=0),
        np.median(speeds, axis=0),
        speeds.std(axis=0),
        len(errors),
    )


class PhaseSplit(NamedTuple):
    """The end of the ballistic phase on normalised time, and the amplitude covered by then.

    ``method`` names the rule that found it: ``"speed-sd minimum"`` or ``"speed below 10 %"``,
    or says why there is none (``"refused: ..."`` when the rule would place it after the median
    motion has ended; both fractions are then NaN). ``motion_end_fraction`` is the normalised
    time at which the median motion ends (its error first within ``MOTION_END_ERROR``).
    """

    time_fraction: float
    amplitude_fraction: float
    method: str
    motion_end_fraction: float = math.nan


#: Moving-average width (grid points) applied to the speed sd before looking for its minimum.
SPLIT_SMOOTHING = 5
#: Share of the sd's range above its minimum still counted as the minimum (flat stretches).
SPLIT_PLATEAU_SHARE = 0.02
#: A speed-sd minimum only splits the phases once the median speed is below this share of its peak.
SPLIT_MAX_SPEED_SHARE = 0.25
#: An adjustment bump of the speed sd counts when it rises this share of the sd's range above
#: the trough before it.
SPLIT_BUMP_SHARE = 0.1
#: Fallback rule: the ballistic phase ends when the median speed falls below this share of its peak.
SPLIT_FALLBACK_SPEED_SHARE = 0.1
#: The median motion has ended once its normalised error is within this share of the amplitude:
#: a split found at or after that point is refused (there is no adjustment phase left to split
#: off; the effector is at rest while the robot catches up).
MOTION_END_ERROR = 0.02


def phase_split(summary: ProfileSummary) -> PhaseSplit:
    """Split a normalised movement into its ballistic and adjustment phases.

    Method (after the paper, which reads it from the sd of the velocity and takes "the lowest
    value of the standard deviation curve ... at the end of the ballistic motion"): the
    corrective sub-movements are what makes the speed vary between targets, and between the
    primary and the corrective sub-movements every target slows down, so the across-target sd
    of the normalised speed dips there. On that sd (smoothed over ``SPLIT_SMOOTHING`` points):
    once the median speed has fallen to ``SPLIT_MAX_SPEED_SHARE`` of its peak (the primary
    movement ending), the split is the sd's lowest value before the top of the adjustment
    phase's bump (its maximum from there to 95 % of the time), provided that bump rises at
    least ``SPLIT_BUMP_SHARE`` of the sd's range above it. Without such a bump, starting
    at the peak of the median speed: climb to the sd's next local maximum, then descend to its
    first local minimum, or to where it first comes within ``SPLIT_PLATEAU_SHARE`` of its range
    above its lowest value (a flat stretch: every target at rest); a minimum where the median
    speed is still above ``SPLIT_MAX_SPEED_SHARE`` of its peak is passed over (targets of
    different durations crossing). That point, searched up to 95 % of the time, is the split.
    When the search reaches 95 % without finding one, the split falls back to the first time
    after the peak at which the median speed drops below ``SPLIT_FALLBACK_SPEED_SHARE`` of its
    peak. The amplitude fraction is ``1 - median error`` at
    the split. A split at or after the end of the median motion (its error first within
    ``MOTION_END_ERROR``) is refused: both fractions NaN, ``method`` says where each lay.
    """
    grid = summary.grid
    if summary.n_targets == 0 or not np.all(np.isfinite(summary.speed_median)):
        return PhaseSplit(math.nan, math.nan, "no profiles", math.nan)
    n = len(grid)
    i_peak = int(np.argmax(summary.speed_median))
    i_end = int(np.searchsorted(grid, 0.95))
    kernel = np.ones(SPLIT_SMOOTHING) / SPLIT_SMOOTHING
    pad = SPLIT_SMOOTHING // 2
    sd = np.convolve(np.pad(summary.speed_sd, pad, mode="edge"), kernel, mode="valid")[:n]
    method = "speed-sd minimum"
    i_split = -1
    slow = SPLIT_MAX_SPEED_SHARE * summary.speed_median[i_peak]
    # The paper's rule: the lowest value of the speed sd at the end of the ballistic motion,
    # i.e. its minimum between the end of the primary movement (the median speed down to
    # SPLIT_MAX_SPEED_SHARE of its peak) and the top of the adjustment sub-movements' bump.
    slowed = np.flatnonzero(summary.speed_median[i_peak : i_end + 1] <= slow)
    if len(slowed) and i_end - (i_peak + int(slowed[0])) >= 2:
        i_slow = i_peak + int(slowed[0])
        i_top = i_slow + int(np.argmax(sd[i_slow : i_end + 1]))
        i_low = i_slow + int(np.argmin(sd[i_slow : i_top + 1]))
        span = float(sd[i_peak : i_end + 1].max() - sd[i_peak : i_end + 1].min())
        if i_low < i_top and sd[i_top] - sd[i_low] > SPLIT_BUMP_SHARE * span:
            i_split = i_low
    if i_split < 0 and i_end - i_peak >= 3:
        window = sd[i_peak : i_end + 1]
        floor = window.min() + SPLIT_PLATEAU_SHARE * (window.max() - window.min())
        i = i_peak
        while i < i_end:
            while i < i_end and sd[i + 1] > sd[i]:  # the sd may peak a little after the speed
                i += 1
            while i < i_end and sd[i + 1] <= sd[i] and sd[i] > floor:
                i += 1
            # A dip while the median movement is still fast is targets of different durations
            # crossing, not the pause between sub-movements: keep looking.
            if i < i_end and (sd[i] <= floor or summary.speed_median[i] <= slow):
                i_split = i
                break
    if i_split < 0:
        method = "speed below 10 %"
        peak = summary.speed_median[i_peak]
        after = np.flatnonzero(summary.speed_median[i_peak:] < SPLIT_FALLBACK_SPEED_SHARE * peak)
        i_split = i_peak + int(after[0]) if len(after) else n - 1
    ended = np.flatnonzero(summary.error_median[i_peak:] <= MOTION_END_ERROR)
    i_motion_end = i_peak + int(ended[0]) if len(ended) else n - 1
    motion_end = float(grid[i_motion_end])
    if i_split >= i_motion_end:
        return PhaseSplit(
            math.nan,
            math.nan,
            f"refused: the {method} rule lands at {grid[i_split]:.0%} of the time, at or after "
            f"the end of the median motion ({motion_end:.0%}, within "
            f"{MOTION_END_ERROR:.0%} of the target): no adjustment phase to split off",
            motion_end,
        )
    return PhaseSplit(
        float(grid[i_split]), float(1.0 - summary.error_median[i_split]), method, motion_end
    )


class CoordinationCurve(NamedTuple):
    """Ballistic-phase spatial coordination: normalised position (x) and rotation (y) errors."""

    position: FloatArray
    rotation: FloatArray
    n_targets: int


def ballistic_cut(rows: FloatArray, split_time: float, n_points: int) -> FloatArray:
    """Profile rows (on the full-movement grid) cut at ``split_time``, resampled on ``n_points``
    points of ``[0, split_time]`` and renormalised 1 -> 0 on that phase (NaN rows: no motion)."""
    rows = np.atleast_2d(np.asarray(rows, dtype=np.float64))
    grid = profile_grid(rows.shape[1])
    ballistic = np.linspace(0.0, split_time, n_points)
    # Linear interpolation of every row at once: the grid is shared.
    idx = np.clip(np.searchsorted(grid, ballistic, side="right") - 1, 0, len(grid) - 2)
    w = (ballistic - grid[idx]) / (grid[idx + 1] - grid[idx])
    values = rows[:, idx] * (1.0 - w) + rows[:, idx + 1] * w
    start, end = values[:, :1], values[:, -1:]
    span = start - end
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (values - end) / span
    out[np.abs(span[:, 0]) < 1e-9] = math.nan
    return out


class BallisticProfile(NamedTuple):
    """Median and quartiles across targets of the ballistic phase renormalised in time and
    amplitude: error 1 -> 0 and speed ``-d e / d s`` on ``grid`` (ballistic time 0 -> 1).
    Quartiles, not sd: a target whose error barely changes in the phase is renormalised by a
    tiny span, and one such target would dominate an sd."""

    grid: FloatArray
    error_median: FloatArray
    error_q25: FloatArray
    error_q75: FloatArray
    speed_median: FloatArray
    speed_q25: FloatArray
    speed_q75: FloatArray
    n_targets: int


def ballistic_profile(
    profiles: FloatArray, split_time: float, n_points: int = COORDINATION_POINTS
) -> BallisticProfile:
    """The ballistic phase of ``profiles`` (rows on the full grid) as :class:`BallisticProfile`."""
    grid = np.linspace(0.0, 1.0, n_points)
    nan = np.full(n_points, math.nan)
    profiles = np.atleast_2d(np.asarray(profiles, dtype=np.float64))
    if not (np.isfinite(split_time) and split_time > 0) or profiles.shape[0] == 0:
        return BallisticProfile(grid, nan, nan, nan, nan, nan, nan, 0)
    rows = ballistic_cut(profiles[np.all(np.isfinite(profiles), axis=1)], split_time, n_points)
    rows = rows[np.all(np.isfinite(rows), axis=1)]
    if len(rows) == 0:
        return BallisticProfile(grid, nan, nan, nan, nan, nan, nan, 0)
    speeds = -np.gradient(rows, grid, axis=1)
    e25, e50, e75 = np.percentile(rows, [25, 50, 75], axis=0)
    s25, s50, s75 = np.percentile(speeds, [25, 50, 75], axis=0)
    return BallisticProfile(grid, e50, e25, e75, s50, s25, s75, len(rows))


def coordination_side(curve: CoordinationCurve) -> float:
    """Mean of ``rotation - position`` along a coordination curve: > 0 above ``y = x`` (the
    rotation error lags the position error), < 0 below; NaN for an empty curve."""
    if curve.n_targets == 0:
        return math.nan
    return float(np.mean(curve.rotation - curve.position))


def coordination_curve(
    position_profiles: FloatArray,
    rotation_profiles: FloatArray,
    split_time: float,
    n_points: int = COORDINATION_POINTS,
) -> CoordinationCurve:
    """Median normalised rotation error against position error during the ballistic phase.

    Each target's profiles (rows on the full-movement grid) are cut at ``split_time``,
    resampled on ``n_points`` points of ``[0, split_time]`` and renormalised in amplitude on that
    phase (1 at the start, 0 at the end of the ballistic phase). The curve is the median across
    targets, at each ballistic time, of the position error (x) and of the rotation error (y);
    targets lacking either profile are left out.
    """
    position_profiles = np.atleast_2d(np.asarray(position_profiles, dtype=np.float64))
    rotation_profiles = np.atleast_2d(np.asarray(rotation_profiles, dtype=np.float64))
    nan = np.full(n_points, math.nan)
    if not (np.isfinite(split_time) and split_time > 0):
        return CoordinationCurve(nan, nan.copy(), 0)
    keep = np.all(np.isfinite(position_profiles), axis=1) & np.all(
        np.isfinite(rotation_profiles), axis=1
    )
    if not keep.any():
        return CoordinationCurve(nan, nan.copy(), 0)
    pos = ballistic_cut(position_profiles[keep], split_time, n_points)
    rot = ballistic_cut(rotation_profiles[keep], split_time, n_points)
    valid = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(rot), axis=1)
    if not valid.any():
        return CoordinationCurve(nan, nan.copy(), 0)
    return CoordinationCurve(
        np.median(pos[valid], axis=0), np.median(rot[valid], axis=0), int(valid.sum())
    )


def median_curve(curves: list[CoordinationCurve]) -> CoordinationCurve:
    """Pointwise median of per-participant coordination curves (empty ones ignored)."""
    usable = [c for c in curves if c.n_targets > 0]
    if not usable:
        nan = np.full(COORDINATION_POINTS, math.nan)
        return CoordinationCurve(nan, nan.copy(), 0)
    return CoordinationCurve(
        np.median(np.stack([c.position for c in usable]), axis=0),
        np.median(np.stack([c.rotation for c in usable]), axis=0),
        sum(c.n_targets for c in usable),
    )
