"""Synthetic studies with known answers, for the analysis tests and the report benchmark.

Each target's motion is built in closed form so its metrics are known exactly:

* the desired effector follows a minimum-jerk progress ``s(t)`` from its start pose to
  ``1 + a`` times the way to the target in ``move_s`` seconds, then back to the target in
  ``back_s`` seconds (``a``: the overshoot ratio, separately for translation and rotation);
  rotations are ``R0 exp(s * w*)`` with ``w* = log(R0^T R*)``, so the progress along the
  approach axis is exactly ``s * theta0``;
* the robot effector closes its error to the target exponentially, ``e(t) = e0 exp(-k t)``
  (``k`` drawn per target around 0.5 1/s), so its 80 % response time is ``ln(5) / k`` in both
  translation and rotation;
* the target is reached when both errors are within the tolerance, plus the dwell (the paper's
  2 cm, 10 deg and 1 s unless told others, which the sessions store as a real session does);
* the hand is the desired effector shifted by a constant offset (same orientation).

Poses are in W, position (m) + wxyz quaternion; times in seconds on the session clock. The file
is written through :class:`app.data.storage.Recorder` (and :class:`app.data.storage.Store` for the
questionnaires); ``bulk_samples=True`` inserts the samples with one ``executemany`` per trial
instead, for benchmark-sized studies.
"""

from __future__ import annotations

import math
import sqlite3
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pandas as pd
from tqdm import tqdm

from app.analysis.metrics import (
    DWELL_S,
    TOLERANCE_ANGLE_DEG,
    TOLERANCE_ANGLE_RAD,
    TOLERANCE_POSITION_M,
    quat_from_rotvec,
    quat_multiply,
    rotvec_between,
)
from app.experiment.targets import fibonacci_sphere

FloatArray = npt.NDArray[np.float64]

CENTRE_M = np.array([0.45, 0.0, 0.35])
CENTRE_WXYZ = np.array([0.0, 1.0, 0.0, 0.0])  # effector pointing down
HAND_OFFSET_M = np.array([-0.45, 0.0, 0.0])
ROBOT_GAIN = 0.5
#: Trial numbers 1..7 of a mode; 4 and 6 without feedback (the protocol).
TRIAL_NUMBERS = (1, 2, 3, 4, 5, 6, 7)
NO_FEEDBACK_TRIALS = (4, 6)


def min_jerk(x: FloatArray) -> FloatArray:
    """Minimum-jerk progress 0 -> 1 over x in [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(x**3 * (10.0 - 15.0 * x + 6.0 * x * x), dtype=np.float64)


def overshoot_progress(tau: FloatArray, ratio: float, move_s: float, back_s: float) -> FloatArray:
    """Progress towards the target: 0 -> 1 + ratio in move_s, back to 1 in back_s, then 1."""
    forward = (1.0 + ratio) * min_jerk(tau / move_s)
    back = (1.0 + ratio) - ratio * min_jerk((tau - move_s) / back_s)
    return np.where(tau < move_s, forward, back)


@dataclass(frozen=True)
class TargetMotion:
    """The parameters of one synthetic target and its known metrics."""

    t_shown: float
    t_reached: float
    p0: FloatArray
    q0: FloatArray
    p_target: FloatArray
    q_target: FloatArray
    ratio_position: float
    ratio_angle: float
    move_s: float
    back_s: float
    robot_gain: float = ROBOT_GAIN
    #: the success tolerances the target was reached with (its known metrics use them).
    tolerance_m: float = TOLERANCE_POSITION_M
    tolerance_rad: float = TOLERANCE_ANGLE_RAD

    @property
    def initial_distance_m(self) -> float:
        return float(np.linalg.norm(self.p_target - self.p0))

    @property
    def initial_angle_rad(self) -> float:
        return float(np.linalg.norm(rotvec_between(self.q0, self.q_target)))

    def known(self, rate_hz: float | None = None) -> dict[str, float]:
        """The metrics this target must give (definitions in app.analysis.metrics), logged at
        ``rate_hz`` (None: continuously; the window then ends at ``t_reached`` itself)."""
        d0, th0 = self.initial_distance_m, self.initial_angle_rad

        def pct(ratio: float, size: float, tol: float) -> float:
            return math.nan if size <= tol else max(0.0, ratio * size - tol) / size * 100.0

        # The robot's 80 % response, NaN when it falls after the window's last sample: a
        # tolerance wider than a fifth of the initial error can end it first (the paper's 2 cm
        # of 15 cm, and its 1 s dwell, never do).
        response = math.log(5.0) / self.robot_gain
        window = self.t_reached - self.t_shown
        if rate_hz is not None:
            window = (self.n_samples(rate_hz) - 1) / rate_hz
        timed = response <= window
        return {
            "time_s": self.t_reached - self.t_shown,
            "overshoot_position_pct": pct(self.ratio_position, d0, self.tolerance_m),
            "overshoot_angle_pct": pct(self.ratio_angle, th0, self.tolerance_rad),
            "response80_robot_position_s": (
                response if d0 > self.tolerance_m and timed else math.nan
            ),
            "response80_robot_angle_s": (
                response if th0 > self.tolerance_rad and timed else math.nan
            ),
        }

    def n_samples(self, rate_hz: float) -> int:
        """Samples logged at ``rate_hz`` from ``t_shown`` to ``t_reached`` (both included)."""
        return math.floor((self.t_reached - self.t_shown) * rate_hz + 1e-9) + 1

    def samples(self, rate_hz: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Sample times and the hand, desired and robot poses (N, 7) in W."""
        tau = np.arange(self.n_samples(rate_hz)) / rate_hz
        w_target = rotvec_between(self.q0, self.q_target)
        dp = self.p_target - self.p0
        s_p = overshoot_progress(tau, self.ratio_position, self.move_s, self.back_s)
        s_r = overshoot_progress(tau, self.ratio_angle, self.move_s, self.back_s)
        des_p = self.p0 + s_p[:, None] * dp
        des_q = quat_multiply(self.q0, quat_from_rotvec(s_r[:, None] * w_target))
        decay = np.exp(-self.robot_gain * tau)
        rob_p = self.p_target - decay[:, None] * dp
        rob_q = quat_multiply(self.q0, quat_from_rotvec((1.0 - decay)[:, None] * w_target))
        des = np.hstack((des_p, des_q))
        rob = np.hstack((rob_p, rob_q))
        hand = des.copy()
        hand[:, :3] += HAND_OFFSET_M
        return self.t_shown + tau, hand, des, rob


def target_poses(n_targets: int, seed: int) -> tuple[list[str], FloatArray, FloatArray]:
    """Kinds and effector target poses: even indices outer (15 cm, 0-45 deg), odd the centre."""
    rng = np.random.default_rng(seed)
    n_outer = (n_targets + 1) // 2
    directions = fibonacci_sphere(max(n_outer, 1))
    kinds, positions, quats = [], [], []
    for k in range(n_targets):
        if k % 2 == 0:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = rng.uniform(0.0, math.radians(45.0))
            kinds.append("outer")
            positions.append(CENTRE_M + 0.15 * directions[k // 2])
            quats.append(quat_multiply(CENTRE_WXYZ, quat_from_rotvec(axis * angle)))
        else:
            kinds.append("centre")
            positions.append(CENTRE_M.copy())
            quats.append(CENTRE_WXYZ.copy())
    return kinds, np.array(positions), np.array(quats)


def trial_motions(
    kinds: Sequence[str],
    positions: FloatArray,
    quats: FloatArray,
    rng: np.random.Generator,
    t_start: float,
    tolerance_m: float = TOLERANCE_POSITION_M,
    tolerance_rad: float = TOLERANCE_ANGLE_RAD,
    dwell_s: float = DWELL_S,
) -> list[TargetMotion]:
    """One trial's targets, one after the other, starting from the centre pose at ``t_start``;
    each is reached once the robot is within both tolerances, plus ``dwell_s``."""
    motions = []
    p0, q0, t = CENTRE_M.copy(), CENTRE_WXYZ.copy(), t_start
    for k in range(len(kinds)):
        p_target, q_target = positions[k], quats[k]
        d0 = float(np.linalg.norm(p_target - p0))
        th0 = float(np.linalg.norm(rotvec_between(q0, q_target)))
        gain = float(rng.uniform(0.8, 1.2)) * ROBOT_GAIN
        settle = max(
            math.log(max(d0, 1e-9) / tolerance_m) / gain,
            math.log(max(th0, 1e-9) / tolerance_rad) / gain,
            0.0,
        )
        motion = TargetMotion(
            t_shown=t,
            t_reached=t + settle + dwell_s,
            p0=p0,
            q0=q0,
            p_target=p_target,
            q_target=q_target,
            ratio_position=float(rng.uniform(0.0, 0.4)),
            ratio_angle=float(rng.uniform(0.0, 0.4)),
            move_s=float(rng.uniform(0.6, 1.2)),
            back_s=float(rng.uniform(0.3, 0.8)),
            robot_gain=gain,
            tolerance_m=tolerance_m,
            tolerance_rad=tolerance_rad,
        )
        motions.append(motion)
        p0, q0, t = p_target, q_target, motion.t_reached
    return motions


@dataclass(frozen=True)
class SyntheticStudy:
    """What was written: the file and one row of known metrics per target."""

    path: Path
    known: pd.DataFrame  # participant, mode, trial_number, feedback, target_index, kind, metrics
    n_samples: int


_SAMPLE_INSERT = (
    "INSERT INTO samples(trial_id, t, target_index, feedback, mode, "
    + ", ".join(
        f"{p}_{c}"
        for p in ("hand", "des", "rob")
        for c in ("px", "py", "pz", "qw", "qx", "qy", "qz")
    )
    + ", q) VALUES ("
    + ", ".join("?" * 27)
    + ")"
)


def _sample_rows(
    trial_id: int,
    target_index: int,
    feedback: bool,
    mode: str,
    t: FloatArray,
    hand: FloatArray,
    des: FloatArray,
    rob: FloatArray,
    q_blob: bytes,
) -> Iterator[tuple[object, ...]]:
    values = np.hstack((t[:, None], hand, des, rob)).tolist()
    fb = int(feedback)
    for v in values:
        yield (trial_id, v[0], target_index, fb, mode, *v[1:], q_blob)


def write_synthetic_study(
    path: str | Path,
    participants: int = 2,
    trial_numbers: Sequence[int] = TRIAL_NUMBERS,
    targets_per_trial: int = 30,
    sample_rate_hz: float = 100.0,
    seed: int = 0,
    questionnaires: bool = True,
    bulk_samples: bool = False,
    progress: bool = False,
    position_tolerance_m: float = TOLERANCE_POSITION_M,
    angle_tolerance_deg: float = TOLERANCE_ANGLE_DEG,
    dwell_s: float = DWELL_S,
    first_index: int = 0,
) -> SyntheticStudy:
    """Write a synthetic study (schema version 1) and return its known per-target metrics.

    Every participant does both modes (direct first for even indices) with ``trial_numbers``;
    trials 4 and 6 have no feedback. Questionnaire answers are random integers in -3..3 (four
    per participant) when ``questionnaires`` is true. The targets are reached with the success
    rule ``position_tolerance_m``, ``angle_tolerance_deg``, ``dwell_s``, stored in each
    session's ``config_json`` under a real session's keys. ``first_index``: the participants'
    first index (labels from ``S{first_index + 1:02d}``), to add participants to an existing
    file.
    """
    from app.data.storage import Recorder, Store  # the writer is optional for the reading side

    path = Path(path)
    rng = np.random.default_rng(seed)
    kinds, positions, quats = target_poses(targets_per_trial, seed)
    q_blob = np.zeros(7, dtype="<f8").tobytes()
    known_rows: list[dict[str, object]] = []
    n_samples = 0
    bulk: list[tuple[int, int, bool, str, TargetMotion]] = []
    # SessionConfig's names for the rule: the report reads them as a real session's.
    rule = {
        "position_tolerance_m": position_tolerance_m,
        "angle_tolerance_deg": angle_tolerance_deg,
        "dwell_s": dwell_s,
    }
    tolerance_rad = math.radians(angle_tolerance_deg)
    recorder = Recorder(path)
    try:
        for p in tqdm(range(participants), desc="synthetic study", disable=not progress):
            index = first_index + p
            label = f"S{index + 1:02d}"
            participant_id = recorder.ensure_participant(label, index, simulated=True)
            session_id = recorder.create_session(
                participant_id, "gen3", 0.45, 0.01, sample_rate_hz, seed=seed, config=rule
            )
            modes = ("direct", "wand") if index % 2 == 0 else ("wand", "direct")
            t = 0.0
            for mode in modes:
                for number in trial_numbers:
                    feedback = number not in NO_FEEDBACK_TRIALS
                    trial_id = recorder.start_trial(session_id, mode, number, feedback, t)
                    hand_targets = np.hstack((positions + HAND_OFFSET_M, quats))
                    eff_targets = np.hstack((positions, quats))
                    recorder.add_targets(
                        trial_id,
                        [
                            (k, kinds[k], hand_targets[k], eff_targets[k])
                            for k in range(targets_per_trial)
                        ],
                    )
                    motions = trial_motions(
                        kinds,
                        positions,
                        quats,
                        rng,
                        t,
                        position_tolerance_m,
                        tolerance_rad,
                        dwell_s,
                    )
                    for k, motion in enumerate(motions):
                        recorder.target_shown(trial_id, k, motion.t_shown)
                        if bulk_samples:
                            bulk.append((trial_id, k, feedback, mode, motion))
                            n_samples += motion.n_samples(sample_rate_hz)
                        else:
                            ts, hand, des, rob = motion.samples(sample_rate_hz)
                            for i in range(len(ts)):
                                recorder.sample(
                                    trial_id,
                                    ts[i],
                                    k,
                                    feedback,
                                    mode,
                                    hand[i],
                                    des[i],
                                    rob[i],
                                    np.zeros(7),
                                )
                            n_samples += len(ts)
                        recorder.target_reached(trial_id, k, motion.t_reached)
                        known_rows.append(
                            {
                                "participant": label,
                                "mode": mode,
                                "trial_number": number,
                                "feedback": feedback,
                                "target_index": k,
                                "kind": kinds[k],
                                **motion.known(sample_rate_hz),
                            }
                        )
                        t = motion.t_reached
                    recorder.end_trial(trial_id, t, completed=True)
                    t += 5.0
            recorder.end_session(session_id)
    finally:
        recorder.close()
    if bulk:
        conn = sqlite3.connect(path)
        try:
            for trial_id, k, feedback, mode, motion in tqdm(
                bulk, desc="samples", disable=not progress
            ):
                ts, hand, des, rob = motion.samples(sample_rate_hz)
                conn.executemany(
                    _SAMPLE_INSERT,
                    _sample_rows(trial_id, k, feedback, mode, ts, hand, des, rob, q_blob),
                )
            conn.commit()
        finally:
            conn.close()
    if questionnaires:
        with Store(path) as store:
            for p in range(participants):
                pid = store.participant(f"S{first_index + p + 1:02d}").id
                for mode in ("direct", "wand"):
                    for feedback in (True, False):
                        answers = [int(v) for v in rng.integers(-3, 4, size=6)]
                        store.add_questionnaire(pid, mode, feedback, answers)
    return SyntheticStudy(path, pd.DataFrame(known_rows), n_samples)
