"""The console's runtime: the one object that owns the store, the session and the control loop.

``serve`` builds one :class:`Runtime`; the API (:mod:`app.console.api`) and the viewer
(:mod:`app.console.viewer`) both talk to it and never to each other. Commands go through it to the
session; what they show comes from :meth:`Runtime.snapshot`. The session clock is
``time.monotonic()`` (the control loop ticks with it), so every pose is timestamped on arrival.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.console.registration_step import RegistrationStep
from app.data.storage import CLOCK_AT_START_KEY, Recorder, StorageHealth, Store
from app.data.text import check_label
from app.errors import (
    FaultDrill,
    Faulted,
    InputError,
    LoopFailed,
    NotFound,
    QuestionnaireNotDue,
    SessionStateError,
    StorageError,
    ViewFailed,
    say_failure,
)
from app.experiment.design import Design, load_design
from app.experiment.frames import angle_deg, position_wxyz_from_se3
from app.experiment.layout import Layout, default_layout
from app.experiment.loop import ControlLoop
from app.experiment.mapping import MappingParams, Mode, parse_mode
from app.experiment.protocol import TRIALS_PER_MODE, Condition, Protocol, TrialSpec
from app.experiment.registration import FrameRegistry, Registration
from app.experiment.session import (
    RUNNING_STATES,
    Session,
    SessionSnapshot,
    SessionState,
    TrialSummary,
    describe_step,
)
from app.inputs.hand import GIZMO_PREFIX, HandInput, HandLimits, StreamAck
from app.inputs.natnet import TrackerFrame
from robot.backends.base import RobotBackend
from robot.model import RobotModel
from robot.servo import ServoConfig

FloatArray = npt.NDArray[np.float64]

DEFAULT_DB = Path("data") / "wand-teleop.sqlite"
#: After the control loop failed outside a tick: the wait before it runs again (s), so that a
#: failure that repeats (a broken clock) neither spins a core nor floods the log.
LOOP_RESTART_S = 0.05
#: The control loop not ticking for this long while it runs (s) is the fault state: the arm is
#: stopped and the fault shown, where the view would have drawn the last state as current. A
#: tick stuck inside the session (its lock held) stops the view's frames too ("view stale");
#: this catches the rest (the backend's integration, the clock, the pacing). Far above what a
#: loaded machine delays a tick (missed deadlines are counted, not faulted): 1 s.
LOOP_STALL_S = 1.0
#: In the fault state, a tick that keeps raising re-sends the backend's stop at most this often,
#: s: the loop ticks at 1 kHz and a real arm's stop is a network call (the Gen3's Base.Stop);
#: the session's e-stop already holds the controller at zero. A new fault stops at once.
FAULT_STOP_REPEAT_S = 1.0


@dataclass(frozen=True)
class RuntimeConfig:
    """What ``serve`` was asked for.

    Attributes:
        db_path: the SQLite study database (created if missing).
        robot: robot name (``robot.model.ROBOT_NAMES``).
        mode: the mapping to start in (a ``Mode`` value: ``"direct"``, ``"wand"``, ``"scaled"``,
            ``"velocity"``).
        mapping_params: the hybrid mappings' parameters (``SessionConfig``'s fields of the same
            names).
        wand_length_m: palm-to-effector distance at the start, metres.
        participant: participant label; ``None`` creates the next ``P<n>``.
        control_period_s: control loop period, seconds (1 kHz by default).
        sample_rate_hz: rate at which the session records samples.
        realtime_priority: SCHED_FIFO priority asked for the control thread (Linux, needs
            CAP_SYS_NICE; without it the thread keeps the normal scheduler); None: never ask.
        hand_limits: the hand poses' plausibility bound and jump guard (None: the layout's
            distance bound and :class:`app.inputs.hand.HandLimits`' defaults).
        registration_threshold_m: a registration whose worst residual is larger is flagged
            and trials are refused until it is redone or acknowledged (m).
        backend_factory: builds the arm's backend from the model (``serve --robot-backend``,
            :mod:`app.console.arms`); None: the simulated arm.
        servo_config: the servo's parameters (None: ``ServoConfig()``).
        design: the study design (``serve --design``; None: the paper's): conditions,
            protocol, targets and tolerances; stored with every session.
    """

    db_path: Path = DEFAULT_DB
    robot: str = "gen3"
    mode: str = "direct"
    #: None: the design's (0.45 m in the paper's); a value overrides the design's.
    wand_length_m: float | None = None
    participant: str | None = None
    control_period_s: float = 0.001
    sample_rate_hz: float = 100.0
    realtime_priority: int | None = 10
    hand_limits: HandLimits | None = None
    registration_threshold_m: float = 0.005
    backend_factory: Callable[[RobotModel], RobotBackend] | None = None
    servo_config: ServoConfig | None = None
    design: Design | None = None
    mapping_params: MappingParams = field(default_factory=MappingParams)


@dataclass(frozen=True)
class ViewState:
    """Everything the viewer draws, in the world frame W (metres, radians)."""

    q: FloatArray
    T_world_effector: pin.SE3
    T_world_desired: pin.SE3 | None
    T_world_target: pin.SE3 | None
    T_world_hand: pin.SE3 | None
    in_tolerance: bool
    feedback: bool
    mode: str
    state: str
    estopped: bool
    participant: str
    trial_number: int | None
    trials_per_mode: int
    target_index: int | None
    targets_per_trial: int
    dwell_fraction: float
    time_on_target_s: float
    position_error_m: float | None
    angle_error_rad: float | None
    recent_target_times_s: tuple[float, ...]
    show_start_marker: bool
    external_stream: bool
    next_step: str
    storage_problem: str | None = None
    fault: str | None = None
    hand_source: str | None = None
    input_lost: bool = False
    awaiting_hand: bool = False
    # What the experimenter's panel shows besides (app.console.panel).
    trial_running: bool = False
    practice: bool = False
    #: The protocol trial waiting or running, in words (None: none, or a practice trial).
    current_step: str | None = None
    #: The protocol step after the current one (in words), or None.
    after_step: str | None = None
    #: The protocol's next step as (mode, feedback) and its number, for the start button
    #: (None: finished).
    next_condition: tuple[str, bool] | None = None
    next_number: int | None = None
    trial_elapsed_s: float | None = None
    dwell_s: float = 0.0
    dwell_required_s: float = 1.0
    last_trial: TrialSummary | None = None
    #: Why mode and feedback cannot be changed now (None: they can).
    protocol_lock: str | None = None
    hand_at_start: bool = False
    questionnaire_due: str | None = None
    #: The wand's length now and the length it slides to (m).
    wand_length_m: float = 0.45
    wand_length_target_m: float = 0.45
    #: What this start found left open by a process that stopped (a crash, a kill), in words
    #: ("" : nothing): shown until a trial of this run ends.
    interrupted_note: str = ""


@dataclass(frozen=True)
class ParticipantProgress:
    """A participant's place in the protocol, read from the database."""

    label: str
    known: bool
    participant_index: int
    trials_done: int
    trials_total: int
    next_step: TrialSpec | None
    questionnaires_owed: int
    trials_per_mode: int = TRIALS_PER_MODE

    def describe(self) -> str:
        """One line: "P03: 1 of 14 trials done, next: direct trial 2 of 7, feedback shown"."""
        new = "" if self.known else " (new)"
        if self.next_step is None:
            rest = "protocol finished, practice trials only"
        else:
            rest = f"next: {describe_step(self.next_step, self.trials_per_mode)}"
        owed = ""
        if self.questionnaires_owed:
            owed = f", {self.questionnaires_owed} questionnaire(s) owed"
        return (
            f"{self.label}{new}: {self.trials_done} of {self.trials_total} trials done{owed}, "
            f"{rest}"
        )

    def as_json(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "known": self.known,
            "participant_index": self.participant_index,
            "trials_done": self.trials_done,
            "trials_total": self.trials_total,
            "next_step": _spec_json(self.next_step),
            "questionnaires_owed": self.questionnaires_owed,
            "summary": self.describe(),
        }


def _ask_realtime(priority: int | None) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority``; whether it was granted.

    A 1 kHz loop woken by a timer on a busy machine otherwise waits behind every other runnable
    thread and misses deadlines. The loop sleeps most of each period, so it cannot starve the
    machine (and Linux throttles real-time threads at 95 % of the CPU anyway).
    """
    if priority is None or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError):
        return False
    return True


def pose_json(T: pin.SE3 | None) -> dict[str, list[float]] | None:
    """A world pose as ``{"position_m": [...], "wxyz": [...]}`` (None stays None)."""
    if T is None:
        return None
    p, q = position_wxyz_from_se3(T)
    return {"position_m": p.tolist(), "wxyz": q.tolist()}


class Runtime:
    """Store + recorder + session + control loop thread, shared by the API and the viewer."""

    def __init__(self, config: RuntimeConfig, clock: Any = time.monotonic) -> None:
        self.config = config
        self.clock = clock
        design = config.design if config.design is not None else load_design()
        if config.wand_length_m is not None:
            design = design.with_overrides(wand_length_m=config.wand_length_m)
        self.design: Design = design
        # The command line's hybrid mapping parameters (serve --scaled-gain, ...) under the
        # design's: a design that sets one of them wins.
        self.session_config = design.session_config(
            control_period_s=config.control_period_s,
            sample_rate_hz=config.sample_rate_hz,
            **config.mapping_params.as_dict(),
        )
        self.layout: Layout = default_layout(config.robot, self.session_config.wand_length_m)
        self.registry = FrameRegistry(
            [Registration.from_transform("robot_base", self.layout.T_world_base)]
        )
        # The recorder first: it takes the file's writer lock (a second serve stops here) and
        # closes what a killed serve left open, before anything reads the protocol position.
        # A database that stops taking rows stops the arm (the fault state) until it is back
        # and the experimenter clears the fault; the rows are held meanwhile (Recorder).
        #: The study file did not exist before this start (a mistyped --db is a new, empty
        #: study): serve's start lines, /api/state's storage and the console's panel say so.
        self.new_database = not Path(config.db_path).exists()
        self.recorder = Recorder(config.db_path, on_health=self._on_storage_health)
        try:
            self.store = Store(config.db_path)
        except BaseException:
            self.recorder.close()
            raise
        self.interrupted_note = self._interrupted_words()
        self._lock = threading.Lock()
        # Orders what acts on the current session at once (an e-stop, a fault, a trial's
        # start) against set_participant's swap of it. Held only to read or replace
        # ``self.session`` and make that one call, never across a wait for the database: the
        # recorder's writer thread reports a failing file through _on_fault, which takes it.
        self._swap = threading.Lock()
        self._stop = threading.Event()
        self._loop_thread: threading.Thread | None = None
        self._closed = False
        self.realtime_scheduling = False
        self._fault_stop_t: float | None = None  # clock time of the last stop sent by _on_fault
        self._loop_ready = threading.Event()
        self._input_status: dict[str, Callable[[], dict[str, Any]]] = {}
        from robot.backends.sim import SimulatedArm
        from robot.model import load_robot

        self.robot = load_robot(config.robot)
        try:  # a real arm connects here; a refusal is serve's one-line start-up error
            self.backend = (config.backend_factory or SimulatedArm)(self.robot)
        except BaseException:
            self.store.close()
            self.recorder.close()
            raise
        # The design's targets, the same for every participant (computed once).
        self.targets = design.make_targets(self.robot, self.layout, self.session_config.seed)
        self.session_id: int | None = None
        self.session = self._new_session(config.participant)
        _keep_mode(self.session, config.mode)
        # Every hand pose, streamed or dragged, reaches whichever session is current.
        self.hand = HandInput(
            self.registry,
            lambda T, t, reanchor: self.session.submit_hand_pose(T, t, reanchor),
            self.clock,
            T_world_start_hand=self.layout.T_world_hand_start,
            limits=config.hand_limits or HandLimits(max_distance_m=self.layout.max_hand_distance_m),
        )
        # The console's registration (app.console.registration_step): the newest accepted one
        # in this database is in force from the start.
        self.registration = RegistrationStep(self, config.registration_threshold_m)
        self.registration.reuse_stored()
        self.fault_wall: float | None = None  # Unix time of the current fault
        self._drill_requested = False
        # The loop ticks the runtime, which forwards to the current session, so that selecting
        # another participant swaps the session without stopping the loop or the arm. A tick
        # that raises puts the session in its fault state (see _on_fault): the loop lives on.
        self.loop = ControlLoop(
            self, self.backend, config.control_period_s, on_fault=self._on_fault
        )

    # --- sessions and participants ----------------------------------------------------------------
    @property
    def participant_label(self) -> str:
        return self.session.participant_label

    def _new_session(self, label: str | None) -> Session:
        # The one label rule, wherever the label came from (API, console box, --participant).
        label = check_label(label) if label is not None else None
        label = label or self._resumed_label() or self._next_label()
        index = self._participant_index_for(label)
        participant_id = self.recorder.ensure_participant(label, index)
        protocol = self.design.protocol(index)
        completed, answered = self._progress(participant_id, protocol)
        session_id = self.recorder.create_session(
            participant_id,
            self.config.robot,
            self.session_config.wand_length_m,
            self.config.control_period_s,
            self.config.sample_rate_hz,
            config={
                **self.session_config.as_dict(),
                "source": "serve",
                "design": self.design.summary(),
                CLOCK_AT_START_KEY: float(self.clock()),
            },
            design=(self.design.text, self.design.sha256),
        )
        self.session_id = session_id
        return Session(
            self.robot,
            self.backend,
            self.layout,
            protocol,
            config=self.session_config,
            recorder=self.recorder,
            session_id=session_id,
            participant_label=label,
            participant_index=index,
            completed=completed,
            answered=answered,
            servo_config=self.config.servo_config,
            targets=self.targets,
        )

    def _progress(
        self, participant_id: int, protocol: Protocol
    ) -> tuple[list[TrialSpec], list[Condition]]:
        """The protocol steps this participant completed and the questionnaires answered,
        from the database (every session of theirs, this serve's and earlier ones)."""
        progress = self.recorder.progress(participant_id)
        completed = [
            spec
            for spec in protocol.trials
            if (spec.mode.value, spec.number, spec.feedback) in set(progress.completed)
        ]
        answered = [Condition(Mode(mode), feedback) for mode, feedback in progress.answered]
        return completed, answered

    def _resumed_label(self) -> str | None:
        """With no participant asked for: the participant whose session this start closed as
        interrupted (a crash or a kill), unless their protocol is finished."""
        for label in reversed(self.recorder.interrupted.participants):
            participant = self.store.participant(label)
            protocol = self.design.protocol(participant.participant_index)
            completed, _ = self._progress(participant.id, protocol)
            if len(completed) < len(protocol.trials):
                return label
        return None

    def _next_label(self) -> str:
        taken = {p.label for p in self.store.participants()}
        n = len(taken) + 1
        while f"P{n:02d}" in taken:
            n += 1
        return f"P{n:02d}"

    def set_participant(self, label: str) -> None:
        """Continue with participant ``label`` (created if new) in a new session row.

        Raises:
            InvalidLabel: ``label`` breaks the label rule (:mod:`app.data.text`).
            SessionStateError: a trial is waiting or running (stop it first).
            Faulted: the loop is in its fault state (clear it first).
        """
        check_label(label)
        with self._lock:
            snap = self.session.snapshot()
            if snap.fault is not None:  # a new session must not leave the fault state unseen
                raise Faulted(snap.fault.reason, snap.fault.t)
            if snap.state is SessionState.WAITING_FOR_START or snap.state in RUNNING_STATES:
                raise SessionStateError("stop the trial before changing participant", snap.state)
            if label == snap.participant_label:
                return
            old_id = self.session_id
            new = self._new_session(label)  # three round trips to the database's writer
            _keep_mode(new, snap.mode)
            with self._swap:
                # What reached the old session while the new one was made goes with the swap:
                # an e-stop or a fault latched now must not be left behind on a session no
                # view shows (the new one would have accepted poses and trials).
                now = self.session.snapshot()
                started = now.state is SessionState.WAITING_FOR_START or (
                    now.state in RUNNING_STATES
                )
                if not started:
                    if now.fault is not None:
                        new.enter_fault(now.fault.reason, now.fault.t)
                    if now.estopped:
                        new.emergency_stop()
                    self.session = new
            if started:  # a trial began meanwhile (another tab, a script): it keeps its session
                self.session_id = old_id
                if new.session_id is not None:
                    self.recorder.end_session(new.session_id)
                raise SessionStateError("stop the trial before changing participant", now.state)
            self.registration.store_with_session()
            if old_id is not None:
                self.recorder.end_session(old_id)

    def participant_progress(self, label: str) -> ParticipantProgress:
        """Where participant ``label`` stands in their protocol, from the database (a new
        label: the protocol they would get, nothing done).

        Raises:
            InvalidLabel: ``label`` breaks the label rule.
        """
        label = check_label(label)
        index = self._participant_index_for(label)
        protocol = self.design.protocol(index)
        try:
            participant_id: int | None = self.store.participant(label).id
        except NotFound:
            participant_id = None
        completed: list[TrialSpec] = []
        answered: list[Condition] = []
        if participant_id is not None:
            completed, answered = self._progress(participant_id, protocol)
        done = set(completed)
        next_step = next((spec for spec in protocol.trials if spec not in done), None)
        owed = len(protocol.next_step(completed, answered).questionnaires)
        return ParticipantProgress(
            label,
            participant_id is not None,
            index,
            len(done),
            len(protocol.trials),
            next_step,
            owed,
            self.design.per_condition,
        )

    def tick(self, t: float) -> None:
        """One control tick of the current session (called by the control loop)."""
        if self._drill_requested:
            self._drill_requested = False
            raise FaultDrill("fault drill requested by the experimenter")
        self.session.tick(t)

    def fault_drill(self) -> None:
        """Make the next control tick raise, as a real failure would: the arm stops and the
        fault is reported and recorded (a check of the safety chain before a session).

        Raises:
            SessionStateError: the loop is in its fault state already (a drill then would
                only be dropped: the first fault is the one kept).
        """
        fault = self.session.fault
        if fault is not None:
            raise SessionStateError(
                f"already in the fault state ({fault.reason}): clear the fault before a drill",
                self.session.snapshot().state,
            )
        self._drill_requested = True

    def _on_fault(self, exc: Exception, t: float) -> None:
        """A tick raised: stop the arm first, then latch the session's fault state (reported
        by /api/state, the view's banner and a ``fault`` event). Already in the fault state,
        the stop is re-sent at most every ``FAULT_STOP_REPEAT_S``. Never raises."""
        session = getattr(self, "session", None)
        try:
            now: float | None = self.clock()
        except Exception:  # the clock may be what failed (LoopFailed): stop regardless
            now = None
        last = self._fault_stop_t
        repeated = session is not None and session.fault is not None
        if not repeated or now is None or last is None or now - last >= FAULT_STOP_REPEAT_S:
            self._fault_stop_t = now
            try:
                self.backend.stop()
            except Exception as stop_exc:  # the session's e-stop below commands zero again
                say_failure("stopping the arm failed:", stop_exc)
        reason = f"{type(exc).__name__}: {exc}"[:500]
        try:
            with self._swap:  # the session current now (see set_participant)
                new = self.session.enter_fault(reason, t)
        except Exception as latch_exc:
            say_failure("latching the fault state failed:", latch_exc)
            new = True
        if new:
            self.fault_wall = time.time()
            say_failure(f"FAULT at t={t:.3f} s, the arm is stopped: {reason}", exc)

    def input_fault(self, source: str, exc: Exception) -> None:
        """A pose source's thread failed (not a refused pose): the fault state, as for a tick
        that raised (the arm stops; /api/state, the view's banner and a ``fault`` event)."""
        self._thread_fault(InputError(f"{source} input: {type(exc).__name__}: {exc}"))

    def view_fault(self, exc: Exception) -> None:
        """The view's drawing thread failed a frame (it draws on): the fault state, as for a
        failed input. Called for every failed frame; only the first latches a new fault."""
        self._thread_fault(ViewFailed(f"view: {type(exc).__name__}: {exc}"))

    def _thread_fault(self, reason: Exception) -> None:
        session = getattr(self, "session", None)
        self._on_fault(reason, session.snapshot().t if session is not None else 0.0)

    def _on_storage_health(self, health: StorageHealth) -> None:
        """The Recorder's writer thread: the file stopped (or resumed) taking rows."""
        session = getattr(self, "session", None)  # None while the runtime is being built
        if health.ok or session is None:
            return
        reason = StorageError(
            f"database writes failing ({health.error}); rows held in memory (at most "
            f"{health.max_held_rows} samples) and written when the file takes them again"
        )
        self._on_fault(reason, session.snapshot().t)

    def clear_fault(self) -> None:
        """The experimenter clears the fault: poses and trials are accepted again.

        Raises:
            SessionStateError: the database still cannot be written (the fault stays).
        """
        health = self.recorder.health()
        if not health.ok:
            raise SessionStateError(
                f"the database still cannot be written ({health.error}): the fault stays until "
                "it can",
                self.session.snapshot().state,
            )
        self.session.clear_fault()
        self.fault_wall = None

    # --- commands (the viewer's buttons and the API's routes) ----------------------------------
    def start_trial(
        self,
        mode: str | None = None,
        feedback: bool | None = None,
        force: bool = False,
        practice: bool = False,
    ) -> None:
        """Start the protocol's next trial, or with ``practice`` a practice trial (of ``mode``
        and ``feedback``, by default the current ones).

        It begins when the hand and the robot are at the start point, or at the next tick with
        ``force``.
        """
        self.registration.check_can_start()
        with self._swap:
            self.session.start_trial(mode=mode, feedback=feedback, force=force, practice=practice)

    def protocol_lock(self) -> str | None:
        """Why mode and feedback cannot change now (a protocol trial), or None."""
        return self.session.protocol_lock()

    def force_start(self) -> None:
        """Begin the waiting trial now, wherever the hand is."""
        self.session.force_start()

    def stop_trial(self) -> None:
        self.session.stop_trial()

    def set_mode(self, mode: str) -> None:
        self.session.set_mode(mode)

    def set_feedback(self, visible: bool) -> None:
        self.session.set_feedback(visible)

    def set_wand_length(self, length_m: float) -> None:
        self.session.set_wand_length(length_m)

    def reanchor(self) -> None:
        self.session.reanchor()

    def emergency_stop(self) -> None:
        with self._swap:  # the session current now, not one set_participant is replacing
            self.session.emergency_stop()

    def rearm(self) -> None:
        self.session.rearm()

    def snapshot(self) -> SessionSnapshot:
        return self.session.snapshot()

    def state(self) -> dict[str, Any]:
        """What GET /api/state returns: the snapshot, the loop counters, the hand source."""
        self.check_loop()
        snap = self.snapshot()
        out = state_json(snap)
        out["trials_per_mode"] = self.design.per_condition
        if snap.fault is not None:
            out["fault"] = {**out["fault"], "wall": self.fault_wall}
        out["external_stream"] = self.external_stream_active()
        out["inputs"] = {name: status() for name, status in self._input_status.items()}
        out["hand_source"] = self.hand.active_source
        box = self.layout.box
        out["workspace"] = {
            "lower_m": list(box.lower_m),
            "upper_m": list(box.upper_m),
            "table_z_m": box.table_z_m,
            "floor_z_m": box.floor_z_m,
            "max_hand_distance_m": self.hand.limits.max_distance_m,
        }
        out["protocol_lock"] = self.session.protocol_lock()
        out["loop"] = self.loop_stats()
        out["storage"] = self.storage_state()
        out["registration"] = self.registration.status()
        backend_status = getattr(self.backend, "status", None)
        out["backend"] = backend_status() if backend_status is not None else {"backend": "sim"}
        servo = self.config.servo_config
        out["servo"] = {
            "collision_envelope": servo is not None and servo.envelope is not None,
            "reduced_speed_mps": None if servo is None else servo.reduced_speed_mps,
            "tool_length_m": None if servo is None else servo.tool_length_m,
        }
        return out

    def _interrupted_words(self) -> str:
        """The trials this start closed as interrupted, for the panel ("": none)."""
        ids = set(self.recorder.interrupted.trials)
        if not ids:
            return ""
        sessions = {s.id: s.participant_id for s in self.store.sessions()}
        labels = {p.id: p.label for p in self.store.participants()}
        named = [
            f"{labels.get(sessions.get(t.session_id, -1), '?')} "
            + ("practice" if t.trial_number == 0 else f"{t.mode} trial {t.trial_number}")
            for t in self.store.trials()
            if t.id in ids
        ]
        return (
            "The last run stopped during a trial (a crash or a kill): "
            + ", ".join(named)
            + " closed as interrupted, kept as not completed (a protocol trial runs again)."
        )

    def storage_state(self) -> dict[str, Any]:
        """The recorder's health (``app.data.storage.StorageHealth``) and what this start
        closed as interrupted: GET /api/state's ``storage``."""
        out = self.recorder.health().as_json()
        out["path"] = str(Path(self.config.db_path).resolve())
        out["new_file"] = self.new_database
        interrupted = self.recorder.interrupted
        out["interrupted_at_start"] = {
            "trials": list(interrupted.trials),
            "sessions": list(interrupted.sessions),
        }
        return out

    def desired_pose(self) -> pin.SE3 | None:
        """The desired effector in W while a target runs, else None (one lock, no snapshot:
        the viewer's fast lane reads it at twice its frame rate)."""
        return self.session.desired_pose()

    def view_state(self) -> ViewState | None:
        """What the viewer draws, from one snapshot; None before the first control tick.

        Only the snapshot is read: the robot model's and the backend's Pinocchio data belong
        to the control thread.
        """
        self.check_loop()
        snap = self.snapshot()
        T_eff = snap.T_world_effector
        if T_eff is None or not snap.q.size:
            return None
        q = snap.q
        nxt = snap.next_step
        per_mode = self.design.per_condition
        questionnaire_due = None
        if snap.questionnaire_due is not None:
            due = snap.questionnaire_due
            fb = "with" if due.feedback else "without"
            questionnaire_due = f"{due.mode.value}, {fb} feedback"
            next_step = f"questionnaire ({questionnaire_due})"
        elif nxt is None:
            next_step = "protocol finished"
        else:
            next_step = describe_step(nxt, per_mode)
        waiting_or_running = snap.trial_running or snap.state is SessionState.WAITING_FOR_START
        current = snap.trial if waiting_or_running and snap.trial is not None else None
        return ViewState(
            q=q,
            T_world_effector=T_eff,
            T_world_desired=snap.T_world_desired,
            T_world_target=snap.T_world_target,
            T_world_hand=snap.T_world_hand,
            in_tolerance=snap.in_tolerance,
            feedback=snap.feedback_visible,
            mode=snap.mode.value,
            state=snap.state.value,
            estopped=snap.estopped,
            participant=snap.participant_label,
            trial_number=snap.trial_number or None,
            trials_per_mode=self.design.per_condition,
            target_index=snap.target_index,
            targets_per_trial=snap.n_targets,
            dwell_fraction=snap.dwell_progress if snap.in_tolerance else 0.0,
            time_on_target_s=snap.time_on_target_s,
            position_error_m=snap.position_error_to_target_m,
            angle_error_rad=snap.angle_error_to_target_rad,
            recent_target_times_s=snap.recent_target_times_s,
            show_start_marker=snap.state is SessionState.WAITING_FOR_START,
            external_stream=self.external_stream_active(),
            next_step=next_step,
            fault=None if snap.fault is None else snap.fault.reason,
            hand_source=self.hand.active_source,
            input_lost=snap.input_lost,
            awaiting_hand=snap.awaiting_hand,
            storage_problem=self._storage_problem(),
            trial_running=snap.trial_running,
            practice=snap.practice,
            current_step=None if current is None else describe_step(current, per_mode),
            after_step=(
                None if snap.after_step is None else describe_step(snap.after_step, per_mode)
            ),
            next_condition=None if nxt is None else (nxt.mode.value, nxt.feedback),
            next_number=None if nxt is None else nxt.number,
            trial_elapsed_s=snap.trial_elapsed_s,
            dwell_s=snap.dwell_s,
            dwell_required_s=snap.dwell_required_s,
            last_trial=snap.last_trial,
            protocol_lock=self.session.protocol_lock(),
            hand_at_start=snap.hand_at_start,
            questionnaire_due=questionnaire_due,
            wand_length_m=snap.wand_length_m,
            wand_length_target_m=snap.wand_length_target_m,
            interrupted_note=self.interrupted_note,
        )

    def _storage_problem(self) -> str | None:
        """One line for the console while rows do not reach the database, else None."""
        health = self.recorder.health()
        if health.ok:
            return None
        dropped = f", {health.dropped_rows} dropped" if health.dropped_rows else ""
        return (
            f"database writes failing: {health.error}; {health.held_rows} rows held in memory "
            f"(at most {health.max_held_rows}){dropped}"
        )

    # --- pose sources (app.inputs.hand) ----------------------------------------------------------
    def submit_hand_poses(
        self, poses: Sequence[tuple[str, pin.SE3, float]], source: str = "api"
    ) -> StreamAck:
        """An external stream's poses (frame, T_frame_hand, t_sent_s): see HandInput.

        Raises:
            Faulted: the loop is in its fault state (even for a pose the jump guard holds).
        """
        self._refuse_in_fault()
        # During a registration the tool's poses in the frame being registered are the
        # tracker's frames it reads a point from, as NatNet's are (log_tracker_frame): a
        # tracker that streams over the API can "Record point" too. Read before the hand takes
        # them (unregistered, the tracker's raw coordinates may be too far for the hand's
        # guard), from the source that may drive only.
        step = self.registration
        if step.active:
            self.hand.check_source(source)
            now = self.clock()
            for frame, T_frame_tool, _ in poses:
                if frame == step.frame:
                    step.observe(T_frame_tool, now)
        return self.hand.submit_stream(poses, source)

    def check_hand_source(self, source: str) -> None:
        """Refuse a pose of ``source`` before it is parsed into a transform: 503 in the fault
        state, 409 when another source drives the hand (see HandInput.check_source).

        Raises:
            Faulted: the loop is in its fault state.
            SourceConflict: another source drives the hand.
        """
        self._refuse_in_fault()
        self.hand.check_source(source)

    def _refuse_in_fault(self) -> None:
        fault = self.session.fault
        if fault is not None:
            raise Faulted(fault.reason, fault.t)

    def set_hand_source(self, source: str | None) -> None:
        """The experimenter's switch of the hand source (None: the next one to send)."""
        self.hand.set_active_source(source)

    def external_stream_active(self) -> bool:
        """Whether an API client sent a hand pose recently (the gizmo then only follows)."""
        return self.hand.external_stream_active()

    def streamed_hand(self) -> pin.SE3 | None:
        """The last hand pose an API client submitted, in W (None before the first)."""
        return self.hand.streamed_hand()

    def log_tracker_frame(self, source: str, frame: TrackerFrame) -> None:
        """Log one tracker frame (arrival time on the session clock, Motive's stamps) in the
        current session's ``tracker_frames``."""
        self.registration.observe(frame.T_tracker_body, frame.t_arrival_s)
        if self.session_id is None:
            return
        stamps = (frame.stamp_mid_exposure, frame.stamp_data_received, frame.stamp_transmit)
        self.recorder.tracker_frame(
            self.session_id,
            frame.t_arrival_s,
            source,
            frame.frame_number,
            frame.T_tracker_body is not None,
            stamps,
            frame.clock_frequency_hz,
        )

    def add_input_status(self, name: str, status: Callable[[], dict[str, Any]]) -> None:
        """Show a pose source's status (a tracker's connection and counters) in the state."""
        self._input_status[name] = status

    def submit_gizmo_pose(self, T_world_hand: pin.SE3, client: str | int = "") -> StreamAck:
        """One tab's drag gizmo as the hand; SourceConflict while another source drives."""
        self._refuse_in_fault()
        return self.hand.submit_gizmo(T_world_hand, client)

    def gizmo_client(self) -> str | None:
        """The viser client id whose gizmo drives the hand (None: no gizmo does)."""
        active = self.hand.active_source
        if active is None or not active.startswith(GIZMO_PREFIX):
            return None
        return active[len(GIZMO_PREFIX) :]

    # --- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the control loop thread (real-time paced)."""
        if self._loop_thread is not None:
            return
        self._loop_thread = threading.Thread(
            target=self._run_loop, name="wand-teleop-control", daemon=True
        )
        self._loop_thread.start()

        self._loop_ready.wait(timeout=5.0)

    def check_loop(self) -> None:
        """The control loop's liveness, checked by its readers (the view's frames, GET
        /api/state): no tick for :data:`LOOP_STALL_S` while it runs is the fault state."""
        last = self.loop.last_tick_wall
        if self._loop_thread is None or last is None or self._stop.is_set():
            return
        age = self.clock() - last
        if age > LOOP_STALL_S and self.session.fault is None:
            self._thread_fault(
                LoopFailed(f"control loop: no tick for {age:.1f} s (stalled); the arm is stopped")
            )

    def _run_loop(self) -> None:
        """The control thread. It ends only when the runtime closes: ``run_realtime`` takes
        every tick's exception to the fault state itself, and one raised outside a tick (the
        clock, the pacing sleep) stops the arm, latches the fault and the loop is run again."""
        try:
            self.realtime_scheduling = _ask_realtime(self.config.realtime_priority)
        except Exception as exc:  # the loop runs at the default priority, as when refused
            say_failure("asking for real-time scheduling failed:", exc)
        finally:
            self._loop_ready.set()
        while not self._stop.is_set():
            try:
                self.loop.run_realtime(self._stop, clock=self.clock)
            except Exception as exc:  # the top of the control thread
                self._on_fault(LoopFailed(f"control loop: {type(exc).__name__}: {exc}"), 0.0)
                self._stop.wait(LOOP_RESTART_S)
            except BaseException as exc:  # not an error to tick on: the arm is stopped first
                with contextlib.suppress(Exception):
                    self.backend.stop()
                say_failure("the control loop ended, the arm is stopped:", exc)
                raise

    def close(self) -> None:
        """Stop the loop, stop the arm, close the recorder (everything written). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._loop_thread is not None:
            self._loop_thread.join(timeout=5.0)
        self.backend.stop()
        close_backend = getattr(self.backend, "close", None)  # a real arm: Stop, disconnect
        if close_backend is not None:
            close_backend()
        try:
            self._close_session()
            self.recorder.close()
        finally:
            self.store.close()

    def _close_session(self) -> None:
        snap = self.session.snapshot()
        if snap.state in RUNNING_STATES or snap.state is SessionState.WAITING_FOR_START:
            self.session.stop_trial()  # recorded as not completed
        if self.session_id is not None:
            self.recorder.end_session(self.session_id)

    def loop_stats(self) -> dict[str, float]:
        """Control loop counters since start (ticks run, deadlines missed)."""
        return {
            "ticks": float(self.loop.ticks),
            "missed_ticks": float(self.loop.missed_ticks),
            "missed_tick_fraction": float(self.loop.missed_tick_fraction),
            "faulted_ticks": float(self.loop.faulted_ticks),
            "control_period_s": float(self.loop.control_period_s),
            "realtime_scheduling": float(self.realtime_scheduling),
        }

    # --- questionnaires -------------------------------------------------------------------------
    def questionnaires_due(self, participant: str) -> tuple[Condition, ...]:
        """The questionnaires participant ``participant`` owes now, the oldest first (empty:
        none). The one rule behind ``GET /api/questionnaires/due`` and the refusal of an undue
        questionnaire: the current participant's are the session's (it knows a trial that just
        ended before the database does); anyone else's follow from the database, by the same
        protocol rule (due after their trial, until answered).

        Raises:
            NotFound: no participant with this label.
        """
        session = self.session
        if participant == session.participant_label:
            return session.questionnaires_due()
        p = self.store.participant(participant)
        protocol = self.design.protocol(p.participant_index)
        completed, answered = self._progress(p.id, protocol)
        return protocol.next_step(completed, answered).questionnaires

    def add_questionnaire(
        self, participant: str, mode: str, feedback: bool, answers: Sequence[int]
    ) -> dict[str, Any]:
        """Store one questionnaire, if it is due (:meth:`questionnaires_due`).

        Raises:
            NotFound: no participant with this label.
            InvalidAnswer: an answer outside the scale.
            DuplicateAnswer: this condition's questionnaire is answered already.
            QuestionnaireNotDue: not due (a condition not run yet, or not in the protocol):
                stored, it would block the real questionnaire later and enter the report.
        """
        p = self.store.participant(participant)
        condition = Condition(parse_mode(mode), bool(feedback))
        # The lock keeps the participant (and so the session) from changing between the check
        # and the acknowledgement.
        with self._lock:
            due = self.questionnaires_due(p.label)
            answered = any(
                (q.mode, q.feedback) == (condition.mode.value, condition.feedback)
                for q in self.store.questionnaires(p.id)
            )
            if condition not in due and not answered:  # answered: the store says so (409)
                raise QuestionnaireNotDue(
                    p.label, condition.describe(), [c.describe() for c in due]
                )
            qid = self.store.add_questionnaire(p.id, mode, feedback, answers)
            session = self.session
            if session.participant_label == p.label:
                session.acknowledge_questionnaire(condition.mode, condition.feedback)
        row = next(q for q in self.store.questionnaires(p.id) if q.id == qid)
        return self._questionnaire_json(p.label, row)

    def questionnaires(self, participant: str | None = None) -> list[dict[str, Any]]:
        """Stored questionnaires (of one participant, or all); NotFound for an unknown label."""
        labels = {p.id: p.label for p in self.store.participants()}
        if participant is None:
            rows = self.store.questionnaires()
        else:
            rows = self.store.questionnaires(self.store.participant(participant).id)
        return [self._questionnaire_json(labels[q.participant_id], q) for q in rows]

    @staticmethod
    def _questionnaire_json(label: str, q: Any) -> dict[str, Any]:
        return {
            "participant": label,
            "mode": q.mode,
            "feedback": q.feedback,
            "answers": list(q.answers),
            "submitted_wall": q.submitted_wall,
        }

    def _participant_index_for(self, label: str) -> int:
        try:
            return self.store.participant(label).participant_index
        except NotFound:
            # A new participant takes the next index (the protocol alternates the start mode).
            return len(self.store.participants())


def _keep_mode(session: Session, mode: Mode | str) -> None:
    """Show ``mode`` before the next trial; a finished participant has no next trial, and no
    mode to switch (the session refuses it)."""
    if session.snapshot().state is not SessionState.FINISHED:
        session.set_mode(mode)


def _spec_json(spec: TrialSpec | None) -> dict[str, Any] | None:
    if spec is None:
        return None
    return {"mode": spec.mode.value, "number": spec.number, "feedback": spec.feedback}


def _summary_json(summary: TrialSummary | None) -> dict[str, Any] | None:
    if summary is None:
        return None
    return {
        "mode": summary.mode.value,
        "number": summary.number,
        "feedback": summary.feedback,
        "practice": summary.practice,
        "completed": summary.completed,
        "targets_reached": summary.targets_reached,
        "n_targets": summary.n_targets,
        "target_times_s": list(summary.target_times_s),
        "median_time_s": summary.median_time_s,
        "duration_s": summary.duration_s,
    }


def _deg(angle_rad: float | None) -> float | None:
    return None if angle_rad is None else angle_deg(angle_rad)


def state_json(snap: SessionSnapshot) -> dict[str, Any]:
    """The snapshot as plain JSON values: poses in W (position_m + wxyz), angles in degrees."""
    due = snap.questionnaire_due
    return {
        "t_s": snap.t,
        "state": snap.state.value,
        "trial_running": snap.trial_running,
        "mode": snap.mode.value,
        "wand_length_m": snap.wand_length_m,
        "wand_length_target_m": snap.wand_length_target_m,
        "feedback": snap.feedback_visible,
        "participant": snap.participant_label,
        "participant_index": snap.participant_index,
        "step_index": snap.step_index,
        "n_steps": snap.n_steps,
        "trial": _spec_json(snap.trial),
        "trial_number": snap.trial_number,
        "trials_per_mode": TRIALS_PER_MODE,
        "practice": snap.practice,
        "next_step": _spec_json(snap.next_step),
        "after_step": _spec_json(snap.after_step),
        "trial_elapsed_s": snap.trial_elapsed_s,
        "last_trial": _summary_json(snap.last_trial),
        "questionnaire_due": None
        if due is None
        else {"mode": due.mode.value, "feedback": due.feedback},
        "target_index": snap.target_index,
        "n_targets": snap.n_targets,
        "target_kind": snap.target_kind,
        "target": pose_json(snap.T_world_target),
        "hand_target": pose_json(snap.T_world_hand_target),
        "hand_target_nominal": pose_json(snap.T_world_hand_target_nominal),
        "in_tolerance": snap.in_tolerance,
        "dwell_progress": snap.dwell_progress,
        "dwell_s": snap.dwell_s,
        "dwell_required_s": snap.dwell_required_s,
        "time_on_target_s": snap.time_on_target_s,
        "recent_target_times_s": list(snap.recent_target_times_s),
        "targets_reached": snap.targets_reached,
        "hand": pose_json(snap.T_world_hand),
        "desired": pose_json(snap.T_world_desired),
        "effector": pose_json(snap.T_world_effector),
        "q_rad": snap.q.tolist(),
        "errors": {
            "position_to_target_m": snap.position_error_to_target_m,
            "angle_to_target_deg": _deg(snap.angle_error_to_target_rad),
            "position_to_desired_m": snap.position_error_to_desired_m,
            "angle_to_desired_deg": _deg(snap.angle_error_to_desired_rad),
        },
        "watchdog_tripped": snap.watchdog_tripped,
        "estopped": snap.estopped,
        "fault": None if snap.fault is None else {"reason": snap.fault.reason, "t_s": snap.fault.t},
        "input_lost": snap.input_lost,
        "awaiting_hand": snap.awaiting_hand,
        "hand_at_start": snap.hand_at_start,
        "start_hand": pose_json(snap.T_world_start_hand),
        "start_effector": pose_json(snap.T_world_start_effector),
    }
