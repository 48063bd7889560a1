"""The control loop: simulated time is exact; real time is paced and counts missed ticks."""

from __future__ import annotations

import threading
from typing import Any

import pytest

from app.experiment.loop import ControlLoop


class Log:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float]] = []


class FakeSession:
    def __init__(self, log: Log, clock: FakeClock | None = None, work_s: float = 0.0) -> None:
        self.log = log
        self.clock = clock
        self.work_s = work_s
        self.slow_ticks: set[int] = set()
        self.n = 0

    def tick(self, t: float) -> None:
        self.log.calls.append(("tick", t))
        if self.clock is not None:
            self.clock.now += self.work_s * (6.0 if self.n in self.slow_ticks else 1.0)
        self.n += 1


class FakeArm:
    def __init__(self, log: Log) -> None:
        self.log = log

    def step(self, dt: float) -> None:
        self.log.calls.append(("step", dt))


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0
        self.slept = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept += s
        self.now += s


def test_simulated_ticks_are_exact_and_ordered() -> None:
    log = Log()
    loop = ControlLoop(FakeSession(log), FakeArm(log), 0.004, t_start=1.0)
    seen: list[float] = []
    loop.step_n(3, on_tick=lambda t: log.calls.append(("pose", t)))
    assert log.calls == [
        ("pose", 1.0),
        ("tick", 1.0),
        ("step", 0.004),
        ("pose", 1.004),
        ("tick", 1.004),
        ("step", 0.004),
        ("pose", 1.008),
        ("tick", 1.008),
        ("step", 0.004),
    ]
    assert loop.t == pytest.approx(1.012)
    loop.run_for(10.0, seen.append)
    # 2500 ticks of 4 ms; tick k is at exactly t_start + k * dt (no accumulated rounding).
    assert len(seen) == 2500 and seen[-1] == 1.0 + 2502 * 0.004


def test_run_until_stops_when_done() -> None:
    log = Log()
    session = FakeSession(log)
    loop = ControlLoop(session, object(), 0.001)  # a backend without step (a real arm)
    assert loop.run_until(lambda: session.n >= 100, max_duration_s=10.0, check_every=10)
    assert session.n == 100 and all(kind == "tick" for kind, _ in log.calls)
    assert not loop.run_until(lambda: False, max_duration_s=0.05)
    assert session.n == 150


def test_realtime_paces_ticks_and_counts_missed_deadlines() -> None:
    log = Log()
    clock = FakeClock()
    session = FakeSession(log, clock, work_s=0.0004)
    session.slow_ticks = {5}  # one tick takes 2.4 ms: the next deadline is missed
    stop = threading.Event()
    loop = ControlLoop(session, FakeArm(log), 0.001)

    def on_tick(t: float) -> None:
        if session.n >= 20:
            stop.set()

    loop.run_realtime(stop, on_tick=on_tick, clock=clock, sleep=clock.sleep)
    ticks = [t for kind, t in log.calls if kind == "tick"]
    assert len(ticks) == 21 and loop.ticks == 21
    assert loop.missed_ticks == 1
    assert loop.missed_tick_fraction == pytest.approx(1 / 22)
    # Ticks sit on the 1 ms grid (the late one skips a deadline instead of bunching up).
    offsets = [round((t - 100.0) / 0.001, 6) for t in ticks]
    assert offsets[:6] == [0, 1, 2, 3, 4, 5]
    assert offsets[6] == pytest.approx(7.4) and offsets[7:9] == [8, 9]
    # The arm is integrated over the time that really passed between ticks.
    steps = [dt for kind, dt in log.calls if kind == "step"]
    assert sum(steps) == pytest.approx(ticks[-1] - ticks[0])


def test_control_period_must_be_positive() -> None:
    with pytest.raises(ValueError, match="control_period_s"):
        ControlLoop(FakeSession(Log()), object(), 0.0)


class RaisingSession:
    """Raises on the chosen ticks."""

    def __init__(self, failing: set[int]) -> None:
        self.failing = failing
        self.n = 0

    def tick(self, t: float) -> None:
        self.n += 1
        if self.n in self.failing:
            raise FloatingPointError(f"tick {self.n}")


class StoppableArm:
    def __init__(self) -> None:
        self.stops = 0

    def step(self, dt: float) -> None:
        pass

    def stop(self) -> None:
        self.stops += 1


def test_a_real_time_tick_that_raises_goes_to_the_fault_handler_and_the_loop_lives_on() -> None:
    clock = FakeClock()
    session = RaisingSession({3, 5})
    faults: list[tuple[str, float]] = []
    loop = ControlLoop(
        session, StoppableArm(), 0.001, on_fault=lambda e, t: faults.append((str(e), t))
    )
    stop = threading.Event()

    def sleep(dt: float) -> None:
        clock.now += dt
        if session.n >= 10:
            stop.set()

    loop.run_realtime(stop, clock=clock, sleep=sleep)
    assert session.n >= 10 and loop.ticks >= 10
    assert [f[0] for f in faults] == ["tick 3", "tick 5"] and loop.faulted_ticks == 2


def test_without_a_handler_the_real_time_loop_stops_the_backend_and_goes_on(capsys: Any) -> None:
    clock = FakeClock()
    session = RaisingSession({2})
    arm = StoppableArm()
    loop = ControlLoop(session, arm, 0.001)
    stop = threading.Event()

    def sleep(dt: float) -> None:
        clock.now += dt
        if session.n >= 5:
            stop.set()

    loop.run_realtime(stop, clock=clock, sleep=sleep)
    assert session.n >= 5 and arm.stops == 1
    assert "FloatingPointError: tick 2" in capsys.readouterr().err


def test_simulated_ticks_raise_unless_a_handler_is_given() -> None:
    with pytest.raises(FloatingPointError):
        ControlLoop(RaisingSession({2}), StoppableArm(), 0.01).step_n(5)
    faults: list[float] = []
    loop = ControlLoop(
        RaisingSession({2}), StoppableArm(), 0.01, on_fault=lambda e, t: faults.append(t)
    )
    assert loop.step_n(5) == pytest.approx(0.05)
    assert faults == [pytest.approx(0.01)]


class BrokenStream:
    """A stderr whose reader is gone (serve's output piped to a program that quit)."""

    def write(self, text: str) -> int:
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self) -> None:
        raise BrokenPipeError(32, "Broken pipe")


def test_a_fault_with_a_broken_stderr_stops_the_arm_and_the_loop_lives_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The fault's report fails too: the handler, then the default one, print to stderr. The
    arm is stopped all the same and the loop keeps ticking (it ended the control thread)."""
    clock = FakeClock()
    session = RaisingSession({2})
    arm = StoppableArm()

    def handler(exc: Exception, t: float) -> None:
        raise OSError("the handler's own report failed")

    loop = ControlLoop(session, arm, 0.001, on_fault=handler)
    stop = threading.Event()

    def sleep(dt: float) -> None:
        clock.now += dt
        if session.n >= 8:
            stop.set()

    monkeypatch.setattr("sys.stderr", BrokenStream())
    loop.run_realtime(stop, clock=clock, sleep=sleep)
    assert session.n >= 8 and loop.ticks >= 8
    assert arm.stops == 1 and loop.faulted_ticks == 1
