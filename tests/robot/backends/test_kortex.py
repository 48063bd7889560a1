"""The Kortex backend against a fake of Kinova's API (tests/fakes/kortex_api, written from
Kinova's published Python API): call order, units, limits, Stop on every exit path."""

from __future__ import annotations

import math
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from robot import BackendFault, BackendUnavailable, RobotBackend, load_robot
from robot.backends.kortex import (
    INSTALL_HINT,
    JOINT_SPEED_LIMITS_DEG_S,
    KortexArm,
    KortexConfig,
    load_kortex_api,
)
from tests.conftest import wait_for

FAKES = Path(__file__).resolve().parents[2] / "fakes"
ADDRESS = "127.0.0.1"


def forget_kortex_api() -> None:
    """Drop every imported kortex_api module (the next import finds whatever is on the path)."""
    for name in [m for m in sys.modules if m == "kortex_api" or m.startswith("kortex_api.")]:
        del sys.modules[name]


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> Iterator[Any]:
    """The fake kortex_api on the path, with a fresh arm at 127.0.0.1."""
    monkeypatch.syspath_prepend(str(FAKES))
    forget_kortex_api()
    from kortex_api import _fake

    _fake.ARMS.clear()
    yield _fake
    _fake.ARMS.clear()
    forget_kortex_api()


@pytest.fixture
def gen3() -> Any:
    return load_robot("gen3")


def _arm(gen3: Any, **kw: Any) -> KortexArm:
    return KortexArm(gen3, KortexConfig(address=ADDRESS, **kw))


def _names(arm: Any) -> list[str]:
    return [c[0] for c in arm.calls()]


def test_missing_kortex_api_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    forget_kortex_api()
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # an import of it then fails
    with pytest.raises(BackendUnavailable) as info:
        load_kortex_api()
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(INSTALL_HINT)
    assert "pip install" in message and "github.com/Kinovarobotics/kortex" in message


def test_a_kortex_api_that_fails_to_import_is_one_line_with_the_workaround(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Kinova's wheel with its old protobuf on Python >= 3.10 fails with an AttributeError, not
    an ImportError: still the one line, with Kinova's workaround, not a traceback."""
    package = tmp_path / "kortex_api"
    package.mkdir()
    # What protobuf 3.x's containers.py does at import.
    (package / "__init__.py").write_text("import collections\n\ncollections.MutableMapping\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    forget_kortex_api()
    try:
        with pytest.raises(BackendUnavailable) as info:
            load_kortex_api()
    finally:
        forget_kortex_api()
    message = str(info.value)
    assert "\n" not in message and message.startswith(INSTALL_HINT)
    assert "AttributeError: module 'collections' has no attribute 'MutableMapping'" in message
    assert "pip install protobuf==3.20 deprecated==1.2.7" in message and "--no-deps" in message
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_connects_in_kinovas_order_and_reads_joint_positions(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3, session_timeout_s=12.0, connection_timeout_s=1.5)
    try:
        assert isinstance(arm, RobotBackend)
        fake_arm = fake.ARMS[ADDRESS]
        names = _names(fake_arm)
        assert names[:8] == [
            "connect", "connect", "CreateSession", "CreateSession",
            "GetActuatorCount", "GetArmState", "SetServoingMode", "RefreshFeedback",
        ]  # fmt: skip
        assert fake_arm.calls("connect") == [("connect", "tcp", 10000), ("connect", "udp", 10001)]
        # Timeouts in milliseconds, on both sessions.
        assert fake_arm.calls("CreateSession") == [
            ("CreateSession", "tcp", "admin", 12000, 1500),
            ("CreateSession", "udp", "admin", 12000, 1500),
        ]
        assert fake_arm.calls("SetServoingMode") == [("SetServoingMode", 2)]  # single level
        state = arm.read_state()
        # Kortex reports [0, 360) degrees: joint 4 at -130 deg comes as 230 and is -130 here.
        np.testing.assert_allclose(state.q, gen3.q_home, atol=1e-9)
        assert state.T_base_ee.isApprox(gen3.forward(gen3.q_home), 1e-9)
        assert not any(n.startswith("Send") for n in names)  # nothing moves before a command
    finally:
        arm.close()


def test_joint_speeds_in_deg_per_s_within_kinovas_limits(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        dq = np.array([0.1, -0.2, 0.05, 0.0, 0.3, -0.1, 0.2])  # rad/s, inside the limits
        arm.command_joint_velocities(dq)
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 2, 5.0)
        _, values = fake_arm.calls("SendJointSpeedsCommand")[-1]
        assert [i for i, _, _ in values] == list(range(7))
        assert all(d == 0 for _, _, d in values)
        np.testing.assert_allclose([v for _, v, _ in values], np.degrees(dq), rtol=1e-12)
        # Far too fast: scaled uniformly into 80/70 deg/s (the direction kept), never refused.
        fast = np.array([2.0, 1.0, -2.0, 0.5, 3.0, -1.0, 0.0])
        arm.command_joint_velocities(fast)
        n = len(fake_arm.calls("SendJointSpeedsCommand"))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) > n + 1, 5.0)
        _, values = fake_arm.calls("SendJointSpeedsCommand")[-1]
        sent = np.array([v for _, v, _ in values])
        assert np.all(np.abs(sent) <= np.array(JOINT_SPEED_LIMITS_DEG_S) + 1e-9)
        assert math.isclose(float(np.max(np.abs(sent) / JOINT_SPEED_LIMITS_DEG_S)), 1.0)
        np.testing.assert_allclose(sent / np.linalg.norm(sent), fast / np.linalg.norm(fast))
        assert fake_arm.violations == []
        assert arm.status()["limited_commands"] >= 1
    finally:
        arm.close()


def test_streams_at_its_rate_not_at_the_controllers(fake: Any, gen3: Any) -> None:
    """The controller commands at 1 kHz; the arm gets at most rate_hz commands a second."""
    import time

    arm = _arm(gen3, rate_hz=40.0)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        t0 = time.monotonic()
        n0 = len(fake_arm.calls("SendJointSpeedsCommand"))
        while time.monotonic() - t0 < 0.5:
            arm.command_joint_velocities(np.full(7, 0.01))
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        sent = len(fake_arm.calls("SendJointSpeedsCommand")) - n0
        assert 1 <= sent <= 40.0 * elapsed + 2
    finally:
        arm.close()


def test_twist_command_in_the_tool_frame_m_per_s_and_deg_per_s(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3, command="twist")
    fake_arm = fake.ARMS[ADDRESS]
    try:
        q = arm.read_state().q
        dq = np.array([0.05, 0.1, 0.0, -0.1, 0.0, 0.05, 0.0])
        arm.command_joint_velocities(dq)
        assert wait_for(lambda: len(fake_arm.calls("SendTwistCommand")) >= 1, 5.0)
        _, frame, lin, ang = fake_arm.calls("SendTwistCommand")[0]
        assert frame == fake.CARTESIAN_REFERENCE_FRAME_TOOL
        J = pin.computeFrameJacobian(gen3.model, gen3.new_data(), q, gen3.ee_frame_id, pin.LOCAL)
        twist = J.dot(dq)
        np.testing.assert_allclose(lin, twist[:3], atol=1e-6)
        np.testing.assert_allclose(ang, np.degrees(twist[3:]), atol=1e-4)
        # A joint motion whose twist is beyond 0.5 m/s is scaled to it.
        arm.command_joint_velocities(np.array([1.3, 1.3, 0.0, 1.3, 0.0, 0.0, 0.0]))
        n = len(fake_arm.calls("SendTwistCommand"))
        assert wait_for(lambda: len(fake_arm.calls("SendTwistCommand")) > n + 1, 5.0)
        _, _, lin, ang = fake_arm.calls("SendTwistCommand")[-1]
        assert np.linalg.norm(lin) <= 0.5 + 1e-9 and np.linalg.norm(ang) <= 100.0 + 1e-9
        assert fake_arm.violations == []
    finally:
        arm.close()


def test_watchdog_stops_the_arm_when_commands_stop(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3, command_timeout_s=0.1)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: arm.status()["watchdog_stops"] == 1, 5.0)
        names = _names(fake_arm)
        last_send = max(i for i, n in enumerate(names) if n == "SendJointSpeedsCommand")
        assert "Stop" in names[last_send:]
        n = len(fake_arm.calls("SendJointSpeedsCommand"))
        assert not wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) > n, 0.3)
        np.testing.assert_array_equal(fake_arm.speeds_deg, 0.0)
        # A fresh command moves again.
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) > n, 5.0)
    finally:
        arm.close()


def test_stop_calls_stop_at_once_and_sends_nothing_after(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3, command_timeout_s=5.0)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 1, 5.0)
        arm.stop()
        assert _names(fake_arm)[-1] == "Stop"  # before stop() returned
        n = len(fake_arm.calls("SendJointSpeedsCommand"))
        assert not wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) > n, 0.3)
    finally:
        arm.close()


def test_a_refused_command_is_raised_in_the_control_thread_and_stops_the_arm(
    fake: Any, gen3: Any
) -> None:
    arm = _arm(gen3)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        fake_arm.refuse_next = 1
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: fake_arm.violations != [], 5.0)
        assert wait_for(lambda: "Stop" in _names(fake_arm), 5.0)
        with pytest.raises(BackendFault, match="refused"):
            arm.read_state()
        arm.read_state()  # raised once: the fault state owns it from there
    finally:
        arm.close()


def test_an_arm_in_fault_is_a_backend_fault(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        fake_arm.active_state = fake.ARMSTATE_IN_FAULT
        fake_arm.fault_bank_a = 0x10
        assert wait_for(lambda: arm.status()["faults"] >= 1, 5.0)
        with pytest.raises(BackendFault, match="fault_bank_a=0x10"):
            arm.read_state()
        assert "Stop" in _names(fake_arm)
    finally:
        arm.close()


def test_close_stops_then_closes_both_sessions_and_disconnects(fake: Any, gen3: Any) -> None:
    arm = _arm(gen3)
    fake_arm = fake.ARMS[ADDRESS]
    arm.command_joint_velocities(np.full(7, 0.05))
    assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 1, 5.0)
    arm.close()
    arm.close()  # idempotent
    names = _names(fake_arm)
    assert names[-5:] == ["Stop", "CloseSession", "CloseSession", "disconnect", "disconnect"]
    assert fake_arm.connected == set()
    n = len(names)
    assert not wait_for(lambda: len(fake_arm.log) > n, 0.2)  # the stream has ended


@pytest.mark.parametrize(
    ("setup", "match"),
    [
        (lambda a: setattr(a, "password", "secret"), "wrong username or password"),
        (lambda a: setattr(a, "active_state", 4), "in fault"),
    ],
)
def test_a_refused_start_closes_what_it_opened(
    fake: Any, gen3: Any, setup: Any, match: str
) -> None:
    setup(fake.arm_at(ADDRESS))
    with pytest.raises(BackendUnavailable, match=match):
        _arm(gen3)
    fake_arm = fake.ARMS[ADDRESS]
    assert fake_arm.connected == set()
    assert not any(n.startswith("Send") for n in _names(fake_arm))


def test_an_unreachable_arm_is_one_clear_error(fake: Any, gen3: Any) -> None:
    with pytest.raises(BackendUnavailable, match=r"192\.0\.2\.1"):
        KortexArm(gen3, KortexConfig(address="192.0.2.1"))


def test_only_a_seven_joint_arm(fake: Any) -> None:
    from robot import InvalidConfiguration

    with pytest.raises(InvalidConfiguration):
        KortexArm(load_robot("ur5"), KortexConfig(address=ADDRESS))


class _WaitFailsOnce(threading.Event):
    """The stream's pacing wait, failing once when armed (outside any cycle's own guard)."""

    armed = False

    def wait(self, timeout: float | None = None) -> bool:
        if self.armed:
            self.armed = False
            raise RuntimeError("the pacing wait failed")
        return super().wait(timeout)


def test_a_stream_thread_that_ends_stops_the_arm_and_every_read_raises(
    fake: Any, gen3: Any
) -> None:
    """STYLE.md, Safety first: the stream thread never ends silently. A failure outside a
    cycle ends it; it stops the arm (Base.Stop) and read_state raises from then on, every time,
    so the control loop's fault state holds (a cleared fault cannot resume a dead stream)."""
    arm = _arm(gen3)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        wake = _WaitFailsOnce()
        arm._wake = wake
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 1, 5.0)
        stops_before = len(fake_arm.calls("Stop"))
        wake.armed = True
        assert wait_for(lambda: not arm._thread.is_alive(), 5.0)
        assert len(fake_arm.calls("Stop")) == stops_before + 1
        for _ in range(2):
            with pytest.raises(BackendFault, match="thread ended: RuntimeError"):
                arm.read_state()
        assert arm.status()["faults"] == 1
    finally:
        arm.close()


# --- a stalled call (the fake's hang): the control loop and the stop never wait on it ---------
# A stream at 2 Hz gives its calls a timeout of 1 s: a hang lasts that long unless released,
# ample time for the assertions, which are about order (what happened while the call hung),
# not about how fast this machine is.
SLOW_RATE_HZ = 2.0


def _hung(fake_arm: Any, name: str) -> None:
    """Make the stream's next ``name`` hang (until released, or its timeout) and wait for it."""
    fake_arm.hang(name, 30.0)
    assert fake_arm.hanging.wait(5.0), f"the stream never called {name}"


def _in_thread(call: Any, fake_arm: Any) -> tuple[threading.Thread, dict[str, Any]]:
    """Run ``call`` in a thread; the dict says whether it returned, whether the fake's call was
    still hanging when it did, and what it raised (``"error"``, for the test's message)."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            call()
        except BaseException as exc:  # the top of the thread: kept for the test's assertion
            out["error"] = exc
            return
        out["hanging_at_return"] = fake_arm.hanging.is_set()
        out["returned"] = True

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, out


def test_every_call_carries_a_timeout_of_two_stream_periods(fake: Any, gen3: Any) -> None:
    """Kortex's default call timeout is 10 s: every call passes its own (the stream's, 50 ms at
    40 Hz; the setup's, bounded too)."""
    arm = _arm(gen3, rate_hz=40.0)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 2, 5.0)
        arm.stop()
        status = arm.status()
    finally:
        arm.close()
    timeouts = fake_arm.timeouts
    assert all(ms is not None for _, ms in timeouts), timeouts
    from robot.backends.kortex import SETUP_CALL_TIMEOUT_MS

    assert arm.call_timeout_ms == 50 and status["call_timeout_ms"] == 50
    setup = {"CreateSession", "GetActuatorCount", "GetArmState", "SetServoingMode", "CloseSession"}
    for name, ms in timeouts:
        if name in setup:
            assert ms == SETUP_CALL_TIMEOUT_MS, (name, ms)
    stream = [(n, ms) for n, ms in timeouts if n not in setup]
    assert stream[0] == ("RefreshFeedback", SETUP_CALL_TIMEOUT_MS)  # the first, at connect
    assert {n for n, _ in stream[1:]} >= {"RefreshFeedback", "SendJointSpeedsCommand", "Stop"}
    assert all(ms == 50 for _, ms in stream[1:]), stream


@pytest.mark.parametrize("hung", ["RefreshFeedback", "SendJointSpeedsCommand"])
def test_the_control_loops_command_returns_while_a_call_to_the_arm_hangs(
    fake: Any, gen3: Any, hung: str
) -> None:
    arm = _arm(gen3, rate_hz=SLOW_RATE_HZ, command_timeout_s=30.0)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        _hung(fake_arm, hung)
        thread, out = _in_thread(lambda: arm.command_joint_velocities(np.full(7, 0.02)), fake_arm)
        thread.join(1.5)
        assert out.get("returned"), f"command_joint_velocities waited or raised: {out}"
        assert out["hanging_at_return"]
    finally:
        fake_arm.release()
        arm.close()


def test_stop_reaches_the_arm_while_a_feedback_hangs_and_no_stale_command_follows(
    fake: Any, gen3: Any
) -> None:
    arm = _arm(gen3, rate_hz=SLOW_RATE_HZ, command_timeout_s=30.0)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 1, 5.0)
        # The cycle has read nothing yet of what follows: it hangs in its feedback.
        _hung(fake_arm, "RefreshFeedback")
        thread, out = _in_thread(arm.stop, fake_arm)
        thread.join(1.5)
        assert out.get("returned"), f"stop() waited for the hung feedback or raised: {out}"
        names = _names(fake_arm)
        assert "Stop" in names and "hang ended" not in names  # Stop while it hung
        sends = len(fake_arm.calls("SendJointSpeedsCommand"))
        fake_arm.release()  # the feedback answers: the cycle goes on, after the stop
        assert wait_for(lambda: arm.cycles >= 2 and not fake_arm.hanging.is_set(), 5.0)
        cycles = arm.cycles
        assert wait_for(lambda: arm.cycles > cycles, 5.0)  # one more full cycle since
        assert len(fake_arm.calls("SendJointSpeedsCommand")) == sends  # the stop holds
        np.testing.assert_array_equal(fake_arm.speeds_deg, 0.0)
        # The controller's next command (after its re-arm) moves the arm again.
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) > sends, 5.0)
    finally:
        fake_arm.release()
        arm.close()


def test_a_stop_during_a_hung_send_goes_out_after_it_never_before(fake: Any, gen3: Any) -> None:
    """The command being sent when stop() comes cannot overtake the Stop: stop() waits for that
    one send (bounded by its timeout) and nothing is sent after the Stop."""
    arm = _arm(gen3, rate_hz=SLOW_RATE_HZ, command_timeout_s=30.0)
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        _hung(fake_arm, "SendJointSpeedsCommand")
        thread, _ = _in_thread(arm.stop, fake_arm)
        assert not wait_for(lambda: "Stop" in _names(fake_arm), 0.2)
        fake_arm.release()
        thread.join(5.0)
        names = _names(fake_arm)
        assert names.index("hang ended") < names.index("Stop")
        cycles = arm.cycles
        assert wait_for(lambda: arm.cycles > cycles + 1, 5.0)
        after = _names(fake_arm)[names.index("Stop") :]
        assert "SendJointSpeedsCommand" not in after
    finally:
        fake_arm.release()
        arm.close()


@pytest.mark.parametrize("hung", ["RefreshFeedback", "SendJointSpeedsCommand"])
def test_a_call_that_times_out_is_a_fault_and_the_arm_is_stopped(
    fake: Any, gen3: Any, hung: str
) -> None:
    arm = _arm(gen3, rate_hz=40.0, command_timeout_s=30.0)  # calls time out after 50 ms
    fake_arm = fake.ARMS[ADDRESS]
    try:
        arm.command_joint_velocities(np.full(7, 0.05))
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 1, 5.0)
        fake_arm.hang(hung, 30.0)
        assert wait_for(lambda: arm.status()["faults"] >= 1, 3.0)  # not after 10 s, or never
        with pytest.raises(BackendFault, match=rf"{hung} got no answer .* within 50 ms"):
            arm.read_state()
        names = _names(fake_arm)
        assert ("hang ended", hung, "timed out") in fake_arm.calls("hang ended")
        assert wait_for(lambda: "Stop" in _names(fake_arm)[names.index("hang ended") :], 3.0)
        np.testing.assert_array_equal(fake_arm.speeds_deg, 0.0)
    finally:
        fake_arm.release()
        arm.close()


def test_a_tool_set_on_the_arm_is_refused_in_twist_mode_and_shown_in_joint_mode(
    fake: Any, gen3: Any
) -> None:
    """A tool set in Kinova's web app moves the arm's tool frame 12 cm out: a twist meant for
    the effector would act at the tool's point, so twist mode is refused at connection and
    says what to change; joint speeds do not depend on it (connected, the offset shown)."""
    fake.arm_at(ADDRESS).tool_offset_m = 0.12
    with pytest.raises(BackendUnavailable, match=r"120 mm .* tool") as info:
        _arm(gen3, command="twist")
    assert "--kortex-command joint" in str(info.value)
    arm = _arm(gen3, command="joint")
    try:
        assert arm.status()["tool_offset_m"] == pytest.approx(0.12, abs=1e-6)
    finally:
        arm.close()
    fake.arm_at(ADDRESS).tool_offset_m = 0.0  # no tool: twist mode connects
    arm = _arm(gen3, command="twist")
    try:
        assert arm.status()["tool_offset_m"] == pytest.approx(0.0, abs=1e-6)
    finally:
        arm.close()
