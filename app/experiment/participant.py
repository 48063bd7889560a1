"""A simulated participant: a person doing the task from what the view shows.

The model (all poses in W, metres; rotations about the palm, expressed in W), after the
motor-control literature: a reach is a ballistic primary movement followed by corrective
sub-movements (Woodworth 1899; Meyer et al. 1988, the optimised sub-movement model), each a
minimum-jerk profile (Flash & Hogan 1985) whose duration follows Fitts' law (Fitts 1954), with
end-point variability proportional to the amplitude (Schmidt et al. 1979); translation and
rotation are planned together but each with its own time course (Torres & Zipser 2004, the
paper's reference for the coordination analysis). The paper itself cites only Torres & Zipser
for motor control; the rest is the standard account its "ballistic / adjust" reading rests on.

- Perception: the participant looks at the headset view
  (:meth:`app.experiment.session.Session.view`) ``perception_rate_hz`` times a second and acts
  on what it saw ``visual_delay_s`` ago (the red/green target, the magenta robot effector, and
  the blue desired effector only while the feedback is shown); the delay counts from the time
  the view shows (the last tick's).
- Internal model: the hand pose that would put the desired effector on the target is
  ``mapping.hand_for(target)``, misjudged by a per-target bias (``model_error_*``).
- Ballistic (primary) movement: ``reaction_time_s`` after a new target appears, a minimum-jerk
  movement towards the (misjudged) hand goal with an amplitude gain drawn per target and per
  component around ``ballistic_fraction`` (sd ``reach_gain_sd``, 2.5 times that for the rotation,
  :data:`ROTATION_GAIN_SD`): mostly short of the goal, sometimes past it. Its translation lasts
  ``pacing * (a + b log2(1 + D / W))`` (Fitts, slowed to the slow robot: operators of a
  sluggish or delayed manipulator slow down and "move and wait", Sheridan & Ferrell 1963; slow
  enough that the robot, k = 0.5 1/s, follows the primary closely and the primary fills about
  half of a target's time, as in the paper), its rotation ``rotation_timing`` times that (it
  ends a little earlier), with end-point noise.
- Corrections: ``correction_delay_s`` after a movement ends, if the error it sees is above its
  satisfaction threshold, a smaller minimum-jerk movement by ``gain`` times that error (mapped
  into hand space through the mapping). With the feedback the error is the blue cube's; without
  it only the robot's delayed effector is visible: the participant waits until it slows below
  ``settle_speed_*``, then extrapolates it ``lag_prediction_s`` ahead from its visible speed --
  far shorter than the robot's real 2 s time constant (k = 0.5 1/s), so it over-corrects, the
  robot overshoots and the target takes longer.
- Learning across trials (:class:`TrialPlan`, from what the participant is told and sees: it
  counts the trials of each mode and those without feedback): trial 1 as above; trial 2, told
  the targets repeat, over-reaches (``repeat_overreach`` added to the gain) with
  :data:`REPEAT_NOISE` times the end-point noise; from trial 3 careful again
  (:data:`PRACTISED_NOISE`); without feedback the primary movement has no online guidance
  (:data:`NO_FEEDBACK_NOISE`, less on the second such trial) and, on the second trial without
  feedback of a mode, the robot's lag is predicted ``lag_learning`` times further ahead.
- No deadlock: while a target is not reached the participant keeps checking; after
  ``patience_s`` without success it corrects anyway and tightens its threshold. A correction
  that would take the hand beyond ``TRUST_RADIUS_M`` / ``TRUST_ANGLE_RAD`` of where it believes
  the hand belongs while the robot does not follow (stuck at a joint limit or a singularity;
  without feedback the corrections would otherwise wind up without bound), or twice that far
  in any case, is replaced by a retreat: the hand goes back to the start point, waits
  ``RETREAT_WAIT_S`` and makes a new ballistic movement.

The hybrid mappings (:mod:`app.experiment.mapping`):

- Scaled Direct is a position mapping like Direct and Wand: the same sub-movements, aimed at
  ``mapping.hand_for(target)``, which divides the effector's displacement by the gains (a hand
  movement of 7.5 cm for a 15 cm target at gain 2). Corrections go through ``hand_for`` as well,
  so they are scaled down in the same way.
- Velocity (rate control) is steered, not reached for: at each look the participant wants the
  effector it sees (the blue desired one with the feedback, else the robot's, extrapolated
  ``lag_prediction_s`` ahead as above) to close its remaining error ``E = inv(T_seen) T_target``
  at ``rate_gain`` (1/s, a P-controller: the body twist ``rate_gain * log6(E)``; without the
  feedback ``rate_gain_robot``, lower, because the robot it steers on lags the desired pose by
  its own 2 s time constant), and holds its hand where the mapping commands that twist: the
  displacement from the anchor ``twist / gain`` plus the deadband, in the twist's direction
  (:meth:`app.experiment.mapping.VelocityMapping.twist_for` inverted), at most
  ``RATE_MAX_HAND_M`` / ``RATE_MAX_HAND_RAD`` from the anchor (an arm's comfortable push). When
  the error it sees is within its satisfaction threshold, or the target is green, it brings the
  hand back to the anchor (inside the deadband: the effector holds still). The hand follows that
  goal with the first-order lag ``RATE_HAND_TIME_CONSTANT_S`` and end-point noise proportional
  to the push; it starts ``reaction_time_s`` after a new target appears. After ``patience_s``
  with the target not reached and the robot at rest, it steers on the robot's effector even with
  the feedback shown, with a tighter threshold (the robot may stop short of the desired pose).

Sources of the parameters (ranges drawn per participant in :meth:`ParticipantParams.from_seed`;
"paper" = /work/shared/paper.tex, "fidelity" = the row of ``benchmarks/fidelity.py`` it is
calibrated to):

======================== ================ ====================================================
parameter                range            source
======================== ================ ====================================================
reaction_time_s          0.22-0.32 s      simple visual reaction times (Luce 1986)
correction_delay_s       0.15-0.25 s      visual feedback loop time (Keele & Posner 1968;
                                          Elliott et al. 2010: 100-200 ms)
visual_delay_s           0.08-0.12 s      retina-to-cortex latency (~100 ms)
ballistic_fraction       0.85-0.95        paper: ballistic 80-95 % of the amplitude; primary
                                          movements undershoot (Elliott et al. 2010)
fitts_a_s, fitts_b_s     0.15-0.25, 0.12- Fitts' law constants of arm reaches (MacKenzie 1992)
                         0.18 s/bit
endpoint_noise           4-8 % of D       Schmidt et al. 1979 (sd proportional to amplitude)
endpoint_noise_floor_*   0.5-1.5 mm,      hand tremor / tracking floor
                         0.3-0.8 deg
model_error_*            5-12 mm,         misjudging the mapping's hand goal; calibrated to
                         0.5-1.5 deg      the need for corrections (paper: adjust phase) and,
                                          for the angle, to the ballistic phase's share of the
                                          rotation amplitude (paper: 80-95 %; fidelity
                                          "ballistic phase ... angle": 1.5-4 deg gave 78 %,
                                          1-2.5 deg 79-82 %, 0.5-1.5 deg 82-84 %)
gain_feedback/robot      0.75-0.95        corrections undershoot like primaries
lag_prediction_s         0.05-0.2 s       calibrated: overshoot without feedback (paper:
                                          higher without, fig. overshoots) and time higher
                                          without feedback (fidelity: 0.1-0.35 s with the paced
                                          primary gave Direct x1.02 at 20 participants: the
                                          robot follows a slow primary closely, so a longer
                                          prediction over-corrects too little)
satisfied_fraction       0.35-0.55        aims inside the tolerance
patience_s               2-3 s            no deadlock (not in the paper)
settle_speed_*           6-12 cm/s,       waits for the robot to slow before judging it (3-6
                         12-24 deg/s      cm/s, nearly at rest, tried: fewer over-corrections,
                                          and trials without feedback became faster than with,
                                          x0.91 Direct, fidelity "higher without feedback")
pacing                   5.6-6.8          calibrated: ballistic ~50 % of the time (paper,
                                          Results "End effector Motion"; fidelity "ballistic
                                          phase": 3.8-4.6 gave 31-37 %, 5.3-6.4 gave 37-46 %,
                                          6.1-7.4 gave 40-49 %); Sheridan & Ferrell 1963
rotation_timing          0.90-0.98        calibrated: hand coordination slightly below y = x
                                          (paper, Discussion), and the rotation's ballistic
                                          phase as long as the translation's (paper: "consistent
                                          across" components; 0.85-0.95 put the Wand angle's
                                          split 7 points before its position's); Torres &
                                          Zipser 2004
reach_gain_sd            0.05-0.08        calibrated: overshoot present with feedback, within
                                          ~10 % (paper, Discussion)
repeat_overreach         0.10-0.18        calibrated: overshoot spike at trial 2, drop at 3
                                          (paper, Results "Overshoot", Discussion)
lag_learning             1.3-1.8          calibrated: trial 6 overshoot below trial 4 (paper)
rate_gain                1.0-1.5 1/s      rate control (not in the paper; RATE_GAIN_RANGE): the
                                          closing rate aimed for on an integrating tool, low
                                          enough that the loop with the 0.1 s visual delay and
                                          the hand's 0.15 s lag does not oscillate
rate_gain_robot          0.25-0.4 1/s     steering on the lagging robot (k = 0.5 1/s) makes the
                                          loop second order: a gain below k keeps it damped
                                          (RATE_GAIN_ROBOT_RANGE)
REPEAT_NOISE etc.        constants        see their comments below
======================== ================ ====================================================

It drives the session only through :meth:`app.experiment.session.Session.submit_hand_pose` (at
``submit_rate_hz``, like a tracker) and reads only :meth:`app.experiment.session.Session.view`.
Random draws come from a generator per (participant seed, trial, target), so the control period
changes the timing of a decision by at most one tick, never the random numbers it uses.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.experiment.mapping import Mode, VelocityMapping
from app.experiment.session import RUNNING_STATES, HeadsetView, Session, SessionState

FloatArray = npt.NDArray[np.float64]

#: Metres per radian when a rotation and a translation are summed into one movement size.
RADIUS_FOR_ANGLE_M = 0.1
#: How far from where it believes the hand must be (``mapping.hand_for(target)``) a participant
#: lets corrections take its hand before it concludes the robot is stuck, backs off and retries.
TRUST_RADIUS_M = 0.10
TRUST_ANGLE_RAD = math.radians(40.0)
#: A retreat goes this fraction of the way back to the start point (all of it: the centre pose
#: is well conditioned), then waits this long.
RETREAT_FRACTION = 1.0
RETREAT_WAIT_S = 1.5
#: Rate control (the velocity mapping, see the module docstring): the range of the closing rate
#: a participant aims for when steering the desired effector it sees (1/s), and when steering
#: the robot's lagging effector (the feedback hidden).
RATE_GAIN_RANGE = (1.0, 1.5)
RATE_GAIN_ROBOT_RANGE = (0.25, 0.4)
#: How far from the anchor the hand is pushed at most, m and rad.
RATE_MAX_HAND_M = 0.15
RATE_MAX_HAND_RAD = math.radians(60.0)
#: The hand follows its rate-control goal with this first-order time constant, s.
RATE_HAND_TIME_CONSTANT_S = 0.15


@dataclass(frozen=True)
class ParticipantParams:
    """One simulated participant's motor and perceptual parameters (seconds, metres, rad)."""

    reaction_time_s: float
    correction_delay_s: float
    visual_delay_s: float
    ballistic_fraction: float
    fitts_a_s: float
    fitts_b_s: float
    endpoint_noise: float
    endpoint_noise_floor_m: float
    endpoint_noise_floor_rad: float
    model_error_m: float
    model_error_rad: float
    gain_feedback: float
    gain_robot: float
    lag_prediction_s: float
    satisfied_fraction: float
    patience_s: float
    settle_speed_mps: float
    settle_speed_rps: float
    pacing: float = 1.0
    rotation_timing: float = 1.0
    reach_gain_sd: float = 0.0
    repeat_overreach: float = 0.0
    lag_learning: float = 1.0
    rate_gain: float = 1.2
    rate_gain_robot: float = 0.3
    perception_rate_hz: float = 30.0
    submit_rate_hz: float = 240.0

    @classmethod
    def from_seed(cls, seed: int) -> ParticipantParams:
        """Parameters drawn for participant ``seed`` (different seeds: different people)."""
        rng = np.random.default_rng([0x5EED, seed])

        def u(lo: float, hi: float) -> float:
            return float(rng.uniform(lo, hi))

        return cls(
            reaction_time_s=u(0.22, 0.32),
            correction_delay_s=u(0.15, 0.25),
            visual_delay_s=u(0.08, 0.12),
            ballistic_fraction=u(0.85, 0.95),
            fitts_a_s=u(0.15, 0.25),
            fitts_b_s=u(0.12, 0.18),
            endpoint_noise=u(0.04, 0.08),
            endpoint_noise_floor_m=u(0.0005, 0.0015),
            endpoint_noise_floor_rad=math.radians(u(0.3, 0.8)),
            model_error_m=u(0.005, 0.012),
            model_error_rad=math.radians(u(0.5, 1.5)),
            gain_feedback=u(0.75, 0.95),
            gain_robot=u(0.75, 0.95),
            lag_prediction_s=u(0.05, 0.2),
            satisfied_fraction=u(0.35, 0.55),
            patience_s=u(2.0, 3.0),
            settle_speed_mps=u(0.06, 0.12),
            settle_speed_rps=math.radians(u(12.0, 24.0)),
            # Drawn after the older parameters so that those keep their values per seed.
            pacing=u(5.6, 6.8),
            rotation_timing=u(0.90, 0.98),
            reach_gain_sd=u(0.05, 0.08),
            repeat_overreach=u(0.10, 0.18),
            lag_learning=u(1.3, 1.8),
            rate_gain=u(*RATE_GAIN_RANGE),
            rate_gain_robot=u(*RATE_GAIN_ROBOT_RANGE),
        )

    def as_dict(self) -> dict[str, float]:
        """Plain values, for the participant's ``params_json``."""
        return asdict(self)


class _Movement(NamedTuple):
    """A minimum-jerk movement of the hand from (p0, R0) by (dp, dtheta) in W; the translation
    takes ``duration`` s, the rotation ``duration_rot`` s, both from ``t0``."""

    t0: float
    duration: float
    duration_rot: float
    p0: FloatArray
    R0: FloatArray
    dp: FloatArray
    dtheta: FloatArray


class MovementRecord(NamedTuple):
    """One movement the participant made: ``kind`` is ``"primary"`` (the ballistic movement),
    ``"correction"``, ``"retreat"`` or ``"start"`` (back to the start point); ``target`` the
    target index it was for (None: none shown); ``t_start`` / ``t_end`` in session time (s)."""

    kind: str
    target: int | None
    t_start: float
    t_end: float


class TrialPlan(NamedTuple):
    """How the participant moves in the current trial, from what it knows of the protocol.

    ``speed``: divides the primary movement's duration; ``overreach``: added to its amplitude
    gain; ``noise``: multiplies its end-point noise; ``lag_prediction_s``: how far ahead it
    extrapolates the robot when the feedback is hidden.
    """

    speed: float
    overreach: float
    noise: float
    lag_prediction_s: float


#: Learning across trials (see the module docstring): the factors per trial of a mode.
#: Trial 2, told the targets repeat: over-reaching and less precise (paper, Discussion:
#: "attempted to expedite their movements, inadvertently resulting in higher overshoot"). The
#: expediting is the over-reach (the 80 % point comes sooner); a shorter primary movement as
#: well (1.1-1.15 tried) made the 80 % response time fall at trial 2, where the paper has it
#: rise, so the duration is kept (speed 1.0).
REPEAT_SPEED = 1.0
REPEAT_NOISE = 3.5
#: The rotation's amplitude gain varies this much more than the translation's (calibrated to the
#: paper's rotation overshoot, present with feedback but "not exceeding 10 %": with the 10 deg
#: tolerance on 0-45 deg rotations a gain as precise as the translation's never shows one; 2.0
#: gave it on 4 % of the targets, 2.5 on 5 %).
ROTATION_GAIN_SD = 2.5
#: Trial 3 on: "an awareness that the overshoot strategy was sub-optimal": back to a careful
#: amplitude, the end-point noise a little lower with practice.
PRACTISED_NOISE = 0.9
#: Without the blue feedback the primary movement has no online visual guidance of the desired
#: effector (Woodworth 1899; Elliott et al. 2010: end-point variability grows without vision of
#: the controlled point): more end-point noise, less on the second such trial ("better
#: integration of the mapping, leading to more accurate ballistic motions", paper, Discussion).
#: Calibrated: time per target higher without feedback (fidelity; (2.2, 1.2) was enough with the
#: unpaced primary, but with the paced one the robot follows closely, the over-corrections
#: without feedback shrink, and Direct's trials without feedback became faster than with,
#: x0.94; (3.5, 1.8) still gave x0.97, its second trial without feedback the fastest of all).
NO_FEEDBACK_NOISE = (3.5, 2.5)


def _next_slot(slot: float, period: float, t: float) -> float:
    """The first slot of the schedule ``slot + k * period`` after ``t``."""
    if not math.isfinite(slot) or t - slot > 10.0 * period:
        return t + period  # first call, or a long gap: restart the schedule here
    return slot + period * (1 + math.floor((t + 1e-9 - slot) / period))


def _norm(v: FloatArray) -> float:
    """Euclidean norm of a 3-vector (np.linalg.norm costs four times more at this size)."""
    x, y, z = v.tolist()
    return math.hypot(x, y, z)


def _grow(x: FloatArray, deadband: float) -> FloatArray:
    """``x`` lengthened by ``deadband`` along itself (what the velocity mapping's ``shrink``
    takes back off); zero stays zero."""
    norm = _norm(x)
    if norm <= 1e-12:
        return np.zeros(3)
    return np.asarray(x * (1.0 + deadband / norm), dtype=np.float64)


def _capped(x: FloatArray, limit: float) -> FloatArray:
    """``x`` shortened to ``limit`` along itself when longer."""
    norm = _norm(x)
    return x if norm <= limit else np.asarray(x * (limit / norm), dtype=np.float64)


def _min_jerk(s: float) -> float:
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _difference(T_from: pin.SE3, T_to: pin.SE3) -> tuple[FloatArray, FloatArray]:
    """Translation (m) and rotation vector (rad, in W, about the frame's origin) from one pose to
    another: ``p_to = p_from + dp``, ``R_to = exp3(dtheta) R_from``."""
    dp = T_to.translation - T_from.translation
    dtheta = pin.log3(T_to.rotation @ T_from.rotation.T)
    return dp, dtheta


class SimulatedParticipant:
    """Drives ``session`` like a person would, from ``params`` (see the module docstring).

    Call :meth:`on_tick` at every control tick (``ControlLoop`` passes it as ``on_tick``).

    Args:
        session: the session to drive.
        params: the participant's parameters (``ParticipantParams.from_seed(seed)``).
        seed: the seed of the motor noise and misjudgements.
    """

    def __init__(self, session: Session, params: ParticipantParams, seed: int) -> None:
        self.session = session
        self.params = params
        self.seed = int(seed)
        self._perceive_period = 1.0 / params.perception_rate_hz
        self._submit_period = 1.0 / params.submit_rate_hz
        self._next_perceive = -math.inf
        self._next_submit = -math.inf
        self._seen: deque[HeadsetView] = deque(maxlen=64)
        self._start = session.layout.T_world_hand_start.copy()
        self._hand = self._start.copy()
        self._move: _Movement | None = None
        self._t_decide: float | None = None  # when to look at the error and decide
        self._trial_key: int | None = None
        self._target: int | None = None
        self._rng = np.random.default_rng([self.seed, 0, 0])
        self._threshold_scale = 1.0
        self._t_last_action = 0.0
        self._going_to_start = False
        self._ballistic_pending = False
        self._extra_wait_s = 0.0
        self._trials_in_mode: dict[Mode, int] = {}
        self._no_feedback_in_mode: dict[Mode, int] = {}
        self._plan = TrialPlan(1.0, 0.0, 1.0, params.lag_prediction_s)
        self.corrections = 0  # corrective sub-movements made (all targets)
        #: Every movement made, in order (what it was, for which target, when, in session time).
        self.movements: list[MovementRecord] = []
        self.retreats = 0  # back-off-and-retry moves (the robot stuck at a limit)
        # Rate control (the velocity mapping): the hand pose it holds its hand at, when (session
        # time) it starts steering on the current target, whether it steers on the robot even
        # with the feedback (impatient), the last tracking time and the open "push" record.
        self._hand_goal: pin.SE3 | None = None
        self._steer_from = math.inf
        self._steer_on_robot = False
        self._t_tracked = 0.0
        self._push: int | None = None

    # ------------------------------------------------------------------ the tick

    def on_tick(self, t: float) -> None:
        """Look (at the perception rate), decide, move the hand and send its pose."""
        # Both rates run on their own schedule (k / rate), not "one period after the last tick
        # that fired", so that a coarse control period does not lower them.
        if t + 1e-9 >= self._next_perceive:
            self._next_perceive = _next_slot(self._next_perceive, self._perceive_period, t)
            self._look(t)
        if t + 1e-9 >= self._next_submit:
            nxt = self._next_submit + self._submit_period  # the usual case, without the call
            self._next_submit = (
                nxt if nxt > t + 1e-9 else _next_slot(self._next_submit, self._submit_period, t)
            )
            if self._move is not None:
                self._advance(t)
            elif self._hand_goal is not None:
                self._track(t)
            self.session.submit_hand_pose(self._hand, t)

    @property
    def plan(self) -> TrialPlan:
        """How it moves in the current trial (what it has learnt so far)."""
        return self._plan

    @property
    def T_world_hand(self) -> pin.SE3:
        """The hand's current pose in W (what the participant feels)."""
        return self._hand

    # ------------------------------------------------------------------ movement

    def _advance(self, t: float) -> None:
        move = self._move
        assert move is not None
        elapsed = t - move.t0
        if elapsed <= 0.0:
            return
        s = elapsed / move.duration
        s_rot = elapsed / move.duration_rot
        if s >= 1.0 and s_rot >= 1.0:
            self._move = None
            self._t_last_action = t
            self._t_decide = t + self.params.correction_delay_s + self._extra_wait_s
            self._extra_wait_s = 0.0
        f = _min_jerk(min(s, 1.0))
        f_rot = _min_jerk(min(s_rot, 1.0))
        self._hand = pin.SE3(pin.exp3(f_rot * move.dtheta).dot(move.R0), move.p0 + f * move.dp)

    def _track(self, t: float) -> None:
        """Rate control: the hand follows its goal with a first-order lag."""
        goal = self._hand_goal
        assert goal is not None
        dt = t - self._t_tracked
        self._t_tracked = t
        if dt <= 0.0:
            return
        alpha = 1.0 - math.exp(-dt / RATE_HAND_TIME_CONSTANT_S)
        dp, dtheta = _difference(self._hand, goal)
        self._hand = pin.SE3(
            pin.exp3(alpha * dtheta) @ self._hand.rotation, self._hand.translation + alpha * dp
        )

    def _start_move(
        self,
        t: float,
        dp: FloatArray,
        dtheta: FloatArray,
        noisy: bool,
        primary: bool = False,
        kind: str = "correction",
    ) -> None:
        p = self.params
        size = _norm(dp) + RADIUS_FOR_ANGLE_M * _norm(dtheta)
        width = self.session.config.position_tolerance_m
        duration = p.fitts_a_s + p.fitts_b_s * math.log2(1.0 + size / width)
        noise = p.endpoint_noise
        duration_rot = duration
        if primary:
            # The primary movement is paced to the slow robot and timed per component.
            duration *= p.pacing / self._plan.speed
            duration_rot = duration * p.rotation_timing
            noise *= self._plan.noise
        if noisy:
            rng = self._rng
            sd_p = noise * _norm(dp) + p.endpoint_noise_floor_m
            sd_r = noise * _norm(dtheta) + p.endpoint_noise_floor_rad
            dp = dp + rng.normal(0.0, sd_p / math.sqrt(3.0), 3)
            dtheta = dtheta + rng.normal(0.0, sd_r / math.sqrt(3.0), 3)
        kind = "primary" if primary else kind
        self.movements.append(
            MovementRecord(kind, self._target, t, t + max(duration, duration_rot))
        )
        hand = self._hand
        self._move = _Movement(
            t,
            duration,
            duration_rot,
            np.array(hand.translation),
            np.array(hand.rotation),
            dp,
            dtheta,
        )
        self._t_decide = None
        self._t_last_action = t

    # ------------------------------------------------------------------ perception, decisions

    def _look(self, t: float) -> None:
        snap = self.session.view()
        self._seen.append(snap)
        seen = self._delayed(t)
        if seen is None:
            return
        if seen.state is SessionState.WAITING_FOR_START:
            self._go_to_start(t)
            return
        self._going_to_start = False
        if seen.state not in RUNNING_STATES or snap.mapping is None:
            return
        if seen.trials_started != self._trial_key or seen.target_index != self._target:
            self._new_target(t, seen, snap.mapping.mode)
            return
        if isinstance(snap.mapping, VelocityMapping):
            self._steer(t, seen, snap.mapping)
            return
        if self._hand_goal is not None:  # switched away from the velocity mode mid-trial
            self._hand_goal = None
            self._end_push(t)
        if self._move is not None or self._t_decide is None or t < self._t_decide:
            return
        self._decide(t, seen, snap)

    def _delayed(self, t: float, extra_s: float = 0.0) -> HeadsetView | None:
        """The latest look at least ``visual_delay_s + extra_s`` old (None if none yet)."""
        cutoff = t - self.params.visual_delay_s - extra_s + 1e-9
        found = None
        for seen in reversed(self._seen):
            if seen.t <= cutoff:
                found = seen
                break
        return found

    def _go_to_start(self, t: float) -> None:
        self._hand_goal = None  # rate control ends with the trial
        self._end_push(t)
        if self._going_to_start or self._move is not None:
            return
        self._going_to_start = True
        self._target = None
        dp, dtheta = _difference(self._hand, self._start)
        if _norm(dp) < 1e-4 and _norm(dtheta) < 1e-3:
            return
        self._start_move(t + self.params.reaction_time_s, dp, dtheta, noisy=False, kind="start")

    def _new_trial(self, seen: HeadsetView, mode: Mode) -> None:
        """Count the trial (the participant knows the protocol) and plan how it will move."""
        p = self.params
        n = self._trials_in_mode[mode] = self._trials_in_mode.get(mode, 0) + 1
        if not seen.feedback_visible:
            k = self._no_feedback_in_mode[mode] = self._no_feedback_in_mode.get(mode, 0) + 1
            lag = p.lag_prediction_s * (1.0 if k == 1 else p.lag_learning)
            noise = NO_FEEDBACK_NOISE[min(k, len(NO_FEEDBACK_NOISE)) - 1]
            self._plan = TrialPlan(1.0, 0.0, noise, lag)
        elif n == 2:
            self._plan = TrialPlan(
                REPEAT_SPEED, p.repeat_overreach, REPEAT_NOISE, p.lag_prediction_s
            )
        else:
            self._plan = TrialPlan(1.0, 0.0, 1.0 if n == 1 else PRACTISED_NOISE, p.lag_prediction_s)

    def _new_target(self, t: float, seen: HeadsetView, mode: Mode) -> None:
        if seen.trials_started != self._trial_key:
            self._new_trial(seen, mode)
        self._trial_key = seen.trials_started
        self._target = seen.target_index
        self._rng = np.random.default_rng([self.seed, seen.trials_started, seen.target_index or 0])
        self._threshold_scale = 1.0
        self._move = None
        # The ballistic movement is planned when it starts; _decide with ballistic=True does it.
        self._t_decide = t + max(0.0, self.params.reaction_time_s - self.params.visual_delay_s)
        self._ballistic_pending = True
        self._end_push(t)
        if mode is Mode.VELOCITY:
            # Rate control: steering starts after the same reaction time; till then the hand
            # stays where it is.
            self._steer_from = self._t_decide
            self._steer_on_robot = False
            self._t_last_action = t
            if self._hand_goal is None:
                self._hand_goal = self._hand.copy()
                self._t_tracked = t

    def _decide(self, t: float, seen: HeadsetView, snap: HeadsetView) -> None:
        p = self.params
        mapping = snap.mapping
        assert mapping is not None and seen.T_world_target is not None
        if self._ballistic_pending:
            self._ballistic_pending = False
            rng = self._rng
            goal = mapping.hand_for(seen.T_world_target)
            dp, dtheta = _difference(self._hand, goal)
            # Misjudged goal: a bias of the internal model, drawn once per target.
            dp = dp + rng.normal(0.0, p.model_error_m / math.sqrt(3.0), 3)
            dtheta = dtheta + rng.normal(0.0, p.model_error_rad / math.sqrt(3.0), 3)
            # Amplitude gains, drawn per target and per component: mostly short of the goal,
            # sometimes past it (more so when over-reaching on purpose).
            mean_gain = p.ballistic_fraction + self._plan.overreach
            sd_gain = p.reach_gain_sd * self._plan.noise
            gain_p = mean_gain + sd_gain * float(rng.standard_normal())
            gain_r = mean_gain + ROTATION_GAIN_SD * sd_gain * float(rng.standard_normal())
            self._start_move(t, gain_p * dp, gain_r * dtheta, True, primary=True)
            return
        if seen.in_tolerance:
            # Green: hold still; look again later (it may turn red again).
            self._t_decide = t
            self._t_last_action = t
            return
        if seen.feedback_visible and seen.T_world_desired is not None:
            T_seen, gain = seen.T_world_desired, p.gain_feedback
        else:
            # Only the robot is visible: wait until it slows down to see where it is going.
            if not self._robot_settled(t, seen, p.settle_speed_mps, p.settle_speed_rps):
                self._t_decide = t
                return
            T_seen, gain = self._predicted_robot(t, seen), p.gain_robot
        if T_seen is None:
            self._t_decide = t
            return
        cfg = self.session.config
        dp_e, dth_e = _difference(T_seen, seen.T_world_target)
        scale = p.satisfied_fraction * self._threshold_scale
        satisfied = _norm(dp_e) < scale * cfg.position_tolerance_m and _norm(
            dth_e
        ) < scale * math.radians(cfg.angle_tolerance_deg)
        # Waiting is right while the robot still moves; once it has settled off the target
        # for patience_s, correct anyway with a tighter threshold (never a deadlock).
        impatient = t - self._t_last_action > p.patience_s and self._robot_settled(
            t, seen, 0.005, math.radians(3.0)
        )
        if satisfied and not impatient:
            self._t_decide = t  # keep watching
            return
        if impatient:
            self._threshold_scale *= 0.7
        # Map the seen effector error into hand space: the hand that would give the seen pose
        # vs the hand that gives the target.
        H_goal = mapping.hand_for(seen.T_world_target)
        dp, dtheta = _difference(mapping.hand_for(T_seen), H_goal)
        dp, dtheta = gain * dp, gain * dtheta
        # Where that correction would put the hand, against where it believes the hand belongs:
        # corrections that keep pushing while the robot does not follow (a joint limit or a
        # singularity) would wind the hand up without bound; a person backs off and retries.
        new_p = self._hand.translation + dp
        new_R = pin.exp3(dtheta) @ self._hand.rotation
        off_p = _norm(new_p - H_goal.translation)
        off_a = _norm(pin.log3(new_R @ H_goal.rotation.T))
        outside = off_p > TRUST_RADIUS_M or off_a > TRUST_ANGLE_RAD
        far_outside = off_p > 2.0 * TRUST_RADIUS_M or off_a > 2.0 * TRUST_ANGLE_RAD
        # Outside while the robot still moves is ordinary over-correction (no feedback); outside
        # with the robot not following, or far outside, is a stuck robot.
        if far_outside or (outside and self._robot_settled(t, seen, 0.005, math.radians(3.0))):
            self._retreat(t, H_goal)
            return
        self.corrections += 1
        self._start_move(t, dp, dtheta, True)

    def _steer(self, t: float, seen: HeadsetView, mapping: VelocityMapping) -> None:
        """Rate control (the velocity mapping; see the module docstring): a P-controller on the
        effector it sees, through the hand's displacement from the anchor."""
        p = self.params
        if self._hand_goal is None:
            # The mode switched to velocity during this target (a practice run): stop the
            # movement under way, hold the hand, steer after a reaction time.
            self._move = None
            self._hand_goal, self._t_tracked = self._hand.copy(), t
            self._steer_from = t + max(0.0, p.reaction_time_s - p.visual_delay_s)
            self._steer_on_robot = False
            self._t_last_action = t
        if t < self._steer_from or seen.T_world_target is None:
            return
        cfg = self.session.config
        anchor = mapping.T_world_hand0
        if seen.in_tolerance:
            self._hold(t, anchor)  # green: the effector still, and wait for the dwell
            return
        settled = self._robot_settled(t, seen, 0.005, math.radians(3.0))
        if t - self._t_last_action > p.patience_s and settled:
            # Not reached and the robot at rest: steer on the robot itself, more precisely.
            self._steer_on_robot = True
            self._threshold_scale *= 0.7
            self._t_last_action = t
        T_seen: pin.SE3 | None
        if seen.feedback_visible and seen.T_world_desired is not None and not self._steer_on_robot:
            T_seen, rate = seen.T_world_desired, p.rate_gain
        else:
            T_seen, rate = self._predicted_robot(t, seen), p.rate_gain_robot
        if T_seen is None:
            return
        dp_e, dth_e = _difference(T_seen, seen.T_world_target)
        scale = p.satisfied_fraction * self._threshold_scale
        if _norm(dp_e) < scale * cfg.position_tolerance_m and _norm(dth_e) < scale * math.radians(
            cfg.angle_tolerance_deg
        ):
            self._hold(t, anchor)
            return
        # The body twist that closes the seen error at `rate`, and the hand displacement that
        # commands it (VelocityMapping.twist_for inverted: past the deadband, then capped).
        xi = rate * pin.log6(T_seen.inverse() * seen.T_world_target).vector
        push_p = _capped(_grow(xi[:3] / mapping.gain, mapping.deadband_m), RATE_MAX_HAND_M)
        push_r = _capped(
            _grow(xi[3:] / mapping.rotation_gain, mapping.deadband_rad), RATE_MAX_HAND_RAD
        )
        rng = self._rng
        sd_p = p.endpoint_noise * _norm(push_p) + p.endpoint_noise_floor_m
        sd_r = p.endpoint_noise * _norm(push_r) + p.endpoint_noise_floor_rad
        push_p = push_p + rng.normal(0.0, sd_p / math.sqrt(3.0), 3)
        push_r = push_r + rng.normal(0.0, sd_r / math.sqrt(3.0), 3)
        self._hand_goal = anchor * pin.SE3(pin.exp3(push_r), push_p)
        if self._push is None:
            self._push = len(self.movements)
            self.movements.append(MovementRecord("push", self._target, t, t))
        else:
            self.movements[self._push] = self.movements[self._push]._replace(t_end=t)

    def _hold(self, t: float, anchor: pin.SE3) -> None:
        """Rate control: the hand back to the anchor (inside the deadband: nothing moves)."""
        self._hand_goal = anchor
        self._end_push(t)

    def _end_push(self, t: float) -> None:
        if self._push is not None:
            self.movements[self._push] = self.movements[self._push]._replace(t_end=t)
            self._push = None

    def _retreat(self, t: float, H_goal: pin.SE3) -> None:
        """Move the hand part of the way back towards the start, wait, then a new ballistic."""
        dp_back, dth_back = _difference(H_goal, self._start)
        retreat = pin.SE3(
            pin.exp3(RETREAT_FRACTION * dth_back) @ H_goal.rotation,
            H_goal.translation + RETREAT_FRACTION * dp_back,
        )
        dp, dtheta = _difference(self._hand, retreat)
        self.retreats += 1
        self._threshold_scale = 1.0
        self._start_move(t, dp, dtheta, False, kind="retreat")
        self._extra_wait_s = RETREAT_WAIT_S
        self._ballistic_pending = True

    def _robot_settled(
        self, t: float, seen: HeadsetView, speed_mps: float, speed_rps: float
    ) -> bool:
        """Whether the robot's visible effector moves slower than these speeds (m/s, rad/s)."""
        before = self._delayed(t, extra_s=0.2)
        if seen.T_world_effector is None or before is None or before.T_world_effector is None:
            return True
        dt = seen.t - before.t
        if dt <= 0.0:
            return True
        dp, dtheta = _difference(before.T_world_effector, seen.T_world_effector)
        return _norm(dp) < speed_mps * dt and _norm(dtheta) < (speed_rps * dt)

    def _predicted_robot(self, t: float, seen: HeadsetView) -> pin.SE3 | None:
        """The robot's delayed effector, extrapolated ``lag_prediction_s`` ahead from its speed."""
        if seen.T_world_effector is None:
            return None
        before = self._delayed(t, extra_s=0.1)
        if before is None or before.T_world_effector is None or before.t >= seen.t:
            return seen.T_world_effector
        dt = seen.t - before.t
        dp, dtheta = _difference(before.T_world_effector, seen.T_world_effector)
        k = self._plan.lag_prediction_s / dt
        T = seen.T_world_effector
        return pin.SE3(pin.exp3(k * dtheta) @ T.rotation, T.translation + k * dp)
