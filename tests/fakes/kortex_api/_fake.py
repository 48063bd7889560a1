"""A fake of the parts of Kinova's ``kortex_api`` that robot/backends/kortex.py uses.

Written from Kinova's published Python API (github.com/Kinovarobotics/kortex: api_python/doc and
the examples 102-Movement_high_level/03-twist_command.py, 04-send_joint_speeds.py and
utilities.py): the same module paths, class and method names, field names and units
(JointSpeed.value deg/s; Twist linear m/s, angular deg/s; ActuatorFeedback.position degrees in
[0, 360), velocity deg/s; CreateSessionInfo timeouts in ms).

Behind it a simulated arm (:class:`FakeGen3`), one per address, which checks what the real arm
checks and what Kinova documents: a transport connected before its router is used, a session
before any service call, single-level servoing before a high-level command, seven joint speeds
with identifiers 0-6, the joint limits (80 deg/s joints 1-4, 70 deg/s joints 5-7, firmware 2.2)
and the twist limits (0.5 m/s, 100 deg/s). A command outside them is refused with
``KServerException``, as the arm refuses it. Every call is logged (``FakeGen3.log``, and one JSON
line per call in ``$FAKE_KORTEX_LOG`` when set, for a serve subprocess), with the timeout it
was given (``FakeGen3.timeouts``).

Every service call takes Kinova's keyword ``options`` (a ``RouterClientSendOptions``, as in
api_python/examples/000-Getting_Started/03-api_mechanism.py; without it the router's default
``timeout_ms`` of 10000 applies). :meth:`FakeGen3.hang` makes the next call of a method stall as
a call to an unresponsive arm does: it blocks for the given seconds (then answers), or until its
timeout, when it raises ``TimeoutError`` (what the router's wait for the answer raises,
``concurrent.futures.TimeoutError``, the same class since Python 3.11), or until
:meth:`FakeGen3.release`.

Only loopback addresses (127.x) have an arm; any other address is unreachable.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from typing import Any

import numpy as np

#: The router's default call timeout, ms (RouterClientSendOptions.timeout_ms).
DEFAULT_TIMEOUT_MS = 10000

# --- protobuf-like messages -------------------------------------------------------------------
SINGLE_LEVEL_SERVOING = 2
LOW_LEVEL_SERVOING = 3
CARTESIAN_REFERENCE_FRAME_MIXED = 1
CARTESIAN_REFERENCE_FRAME_TOOL = 2
CARTESIAN_REFERENCE_FRAME_BASE = 3
ARMSTATE_IDLE = 2
ARMSTATE_IN_FAULT = 4
ARMSTATE_SERVOING_READY = 7

JOINT_LIMITS_DEG_S = (80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0)
TWIST_LINEAR_LIMIT = 0.5
TWIST_ANGULAR_LIMIT = 100.0
HOME_DEG = (0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0)


class _Repeated(list):
    def __init__(self, factory: Any) -> None:
        super().__init__()
        self._factory = factory

    def add(self) -> Any:
        item = self._factory()
        self.append(item)
        return item


class CreateSessionInfo:
    def __init__(self) -> None:
        self.username = ""
        self.password = ""
        self.session_inactivity_timeout = 0
        self.connection_inactivity_timeout = 0


class ServoingModeInformation:
    def __init__(self, servoing_mode: int = 0) -> None:
        self.servoing_mode = servoing_mode


class JointSpeed:
    def __init__(self) -> None:
        self.joint_identifier = 0
        self.value = 0.0
        self.duration = 0


class JointSpeeds:
    def __init__(self) -> None:
        self.joint_speeds = _Repeated(JointSpeed)
        self.duration = 0


class Twist:
    def __init__(self) -> None:
        self.linear_x = self.linear_y = self.linear_z = 0.0
        self.angular_x = self.angular_y = self.angular_z = 0.0


class TwistCommand:
    def __init__(self) -> None:
        self.reference_frame = 0
        self.twist = Twist()
        self.duration = 0


class RouterClientSendOptions:
    def __init__(self) -> None:
        self.andForget = False
        self.delay_ms = 0
        self.timeout_ms = DEFAULT_TIMEOUT_MS


class KServerException(Exception):
    """What the API raises when the arm answers a call with an error."""

    def __init__(self, message: str, code: int = 1, sub_code: int = 0) -> None:
        super().__init__(message)
        self._code, self._sub_code = code, sub_code

    def get_error_code(self) -> int:
        return self._code

    def get_error_sub_code(self) -> int:
        return self._sub_code


class _NS:
    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)


# --- the simulated arm ------------------------------------------------------------------------
class FakeGen3:
    """A Gen3 under high-level joint speed or twist control, integrated on each feedback."""

    def __init__(self, address: str, q_deg: tuple[float, ...] = HOME_DEG) -> None:
        self.address = address
        self.username, self.password = "admin", "admin"
        self.q_deg = np.array(q_deg, dtype=float)
        self.speeds_deg = np.zeros(7)
        self.twist: tuple[np.ndarray, np.ndarray] | None = None  # tool frame, m/s and deg/s
        self.servoing_mode = SINGLE_LEVEL_SERVOING - 1  # not yet set by the client
        self.active_state = ARMSTATE_SERVOING_READY
        self.fault_bank_a = 0
        self.sessions: list[CreateSessionInfo] = []
        self.connected: set[int] = set()
        self.log: list[tuple[Any, ...]] = []
        self.violations: list[str] = []  # what a real arm refused
        self.refuse_next = 0  # refuse this many high-level commands (a KServerException each)
        self.fail_feedback = False
        self.timeouts: list[tuple[str, int | None]] = []  # (method, timeout_ms or None: none)
        self._hangs: dict[str, float] = {}  # method -> seconds its next call blocks
        self.hanging = threading.Event()  # set while a call hangs
        self._release = threading.Event()
        self._t = time.monotonic()
        self._lock = threading.Lock()
        self._model: Any = None
        #: A tool set in Kinova's web app: its tool frame this far (m) along the flange's z.
        self.tool_offset_m = 0.0

    def record(self, *entry: Any) -> None:
        self.log.append((time.monotonic(), *entry))
        path = os.environ.get("FAKE_KORTEX_LOG")
        if path:
            with open(path, "a", encoding="utf-8") as f:
                f.write(json.dumps([entry[0], *[_plain(e) for e in entry[1:]]]) + "\n")

    def hang(self, name: str, seconds: float) -> None:
        """Make the next call of method ``name`` block for ``seconds`` (then answer), or until
        its timeout (then raise ``TimeoutError``), or until :meth:`release`."""
        self._release.clear()
        self._hangs[name] = seconds

    def release(self) -> None:
        """End a hang now (the call answers) and drop the hangs not yet started."""
        self._hangs.clear()
        self._release.set()

    def service(self, name: str, options: RouterClientSendOptions | None) -> None:
        """One service call arriving: its timeout noted, and its hang if one was set. Logs
        ``("hang ended", name, how)`` when a hang ends (``how``: "answered", "released" or
        "timed out")."""
        timeout_ms = None if options is None else int(options.timeout_ms)
        self.timeouts.append((name, timeout_ms))
        seconds = self._hangs.pop(name, None)
        if seconds is None:
            return
        limit_s = (DEFAULT_TIMEOUT_MS if timeout_ms is None else timeout_ms) / 1000.0
        self.hanging.set()
        try:
            released = self._release.wait(min(seconds, limit_s))
        finally:
            self.hanging.clear()
        if released:
            self.record("hang ended", name, "released")
        elif limit_s <= seconds:
            self.record("hang ended", name, "timed out")
            raise TimeoutError(f"{name}: no answer within {limit_s * 1000:.0f} ms")
        else:
            self.record("hang ended", name, "answered")

    def calls(self, name: str | None = None) -> list[tuple[Any, ...]]:
        """The logged calls (without their times), all or those of one method."""
        return [e[1:] for e in self.log if name is None or e[1] == name]

    def refuse(self, reason: str) -> None:
        self.violations.append(reason)
        raise KServerException(reason)

    def _integrate(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        if self.twist is not None:
            self.q_deg += np.degrees(self._twist_to_joints(*self.twist)) * dt
        else:
            self.q_deg += self.speeds_deg * dt

    def _tool_position(self) -> tuple[float, float, float]:
        """BaseFeedback's tool_pose_x/y/z (m, base frame): the tool frame's origin, the model's
        effector frame moved ``tool_offset_m`` along its z (a tool configured on the arm)."""
        import pinocchio as pin

        from robot.model import load_robot

        if self._model is None:
            self._model = load_robot("gen3")
        robot = self._model
        data = robot.new_data()
        pin.forwardKinematics(robot.model, data, np.radians(self.q_deg))
        T = pin.updateFramePlacement(robot.model, data, robot.ee_frame_id)
        p = T.translation + T.rotation[:, 2] * self.tool_offset_m
        return float(p[0]), float(p[1]), float(p[2])

    def _twist_to_joints(self, lin: np.ndarray, ang_deg: np.ndarray) -> np.ndarray:
        import pinocchio as pin

        from robot.model import load_robot

        if self._model is None:
            self._model = load_robot("gen3")
        robot = self._model
        J = pin.computeFrameJacobian(
            robot.model, robot.new_data(), np.radians(self.q_deg), robot.ee_frame_id, pin.LOCAL
        )
        twist = np.concatenate([lin, np.radians(ang_deg)])
        return np.linalg.lstsq(J, twist, rcond=None)[0]

    def feedback(self) -> Any:
        with self._lock:
            if self.fail_feedback:
                raise KServerException("feedback timeout")
            self._integrate()
            actuators = [
                _NS(position=float(np.mod(p, 360.0)), velocity=float(v))
                for p, v in zip(self.q_deg, self._velocity_deg(), strict=True)
            ]
            x, y, z = self._tool_position()
            base = _NS(
                active_state=self.active_state,
                fault_bank_a=self.fault_bank_a,
                fault_bank_b=0,
                tool_pose_x=x,
                tool_pose_y=y,
                tool_pose_z=z,
            )
            return _NS(base=base, actuators=actuators, frame_id=len(self.log))

    def _velocity_deg(self) -> np.ndarray:
        if self.twist is not None:
            return np.degrees(self._twist_to_joints(*self.twist))
        return self.speeds_deg.copy()

    def stop(self) -> None:
        with self._lock:
            self._integrate()
            self.speeds_deg = np.zeros(7)
            self.twist = None


ARMS: dict[str, FakeGen3] = {}
_ARMS_LOCK = threading.Lock()


def arm_at(address: str) -> FakeGen3:
    """The arm at ``address`` (created on first use; only loopback addresses have one)."""
    if not address.startswith("127."):
        raise OSError(f"no route to {address}")
    with _ARMS_LOCK:
        if address not in ARMS:
            ARMS[address] = FakeGen3(address)
        return ARMS[address]


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


# --- transports, router, session --------------------------------------------------------------
class _Transport:
    port_kind = ""

    def __init__(self) -> None:
        self.arm: FakeGen3 | None = None
        self.port: int | None = None

    def connect(self, ip: str, port: int) -> None:
        arm = arm_at(ip)
        expected = 10000 if self.port_kind == "tcp" else 10001
        if port != expected:
            raise OSError(f"connection refused on {ip}:{port} ({self.port_kind})")
        self.arm, self.port = arm, port
        arm.connected.add(port)
        arm.record("connect", self.port_kind, port)

    def disconnect(self) -> None:
        if self.arm is not None:
            self.arm.connected.discard(self.port or 0)
            self.arm.record("disconnect", self.port_kind)
            self.arm = None


class TCPTransport(_Transport):
    port_kind = "tcp"


class UDPTransport(_Transport):
    port_kind = "udp"


class RouterClient:
    def __init__(self, transport: _Transport, error_callback: Any) -> None:
        self.transport = transport
        self.error_callback = error_callback
        self.session: CreateSessionInfo | None = None

    @staticmethod
    def basicErrorCallback(exception: Exception) -> None:
        print("router error:", exception)

    def arm(self, need_session: bool = True) -> FakeGen3:
        arm = self.transport.arm
        if arm is None:
            raise KServerException("transport not connected")
        if need_session and self.session is None:
            arm.refuse("a call before CreateSession")
        return arm


class SessionManager:
    def __init__(self, router: RouterClient) -> None:
        self.router = router

    def CreateSession(
        self, info: CreateSessionInfo, options: RouterClientSendOptions | None = None
    ) -> None:
        arm = self.router.arm(need_session=False)
        arm.record(
            "CreateSession",
            self.router.transport.port_kind,
            info.username,
            info.session_inactivity_timeout,
            info.connection_inactivity_timeout,
        )
        arm.service("CreateSession", options)
        if (info.username, info.password) != (arm.username, arm.password):
            raise KServerException("login failed: wrong username or password")
        self.router.session = info
        arm.sessions.append(info)

    def CloseSession(self, options: RouterClientSendOptions | None = None) -> None:
        arm = self.router.arm()
        arm.record("CloseSession", self.router.transport.port_kind)
        arm.service("CloseSession", options)
        self.router.session = None


# --- services ---------------------------------------------------------------------------------
class BaseClient:
    def __init__(self, router: RouterClient) -> None:
        self.router = router
        if router.transport.port_kind != "tcp":
            raise KServerException("BaseClient needs the TCP router (port 10000)")

    def GetActuatorCount(
        self, deviceId: int = 0, options: RouterClientSendOptions | None = None
    ) -> Any:
        arm = self.router.arm()
        arm.record("GetActuatorCount")
        arm.service("GetActuatorCount", options)
        return _NS(count=7)

    def GetArmState(self, deviceId: int = 0, options: RouterClientSendOptions | None = None) -> Any:
        arm = self.router.arm()
        arm.record("GetArmState")
        arm.service("GetArmState", options)
        return _NS(active_state=arm.active_state)

    def SetServoingMode(
        self,
        info: ServoingModeInformation,
        deviceId: int = 0,
        options: RouterClientSendOptions | None = None,
    ) -> None:
        arm = self.router.arm()
        arm.record("SetServoingMode", info.servoing_mode)
        arm.service("SetServoingMode", options)
        arm.servoing_mode = info.servoing_mode

    def Stop(self, deviceId: int = 0, options: RouterClientSendOptions | None = None) -> None:
        arm = self.router.arm()
        arm.record("Stop")
        arm.service("Stop", options)
        arm.stop()

    def _check_ready(self, arm: FakeGen3) -> None:
        if arm.servoing_mode != SINGLE_LEVEL_SERVOING:
            arm.refuse("high-level command outside single-level servoing")
        if arm.active_state == ARMSTATE_IN_FAULT:
            arm.refuse("the arm is in fault")
        if arm.refuse_next > 0:
            arm.refuse_next -= 1
            arm.refuse("command refused (injected)")

    def SendJointSpeedsCommand(
        self,
        speeds: JointSpeeds,
        deviceId: int = 0,
        options: RouterClientSendOptions | None = None,
    ) -> None:
        arm = self.router.arm()
        values = [(s.joint_identifier, s.value, s.duration) for s in speeds.joint_speeds]
        arm.record("SendJointSpeedsCommand", values)
        arm.service("SendJointSpeedsCommand", options)
        self._check_ready(arm)
        if sorted(i for i, _, _ in values) != list(range(7)):
            arm.refuse(f"joint speeds must name joints 0-6 once each, got {values}")
        out = np.zeros(7)
        for i, value, _ in values:
            if not math.isfinite(value) or abs(value) > JOINT_LIMITS_DEG_S[i] + 1e-9:
                arm.refuse(f"joint {i} speed {value} deg/s beyond {JOINT_LIMITS_DEG_S[i]}")
            out[i] = value
        with arm._lock:
            arm._integrate()
            arm.speeds_deg, arm.twist = out, None

    def SendTwistCommand(
        self,
        command: TwistCommand,
        deviceId: int = 0,
        options: RouterClientSendOptions | None = None,
    ) -> None:
        arm = self.router.arm()
        tw = command.twist
        lin = np.array([tw.linear_x, tw.linear_y, tw.linear_z], dtype=float)
        ang = np.array([tw.angular_x, tw.angular_y, tw.angular_z], dtype=float)
        arm.record("SendTwistCommand", command.reference_frame, lin.tolist(), ang.tolist())
        arm.service("SendTwistCommand", options)
        self._check_ready(arm)
        if np.linalg.norm(lin) > TWIST_LINEAR_LIMIT + 1e-9:
            arm.refuse(f"linear speed {np.linalg.norm(lin)} m/s beyond 0.5")
        if np.linalg.norm(ang) > TWIST_ANGULAR_LIMIT + 1e-9:
            arm.refuse(f"angular speed {np.linalg.norm(ang)} deg/s beyond 100")
        if command.reference_frame != CARTESIAN_REFERENCE_FRAME_TOOL:
            arm.violations.append(f"twist in frame {command.reference_frame}, not the tool's")
        with arm._lock:
            arm._integrate()
            arm.twist, arm.speeds_deg = (lin, ang), np.zeros(7)


class BaseCyclicClient:
    def __init__(self, router: RouterClient) -> None:
        self.router = router
        if router.transport.port_kind != "udp":
            raise KServerException("BaseCyclicClient needs the UDP router (port 10001)")

    def RefreshFeedback(
        self, deviceId: int = 0, options: RouterClientSendOptions | None = None
    ) -> Any:
        arm = self.router.arm()
        arm.record("RefreshFeedback")
        arm.service("RefreshFeedback", options)
        return arm.feedback()
