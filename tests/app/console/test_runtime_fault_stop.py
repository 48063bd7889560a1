"""The runtime's fault handler (app/console/runtime.py ``_on_fault``) with a backend whose reads
keep failing: the arm is stopped at once on a new fault, and a tick that keeps raising in the
fault state re-sends the stop at most once a second, not at every tick (for the Gen3 each stop
is a Base.Stop over the network, and the loop ticks at 1 kHz)."""

from __future__ import annotations

from pathlib import Path

from app.console.runtime import FAULT_STOP_REPEAT_S, Runtime, RuntimeConfig
from robot import BackendFault
from robot.backends.base import RobotState
from robot.backends.sim import SimulatedArm
from robot.model import RobotModel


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
