"""The runtime (app.console.runtime): what acts on the session while a participant change
builds the next one, the control loop's thread outliving what fails in it, and the fault
handler with a backend whose reads keep failing: the arm is stopped at once on a new fault, and
a tick that keeps raising in the fault state re-sends the stop at most once a second, not at
every tick (for the Gen3 each stop is a Base.Stop over the network, and the loop ticks at
1 kHz)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from app.console.runtime import FAULT_STOP_REPEAT_S, Runtime, RuntimeConfig
from app.errors import Faulted
from app.experiment.session import SessionState, SessionStateError
from robot import BackendFault
from robot.backends.base import RobotState
from robot.backends.sim import SimulatedArm
from robot.model import RobotModel


def during_new_session(rt: Runtime, monkeypatch: pytest.MonkeyPatch, act: Callable[[], None]):
    """Run ``act`` while set_participant builds the next session (after its database round
    trips, before the swap), as an e-stop or a fault from another thread would."""
    build = rt._new_session

    def slow(label: str | None):
        new = build(label)
        act()
        return new

    monkeypatch.setattr(rt, "_new_session", slow)


def test_an_estop_while_the_participant_changes_stays_latched(runtime, monkeypatch) -> None:
    during_new_session(runtime, monkeypatch, runtime.emergency_stop)
    runtime.set_participant("P02")
    snap = runtime.snapshot()
    assert snap.participant_label == "P02"
    assert snap.estopped  # it was latched on P01's session alone, which no view shows


def test_a_fault_while_the_participant_changes_stays_latched(runtime, monkeypatch) -> None:
    during_new_session(
        runtime, monkeypatch, lambda: runtime._on_fault(RuntimeError("encoder lost"), 1.0)
    )
    runtime.set_participant("P02")
    snap = runtime.snapshot()
    assert snap.participant_label == "P02"
    assert snap.fault is not None and "encoder lost" in snap.fault.reason
    with pytest.raises(Faulted):  # the new session refuses trials until cleared
        runtime.start_trial(force=True)


def test_a_trial_started_while_the_participant_changes_keeps_its_session(
    runtime, monkeypatch
) -> None:
    during_new_session(runtime, monkeypatch, lambda: runtime.start_trial(force=True))
    with pytest.raises(SessionStateError, match="stop the trial"):
        runtime.set_participant("P02")
    snap = runtime.snapshot()
    assert snap.participant_label == "P01"
    assert snap.state is SessionState.WAITING_FOR_START
    runtime.stop_trial()
    monkeypatch.undo()  # no trial starts this time
    runtime.set_participant("P02")  # once stopped, the change goes through
    assert runtime.snapshot().participant_label == "P02"
    runtime.recorder.flush()
    sessions = runtime.store.sessions(runtime.store.participant("P02").id)
    # The session made for the refused change is ended, not left open.
    assert len(sessions) == 2
    assert sessions[0].ended_wall is not None and sessions[1].ended_wall is None


def test_the_control_thread_outlives_a_failure_outside_a_tick(tmp_path: Path) -> None:
    """The loop's clock raises once (outside any tick): the arm is stopped, the fault is
    latched and shown, and the loop runs again (the control thread had ended, silently)."""
    rt = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="P01"))
    clock = rt.clock
    calls = {"n": 0}

    def flaky() -> float:
        calls["n"] += 1
        if calls["n"] == 50:
            raise OSError("clock_gettime failed")
        return clock()

    rt.clock = flaky
    try:
        rt.start()
        deadline = time.monotonic() + 20.0
        while rt.snapshot().fault is None and time.monotonic() < deadline:
            time.sleep(0.02)
        fault = rt.snapshot().fault
        assert fault is not None and "clock_gettime failed" in fault.reason
        ticks = rt.loop.ticks
        while rt.loop.ticks <= ticks + 10 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rt.loop.ticks > ticks + 10  # ticking again, in the fault state
        assert rt._loop_thread is not None and rt._loop_thread.is_alive()
    finally:
        rt.close()


def test_a_stalled_control_loop_is_the_fault_state(tmp_path: Path) -> None:
    """The arm's integration blocks outside the session (its lock free, so the view would go
    on drawing the last state as current): its readers find no tick for over a second, the arm
    is stopped and the fault latched, and it stays latched when the loop ticks again."""
    rt = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="P01"))
    release = threading.Event()
    stuck = threading.Event()
    step = rt.loop._step
    assert step is not None

    def blocking_step(dt: float) -> None:
        if not release.is_set() and rt.loop.ticks > 20:
            stuck.set()
            release.wait(10.0)
        step(dt)

    rt.loop._step = blocking_step
    try:
        rt.start()
        assert stuck.wait(10.0)
        assert rt.state()["fault"] is None  # a tick just late is no fault
        deadline = time.monotonic() + 10.0
        while rt.snapshot().fault is None and time.monotonic() < deadline:
            time.sleep(0.1)
            rt.view_state()  # the view's frame reads it
        fault = rt.snapshot().fault
        assert fault is not None and "stalled" in fault.reason
        release.set()
        ticks = rt.loop.ticks
        while rt.loop.ticks < ticks + 10 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rt.snapshot().fault is not None  # cleared by the experimenter, not by itself
    finally:
        release.set()
        rt.close()


class FailingArm(SimulatedArm):
    """The simulated arm, counting its stops; its reads fail while ``failing`` is set."""

    def __init__(self, robot: RobotModel) -> None:
        super().__init__(robot)
        self.failing = False
        self.stop_calls = 0

    def read_state(self) -> RobotState:
        if self.failing:
            raise BackendFault("the arm's link is down")
        return super().read_state()

    def stop(self) -> None:
        self.stop_calls += 1
        super().stop()


class ManualClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_a_tick_that_keeps_raising_in_the_fault_state_does_not_stop_at_every_tick(
    tmp_path: Path,
) -> None:
    arms: list[FailingArm] = []

    def factory(robot: RobotModel) -> FailingArm:
        arms.append(FailingArm(robot))
        return arms[-1]

    clock = ManualClock()
    runtime = Runtime(
        RuntimeConfig(db_path=tmp_path / "s.sqlite", backend_factory=factory), clock=clock
    )
    try:
        (arm,) = arms
        runtime.loop.step_n(10)  # healthy ticks
        before = arm.stop_calls
        arm.failing = True
        runtime.loop.step_n(1)
        assert runtime.session.fault is not None
        assert "link is down" in runtime.session.fault.reason
        first = arm.stop_calls - before
        assert first >= 1  # the new fault: the arm stopped at once
        runtime.loop.step_n(1000)  # a second of ticks at 1 kHz, on a clock that stands still
        assert runtime.loop.faulted_ticks == 1001
        assert arm.stop_calls - before == first  # not one stop per tick
        clock.now += FAULT_STOP_REPEAT_S
        runtime.loop.step_n(1)
        assert arm.stop_calls - before == first + 1  # the stop is repeated, once a second
        runtime.loop.step_n(100)
        assert arm.stop_calls - before == first + 1
        # Cleared, the next fault is a new one: stopped at once, whatever the time since.
        arm.failing = False
        runtime.clear_fault()
        runtime.loop.step_n(5)
        assert runtime.session.fault is None
        stops = arm.stop_calls
        arm.failing = True
        runtime.loop.step_n(1)
        assert runtime.session.fault is not None and arm.stop_calls > stops
    finally:
        runtime.close()
