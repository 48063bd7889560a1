"""The control loop: the one place that knows whether time is real or simulated.

Each tick calls ``on_tick(t)`` (a pose source such as the simulated participant, optional), then
``session.tick(t)`` (mapping -> desired effector -> servo command), then ``backend.step(dt)`` when
the backend integrates its own motion (the simulated arm; a real arm moves by itself).

``run_realtime`` paces ticks with ``time.monotonic`` and counts the deadlines it missed;
``step_n`` / ``run_for`` / ``run_until`` advance simulated time as fast as the machine allows,
with tick ``k`` at exactly ``t_start + k * control_period_s`` (no accumulated rounding).

The real-time loop never dies of an exception in a tick (a pose source, the session, the
backend's step): the exception goes to ``on_fault(exc, t)`` (by default: the backend is stopped
and the traceback printed) and the loop keeps its period, so the owner can report the fault and
the arm is commanded at every tick (the session's fault state commands zero). The simulated
methods let exceptions through unless an ``on_fault`` was given: a study run or a test should
stop at its first error.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

from app.errors import say_failure


class Tickable(Protocol):
    """What the loop drives: :class:`app.experiment.session.Session` (``t``: s, its clock)."""

    def tick(self, t: float) -> None: ...


OnTick = Callable[[float], None]
#: Called with the exception a tick raised and the tick's time (s); must not raise.
OnFault = Callable[[Exception, float], None]


class ControlLoop:
    """Drives a session and its backend at a fixed control period (seconds).

    Args:
        session: called with ``tick(t)`` once per control period.
        backend: the robot backend; if it has ``step(dt)`` (the simulated arm) it is integrated
            for ``dt`` seconds after each session tick.
        control_period_s: seconds between ticks (0.001 under ``serve``, 0.01 by default under
            ``simulate``).
        t_start: the session time of the first simulated tick.
        on_fault: what to do with an exception raised in a tick (see the module docstring);
            None: under ``run_realtime``, stop the backend and print the traceback.
    """

    def __init__(
        self,
        session: Tickable,
        backend: object,
        control_period_s: float,
        t_start: float = 0.0,
        on_fault: OnFault | None = None,
    ) -> None:
        if not control_period_s > 0.0:
            raise ValueError(f"control_period_s must be > 0, got {control_period_s}")
        self.session = session
        self.backend = backend
        self.control_period_s = float(control_period_s)
        self._step: Callable[[float], None] | None = getattr(backend, "step", None)
        self._t_start = float(t_start)
        self._k = 0  # simulated ticks done
        self.ticks = 0  # ticks run in real time
        self.missed_ticks = 0  # deadlines skipped in real time because a tick ran late
        self.on_fault = on_fault
        self.faulted_ticks = 0  # ticks that raised (each handed to on_fault)
        self.last_tick_wall: float | None = None  # clock reading of the last real-time tick

    # --- simulated time -------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Session time (s) of the next simulated tick."""
        return self._t_start + self._k * self.control_period_s

    def step_n(self, n: int, on_tick: OnTick | None = None) -> float:
        """Run ``n`` simulated ticks; returns the session time of the next tick."""
        if self.on_fault is not None:
            return self._step_n_guarded(n, on_tick)
        dt = self.control_period_s
        tick = self.session.tick
        step = self._step
        t_start = self._t_start
        k = self._k
        for _ in range(n):
            t = t_start + k * dt
            if on_tick is not None:
                on_tick(t)
            tick(t)
            if step is not None:
                step(dt)
            k += 1
        self._k = k
        return self.t

    def _step_n_guarded(self, n: int, on_tick: OnTick | None) -> float:
        dt = self.control_period_s
        for _ in range(n):
            t = self.t
            self._guarded(t, dt, on_tick)
            self._k += 1
        return self.t

    def _guarded(self, t: float, dt: float, on_tick: OnTick | None) -> None:
        """One tick (source, session, then the backend's integration over ``dt``); an
        exception goes to the fault handler instead of ending the loop."""
        try:
            if on_tick is not None:
                on_tick(t)
            self.session.tick(t)
        except Exception as exc:  # the loop must outlive any tick
            self._fault(exc, t)
        if self._step is not None and dt > 0.0:
            try:
                self._step(dt)
            except Exception as exc:
                self._fault(exc, t)

    def _fault(self, exc: Exception, t: float) -> None:
        self.faulted_ticks += 1
        handler = self.on_fault
        try:
            if handler is None:
                self._default_fault(exc, t)
            else:
                handler(exc, t)
        except Exception:  # a failing handler must not end the loop either
            self._default_fault(exc, t)

    def _default_fault(self, exc: Exception, t: float) -> None:
        """Stop the backend and say so; never raises."""
        stop = getattr(self.backend, "stop", None)
        if stop is not None:
            try:
                stop()
            except Exception as stop_exc:
                say_failure("stopping the arm failed:", stop_exc)
        if self.faulted_ticks == 1 or self.faulted_ticks % 1000 == 0:
            say_failure(f"control tick at t={t:.3f} s failed:", exc)

    def run_for(self, duration_s: float, on_tick: OnTick | None = None) -> float:
        """Run simulated ticks covering ``duration_s`` seconds; returns the next tick's time."""
        return self.step_n(round(duration_s / self.control_period_s), on_tick)

    def run_until(
        self,
        done: Callable[[], bool],
        max_duration_s: float,
        on_tick: OnTick | None = None,
        check_every: int = 25,
    ) -> bool:
        """Run simulated ticks until ``done()`` is true or ``max_duration_s`` has passed.

        ``done`` is checked every ``check_every`` ticks (it may take the session lock).
        Returns whether ``done()`` became true.
        """
        n_max = round(max_duration_s / self.control_period_s)
        n = 0
        while n < n_max:
            if done():
                return True
            chunk = min(check_every, n_max - n)
            self.step_n(chunk, on_tick)
            n += chunk
        return done()

    # --- real time ------------------------------------------------------------------------
    @property
    def missed_tick_fraction(self) -> float:
        """Fraction of real-time deadlines skipped because a tick (or the OS) ran late."""
        total = self.ticks + self.missed_ticks
        return self.missed_ticks / total if total else 0.0

    def run_realtime(
        self,
        stop_event: threading.Event,
        on_tick: OnTick | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        """Tick at the control period on ``clock`` (seconds) until ``stop_event`` is set.

        The session is ticked with the clock's reading. A tick that starts more than one period
        after its deadline skips the deadlines it missed (counted in ``missed_ticks``) instead of
        running a burst of catch-up ticks, which would move the robot in jerks.
        """
        period = self.control_period_s
        step = self._step
        deadline = clock()
        t_last = deadline
        while not stop_event.is_set():
            now = clock()
            if now < deadline:
                sleep(deadline - now)
                now = clock()
            late = now - deadline
            if late > period:
                skipped = int(late // period)
                self.missed_ticks += skipped
                deadline += skipped * period
            # Integrate the last command over the time that really passed, then tick at `now`
            # (the simulated order, tick-then-step, is the same sequence shifted by one call).
            try:
                if step is not None and now > t_last:
                    step(now - t_last)
                t_last = now
                if on_tick is not None:
                    on_tick(now)
                self.session.tick(now)
            except Exception as exc:  # the loop must outlive any tick
                t_last = now
                self._fault(exc, now)
            self.ticks += 1
            self.last_tick_wall = now
            deadline += period
