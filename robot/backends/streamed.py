"""What the streamed backends share: a thread of the backend's own sends the controller's latest
command to the arm at ``rate_hz``.

A real arm's command interface is slower than the 1 kHz controller (Kortex's high-level API at
about 40 Hz, MoveIt Servo's input topic at its publish period), and a call to it can stall (a
lost packet, a busy arm). So the controller's calls never wait on the network, and the stream
thread talks to the arm:

- :meth:`StreamedArm.command_joint_velocities` checks and stores the command with its time,
  under ``_lock``, which is held only for a few assignments and never across a call to the arm;
- every cycle, :meth:`StreamedArm._cycle` (the backend's, run without a lock held) reads the arm
  and sends the stored command, or stops the arm when the controller has gone quiet; it decides
  what to send and sends it with ``_send_lock`` held, which a stop takes too, so a stop is never
  overtaken by a command decided before it (a stop waits at most for one send under way, which
  the backend bounds by its calls' timeout; never for a read of the arm);
- an exception in a cycle never ends the thread: it is kept (the first one wins) and raised from
  the next :meth:`StreamedArm.read_state`, in the control thread, whose fault handler stops
  everything; the backend's :meth:`StreamedArm._on_stream_error` says what the stream itself
  does about it.

Subclasses (:class:`robot.backends.kortex.KortexArm`, :class:`robot.backends.ros.RosServoArm`)
call :meth:`StreamedArm._init_stream` first in their constructor, then :meth:`StreamedArm._start`
when their configuration is set; they implement ``_connect``, ``_disconnect``, ``_cycle``,
``_on_command`` and ``_on_stream_error``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from robot.backends.base import RobotState
from robot.errors import BackendFault, BackendUnavailable, InvalidConfiguration
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]

_log = logging.getLogger("wand_teleop.backend")


class StreamedArm(ABC):
    """The stream thread, the stored command and the latched fault of a streamed backend."""

    #: The stream's name in a fault's message ("Kortex stream: ...").
    STREAM_NAME = "stream"

    def _init_stream(self, robot: RobotModel, clock: Callable[[], float], rate_hz: float) -> None:
        self.robot = robot
        self._clock = clock
        self._period_s = 1.0 / rate_hz
        self._nq = robot.nq
        # Guards the stored command, its time, _stopped and the subclass's flags: held for a
        # few assignments only, never across a call to the arm, so the control loop's
        # command_joint_velocities (1 kHz, inside the controller's and the session's locks)
        # never waits on the network.
        self._lock = threading.Lock()
        # Orders what goes to the arm: held while a cycle decides on and sends a command, and
        # around every stop, so no command decided before a stop reaches the arm after it.
        # Never taken by the controller's calls; never held around a read of the arm.
        self._send_lock = threading.Lock()
        self._command: Vector = np.zeros(self._nq)
        self._t_command = -math.inf
        self._stopped = True  # nothing to send until the controller commands
        self._error: BaseException | None = None
        self._closed = False
        self._wake = threading.Event()
        self._state: RobotState | None = None
        # Why the stream thread ended while not closed: raised by every read_state from then on
        # (the backend cannot move the arm any more; a new one must be made).
        self._dead: str | None = None
        # Counters, for /api/state and the tests.
        self.cycles = 0
        self.stops = 0
        self.watchdog_stops = 0
        self.faults = 0

    def _start(self, where: str, thread_name: str) -> None:
        """Connect (undoing a half-made connection on failure) and start the stream thread.

        Raises:
            BackendUnavailable: the connection failed (``where`` says what was tried).
        """
        try:
            self._connect()
        except BaseException as exc:
            self._disconnect()
            if isinstance(exc, BackendUnavailable):
                raise
            raise BackendUnavailable(f"cannot {where}: {type(exc).__name__}: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
        self._thread.start()

    # --- what the subclass provides -----------------------------------------------------------
    @abstractmethod
    def _connect(self) -> None:
        """Connect to the arm and read its first state (``self._state``)."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Undo what ``_connect`` made, also when it stopped half-way; never raises."""

    @abstractmethod
    def _cycle(self) -> None:
        """One cycle of the stream, no lock held (never called once closed): it takes
        ``_lock`` to read the command and ``_send_lock`` around what it sends."""

    @abstractmethod
    def _on_stream_error(self) -> None:
        """After a cycle raised (the fault is latched), no lock held."""

    # --- the controller's side ----------------------------------------------------------------
    def read_state(self) -> RobotState:
        """The last state the stream read.

        Raises:
            BackendFault: the stream failed (a refused command, a lost connection, the arm in
                fault) since the last call: raised once, here, in the control thread.
        """
        if self._dead is not None:
            raise BackendFault(self._dead)
        error, self._error = self._error, None
        if error is not None:
            raise error
        state = self._state
        assert state is not None  # set before _connect returns
        return state

    def command_joint_velocities(self, dq: Vector) -> None:
        """Store the joint velocities (rad/s) for the stream's next cycle.

        Raises:
            InvalidConfiguration: wrong length or a non-finite entry (refused, nothing stored).
        """
        arr = np.asarray(dq, dtype=np.float64)
        if arr.shape != (self._nq,) or not bool(np.isfinite(arr).all()):
            raise InvalidConfiguration(
                f"{self.robot.name}: expected {self._nq} finite joint velocities (rad/s), "
                f"got {arr.tolist()}"
            )
        command = arr.copy()
        with self._lock:
            self._command = command
            self._t_command = self._clock()
            self._stopped = False
            self._on_command()

    @abstractmethod
    def _on_command(self) -> None:
        """A command was stored (``_lock`` held, so no call to the arm here): what else the
        subclass resets."""

    def _commanded_recently(self, timeout_s: float) -> bool:
        """Whether the controller's last command is at most ``timeout_s`` old."""
        return self._clock() - self._t_command <= timeout_s

    # --- the stream ---------------------------------------------------------------------------
    def _run(self) -> None:
        """The thread's top: anything that escapes the stream's loop (not a cycle's failure,
        which the loop handles) ends the stream for good, so it stops the arm and every later
        read_state raises, where the control loop's fault handler stops everything and shows
        and records it; nothing is left streaming a stale command, or silently not streaming."""
        try:
            self._stream()
        except BaseException as exc:
            self._dead = (
                f"{self.STREAM_NAME} thread ended: {type(exc).__name__}: {exc}; the arm was "
                "stopped, restart serve to drive it again"
            )
            self.faults += 1
            _log.error("%s", self._dead, exc_info=exc)
            try:
                with self._lock:
                    self._stopped = True
                self._on_stream_error()
            except Exception:
                _log.exception("%s: the stop after the thread's end failed", self.STREAM_NAME)

    def _stream(self) -> None:
        deadline = time.monotonic()
        while not self._closed:
            try:
                if not self._closed:
                    self._cycle()
            except Exception as exc:  # the thread must outlive any cycle
                self._latch(exc)
                self._on_stream_error()
            self.cycles += 1
            deadline += self._period_s
            now = time.monotonic()
            if deadline < now:  # late (a slow call): no burst of catch-up cycles
                deadline = now
            self._wake.wait(deadline - now)

    def _end_stream(self) -> None:
        """Mark closed and wait for the stream thread to end (before disconnecting)."""
        self._closed = True
        self._wake.set()
        self._thread.join(timeout=5.0)

    def _latch(self, exc: BaseException) -> None:
        """Keep the failure for the control thread's next read_state (the first one wins)."""
        if not isinstance(exc, BackendFault):
            exc = BackendFault(f"{self.STREAM_NAME}: {type(exc).__name__}: {exc}")
        if self._error is None:
            self._error = exc
        # Counted once kept: whoever sees the count go up finds the fault in read_state.
        self.faults += 1
