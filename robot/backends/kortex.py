"""A Kinova Gen3 through Kinova's Kortex API (``kortex_api``), as a :class:`RobotBackend`.

The controller runs at 1 kHz; the arm's high-level API takes commands at about 40 Hz. So
:meth:`KortexArm.command_joint_velocities` and :meth:`KortexArm.read_state` only store and read
(under a lock never held across a call to the arm: no network in them), and a thread of this
backend streams at ``rate_hz``: each cycle it refreshes the cyclic feedback (UDP 10001: joint
positions and velocities, the arm's state), then sends the latest command over TCP 10000, either
as ``Base_pb2.JointSpeeds`` (deg/s, all seven joints) or as a tool-frame
``Base_pb2.TwistCommand`` (m/s and deg/s; the twist the joints would give, ``J(q) dq`` in the
effector frame, which is Kortex's tool frame with no tool offset). Every call of the stream and
every ``Base.Stop()`` carries a timeout of two stream periods (:func:`call_timeout_ms`; Kortex's
own default is 10 s); a call that times out is a fault like a refused one.

Before sending, Kinova's limits are enforced (uniformly, so the direction is kept): joints 80
deg/s on the four large actuators and 70 deg/s on the three small ones (firmware 2.2 and
later), twist 0.5 m/s and 100 deg/s. ``Base.Stop()`` is called on the watchdog (no command from
the controller for ``command_timeout_s``), on :meth:`KortexArm.stop` (the controller's e-stop,
the console's fault state), on a failure of the stream and on :meth:`KortexArm.close`;
:meth:`KortexArm.stop` never waits for a feedback under way, at most for one command being sent
(bounded by its timeout), and no command decided before it reaches the arm after it. A call
the arm refuses (``KServerException``), a call with no answer within its timeout, a lost
connection or the arm reporting ``ARMSTATE_IN_FAULT`` is raised from the next
:meth:`KortexArm.read_state`, in the control thread, where the control loop's fault handler
makes it the console's fault state.

``kortex_api`` is not on PyPI (Kinova ships the wheel, which pins protobuf 3.x): it is imported
only when this backend is built (:func:`load_kortex_api`).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from robot.backends.base import RobotState
from robot.backends.streamed import StreamedArm
from robot.errors import BackendFault, BackendUnavailable, InvalidConfiguration, InvalidServoConfig
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]

#: What to do when ``kortex_api`` is missing or fails to import (one line, printed by serve).
#: The wheel pins protobuf 3.x, whose old releases fail on Python 3.10 and later ("module
#: 'collections' has no attribute 'MutableMapping'"); the workaround is Kinova's maintainers'
#: (Kinovarobotics/Kinova-kortex2_Gen3_G3L issue #191).
INSTALL_HINT = (
    "the Kortex backend needs Kinova's kortex_api, which is not on PyPI: download the wheel "
    "from https://github.com/Kinovarobotics/kortex (Download links) and "
    "`pip install kortex_api-<version>-py3-none-any.whl` into this environment; on Python 3.10 "
    "and later (an AttributeError: 'collections' has no attribute 'MutableMapping') first "
    "`pip install protobuf==3.20 deprecated==1.2.7`, then the wheel with `--no-deps` (Kinova's "
    "advice, Kinovarobotics/Kinova-kortex2_Gen3_G3L#191)"
)

TCP_PORT = 10000  # BaseClient (commands, configuration)
UDP_PORT = 10001  # BaseCyclicClient (feedback, 1 kHz capable)

#: Kinova's joint speed limits since firmware 2.2, deg/s: large actuators (joints 1-4), small (5-7).
JOINT_SPEED_LIMITS_DEG_S: tuple[float, ...] = (80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0)
#: Kinova's twist limits in high-level control.
TWIST_LINEAR_LIMIT_MPS = 0.5
TWIST_ANGULAR_LIMIT_DEG_S = 100.0

COMMAND_MODES = ("joint", "twist")
#: How far the arm's tool frame may be from the model's effector frame in twist mode, m: the
#: feedback's pose is given to 0.1 mm; more than this is a tool set on the arm.
TOOL_MISMATCH_M = 0.005

#: The timeout of every call of the stream and of every ``Base.Stop()``, in stream periods.
#: Kortex's default is 10 s, for which a stalled call would keep the arm on its last command
#: (and hold up a stop behind it) for 400 periods; two periods lets one late answer through,
#: and the next makes the cycle a fault (the arm stopped) instead of a stream that silently
#: falls behind. At 40 Hz: 50 ms.
CALL_TIMEOUT_PERIODS = 2.0
#: The timeout of the calls that set up the connection (session, actuator count, arm state,
#: servoing mode, first feedback) and close it, ms: outside the stream, nothing moves yet, and a
#: session's creation takes longer than a stream period; bounded all the same.
SETUP_CALL_TIMEOUT_MS = 2000


@dataclass(frozen=True)
class KortexConfig:
    """How to reach the arm and how to command it.

    Attributes:
        address: the arm's IP address (Kinova's default 192.168.1.10).
        username: Kortex user.
        password: its password.
        session_timeout_s: the session's inactivity timeout, s (the arm closes it after that).
        connection_timeout_s: the connection's inactivity timeout, s (the arm stops and drops
            a connection silent for that long: the last line of defence if this process dies).
        command: ``"joint"`` (JointSpeeds) or ``"twist"`` (tool-frame TwistCommand).
        rate_hz: cycles per second of the stream (feedback + command); about 40 Hz is what
            the high-level API sustains.
        command_timeout_s: the backend's watchdog: no command from the controller for this
            long and the arm is sent ``Stop``.
    """

    address: str = "192.168.1.10"
    username: str = "admin"
    password: str = "admin"
    session_timeout_s: float = 10.0
    connection_timeout_s: float = 2.0
    command: str = "joint"
    rate_hz: float = 40.0
    command_timeout_s: float = 0.1

    def __post_init__(self) -> None:
        if self.command not in COMMAND_MODES:
            raise InvalidServoConfig(f"Kortex command must be one of {COMMAND_MODES}")
        for name in ("session_timeout_s", "connection_timeout_s", "rate_hz", "command_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InvalidServoConfig(f"KortexConfig.{name} must be > 0, got {value}")
        if self.rate_hz > 1000.0:
            raise InvalidServoConfig(f"KortexConfig.rate_hz at most 1000, got {self.rate_hz}")
        if not self.address:
            raise InvalidServoConfig("KortexConfig.address is empty")


def load_kortex_api() -> SimpleNamespace:
    """Import the parts of ``kortex_api`` this backend uses.

    Raises:
        BackendUnavailable: ``kortex_api`` is not installed or fails to import (the message, one
            line, says how to install it and names the import's error).
    """
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, Common_pb2, Session_pb2
        from kortex_api.Exceptions.KServerException import KServerException
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
        from kortex_api.UDPTransport import UDPTransport
    except Exception as exc:  # not only ImportError: the wheel's old protobuf, see INSTALL_HINT
        detail = " ".join(f"{type(exc).__name__}: {exc}".split())  # one line
        raise BackendUnavailable(f"{INSTALL_HINT} ({detail})") from None
    return SimpleNamespace(
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
        Base_pb2=Base_pb2,
        Common_pb2=Common_pb2,
        Session_pb2=Session_pb2,
        KServerException=KServerException,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        TCPTransport=TCPTransport,
        UDPTransport=UDPTransport,
    )


def call_timeout_ms(rate_hz: float) -> int:
    """The timeout of the stream's calls at ``rate_hz``, ms: ``CALL_TIMEOUT_PERIODS`` periods,
    rounded up to a whole millisecond (Kortex takes an integer)."""
    return max(1, math.ceil(CALL_TIMEOUT_PERIODS * 1000.0 / rate_hz))


def limit_joint_speeds(speeds_deg_s: Vector) -> tuple[Vector, bool]:
    """Scale joint speeds (deg/s) uniformly into Kinova's limits; (speeds, whether scaled)."""
    ratio = float(np.max(np.abs(speeds_deg_s) / np.asarray(JOINT_SPEED_LIMITS_DEG_S)))
    if ratio > 1.0:
        return speeds_deg_s / ratio, True
    return speeds_deg_s, False


def limit_twist(linear_mps: Vector, angular_deg_s: Vector) -> tuple[Vector, Vector, bool]:
    """Scale a twist uniformly into Kinova's limits; (linear, angular, whether scaled)."""
    ratio = max(
        float(np.linalg.norm(linear_mps)) / TWIST_LINEAR_LIMIT_MPS,
        float(np.linalg.norm(angular_deg_s)) / TWIST_ANGULAR_LIMIT_DEG_S,
    )
    if ratio > 1.0:
        return linear_mps / ratio, angular_deg_s / ratio, True
    return linear_mps, angular_deg_s, False


def _wrap_deg(angle: float) -> float:
    """An angle in degrees into (-180, 180] (Kortex reports actuator positions in [0, 360))."""
    wrapped = math.fmod(angle + 180.0, 360.0)
    if wrapped <= 0.0:
        wrapped += 360.0
    return wrapped - 180.0


class KortexArm(StreamedArm):
    """The Gen3 behind Kortex: implements :class:`robot.backends.base.RobotBackend`.

    Connects at construction (TCP and UDP transports, a session on each, single-level
    servoing, a first feedback) and starts the stream thread; :meth:`close` ends both.

    Args:
        robot: the Gen3 model (its effector frame is the arm's tool frame with no tool).
        config: address, credentials, timeouts, command mode and rate.
        api: the ``kortex_api`` namespace (:func:`load_kortex_api`), for tests a fake of it.
        clock: monotonic seconds (the feedback's time stamps and the watchdog).

    Raises:
        BackendUnavailable: ``kortex_api`` missing, or the arm cannot be reached, refuses the
            session, is in fault or is not a 7-actuator arm (whatever was opened is closed).
        InvalidConfiguration: the model is not a 7-joint arm.
    """

    STREAM_NAME = "Kortex stream"

    def __init__(
        self,
        robot: RobotModel,
        config: KortexConfig | None = None,
        api: SimpleNamespace | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if robot.nq != 7:
            raise InvalidConfiguration(
                f"the Kortex backend drives a 7-joint Gen3, not {robot.name}"
            )
        self.config = config if config is not None else KortexConfig()
        self._init_stream(robot, clock, self.config.rate_hz)
        self.api = api if api is not None else load_kortex_api()
        self.call_timeout_ms = call_timeout_ms(self.config.rate_hz)
        self._options = self._send_options(self.call_timeout_ms)
        self._setup_options = self._send_options(SETUP_CALL_TIMEOUT_MS)
        self._data = robot.new_data()
        self._fid = robot.ee_frame_id
        self._q_prev: Vector | None = None
        self.commands_sent = 0
        self.limited_commands = 0
        self.tool_offset_m: float | None = None  # the arm's tool frame from the model's, m
        self._tcp: Any = None
        self._udp: Any = None
        self._sessions: list[Any] = []
        self._base: Any = None
        self._start(f"drive the Gen3 at {self.config.address}", "kortex-stream")

    def _send_options(self, timeout_ms: int) -> Any:
        options = self.api.RouterClientSendOptions()
        options.timeout_ms = timeout_ms
        return options

    # --- connection ---------------------------------------------------------------------------
    def _connect(self) -> None:
        api, cfg = self.api, self.config
        self._tcp = api.TCPTransport()
        router = api.RouterClient(self._tcp, self._router_error)
        self._tcp.connect(cfg.address, TCP_PORT)
        self._udp = api.UDPTransport()
        router_rt = api.RouterClient(self._udp, self._router_error)
        self._udp.connect(cfg.address, UDP_PORT)
        for r in (router, router_rt):
            info = api.Session_pb2.CreateSessionInfo()
            info.username = cfg.username
            info.password = cfg.password
            info.session_inactivity_timeout = round(cfg.session_timeout_s * 1000)  # ms
            info.connection_inactivity_timeout = round(cfg.connection_timeout_s * 1000)  # ms
            manager = api.SessionManager(r)
            manager.CreateSession(info, options=self._setup_options)
            self._sessions.append(manager)
        self._base = api.BaseClient(router)
        self._cyclic = api.BaseCyclicClient(router_rt)
        count = int(self._base.GetActuatorCount(options=self._setup_options).count)
        if count != self._nq:
            raise BackendUnavailable(f"the arm at {cfg.address} has {count} actuators, not 7")
        state = self._base.GetArmState(options=self._setup_options)
        if state.active_state == api.Common_pb2.ARMSTATE_IN_FAULT:
            raise BackendUnavailable(
                f"the arm at {cfg.address} is in fault: clear it (Kinova's web app) first"
            )
        mode = api.Base_pb2.ServoingModeInformation()
        mode.servoing_mode = api.Base_pb2.SINGLE_LEVEL_SERVOING
        self._base.SetServoingMode(mode, options=self._setup_options)
        feedback = self._refresh(self._setup_options)
        self._check_tool(feedback)

    def _check_tool(self, feedback: Any) -> None:
        """The arm's tool frame against the model's effector frame. Twist commands act at the
        tool frame's origin: with a tool set in Kinova's web app, a twist meant for the
        effector would move the arm otherwise. Refused in twist mode; the offset is in
        :meth:`status` either way (joint speeds do not depend on it)."""
        base = feedback.base
        if not all(hasattr(base, f"tool_pose_{a}") for a in "xyz"):
            return
        state = self._state
        assert state is not None
        tool = np.array([float(getattr(base, f"tool_pose_{a}")) for a in "xyz"])
        self.tool_offset_m = float(np.linalg.norm(tool - state.T_base_ee.translation))
        if self.config.command == "twist" and self.tool_offset_m > TOOL_MISMATCH_M:
            raise BackendUnavailable(
                f"the arm's tool frame is {self.tool_offset_m * 1000:.0f} mm from the model's "
                "effector frame (a tool is set in Kinova's web app): a twist would act at the "
                "tool's point. Set the tool to none (Kinova's web app, Robot > Tool), or use "
                "--kortex-command joint"
            )

    def _router_error(self, exc: BaseException) -> None:
        """The router's callback for an error outside a call (e.g. the connection dropped)."""
        self._latch(BackendFault(f"Kortex router: {exc}"))

    def _disconnect(self) -> None:
        """Stop the arm, close the sessions, disconnect (each step tried, whatever fails)."""
        if self._base is not None:
            with contextlib.suppress(Exception):
                self._base.Stop(options=self._options)
                self.stops += 1
        for manager in self._sessions:
            with contextlib.suppress(Exception):
                manager.CloseSession(self._setup_options)
        self._sessions = []
        for transport in (self._udp, self._tcp):
            if transport is not None:
                with contextlib.suppress(Exception):
                    transport.disconnect()
        self._tcp = self._udp = None

    # --- RobotBackend -------------------------------------------------------------------------
    def stop(self) -> None:
        """``Base.Stop()`` now: never after a feedback under way, at most after a command being
        sent (within its timeout, two stream periods), and no command decided before this stop
        follows it; nothing is sent until the controller commands again (after its re-arm). A
        failure is not raised here: it becomes the fault (next read_state)."""
        with self._lock:
            self._command = np.zeros(self._nq)
            self._stopped = True
        with self._send_lock:
            self._send_stop()

    def close(self) -> None:
        """Stop the stream and the arm, close the sessions, disconnect. Idempotent."""
        if self._closed:
            return
        self._end_stream()
        with self._send_lock:
            self._disconnect()

    def status(self) -> dict[str, Any]:
        """Counters of the stream (for the console's state)."""
        return {
            "backend": "kortex",
            "address": self.config.address,
            "command": self.config.command,
            "rate_hz": self.config.rate_hz,
            "call_timeout_ms": self.call_timeout_ms,
            "cycles": self.cycles,
            "commands_sent": self.commands_sent,
            "limited_commands": self.limited_commands,
            "stops": self.stops,
            "watchdog_stops": self.watchdog_stops,
            "faults": self.faults,
            "tool_offset_m": self.tool_offset_m,
        }

    # --- the stream ---------------------------------------------------------------------------
    def _cycle(self) -> None:
        # The feedback without a lock: a stop meanwhile goes out at once.
        feedback = self._refresh(self._options)
        if feedback.base.active_state == self.api.Common_pb2.ARMSTATE_IN_FAULT:
            raise BackendFault(
                f"the Gen3 reports a fault (fault_bank_a={feedback.base.fault_bank_a:#x}, "
                f"fault_bank_b={feedback.base.fault_bank_b:#x}); clear it in Kinova's web app"
            )
        with self._send_lock:
            # Decided here, under the send lock: a stop() since the feedback is seen, and one
            # from now on waits for this send and goes out after it.
            with self._lock:
                if self._stopped:
                    return
                quiet = not self._commanded_recently(self.config.command_timeout_s)
                if quiet:
                    # The controller went quiet (a stalled loop): stop, send nothing until it
                    # is back.
                    self._stopped = True
                command = self._command
            if quiet:
                self.watchdog_stops += 1
                self._send_stop()
            else:
                self._send(command)

    def _on_command(self) -> None:
        """Nothing else: a stop is one ``Base.Stop()``, with nothing left to send after it."""

    def _on_stream_error(self) -> None:
        """The arm stops: ``Base.Stop()``, and nothing is sent until the next command."""
        with self._lock:
            self._stopped = True
        with self._send_lock:
            self._send_stop()

    def _refresh(self, options: Any) -> Any:
        """One cyclic feedback -> the state (degrees -> radians; continuous joints unwrapped)."""
        feedback = self._call("RefreshFeedback", self._cyclic.RefreshFeedback, options=options)
        t = self._clock()
        pos = [math.radians(_wrap_deg(a.position)) for a in feedback.actuators]
        vel = [math.radians(a.velocity) for a in feedback.actuators]
        if len(pos) != self._nq:
            raise BackendFault(f"feedback has {len(pos)} actuators, expected {self._nq}")
        q = np.array(pos)
        if self._q_prev is not None:
            # Continuous joints: the nearest turn to the last reading, so q never jumps 2 pi.
            unbounded = ~np.isfinite(self.robot.q_upper)
            turns = np.round((self._q_prev - q) / (2.0 * math.pi))
            q = np.where(unbounded, q + 2.0 * math.pi * turns, q)
        self._q_prev = q
        pin.forwardKinematics(self.robot.model, self._data, q)
        T_base_ee = pin.updateFramePlacement(self.robot.model, self._data, self._fid)
        self._state = RobotState(t, q.copy(), np.array(vel), T_base_ee)
        return feedback

    def _send(self, dq: Vector) -> None:
        base_pb2 = self.api.Base_pb2
        if self.config.command == "joint":
            speeds, limited = limit_joint_speeds(np.degrees(dq))
            message = base_pb2.JointSpeeds()
            for i, value in enumerate(speeds.tolist()):
                js = message.joint_speeds.add()
                js.joint_identifier = i
                js.value = value  # deg/s
                js.duration = 0
            self._call("SendJointSpeedsCommand", self._base.SendJointSpeedsCommand, message)
        else:
            state = self._state
            assert state is not None
            J = pin.computeFrameJacobian(
                self.robot.model, self._data, state.q, self._fid, pin.LOCAL
            )
            twist = J.dot(dq)  # [v; w] in the effector (tool) frame, m/s and rad/s
            lin, ang, limited = limit_twist(twist[:3], np.degrees(twist[3:]))
            message = base_pb2.TwistCommand()
            message.reference_frame = base_pb2.CARTESIAN_REFERENCE_FRAME_TOOL
            message.duration = 0
            tw = message.twist
            tw.linear_x, tw.linear_y, tw.linear_z = lin.tolist()  # m/s
            tw.angular_x, tw.angular_y, tw.angular_z = ang.tolist()  # deg/s
            self._call("SendTwistCommand", self._base.SendTwistCommand, message)
        self.commands_sent += 1
        if limited:
            self.limited_commands += 1

    def _call(self, name: str, method: Callable[..., Any], *args: Any, options: Any = None) -> Any:
        """One call of the stream, with its timeout (the stream's unless ``options`` is given).

        Raises:
            BackendFault: the arm refused it, or did not answer within the timeout.
        """
        options = options if options is not None else self._options
        try:
            return method(*args, options=options)
        except self.api.KServerException as exc:
            raise BackendFault(f"the Gen3 refused {name}: {exc}") from exc
        except TimeoutError as exc:  # concurrent.futures.TimeoutError too (the same class)
            raise BackendFault(
                f"{name} got no answer from the Gen3 at {self.config.address} within "
                f"{options.timeout_ms} ms (the stream's cycle overran: the arm is stopped)"
            ) from exc

    def _send_stop(self) -> None:
        """Base.Stop() with the stream's timeout, ``_send_lock`` held; a failure is latched as
        the fault."""
        if self._base is None:
            return
        try:
            self._base.Stop(options=self._options)
            self.stops += 1
        except Exception as exc:
            self._latch(BackendFault(f"Base.Stop() failed: {type(exc).__name__}: {exc}"))
