"""The session: the state machine that owns one participant's run of the protocol.

Flow of one control tick (``tick(t)``, 1 kHz under ``serve``)::

    latest hand pose (W) -> mapping -> desired effector (W) -> base frame -> ArmController
    ArmController.step(t) -> robot effector (base) -> target tolerance, dwell, bookkeeping
    every 1 / sample_rate_hz of session time -> one sample to the Recorder

States::

    idle --start_trial--> waiting_for_start --hand (and robot) at the start, or force--> t0
    t0: the trial starts: target_active <--> in_tolerance --dwell--> next target ...
    last target reached --> trial_done | questionnaire_due --acknowledge--> trial_done | finished

``trial_running`` is the umbrella of ``target_active`` and ``in_tolerance`` (the snapshot has a
``trial_running`` flag); the fine state is what ``snapshot().state`` reports.

While waiting for the start the desired effector is held at the layout's start effector pose,
so the robot returns there. At t0 the mapping is anchored on the current hand pose and the
robot's *current* effector pose, so nothing moves when a trial starts. A mode switch and a
re-anchor anchor on the current poses too, so the desired pose never jumps; after a re-arm or a
lost input (the watchdog tripped during a trial) the arm rests until the next hand pose, which
re-anchors the mapping (on the robot's effector after a re-arm, on the current desired pose
after a loss). The desired effector is kept inside the layout's workspace box, above its table.
A tick that raised puts the session in its fault state (:meth:`Session.enter_fault`, called by
the loop's owner): the arm is stopped and poses and trial commands raise ``Faulted`` until the
experimenter clears it. Outside a trial the desired pose is held where the last trial left it
(re-sent every tick). During a trial it is sent only when a new hand pose has arrived, so if the
pose stream stops for ``watchdog_timeout_s`` the controller brings the arm to rest
(``watchdog_tripped`` / ``watchdog_cleared`` events).

Every public method takes the one lock: ``serve`` ticks from its control thread and sends
commands from the API and viewer threads. Commands take no time argument: their events are
stamped with the time of the last tick (the session clock is the tick clock).
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import Faulted, SessionStateError
from app.experiment.frames import PoseError, pose_error, pose_row, pose_values
from app.experiment.layout import Layout
from app.experiment.mapping import (
    Mapping,
    MappingParams,
    Mode,
    WandMapping,
    check_wand_length,
    mapping_from_params,
    parse_mode,
)
from app.experiment.protocol import TRIALS_PER_MODE, Condition, Protocol, TrialSpec
from app.experiment.targets import ReachabilityReport, ReachableTargets, Target, reachable_targets
from robot.controller import ArmController, ControllerState
from robot.servo import ServoConfig, WorkspaceBox

FloatArray = npt.NDArray[np.float64]

#: Session time tolerance when comparing a dwell or a sample period (float rounding of k * dt).
_TIME_EPS = 1e-9


def with_workspace(servo_config: ServoConfig | None, layout: Layout) -> ServoConfig:
    """``servo_config`` (None: the defaults) with the layout's workspace box as its
    :class:`robot.servo.WorkspaceBox`, unless it has one: the servo never drives the effector
    out of the box the desired pose is kept in, nor below the table's clearance."""
    config = servo_config if servo_config is not None else ServoConfig()
    if config.workspace is not None:
        return config
    box = layout.box
    lower = (box.lower_m[0], box.lower_m[1], box.floor_z_m)
    return replace(config, workspace=WorkspaceBox(layout.T_world_base.copy(), lower, box.upper_m))


class SessionState(StrEnum):
    """What the session is doing; the values are what the API and viewer show."""

    IDLE = "idle"
    WAITING_FOR_START = "waiting_for_start"
    TARGET_ACTIVE = "target_active"
    IN_TOLERANCE = "in_tolerance"
    TRIAL_DONE = "trial_done"
    QUESTIONNAIRE_DUE = "questionnaire_due"
    FINISHED = "finished"


#: Mode -> its stored name, looked up per sample.
_MODE_VALUES = {mode: mode.value for mode in Mode}

#: The states of a running trial (the architecture's ``trial_running``).
RUNNING_STATES = frozenset({SessionState.TARGET_ACTIVE, SessionState.IN_TOLERANCE})


@dataclass(frozen=True)
class SessionConfig:
    """Tolerances, rates and sizes of a session (SI units; angles in degrees at the interface).

    Attributes:
        position_tolerance_m: a target is reached when the robot effector is this close...
        angle_tolerance_deg: ...and within this geodesic angle of it...
        dwell_s: ...continuously for this long (leaving the tolerance restarts the dwell).
        sample_rate_hz: samples logged per second of session time during a trial.
        control_period_s: the control loop's period (recorded with the session).
        start_position_tolerance_m: the hand (and the robot) must be this close to the start...
        start_angle_tolerance_deg: ...and within this angle of it for a trial to start.
        n_targets: targets per trial (even: outer and centre alternate); 30 in the paper.
        wand_length_m: the wand's length (palm to effector at the start).
        seed: the seed of the hand targets (the same targets in every trial and both modes).
        target_distance_m: hand translation to an outer target.
        max_rotation_deg: largest hand rotation to an outer target.
        watchdog_timeout_s: the controller brings the robot to rest when no hand pose arrives
            for this long during a trial.
        recent_target_times: how many of the last target times the snapshot carries.
        scaled_gain, scaled_rotation_gain, velocity_gain, velocity_rotation_gain,
        velocity_deadband_m, velocity_deadband_deg, wand_length_rate_m_s: the hybrid
            mappings' parameters (:class:`app.experiment.mapping.MappingParams`, whose defaults
            these are); the paper's protocol uses none of them.
    """

    position_tolerance_m: float = 0.02
    angle_tolerance_deg: float = 10.0
    dwell_s: float = 1.0
    sample_rate_hz: float = 100.0
    control_period_s: float = 0.001
    start_position_tolerance_m: float = 0.03
    start_angle_tolerance_deg: float = 15.0
    n_targets: int = 30
    wand_length_m: float = 0.45
    seed: int = 0
    target_distance_m: float = 0.15
    max_rotation_deg: float = 45.0
    watchdog_timeout_s: float = 0.1
    recent_target_times: int = 5
    scaled_gain: float = 2.0
    scaled_rotation_gain: float = 1.0
    velocity_gain: float = 2.0
    velocity_rotation_gain: float = 1.0
    velocity_deadband_m: float = 0.01
    velocity_deadband_deg: float = 5.0
    wand_length_rate_m_s: float = 0.1

    def __post_init__(self) -> None:
        positive = (
            "position_tolerance_m",
            "angle_tolerance_deg",
            "sample_rate_hz",
            "control_period_s",
            "start_position_tolerance_m",
            "start_angle_tolerance_deg",
            "wand_length_m",
            "watchdog_timeout_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SessionConfig.{name} must be a positive number, got {value}")
        if not (math.isfinite(self.dwell_s) and self.dwell_s >= 0):
            raise ValueError(f"SessionConfig.dwell_s must be >= 0 seconds, got {self.dwell_s}")
        if self.n_targets < 2 or self.n_targets % 2:
            raise ValueError(
                f"SessionConfig.n_targets must be an even number >= 2 (outer and centre "
                f"targets alternate), got {self.n_targets}"
            )
        try:
            self.mapping_params  # noqa: B018 (validates)
        except ValueError as exc:
            raise ValueError(f"SessionConfig.{exc}") from None

    @property
    def mapping_params(self) -> MappingParams:
        """The hybrid mappings' parameters."""
        return MappingParams(
            scaled_gain=self.scaled_gain,
            scaled_rotation_gain=self.scaled_rotation_gain,
            velocity_gain=self.velocity_gain,
            velocity_rotation_gain=self.velocity_rotation_gain,
            velocity_deadband_m=self.velocity_deadband_m,
            velocity_deadband_deg=self.velocity_deadband_deg,
            wand_length_rate_m_s=self.wand_length_rate_m_s,
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain values, for the session's ``config_json``."""
        return asdict(self)


@dataclass(frozen=True)
class SessionFault:
    """Why the session is in its fault state: the failed tick's exception and its time (s)."""

    reason: str
    t: float


@dataclass(frozen=True)
class TrialSummary:
    """How the last trial of the session ended: what the console shows when a trial ends.

    ``number`` is 1..7 for a protocol step, 0 for a practice trial; ``target_times_s`` the
    times (shown -> reached, s) of the targets it reached, in order.
    """

    mode: Mode
    number: int
    feedback: bool
    practice: bool
    completed: bool
    targets_reached: int
    n_targets: int
    target_times_s: tuple[float, ...]
    duration_s: float
    #: why a trial not completed ended: "fault" (the loop's fault state), else "" (stopped by
    #: the experimenter, or the input's end in a replay).
    ended_by: str = ""

    @property
    def median_time_s(self) -> float | None:
        """Median time per reached target (s); None when none was reached."""
        if not self.target_times_s:
            return None
        return float(np.median(self.target_times_s))


@dataclass(frozen=True)
class SessionSnapshot:
    """Everything the viewer and the API show, copied under the lock. Poses in W, metres.

    Errors are robot effector vs target (``*_to_target``) and robot effector vs desired
    (``*_to_desired``); angles are geodesic, radians. ``step_index`` counts protocol steps
    from 0 (the trial running, or the next one); ``trial_number`` is 1..7 within a mode (0 for a
    practice trial outside the protocol). ``mapping`` is the anchored mapping object of the
    running trial (read-only: the session replaces it at every anchor, it never changes it).
    ``T_world_hand_target`` is the hand pose that puts the desired effector on the target under
    that mapping as anchored now (a hand that goes there brings the desired effector onto the
    target); ``T_world_hand_target_nominal`` the target's hand pose for the nominal start.
    ``after_step`` is the protocol step that follows the protocol trial waiting or running
    (None otherwise); ``trial_elapsed_s`` the time since the running trial began;
    ``last_trial`` the summary of the last trial that ended in this session;
    ``wand_length_m`` the wand's length now (during a Wand trial, the anchored stick's; else
    the length set for practice, or the layout's) and ``wand_length_target_m`` the length it
    slides to (:meth:`Session.set_wand_length`).
    """

    t: float
    state: SessionState
    trial_running: bool
    mode: Mode
    feedback_visible: bool
    participant_label: str
    participant_index: int
    step_index: int
    n_steps: int
    trial: TrialSpec | None
    trial_number: int
    practice: bool
    trial_id: int | None
    trials_started: int
    next_step: TrialSpec | None
    questionnaire_due: Condition | None
    target_index: int | None
    n_targets: int
    target_kind: str | None
    T_world_target: pin.SE3 | None
    T_world_hand_target: pin.SE3 | None
    in_tolerance: bool
    dwell_progress: float
    time_on_target_s: float
    recent_target_times_s: tuple[float, ...]
    targets_reached: int
    T_world_hand: pin.SE3 | None
    T_world_desired: pin.SE3 | None
    T_world_effector: pin.SE3 | None
    q: FloatArray
    watchdog_tripped: bool
    estopped: bool
    T_world_start_hand: pin.SE3
    T_world_start_effector: pin.SE3
    start_position_tolerance_m: float
    start_angle_tolerance_rad: float
    T_world_wand_tip: pin.SE3 | None
    mapping: Mapping | None = field(default=None, compare=False)
    fault: SessionFault | None = None
    awaiting_hand: bool = False
    input_lost: bool = False
    T_world_hand_target_nominal: pin.SE3 | None = None
    after_step: TrialSpec | None = None
    trial_elapsed_s: float | None = None
    dwell_s: float = 0.0
    dwell_required_s: float = 0.0
    last_trial: TrialSummary | None = None
    wand_length_m: float = 0.0
    wand_length_target_m: float = 0.0

    # The errors are computed when read (the simulated participant looks 30 times a second
    # and reads none of them).
    @property
    def position_error_to_target_m(self) -> float | None:
        """Robot effector to target, metres (None without a target)."""
        e = self._error(self.T_world_target)
        return None if e is None else e.position_m

    @property
    def angle_error_to_target_rad(self) -> float | None:
        """Robot effector to target, geodesic angle in radians (None without a target)."""
        e = self._error(self.T_world_target)
        return None if e is None else e.angle_rad

    @property
    def position_error_to_desired_m(self) -> float | None:
        """Robot effector to desired effector, metres (None outside a trial)."""
        e = self._error(self.T_world_desired)
        return None if e is None else e.position_m

    @property
    def angle_error_to_desired_rad(self) -> float | None:
        """Robot effector to desired effector, radians (None outside a trial)."""
        e = self._error(self.T_world_desired)
        return None if e is None else e.angle_rad

    @property
    def hand_at_start(self) -> bool:
        """Whether the hand is within the start tolerance of the start point."""
        if self.T_world_hand is None:
            return False
        e = pose_error(self.T_world_hand, self.T_world_start_hand)
        return (
            e.position_m <= self.start_position_tolerance_m
            and e.angle_rad <= self.start_angle_tolerance_rad
        )

    def _error(self, T_world: pin.SE3 | None) -> PoseError | None:
        if T_world is None or self.T_world_effector is None:
            return None
        return pose_error(self.T_world_effector, T_world)


@dataclass(frozen=True)
class TargetResult:
    """A reached target: which trial it belonged to and how long it took (s, shown->reached)."""

    mode: Mode
    trial_number: int
    feedback: bool
    target_index: int
    time_s: float
    t_reached: float


class HeadsetView(NamedTuple):
    """What the headset shows at time ``t`` (poses in W): the view a participant acts on.

    A small, immutable subset of :class:`SessionSnapshot`, cheap enough to take at a person's
    perception rate (the simulated participant looks 30 times a second): the target (red, or
    green ``in_tolerance``), the robot's effector (magenta) and the desired effector (blue;
    None while the feedback is hidden, as in the headset), plus the running trial's anchored
    mapping (what the participant's internal model of the tool stands for).
    """

    t: float
    state: SessionState
    trials_started: int
    target_index: int | None
    in_tolerance: bool
    feedback_visible: bool
    T_world_target: pin.SE3 | None
    T_world_effector: pin.SE3 | None
    T_world_desired: pin.SE3 | None
    mapping: Mapping | None


@dataclass(frozen=True)
class _Trial:
    """The trial waiting or running: a protocol step, or a practice trial (number 0)."""

    mode: Mode
    number: int
    feedback: bool
    step: TrialSpec | None


#: A target in the robot base frame, for the per-tick check: (position, rotation matrix).
_BaseTarget = tuple[tuple[float, float, float], FloatArray]


def _base_target(T: pin.SE3) -> _BaseTarget:
    x, y, z = T.translation.tolist()
    return (float(x), float(y), float(z)), np.array(T.rotation)


def _copy(T: pin.SE3 | None) -> pin.SE3 | None:
    return None if T is None else T.copy()


class Session:
    """One participant's session: protocol steps, trials, targets, dwell, samples and events.

    Args:
        robot: the arm's model (``robot.model.RobotModel``).
        backend: the arm (``robot.backends.sim.SimulatedArm`` or a real one); the session owns the
            :class:`robot.controller.ArmController` that servoes it.
        layout: the workspace (``T_world_base``, start poses, wand length).
        protocol: the participant's :class:`app.experiment.protocol.Protocol`, or its 14 trial
            specifications in order.
        config: tolerances and rates.
        recorder: where samples and events go (``app.data.storage.Recorder``), or None.
        session_id: the recorder's session row (required with a recorder).
        participant_label: shown in the snapshot.
        participant_index: 0-based index (decides the order of the modes).
        servo_config: the controller's ``robot.servo.ServoConfig`` (None: its defaults); the
            layout's workspace box is added to it (:func:`with_workspace`).
        questionnaires_after: protocol step index -> questionnaires due after it (None: the
            protocol's, or for a bare list of steps the same rule, see
            :func:`default_questionnaires`).
        completed: protocol steps this participant already completed (the database's
            record): the session starts at the first step not completed, and a participant
            who completed them all starts ``finished``. Steps not in ``protocol`` are ignored.
        answered: questionnaires already answered; those due after a completed step and not
            answered are due at once.
        targets: every mode's trial targets and their reachability (a study design's target
            set, ``app.experiment.design.Design.make_targets``); None: the paper's, from
            ``config`` (:func:`app.experiment.targets.reachable_targets`). Their count must be
            ``config.n_targets``.
    """

    def __init__(
        self,
        robot: Any,
        backend: Any,
        layout: Layout,
        protocol: Protocol | Sequence[TrialSpec],
        config: SessionConfig | None = None,
        recorder: Any | None = None,
        session_id: int | None = None,
        participant_label: str = "",
        participant_index: int = 0,
        servo_config: ServoConfig | None = None,
        questionnaires_after: dict[int, tuple[Condition, ...]] | None = None,
        completed: Iterable[TrialSpec] = (),
        answered: Iterable[Condition] = (),
        targets: ReachableTargets | None = None,
    ) -> None:
        self.config = config if config is not None else SessionConfig()
        if targets is not None:
            counts = {len(t) for t in targets.targets.values()}
            if counts != {self.config.n_targets}:
                raise ValueError(
                    f"the session's targets number {sorted(counts)} per trial, its config says "
                    f"n_targets={self.config.n_targets}"
                )
        if recorder is not None and session_id is None:
            raise ValueError("a Session with a recorder needs the recorder's session_id")
        self.robot = robot
        self.layout = layout
        self.steps: tuple[TrialSpec, ...] = tuple(
            protocol.trials if isinstance(protocol, Protocol) else protocol
        )
        if not self.steps:
            raise ValueError("the protocol has no trials")
        if questionnaires_after is None and isinstance(protocol, Protocol):
            questionnaires_after = {}
            for due in protocol.questionnaires_due:
                i = self.steps.index(due.after)
                questionnaires_after[i] = (*questionnaires_after.get(i, ()), due.condition)
        self.recorder = recorder
        self.session_id = session_id
        self.participant_label = participant_label
        self.participant_index = participant_index
        self._questionnaires_after = (
            questionnaires_after
            if questionnaires_after is not None
            else default_questionnaires(self.steps)
        )
        self._lock = threading.Lock()
        self._controller = ArmController(
            robot,
            backend,
            servo_config=with_workspace(servo_config, layout),
            watchdog_timeout_s=self.config.watchdog_timeout_s,
        )
        cfg = self.config
        self._pos_tol2: float = cfg.position_tolerance_m**2
        self._cos_angle_tol: float = math.cos(math.radians(cfg.angle_tolerance_deg))
        self._dwell = cfg.dwell_s
        self._sample_period = 1.0 / cfg.sample_rate_hz
        self._T_world_base = layout.T_world_base.copy()
        self._T_base_world = layout.T_world_base.inverse()
        self._T_world_start_hand = layout.T_world_hand_start
        self._T_world_start_eff = layout.T_world_effector_start
        self._T_base_start_eff = self._T_base_world * self._T_world_start_eff
        self._reachable: ReachableTargets | None = targets
        #: Trials per mode (7 in the paper's), for the steps' descriptions: a protocol's own;
        #: for a bare list of steps (a replay's subset) the paper's unless a number exceeds it.
        numbers = [spec.number for spec in self.steps]
        self._per_mode = (
            max(numbers) if isinstance(protocol, Protocol) else max(TRIALS_PER_MODE, *numbers)
        )
        self._targets: dict[Mode, tuple[Target, ...]] = {}
        # Per mode: each target's (position as 3 floats, rotation) in the base frame.
        self._targets_base: dict[Mode, tuple[_BaseTarget, ...]] = {}

        # --- state ---
        self._state = SessionState.IDLE
        self._t = 0.0
        self._done: set[TrialSpec] = {spec for spec in completed if spec in self.steps}
        self._step = self._first_open_step()  # next (or running) protocol step
        answered_set = set(answered)
        self._pending_q: deque[Condition] = deque(
            condition
            for i, spec in enumerate(self.steps)
            if spec in self._done
            for condition in self._questionnaires_after.get(i, ())
            if condition not in answered_set
        )
        self._mode = self.steps[0].mode
        self._feedback = True
        self._trial: _Trial | None = None
        self._trial_id: int | None = None
        self._force_start = False
        self._mapping: Mapping | None = None
        self._params = cfg.mapping_params
        # The wand length set for practice and free runs (None: the anchored stick's).
        self._wand_length_m: float | None = None
        self._hand: pin.SE3 | None = None
        self._hand_t = -math.inf  # session time the last hand pose arrived
        self._hand_new = False
        self._hand_poses = 0  # submitted since the session was made
        self._T_world_desired: pin.SE3 | None = None
        self._T_base_hold: pin.SE3 | None = None  # desired held outside a trial (base frame)
        self._cs: ControllerState | None = None
        self._watchdog = False
        self._estopped = False
        self._fault: SessionFault | None = None
        # During a trial after a lost input or a re-arm: the arm rests until a fresh hand pose
        # re-anchors the mapping on that hand and the current desired pose (after a loss: the
        # desired does not jump) or the robot's effector (after a re-arm: the stop cleared the
        # desired, so nothing moves).
        self._await_hand = False
        self._resume_on_effector = False
        self._lost_since: float | None = None  # session time the running trial's input was lost
        # Session time the running trial's dwell was paused (input lost or e-stopped): the
        # interval is not counted when the hand comes back.
        self._paused_since: float | None = None
        self._target_paused_s = 0.0  # of the target shown: time paused (stopped, input lost)
        self._workspace = layout.box
        if self._pending_q or self._step >= len(self.steps):
            self._settle_state()
        if self._step < len(self.steps):
            self._mode = self.steps[self._step].mode
        # --- target bookkeeping ---
        self._k = 0
        self._t_shown = 0.0
        self._in_tol = False
        self._t_enter = 0.0
        self._reached = 0
        self._recent: deque[float] = deque(maxlen=cfg.recent_target_times)
        self._results: list[TargetResult] = []
        self._trials_started = 0
        self._next_sample = 0.0
        self._t0 = 0.0  # when the running trial began
        self._trial_times: list[float] = []  # the running trial's target times (s)
        self._last_trial: TrialSummary | None = None
        # The active target's (position, rotation) in the base frame, for the per-tick check.
        self._target_base: _BaseTarget = ((0.0, 0.0, 0.0), np.eye(3))
        self._trial_wand_length_m: float | None = None  # the running Wand trial's, m

    # ------------------------------------------------------------------ pose input

    def submit_hand_pose(self, T_world_hand: pin.SE3, t: float, reanchor: bool = False) -> bool:
        """The hand's pose in W (already converted and validated at the edge).

        ``t`` is the edge's time of the pose (s); the session does not read it: the pose is
        timed by the session's own clock, at its last tick, as its other records are.

        ``reanchor``: the edge held inconsistent poses before this one (the jump guard), so the
        mapping is re-anchored on this hand and the current desired pose instead of followed.
        The desired effector is kept inside the layout's workspace. Returns whether the robot
        is emergency-stopped (the pose is then recorded as the hand but moves nothing).

        Raises:
            Faulted: the session is in its fault state.
        """
        with self._lock:
            if self._fault is not None:
                raise Faulted(self._fault.reason, self._fault.t)
            hand = T_world_hand.copy()  # the caller may reuse its object
            self._hand = hand
            self._hand_new = True
            self._hand_poses += 1
            self._hand_t = self._t
            if self._mapping is None or self._state not in RUNNING_STATES or self._estopped:
                return self._estopped
            if self._await_hand:
                self._resume_on_hand()
            elif reanchor and self._T_world_desired is not None:
                self._reanchor_in_trial(self._T_world_desired, "jump_guard")
            else:
                # The desired pose follows the hand at once (one SE3 product), so a snapshot
                # never shows a new hand with the previous desired pose; the tick servoes
                # towards it.
                self._T_world_desired = self._workspace.clamp(self._mapping.follow(hand))
            return False

    def _resume_on_hand(self) -> None:
        """A fresh hand after a loss or a re-arm: re-anchor on it (see ``_await_hand``) and
        close the lost-input interval (the dwell resumes)."""
        self._await_hand = False
        T_world_ee = self._T_world_effector()
        if self._resume_on_effector or self._T_world_desired is None:
            if T_world_ee is not None:
                self._reanchor_in_trial(self._workspace.clamp(T_world_ee), "fresh_hand")
        else:
            self._reanchor_in_trial(self._T_world_desired, "fresh_hand")
        self._resume_on_effector = False
        if self._paused_since is not None:
            if self._in_tol:
                # Dwell counted before the pause is kept; the paused interval is not counted.
                counted = max(0.0, self._paused_since - self._t_enter)
                self._t_enter = self._t - counted
            # The target's time counts the pause; its event says how much of it was one.
            self._target_paused_s += max(0.0, self._t - max(self._paused_since, self._t_shown))
            self._paused_since = None
        if self._lost_since is not None:
            lost_s = max(0.0, self._t - self._lost_since)
            self._event(self._t, "input_restored", self._k, {"lost_s": lost_s})
            self._lost_since = None

    # ------------------------------------------------------------------ the control tick

    def tick(self, t: float) -> None:
        """Advance the session to time ``t`` (s): servo the robot, check the target, log."""
        with self._lock:
            self._t = t
            if self._fault is not None:
                self._read_robot(t)  # the controller is stopped: zero command, state refreshed
                return
            state = self._state
            if state is SessionState.TARGET_ACTIVE or state is SessionState.IN_TOLERANCE:
                self._tick_running(t)
            elif state is SessionState.WAITING_FOR_START:
                self._controller.set_desired(self._T_base_start_eff, t)
                self._read_robot(t)
                # Never start a trial while the robot is emergency-stopped.
                if not self._estopped and (self._force_start or self._at_start()):
                    self._begin_trial(t)
            else:
                if self._T_base_hold is not None:
                    self._controller.set_desired(self._T_base_hold, t)
                self._read_robot(t)

    def _read_robot(self, t: float) -> ControllerState:
        cs = self._controller.step(t)
        self._cs = cs
        if cs.watchdog_tripped != self._watchdog:
            self._watchdog = cs.watchdog_tripped
            self._event(t, "watchdog_tripped" if cs.watchdog_tripped else "watchdog_cleared")
            if cs.watchdog_tripped and self._state in RUNNING_STATES and self._lost_since is None:
                # The hand stream stopped: the arm comes to rest and stays there until a fresh
                # pose re-anchors the mapping (nothing else takes over).
                self._lost_since = t
                if self._paused_since is None:
                    self._paused_since = t
                self._await_hand = True
                self._event(t, "input_lost", self._k)
        return cs

    def _tick_running(self, t: float) -> None:
        mapping = self._mapping
        # Direct and Scaled move only with the hand: nothing to advance (no cost per tick).
        if mapping is not None and (mapping.integrates or mapping.mode is Mode.WAND):
            # An integrating mapping (velocity) or a sliding wand moves the desired pose with
            # the clock, but only while the hand is fresh: a stopped stream moves nothing, and
            # the watchdog rests the arm as in the other modes.
            fresh = t - self._hand_t <= self.config.watchdog_timeout_s
            if fresh and not self._await_hand and not self._estopped:
                moved = mapping.advance(t)
                if moved is not None:
                    clamped = self._workspace.clamp(moved)
                    mapping.limit(clamped)
                    self._T_world_desired = clamped
                    self._hand_new = True
            else:
                mapping.hold(t)
        if self._hand_new and self._T_world_desired is not None:
            self._hand_new = False
            self._controller.set_desired(self._T_base_world.act(self._T_world_desired), t)
        cs = self._read_robot(t)
        # Target check in the base frame (targets converted once per trial): cheap per tick.
        (px, py, pz), R_target = self._target_base
        T = cs.T_base_ee
        p: list[float] = T.translation.tolist()  # typed: the arithmetic below runs on doubles
        dx, dy, dz = p[0] - px, p[1] - py, p[2] - pz
        within = dx * dx + dy * dy + dz * dz <= self._pos_tol2
        if within:
            # cos(angle) = (trace(R_t^T R) - 1) / 2; compared with cos(tolerance) (no arccos).
            within = (float(np.vdot(R_target, T.rotation)) - 1.0) * 0.5 >= self._cos_angle_tol
        if within and not self._in_tol:
            self._in_tol = True
            self._t_enter = t
            self._state = SessionState.IN_TOLERANCE
            self._event(t, "entered_tolerance", self._k)
        elif not within and self._in_tol:
            self._in_tol = False
            self._state = SessionState.TARGET_ACTIVE
            self._event(t, "left_tolerance", self._k)
        if t + _TIME_EPS >= self._next_sample:
            self._log_sample(t)
            # Sample k at t_start + k / rate: a slower tick skips a slot instead of drifting.
            self._next_sample += self._sample_period * (
                1 + math.floor((t + _TIME_EPS - self._next_sample) / self._sample_period)
            )
        if (
            self._in_tol
            and not self._await_hand
            and not self._estopped
            and t - self._t_enter + _TIME_EPS >= self._dwell
        ):
            self._target_reached(t)

    def _at_start(self) -> bool:
        """Hand within the start tolerance of the start point, and the robot of its start."""
        hand = self._hand
        cs = self._cs
        if hand is None or cs is None:
            return False
        cfg = self.config
        tol_a = math.radians(cfg.start_angle_tolerance_deg)
        e_hand = pose_error(hand, self._T_world_start_hand)
        if e_hand.position_m > cfg.start_position_tolerance_m or e_hand.angle_rad > tol_a:
            return False
        # The robot must be back too, or the mapping would be anchored away from the targets.
        e_rob = pose_error(cs.T_base_ee, self._T_base_start_eff)
        return e_rob.position_m <= cfg.start_position_tolerance_m and e_rob.angle_rad <= tol_a

    # ------------------------------------------------------------------ trial bookkeeping

    @property
    def reachability(self) -> ReachabilityReport:
        """The targets' reachability check (both modes), computed once per session."""
        return self._reachable_targets().report

    def _reachable_targets(self) -> ReachableTargets:
        # The same hand targets for both modes, each checked reachable by the arm in both;
        # the few raw draws that fail get a new rotation (app.experiment.targets.reachable_targets).
        if self._reachable is None:
            cfg = self.config
            self._reachable = reachable_targets(
                self.robot,
                self.layout,
                cfg.seed,
                n_outer=cfg.n_targets // 2,
                distance_m=cfg.target_distance_m,
                max_rotation_deg=cfg.max_rotation_deg,
            )
        return self._reachable

    def _targets_for(self, mode: Mode) -> tuple[Target, ...]:
        if mode not in self._targets:
            targets = self._reachable_targets().targets[mode.targets_of]
            self._targets[mode] = targets
            in_base = [self._T_base_world * tg.T_world_effector for tg in targets]
            self._targets_base[mode] = tuple(_base_target(T) for T in in_base)
        return self._targets[mode]

    def _T_world_effector(self) -> pin.SE3 | None:
        return None if self._cs is None else self._T_world_base.act(self._cs.T_base_ee)

    def _reanchor_in_trial(self, T_world_desired: pin.SE3, why: str) -> None:
        """A re-anchor during a trial (a fresh hand after a loss or a re-arm, the jump guard,
        the experimenter's clutch: ``why``), recorded as a ``reanchored`` event: on the hand and
        ``T_world_desired``, so nothing jumps (the arm does not move towards where the hand
        went meanwhile, nor swing with a 90 deg tracker glitch).

        Wand: the stick is rebuilt from where the hand and the desired effector are, which gave
        it a new length silently (0.45 -> 0.52 m after a re-arm) in a trial stored and analysed
        as the 45 cm wand. Its tip now slides back along it to the length the trial began with,
        at the wand's length rate (no jump), and the event records both lengths.
        """
        self._anchor(self._mode, T_world_desired)
        detail: dict[str, Any] = {"why": why}
        mapping = self._mapping
        if isinstance(mapping, WandMapping):
            detail["wand_length_m"] = mapping.length_m
            trial_length = self._trial_wand_length_m
            if (
                trial_length is not None
                and self._trial is not None
                and self._trial.step is not None
            ):
                mapping.set_length(trial_length)  # a protocol trial: its wand, restored
                detail["wand_length_to_m"] = trial_length
        self._event(self._t, "reanchored", detail=detail)

    def _anchor(self, mode: Mode, T_world_desired: pin.SE3) -> None:
        """A new mapping for ``mode`` anchored on the current hand and ``T_world_desired``."""
        hand = self._hand if self._hand is not None else self._T_world_start_hand
        mapping = mapping_from_params(mode, self._params)
        mapping.anchor(hand, T_world_desired, self._t)
        if (
            isinstance(mapping, WandMapping)
            and self._wand_length_m is not None
            and self._trial is not None
            and self._trial.step is None  # a protocol trial keeps the layout's wand
        ):
            mapping.set_length(self._wand_length_m)  # slides there, rate-limited
        self._mapping = mapping
        self._mode = mode
        self._T_world_desired = T_world_desired.copy()
        self._controller.set_desired(self._T_base_world * T_world_desired, self._t)

    def _begin_trial(self, t: float) -> None:
        trial = self._trial
        assert trial is not None
        self._force_start = False
        targets = self._targets_for(trial.mode)
        T_world_ee = self._T_world_effector()
        assert T_world_ee is not None
        self._anchor(trial.mode, T_world_ee)
        # The wand this trial runs with (the re-anchors restore it: _reanchor_in_trial).
        self._trial_wand_length_m = (
            self._mapping.target_length_m if isinstance(self._mapping, WandMapping) else None
        )
        self._hand_new = False
        if self.recorder is not None:
            self._trial_id = self.recorder.start_trial(
                self.session_id,
                trial.mode,
                trial.number,
                self._feedback,
                t,
                mapping=self._mapping_detail(trial.mode, anchored_now=True),
            )
            # The hand targets stored are those of this trial's actual anchor: the hand pose that
            # puts the desired effector on each target under the mapping just anchored (a trial
            # starts anywhere within 3 cm / 15 deg of the start, so the nominal ones are off).
            assert self._mapping is not None
            hand_for = self._mapping.hand_for
            self.recorder.add_targets(
                self._trial_id,
                [
                    (
                        tg.index,
                        tg.kind,
                        pose_row(hand_for(tg.T_world_effector)),
                        pose_row(tg.T_world_effector),
                    )
                    for tg in targets
                ],
            )
        detail = {
            "mode": trial.mode.value,
            "mapping": self._mapping_detail(trial.mode, anchored_now=True),
            "trial_number": trial.number,
            "feedback": self._feedback,
            "step_index": self._step if trial.step is not None else None,
            "hand": pose_row(self._hand).tolist() if self._hand is not None else None,
        }
        self._event(t, "trial_started", detail=detail)
        self._reached = 0
        self._t0 = t
        self._trial_times = []
        self._trials_started += 1
        self._recent.clear()
        self._show_target(0, t)
        self._log_sample(t)  # the first sample is at t0 exactly
        self._next_sample = t + self._sample_period

    def _show_target(self, k: int, t: float) -> None:
        assert self._trial is not None
        self._k = k
        self._target_base = self._targets_base[self._trial.mode][k]
        self._t_shown = t
        self._target_paused_s = 0.0
        self._in_tol = False
        self._state = SessionState.TARGET_ACTIVE
        if self.recorder is not None:
            self.recorder.target_shown(self._trial_id, k, t)
        self._event(t, "target_shown", k)

    def _target_reached(self, t: float) -> None:
        k = self._k
        duration = t - self._t_shown
        if self.recorder is not None:
            self.recorder.target_reached(self._trial_id, k, t)
        self._event(t, "target_reached", k, {"time_s": duration, "paused_s": self._target_paused_s})
        self._recent.append(duration)
        self._trial_times.append(duration)
        trial = self._trial
        assert trial is not None
        self._results.append(TargetResult(trial.mode, trial.number, trial.feedback, k, duration, t))
        self._reached += 1
        if k + 1 < self.config.n_targets:
            self._show_target(k + 1, t)
        else:
            self._end_trial(t, completed=True)

    def _end_trial(self, t: float, completed: bool, ended_by: str = "") -> None:
        trial = self._trial
        assert trial is not None
        if self._trial_id is not None and self.recorder is not None:
            self.recorder.end_trial(self._trial_id, t, completed)
        if self._state in RUNNING_STATES:
            kind = "trial_ended" if completed else "trial_stopped"
            detail: dict[str, Any] = {"targets_reached": self._reached}
            if ended_by:
                detail["ended_by"] = ended_by
            self._event(t, kind, detail=detail)
            self._last_trial = TrialSummary(
                trial.mode,
                trial.number,
                trial.feedback,
                trial.step is None,
                completed,
                self._reached,
                self.config.n_targets,
                tuple(self._trial_times),
                max(0.0, t - self._t0),
                ended_by,
            )
        # Hold the desired pose where the trial left it, so the robot settles and stays.
        if self._T_world_desired is not None:
            self._T_base_hold = self._T_base_world * self._T_world_desired
        self._mapping = None
        self._trial_id = None
        self._in_tol = False
        # A trial that ends while its input is lost or the arm stopped leaves none of that to
        # the next one.
        self._lost_since = self._paused_since = None
        self._await_hand = False
        if not completed:
            self._state = SessionState.IDLE
            self._trial = None
            return
        if trial.step is not None:
            self._pending_q.extend(self._questionnaires_after.get(self._step, ()))
            self._done.add(trial.step)
            self._step = self._first_open_step()
        self._trial = None
        self._settle_state()

    def _first_open_step(self) -> int:
        """Index of the first protocol step not completed (len(steps) when all are)."""
        return next(
            (i for i, spec in enumerate(self.steps) if spec not in self._done), len(self.steps)
        )

    def _settle_state(self) -> None:
        if self._pending_q:
            self._state = SessionState.QUESTIONNAIRE_DUE
        elif self._step >= len(self.steps):
            self._state = SessionState.FINISHED
        else:
            self._state = SessionState.TRIAL_DONE

    def _log_sample(self, t: float) -> None:
        if self.recorder is None or self._trial_id is None:
            return
        cs = self._cs
        T_world_ee = self._T_world_effector()
        assert cs is not None and T_world_ee is not None  # a tick has read the robot first
        hand = self._hand if self._hand is not None else self._T_world_start_hand
        desired = self._T_world_desired if self._T_world_desired is not None else hand
        self.recorder.sample(
            self._trial_id,
            t,
            self._k,
            self._feedback,
            _MODE_VALUES[self._mode],  # Enum.value is a descriptor call: 1 us per sample
            pose_values(hand),
            pose_values(desired),
            pose_values(T_world_ee),
            cs.q,
        )

    def _event(
        self,
        t: float,
        kind: str,
        target_index: int | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        if self.recorder is not None:
            self.recorder.event(self.session_id, self._trial_id, t, kind, target_index, detail)

    # ------------------------------------------------------------------ commands

    def _refuse(self, message: str) -> SessionStateError:
        return SessionStateError(message, self._state.value)

    def protocol_lock(self) -> str | None:
        """Why the mode and feedback cannot be changed now (a protocol trial is waiting or
        running), or None when they can."""
        with self._lock:
            return self._protocol_lock()

    def _protocol_lock(self) -> str | None:
        trial = self._trial
        if trial is None or trial.step is None:
            return None
        if self._state is not SessionState.WAITING_FOR_START and self._state not in RUNNING_STATES:
            return None
        return (
            f"fixed by the protocol during {describe_step(trial.step, self._per_mode)}; "
            "stop the trial to change it"
        )

    def _refuse_in_protocol_trial(self, what: str) -> None:
        reason = self._protocol_lock()
        if reason is not None:
            raise self._refuse(f"the {what} is {reason}")

    def _refuse_when_stopped(self) -> None:
        """Trial commands wait for a cleared fault and a re-armed robot."""
        if self._fault is not None:
            raise Faulted(self._fault.reason, self._fault.t)
        if self._estopped:
            raise self._refuse("the robot is emergency-stopped: re-arm it first")

    def start_trial(
        self,
        mode: Mode | str | None = None,
        feedback: bool | None = None,
        force: bool = False,
        practice: bool = False,
    ) -> TrialSpec | None:
        """Start a trial: the protocol's next step, or with ``practice`` a practice trial.

        Returns the protocol step started, or None for a practice trial.

        The session waits for the hand (and the robot) to be at the start point; ``force``
        starts at the next tick wherever they are. A practice trial (recorded with trial
        number 0; the protocol does not move) runs ``mode`` and ``feedback``, by default the
        current ones, even when they are the next step's. Without ``practice``, a ``mode`` or
        ``feedback`` given must be the next step's.

        Raises:
            SessionStateError: a trial is already running or waiting, a questionnaire is due,
                the protocol is finished (a practice trial is still allowed), or ``mode`` /
                ``feedback`` are not the next step's without ``practice``.
            UnknownMode: an unknown mode name.
        """
        with self._lock:
            self._refuse_when_stopped()
            if self._state not in (SessionState.IDLE, SessionState.TRIAL_DONE):
                if self._state is SessionState.QUESTIONNAIRE_DUE:
                    raise self._refuse(
                        "a questionnaire is due: acknowledge it before starting the next trial"
                    )
                if self._state is not SessionState.FINISHED or not practice:
                    raise self._refuse("cannot start a trial now; stop the current one first")
            nxt = self.steps[self._step] if self._step < len(self.steps) else None
            if practice:
                m = parse_mode(mode) if mode is not None else self._mode
                fb = bool(feedback) if feedback is not None else self._feedback
                trial = _Trial(m, 0, fb, None)
            else:
                if nxt is None:
                    raise self._refuse("the protocol is finished; only practice trials remain")
                wrong = (mode is not None and parse_mode(mode) is not nxt.mode) or (
                    feedback is not None and bool(feedback) is not nxt.feedback
                )
                if wrong:
                    raise self._refuse(
                        f"the protocol's next step is {describe_step(nxt, self._per_mode)}; "
                        "start a practice trial to run another condition"
                    )
                trial = _Trial(nxt.mode, nxt.number, nxt.feedback, nxt)
            self._targets_for(trial.mode)
            self._trial = trial
            self._feedback = trial.feedback
            self._mode = trial.mode
            self._force_start = force
            self._state = SessionState.WAITING_FOR_START
            return trial.step

    def stop_trial(self) -> None:
        """Abort the waiting or running trial (recorded as not completed); back to idle.

        Raises:
            SessionStateError: no trial is waiting or running.
        """
        with self._lock:
            if self._state is SessionState.WAITING_FOR_START:
                self._trial = None
                self._force_start = False
                self._state = SessionState.IDLE
                self._T_base_hold = self._T_base_start_eff  # where it was being sent
                return
            if self._state not in RUNNING_STATES:
                raise self._refuse("no trial to stop")
            self._end_trial(self._t, completed=False)

    def force_start(self) -> None:
        """Start the waiting trial at the next tick, wherever the hand is.

        Raises:
            SessionStateError: no trial is waiting for its start.
        """
        with self._lock:
            self._refuse_when_stopped()
            if self._state is not SessionState.WAITING_FOR_START:
                raise self._refuse("no trial is waiting for its start")
            self._force_start = True

    def set_mode(self, mode: Mode | str) -> None:
        """Switch the mapping; during a trial it is re-anchored on the current poses (no jump).

        Raises:
            SessionStateError: during a protocol trial (waiting or running: the protocol fixes
                the condition), while waiting for the start (stop and restart the trial
                instead) or when the protocol is finished.
            UnknownMode: an unknown mode name.
        """
        new = parse_mode(mode)
        with self._lock:
            if new is not self._mode:
                self._refuse_in_protocol_trial("mode")
            if self._state is SessionState.WAITING_FOR_START:
                raise self._refuse(
                    "the trial's mode is fixed while waiting for its start; stop it and start "
                    "a trial in the other mode"
                )
            if self._state is SessionState.FINISHED:
                raise self._refuse("the session is finished")
            if new is self._mode:
                return
            old = self._mode
            anchored = self._state in RUNNING_STATES and self._T_world_desired is not None
            if anchored:
                self._anchor(new, self._T_world_desired)
            self._mode = new
            mapping = self._mapping_detail(new, anchored_now=anchored)
            detail = {"from": old.value, "to": new.value, "mapping": mapping}
            self._event(self._t, "mode_changed", detail=detail)

    def _mapping_detail(self, mode: Mode, anchored_now: bool = False) -> dict[str, Any]:
        """What storage records of a mapping: its mode and the parameters it uses.

        A Wand ``anchored_now`` (a trial's start, a running mode switch) records its stick as
        built: palm to tip from where the hand and the effector were, which is the layout's
        length only when the hand was on the start pose ("Begin now" starts it anywhere), and
        the length its tip slides to when that differs (a practice length).
        """
        params: dict[str, Any] = dict(self._params.for_mode(mode))
        if mode is Mode.WAND:
            mapping = self._mapping
            if anchored_now and isinstance(mapping, WandMapping) and mapping.anchored:
                params["wand_length_m"] = mapping.length_m
                if abs(mapping.target_length_m - mapping.length_m) > 1e-9:
                    params["wand_length_to_m"] = mapping.target_length_m
            else:
                params["wand_length_m"] = self._wand_length_now()
        return {"mode": mode.value, "params": params}

    def set_wand_length(self, length_m: float) -> float:
        """Set the wand's length for practice and free runs (palm to tip, m). During a Wand
        trial the tip slides there at ``wand_length_rate_m_s`` (the desired pose never jumps);
        otherwise the next Wand anchor slides to it. Returns the length set.

        Raises:
            SessionStateError: during a protocol trial (the protocol fixes the wand), or the
                session is finished.
            InvalidParameter: not a number within the wand's limits.
        """
        value = check_wand_length(length_m)
        with self._lock:
            if self._state is SessionState.FINISHED:
                raise self._refuse("the session is finished")
            self._refuse_in_protocol_trial("wand length")
            old = self._wand_length_now()
            self._wand_length_m = value
            if isinstance(self._mapping, WandMapping) and self._state in RUNNING_STATES:
                self._mapping.set_length(value)
            self._event(self._t, "wand_length_changed", detail={"from_m": old, "to_m": value})
            return value

    def _wand_length_now(self) -> float:
        if isinstance(self._mapping, WandMapping) and self._state in RUNNING_STATES:
            return self._mapping.length_m
        trial = self._trial
        if trial is not None and trial.step is not None and trial.mode is Mode.WAND:
            return self.layout.wand_length_m  # a protocol Wand trial waits: the layout's wand
        if self._wand_length_m is not None:
            return self._wand_length_m
        return self.layout.wand_length_m

    def set_feedback(self, visible: bool) -> None:
        """Show or hide the desired effector (blue cube) and the wand; the robot is unaffected.

        Raises:
            SessionStateError: the session is finished, or a protocol trial is waiting or
                running (the protocol fixes the condition).
        """
        with self._lock:
            if self._state is SessionState.FINISHED:
                raise self._refuse("the session is finished")
            visible = bool(visible)
            if visible == self._feedback:
                return
            self._refuse_in_protocol_trial("feedback")
            self._feedback = visible
            self._event(self._t, "feedback_changed", detail={"visible": visible})

    def reanchor(self) -> None:
        """Re-anchor the mapping on the current hand and desired poses (a clutch: no jump).

        Raises:
            SessionStateError: no trial is running.
        """
        with self._lock:
            if self._state not in RUNNING_STATES or self._T_world_desired is None:
                raise self._refuse("re-anchoring needs a running trial")
            self._reanchor_in_trial(self._T_world_desired, "clutch")

    def hold_at(self, T_world_effector: pin.SE3) -> pin.SE3:
        """Move the arm to ``T_world_effector`` and hold it there, outside a trial (the
        registration's poses). The pose is kept inside the layout's workspace; the servo's
        speed limits apply. Returns the pose held, in W.

        Raises:
            Faulted: the session is in its fault state.
            SessionStateError: emergency-stopped, or a trial is waiting or running.
        """
        with self._lock:
            self._refuse_when_stopped()
            if self._state in RUNNING_STATES or self._state is SessionState.WAITING_FOR_START:
                raise self._refuse("the arm follows the trial now: stop the trial first")
            T_held = self._workspace.clamp(T_world_effector)
            self._T_base_hold = self._T_base_world * T_held
            return T_held

    def emergency_stop(self) -> None:
        """Stop the robot now (never refused); ``rearm`` resumes."""
        with self._lock:
            self._controller.emergency_stop()
            self._force_start = False  # a force-start never fires at the re-arm
            if not self._estopped:
                self._estopped = True
                if self._state in RUNNING_STATES and self._paused_since is None:
                    # The dwell stops with the arm: held through the stop, a target would
                    # count as reached the moment the hand came back after the re-arm.
                    self._paused_since = self._t
                self._event(self._t, "estop")

    def rearm(self) -> None:
        """Resume after an emergency stop; during a trial the arm rests until the next hand
        pose, on which (and the robot's effector) the mapping is re-anchored, so it neither
        jumps to where the hand went meanwhile nor follows a stale pose.

        Raises:
            SessionStateError: the robot is not emergency-stopped.
        """
        with self._lock:
            if not self._estopped:
                raise self._refuse("the robot is not emergency-stopped")
            if self._fault is None:  # the fault keeps the controller stopped until cleared
                self._controller.rearm()
            self._estopped = False
            self._event(self._t, "rearmed")
            T_world_ee = self._T_world_effector()
            if self._state in RUNNING_STATES:
                # Re-anchored on the next (fresh) hand pose, not on the one from before the
                # stop, and on the robot where it stopped (shown as the desired meanwhile).
                self._await_hand = True
                self._resume_on_effector = True
                if T_world_ee is not None:
                    self._T_world_desired = self._workspace.clamp(T_world_ee)
            elif T_world_ee is not None and self._state is not SessionState.WAITING_FOR_START:
                self._T_base_hold = self._T_base_world * T_world_ee

    def enter_fault(self, reason: str, t: float) -> bool:
        """A tick failed: stop the arm and refuse poses and trial commands until cleared.

        The controller is stopped as by an emergency stop (zero velocity, ``backend.stop()``);
        a running or waiting trial is stopped (kept, not completed; the protocol keeps its
        place) and a ``fault`` event is recorded. Never raises; returns False when the session
        was already in its fault state (nothing changes then).
        """
        with self._lock:
            if self._fault is not None:
                return False
            self._fault = SessionFault(reason, float(t))
            self._controller.emergency_stop()
            self._force_start = False
            self._await_hand = False
            self._lost_since = None
            self._paused_since = None
            state = self._state
            # First, with the trial it stops: the trial's rows say a fault ended it (it read
            # as stopped by the experimenter, the fault event on the session alone).
            with contextlib.suppress(Exception):  # storage may be the fault's cause
                self._event(t, "fault", detail={"reason": reason})
            try:
                if state in RUNNING_STATES:
                    self._end_trial(t, completed=False, ended_by="fault")
                elif state is SessionState.WAITING_FOR_START:
                    self._trial = None
                    self._state = SessionState.IDLE
            except Exception:  # the fault is already latched; storage may be the cause
                pass
            if self._state in RUNNING_STATES or self._state is SessionState.WAITING_FOR_START:
                self._state = SessionState.IDLE  # the trial could not be closed cleanly
                self._trial = None
                self._mapping = None
                self._trial_id = None
            return True

    def clear_fault(self) -> SessionFault:
        """Leave the fault state (the experimenter's decision): the arm holds where it is.

        An emergency stop engaged by the experimenter stays engaged.

        Raises:
            SessionStateError: the session is not in its fault state.
        """
        with self._lock:
            fault = self._fault
            if fault is None:
                raise self._refuse("there is no fault to clear")
            self._fault = None
            if not self._estopped:
                self._controller.rearm()
            T_world_ee = self._T_world_effector()
            if T_world_ee is not None:
                self._T_base_hold = self._T_base_world * self._workspace.clamp(T_world_ee)
            detail = {"reason": fault.reason, "t_fault": fault.t}
            self._event(self._t, "fault_cleared", detail=detail)
            return fault

    @property
    def fault(self) -> SessionFault | None:
        """The fault the session is in (None: none)."""
        return self._fault

    def questionnaires_due(self) -> tuple[Condition, ...]:
        """The questionnaires due now, the oldest first (empty: none); the snapshot's
        ``questionnaire_due`` is the first of them."""
        with self._lock:
            return tuple(self._pending_q)

    def acknowledge_questionnaire(
        self, mode: Mode | str | None = None, feedback: bool | None = None
    ) -> Condition:
        """Mark the due questionnaire (the oldest one, or the given mode/feedback) as filled in.

        Raises:
            SessionStateError: no questionnaire is due, or not the one given.
        """
        with self._lock:
            if self._state is not SessionState.QUESTIONNAIRE_DUE or not self._pending_q:
                raise self._refuse("no questionnaire is due")
            due = self._pending_q[0]
            if mode is not None or feedback is not None:
                wanted = Condition(
                    parse_mode(mode) if mode is not None else due.mode,
                    bool(feedback) if feedback is not None else due.feedback,
                )
                if wanted not in self._pending_q:
                    pending = ", ".join(
                        f"{q.mode.value}/feedback={q.feedback}" for q in self._pending_q
                    )
                    raise self._refuse(
                        f"the questionnaire {wanted.mode.value}/feedback={wanted.feedback} is not "
                        f"due; due: {pending}"
                    )
                due = wanted
            self._pending_q.remove(due)
            self._settle_state()
            return due

    # ------------------------------------------------------------------ reading

    @property
    def state(self) -> SessionState:
        return self._state

    def target_results(self) -> list[TargetResult]:
        """Every target reached in this session, in order (a copy)."""
        with self._lock:
            return list(self._results)

    @property
    def targets_reached_total(self) -> int:
        """How many targets this session has reached, over all trials."""
        return len(self._results)

    @property
    def hand_poses_received(self) -> int:
        """How many hand poses :meth:`submit_hand_pose` has taken since the session was made."""
        return self._hand_poses

    @property
    def controller(self) -> ArmController:
        """The session's arm controller (for tests and benchmarks)."""
        return self._controller

    def view(self) -> HeadsetView:
        """What the headset shows now (see :class:`HeadsetView`), taken under the lock."""
        with self._lock:
            state = self._state
            running = state is SessionState.TARGET_ACTIVE or state is SessionState.IN_TOLERANCE
            effector = self._T_world_effector()
            target = desired = mapping = None
            if running and self._trial is not None:
                target = self._targets[self._trial.mode][self._k].T_world_effector.copy()
                mapping = self._mapping
                if self._feedback and self._T_world_desired is not None:
                    desired = self._T_world_desired.copy()
            return HeadsetView(
                self._t,
                state,
                self._trials_started,
                self._k if running else None,
                running and self._in_tol,
                self._feedback,
                target,
                effector,
                desired,
                mapping,
            )

    def desired_pose(self) -> pin.SE3 | None:
        """The desired effector in W while a target runs (None otherwise), without the rest of
        the snapshot: what the viewer sends first, at twice its frame rate (the pose a
        participant needs first; the viewer's fast lane, app.console.viewer)."""
        with self._lock:
            if self._state not in RUNNING_STATES or self._T_world_desired is None:
                return None
            return self._T_world_desired.copy()

    def effector_position(self) -> FloatArray | None:
        """The effector's position in W now (None before the first tick), one lock and no
        snapshot: the registration reads it with each tracker frame."""
        with self._lock:
            T = self._T_world_effector()
            return None if T is None else np.array(T.translation, dtype=np.float64)

    def snapshot(self) -> SessionSnapshot:
        """A consistent copy of everything shown, taken under the lock.

        Only the values are gathered under the lock (copies, or objects nothing mutates); the
        snapshot object is built after it is released: its construction was a third of the
        time the viewer's 45 Hz snapshot held the lock that every pose and tick wait on.
        """
        with self._lock:
            fields = self._snapshot_fields()
        return SessionSnapshot(**fields)

    def _snapshot_fields(self) -> dict[str, Any]:
        state = self._state
        running = state in RUNNING_STATES
        trial = self._trial
        cs = self._cs
        T_world_ee = self._T_world_effector()
        target: Target | None = None
        if running and trial is not None:
            target = self._targets[trial.mode][self._k]
        desired = self._T_world_desired if running else None
        dwell_s = self._t - self._t_enter if running and self._in_tol else 0.0
        progress = 1.0 if self._dwell <= 0 else min(1.0, max(0.0, dwell_s / self._dwell))
        hand = self._hand
        nxt = self.steps[self._step] if self._step < len(self.steps) else None
        trial_number = trial.number if trial is not None else (nxt.number if nxt else 0)
        mapping = self._mapping if running else None
        hand_target = nominal = None
        if target is not None:
            nominal = target.T_world_hand.copy()
            # Where the hand must go for the mapping as anchored now (the trial's anchor, a
            # mode switch or a re-anchor moved it off the nominal one).
            hand_target = mapping.hand_for(target.T_world_effector) if mapping else nominal
        after: TrialSpec | None = None
        if trial is not None and trial.step is not None:
            after = next((s for s in self.steps if s not in self._done and s != trial.step), None)
        return dict(
            t=self._t,
            state=state,
            trial_running=running,
            mode=self._mode,
            feedback_visible=self._feedback,
            participant_label=self.participant_label,
            participant_index=self.participant_index,
            step_index=self._step,
            n_steps=len(self.steps),
            trial=trial.step if trial is not None else None,
            trial_number=trial_number,
            practice=trial is not None and trial.step is None,
            trial_id=self._trial_id,
            trials_started=self._trials_started,
            next_step=nxt,
            questionnaire_due=self._pending_q[0] if self._pending_q else None,
            target_index=self._k if running else None,
            n_targets=self.config.n_targets,
            target_kind=target.kind if target is not None else None,
            T_world_target=_copy(target.T_world_effector) if target is not None else None,
            T_world_hand_target=_copy(hand_target),
            in_tolerance=running and self._in_tol,
            dwell_progress=progress,
            time_on_target_s=self._t - self._t_shown if running else 0.0,
            recent_target_times_s=tuple(self._recent),
            targets_reached=self._reached,
            T_world_hand=_copy(hand),
            T_world_desired=_copy(desired),
            T_world_effector=T_world_ee,
            q=np.array(cs.q, dtype=np.float64) if cs is not None else np.zeros(0),
            watchdog_tripped=self._watchdog,
            estopped=self._estopped,
            T_world_start_hand=self._T_world_start_hand.copy(),
            T_world_start_effector=self._T_world_start_eff.copy(),
            start_position_tolerance_m=self.config.start_position_tolerance_m,
            start_angle_tolerance_rad=math.radians(self.config.start_angle_tolerance_deg),
            T_world_wand_tip=_copy(desired) if self._mode is Mode.WAND else None,
            mapping=mapping,
            fault=self._fault,
            awaiting_hand=running and self._await_hand,
            input_lost=running and self._lost_since is not None,
            T_world_hand_target_nominal=nominal,
            after_step=after,
            trial_elapsed_s=self._t - self._t0 if running else None,
            dwell_s=min(dwell_s, self._dwell),
            dwell_required_s=self._dwell,
            last_trial=self._last_trial,
            wand_length_m=self._wand_length_now(),
            wand_length_target_m=(
                mapping.target_length_m
                if isinstance(mapping, WandMapping)
                else self._wand_length_now()
            ),
        )


def describe_step(spec: TrialSpec, trials_per_mode: int = TRIALS_PER_MODE) -> str:
    """A protocol step in words: "direct trial 2 of 7, feedback shown" (7: the paper's
    trials per mode; a study design's may differ)."""
    shown = "feedback shown" if spec.feedback else "feedback removed"
    return f"{spec.mode.value} trial {spec.number} of {trials_per_mode}, {shown}"


def default_questionnaires(
    steps: Sequence[TrialSpec], timing: str = "session"
) -> dict[int, tuple[Condition, ...]]:
    """The protocol's rule for a bare list of steps, as
    :attr:`app.experiment.protocol.Protocol.questionnaires_due` does: the questionnaires of
    every mode's conditions (modes in the order used, with feedback first) after the last step
    (``"session"``), or each mode's after that mode's last step (``"mode"``)."""
    last: dict[Mode, int] = {}
    conditions: dict[Mode, set[bool]] = {}
    for i, spec in enumerate(steps):
        last[spec.mode] = i
        conditions.setdefault(spec.mode, set()).add(bool(spec.feedback))
    due: dict[int, tuple[Condition, ...]] = {}
    for mode, i in last.items():
        after = len(steps) - 1 if timing == "session" else i
        due[after] = (
            *due.get(after, ()),
            *(Condition(mode, fb) for fb in (True, False) if fb in conditions[mode]),
        )
    return due
