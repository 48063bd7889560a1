"""Any ROS 2 arm through MoveIt Servo, over rosbridge (``roslibpy``), as a :class:`RobotBackend`.

No ROS install is needed on this machine: ``roslibpy`` speaks rosbridge's v2 JSON protocol over a
WebSocket to a ``rosbridge_server`` next to the arm's MoveIt Servo node. The servo of this project
(limits, singularity and collision handling, the watchdog) computes the joint velocities; this
backend turns them into MoveIt Servo's input and streams it at ``rate_hz``, faster than Servo's
``incoming_command_timeout`` (0.1 s by default), each message with a fresh stamp:

- ``"twist"``: ``geometry_msgs/TwistStamped`` on the delta-twist topic, the twist the joints
  would give (``J(q) dq``, m/s and rad/s), expressed in the base frame (header ``frame_id`` the
  base's) or in the effector frame (the effector's id); Servo must take ``speed_units``.
- ``"pose"``: ``geometry_msgs/PoseStamped`` on the pose topic, in the base frame: the effector
  pose that ``pose_lead_s`` of that twist would reach from where the arm is, so Servo's pose
  tracking follows the motion this project's servo chose.
- ``"joint"``: ``control_msgs/JointJog`` on the delta-joint topic, the joint velocities
  themselves (rad/s, by joint name; Servo's JointJog input takes rad/s). The only mode that keeps
  the arm on the joint motion this project's servo chose: from a twist or a pose, Servo's own
  inverse kinematics picks the motion of a 7-joint arm's redundant axis, so the collision
  envelope and the joint limits' margins hold for the effector's path only.

The arm's joint positions come back from ``sensor_msgs/JointState`` (by joint name; a message
without the model's joints is ignored). Stopping (the controller's e-stop, the console's fault
state, the backend's watchdog when the controller goes quiet for ``command_timeout_s``, joint
states older than ``joint_state_timeout_s``, and :meth:`RosServoArm.close`) publishes a zero
twist (or the arm's current pose) a few times and then nothing, so Servo halts at once and its
own timeout holds it. A lost connection, no joint state at the start, and joint states that
stop coming while the controller commands (older than ``joint_state_timeout_s``: the servo
would be commanding from a frozen q) are raised from the next :meth:`RosServoArm.read_state`
(in the control thread, where the control loop makes them the console's fault state); while
the joint states stay stale, the stream publishes no moving command (a command from the
controller meanwhile stops the arm and is raised again). Stale joint states while nothing is
commanded are not a fault until a command comes.

Stamps are in the ROS side's time, estimated from the joint states' own stamps: Servo takes a
command as stale when its node's clock is ``incoming_command_timeout`` past the stamp, so
stamped with this machine's clock, a clock of the ROS side running ahead by d kept the last
command moving for d + 0.1 s after a crash (behind by more than 0.1 s, the arm never moved), and
a simulation on ``use_sim_time`` refused everything. The offset (ROS stamp minus this machine's
time at arrival, the largest of the last :data:`CLOCK_SAMPLES`: the least delayed) is in
:meth:`RosServoArm.status`; joint states without stamps leave the commands on this machine's
clock.

``roslibpy`` is an optional dependency (``pip install 'wand-teleop[ros]'``), imported only when
this backend is built.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from robot.backends.base import RobotState
from robot.backends.streamed import StreamedArm
from robot.errors import BackendFault, BackendUnavailable, InvalidServoConfig
from robot.model import RobotModel

Vector = npt.NDArray[np.float64]

INSTALL_HINT = (
    "the ROS backend needs roslibpy: `pip install 'wand-teleop[ros]'` (or `pip install "
    "roslibpy==2.1.0`), and a rosbridge_server running next to MoveIt Servo"
)

COMMAND_MODES = ("twist", "pose", "joint")
TWIST_FRAMES = ("base", "effector")
#: MoveIt Servo's default incoming_command_timeout, s: the stream must be faster than this.
SERVO_INCOMING_TIMEOUT_S = 0.1
#: The slowest stream, messages per second: two within Servo's incoming timeout, so one late
#: message does not halt the arm (just above 10 Hz, a gap of 91 ms left 9 ms for the jitter of
#: this process, the network and rosbridge).
MIN_RATE_HZ = 2.0 / SERVO_INCOMING_TIMEOUT_S
#: Messages published when stopping (Servo halts on a zero twist; then its timeout holds it).
STOP_MESSAGES = 3
#: How old the latest joint state may be before the backend stops the arm and faults, s. Joint
#: states come at 50 Hz or more (ros2_control's joint_state_broadcaster, MoveIt's setups), so
#: 0.2 s is ten periods or more: rosbridge's WebSocket and its Python thread deliver in bursts,
#: and a tighter bound would fault on jitter. Against SERVO_INCOMING_TIMEOUT_S (0.1 s, how long
#: Servo keeps moving once our commands stop): commands from a frozen q go out for at most 0.2 s
#: plus one stream period, then Servo gets a zero twist and halts at once.
JOINT_STATE_TIMEOUT_S = 0.2
#: Joint states whose stamp - arrival offsets the ROS clock's estimate is the largest of (the
#: least delayed in transit): 64, a second or more of joint states.
CLOCK_SAMPLES = 64


@dataclass(frozen=True)
class RosConfig:
    """Where rosbridge is, which topics and frames MoveIt Servo uses, and the stream's rate.

    Attributes:
        host: rosbridge's address.
        port: rosbridge's port (9090 by default).
        command: ``"twist"`` (TwistStamped), ``"pose"`` (PoseStamped) or ``"joint"``
            (JointJog).
        twist_topic: Servo's delta-twist input (``~/delta_twist_cmds`` of the servo node).
        pose_topic: Servo's pose input (``~/pose_target_cmds``; older setups differ).
        joint_topic: Servo's joint-jog input (``~/delta_joint_cmds``).
        joint_state_topic: where the arm's joint states are published.
        base_frame_id: the frame id of the arm's base (the model's base frame).
        effector_frame_id: the frame id of the effector (the model's effector frame).
        twist_frame: ``"base"`` or ``"effector"``: which frame the twist is expressed in
            (and whose id its header carries).
        rate_hz: messages per second; at least :data:`MIN_RATE_HZ`, 50 by default.
        pose_lead_s: pose mode: how far ahead of the arm, in time, the published pose is, s.
        command_timeout_s: the backend's watchdog: no command for this long and it stops.
        joint_state_timeout_s: the latest joint state older than this (s) and the arm is
            stopped and a fault raised (see ``JOINT_STATE_TIMEOUT_S``).
        connect_timeout_s: how long to wait for rosbridge and the first joint state, s.
        joint_prefix: prefix of the joint names on the ROS side (e.g. ``"left_"``).
    """

    host: str = "127.0.0.1"
    port: int = 9090
    command: str = "twist"
    twist_topic: str = "/servo_node/delta_twist_cmds"
    pose_topic: str = "/servo_node/pose_target_cmds"
    joint_topic: str = "/servo_node/delta_joint_cmds"
    joint_state_topic: str = "/joint_states"
    base_frame_id: str = "base_link"
    effector_frame_id: str = "end_effector_link"
    twist_frame: str = "base"
    rate_hz: float = 50.0
    pose_lead_s: float = 0.1
    command_timeout_s: float = 0.1
    joint_state_timeout_s: float = JOINT_STATE_TIMEOUT_S
    connect_timeout_s: float = 5.0
    joint_prefix: str = ""

    def __post_init__(self) -> None:
        if self.command not in COMMAND_MODES:
            raise InvalidServoConfig(f"ROS command must be one of {COMMAND_MODES}")
        if self.twist_frame not in TWIST_FRAMES:
            raise InvalidServoConfig(f"ROS twist frame must be one of {TWIST_FRAMES}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz >= MIN_RATE_HZ):
            raise InvalidServoConfig(
                f"ROS rate_hz must be at least {MIN_RATE_HZ:g} (two messages within MoveIt "
                f"Servo's incoming command timeout of {SERVO_INCOMING_TIMEOUT_S} s), got "
                f"{self.rate_hz}"
            )
        if self.rate_hz > 1000.0:
            raise InvalidServoConfig(f"ROS rate_hz at most 1000, got {self.rate_hz}")
        for name in (
            "pose_lead_s",
            "command_timeout_s",
            "joint_state_timeout_s",
            "connect_timeout_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise InvalidServoConfig(f"RosConfig.{name} must be > 0, got {value}")
        for name in ("twist_topic", "pose_topic", "joint_topic", "joint_state_topic"):
            if not getattr(self, name).startswith("/"):
                raise InvalidServoConfig(f"RosConfig.{name} must be an absolute topic name")
        if not (self.base_frame_id and self.effector_frame_id):
            raise InvalidServoConfig("the ROS frame ids must not be empty")


def load_roslibpy() -> Any:
    """Import ``roslibpy``.

    Raises:
        BackendUnavailable: it is not installed (the message says how to install it).
    """
    try:
        import roslibpy
    except ImportError as exc:
        raise BackendUnavailable(f"{INSTALL_HINT} ({exc})") from None
    return roslibpy


def stamp(t_unix: float) -> dict[str, int]:
    """A ROS 2 ``builtin_interfaces/Time`` for Unix time ``t_unix`` (s)."""
    ns = round(t_unix * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


class RosServoArm(StreamedArm):
    """A ROS 2 arm behind MoveIt Servo: implements :class:`robot.backends.base.RobotBackend`.

    Connects at construction (rosbridge, the command topic advertised, the joint states
    subscribed, the first joint state received) and starts the stream thread.

    Args:
        robot: the arm's model (joint names as on the ROS side, after ``joint_prefix``).
        config: rosbridge, topics, frames, rate.
        roslibpy: the module (:func:`load_roslibpy`).
        clock: monotonic seconds (the watchdog and the state's time).
        wall: Unix seconds (the messages' stamps).

    Raises:
        BackendUnavailable: roslibpy missing, rosbridge unreachable, or no joint state naming
            the model's joints within ``connect_timeout_s``.
    """

    STREAM_NAME = "ROS stream"

    def __init__(
        self,
        robot: RobotModel,
        config: RosConfig | None = None,
        roslibpy: Any = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.config = cfg = config if config is not None else RosConfig()
        self._init_stream(robot, clock, cfg.rate_hz)
        self._rl = roslibpy if roslibpy is not None else load_roslibpy()
        self._wall = wall
        self._data = robot.new_data()  # the stream thread's
        self._data_js = robot.new_data()  # rosbridge's thread's (joint states)
        self._fid = robot.ee_frame_id
        model = robot.model
        self.joint_names = [cfg.joint_prefix + model.names[j] for j in range(1, model.njoints)]
        self._stopping = 0  # stop messages still to publish
        self._first_state = threading.Event()
        # The ROS side's clock minus this one's, s (None: no stamped joint state yet).
        self._clock_samples: deque[float] = deque(maxlen=CLOCK_SAMPLES)
        self.ros_clock_offset_s: float | None = None
        self._last_stamp = -math.inf  # Unix s of the last stamp published: never back in time
        self.published = 0
        self.joint_states = 0
        self.stale_stops = 0
        self._ros: Any = None
        self._start(f"reach rosbridge at ws://{cfg.host}:{cfg.port}", "ros-servo-stream")

    # --- connection ---------------------------------------------------------------------------
    def _connect(self) -> None:
        rl, cfg = self._rl, self.config
        # asyncio transport: one background loop shared by every connection in the process
        # (twisted's reactor cannot be restarted once stopped).
        self._ros = rl.Ros(cfg.host, cfg.port, transport="asyncio")
        self._ros.run(timeout=cfg.connect_timeout_s)
        self._ros.on("close", self._on_close)
        if cfg.command == "twist":
            self._topic = rl.Topic(self._ros, cfg.twist_topic, "geometry_msgs/msg/TwistStamped")
        elif cfg.command == "joint":
            self._topic = rl.Topic(self._ros, cfg.joint_topic, "control_msgs/msg/JointJog")
        else:
            self._topic = rl.Topic(self._ros, cfg.pose_topic, "geometry_msgs/msg/PoseStamped")
        self._topic.advertise()
        self._joints = rl.Topic(self._ros, cfg.joint_state_topic, "sensor_msgs/msg/JointState")
        self._joints.subscribe(self._on_joint_state)
        if not self._first_state.wait(cfg.connect_timeout_s):
            raise BackendUnavailable(
                f"no {cfg.joint_state_topic} naming {', '.join(self.joint_names)} from rosbridge "
                f"at ws://{cfg.host}:{cfg.port} within {cfg.connect_timeout_s:g} s"
            )

    def _disconnect(self) -> None:
        ros = self._ros
        if ros is None:
            return
        self._ros = None
        for name in ("_joints", "_topic"):
            topic = getattr(self, name, None)
            if topic is None:
                continue
            try:
                if name == "_joints":
                    topic.unsubscribe()
                else:
                    topic.unadvertise()
            except Exception:
                pass
        try:
            ros.off("close", self._on_close)
            ros.close(timeout=2.0)
        except Exception:
            pass

    def _on_close(self, *args: Any) -> None:
        if not self._closed:
            self._latch(BackendFault("the rosbridge connection was closed"))

    def _on_joint_state(self, message: dict[str, Any]) -> None:
        """rosbridge's thread: one JointState -> the state (by name; others ignored)."""
        try:
            names = message.get("name") or []
            positions = message.get("position") or []
            velocities = message.get("velocity") or []
            index = {n: i for i, n in enumerate(names)}
            if not all(n in index for n in self.joint_names):
                return
            q = np.array([float(positions[index[n]]) for n in self.joint_names])
            dq = np.array(
                [
                    float(velocities[index[n]]) if index[n] < len(velocities) else 0.0
                    for n in self.joint_names
                ]
            )
            if not (np.isfinite(q).all() and np.isfinite(dq).all()):
                raise BackendFault(f"non-finite joint state: {q.tolist()}")
            pin.forwardKinematics(self.robot.model, self._data_js, q)
            T = pin.updateFramePlacement(self.robot.model, self._data_js, self._fid)
            self._state = RobotState(self._clock(), q, dq, T)
            self._clock_sample(message.get("header"))
            self.joint_states += 1
            self._first_state.set()
        except Exception as exc:  # never into rosbridge's loop: the fault state takes it
            self._latch(exc)

    def _clock_sample(self, header: Any) -> None:
        """One joint state's stamp against this machine's clock at its arrival."""
        st = header.get("stamp") if isinstance(header, dict) else None
        if not isinstance(st, dict):
            return
        t = float(st.get("sec", 0)) + float(st.get("nanosec", 0)) * 1e-9
        if not (math.isfinite(t) and t > 0.0):  # an unstamped joint state
            return
        self._clock_samples.append(t - self._wall())
        self.ros_clock_offset_s = max(self._clock_samples)

    # --- RobotBackend -------------------------------------------------------------------------
    def _on_command(self) -> None:
        self._stopping = 0  # a new command ends the stop messages

    def stop(self) -> None:
        """Publish the stop now (zero twist, or the current pose) and nothing after a few of
        them until the controller commands again (after its re-arm); no command the stream
        decided on before this stop is published after it."""
        with self._lock:
            self._command = np.zeros(self._nq)
            self._stopped = True
            self._stopping = STOP_MESSAGES
        with self._send_lock:
            self.stops += 1
            self._publish_stop()

    def close(self) -> None:
        """Stop, end the stream, leave rosbridge. Idempotent."""
        if self._closed:
            return
        with self._lock:
            self._stopped = True
            self._stopping = 0
        with self._send_lock:
            try:
                for _ in range(STOP_MESSAGES):
                    self._publish_stop()
            except Exception:
                pass
        self._end_stream()
        self._disconnect()

    def status(self) -> dict[str, Any]:
        """Counters of the stream (for the console's state)."""
        return {
            "backend": "ros",
            "rosbridge": f"ws://{self.config.host}:{self.config.port}",
            "command": self.config.command,
            "rate_hz": self.config.rate_hz,
            "published": self.published,
            "joint_states": self.joint_states,
            "stops": self.stops,
            "watchdog_stops": self.watchdog_stops,
            "stale_stops": self.stale_stops,
            "faults": self.faults,
            "ros_clock_offset_s": self.ros_clock_offset_s,
        }

    # --- the stream ---------------------------------------------------------------------------
    def _cycle(self) -> None:
        if self._ros is None or not self._ros.is_connected:
            raise BackendFault(f"rosbridge at ws://{self.config.host}:{self.config.port} is gone")
        stale = self._stale_joint_states()
        with self._send_lock:
            # Decided under the send lock: a stop() since is seen, a later one goes out after.
            with self._lock:
                newly_stale = stale is not None and not self._stopped
                if self._stopped:
                    action = "stop" if self._stopping > 0 else ""
                    self._stopping = max(0, self._stopping - 1)
                elif stale is not None or not self._commanded_recently(
                    self.config.command_timeout_s
                ):
                    action = "stale" if stale is not None else "watchdog"
                    self._stopped = True
                    self._stopping = STOP_MESSAGES - 1
                else:
                    action = "command"
                command = self._command
            if action == "command":
                self._publish(command)
            elif action:
                if action == "watchdog":
                    self.watchdog_stops += 1
                elif action == "stale":
                    self.stale_stops += 1
                self._publish_stop()
        if newly_stale:
            # Raised when the joint states go stale while the controller commands, and again
            # whenever it commands while they still are (the stop above came first). Not while
            # nothing is commanded: serve's start-up (the targets' check, a second of computing
            # before the control loop runs) delayed the joint states past the timeout and
            # faulted an arm that nothing moved; the loop's first command finds it.
            raise BackendFault(stale)

    def _stale_joint_states(self) -> str | None:
        """Why the latest joint state is too old to servo from (None: it is fresh)."""
        state = self._state
        if state is None:
            return None
        age = self._clock() - state.t
        if age <= self.config.joint_state_timeout_s:
            return None
        return (
            f"no joint state on {self.config.joint_state_topic} for {age:.2f} s (more than "
            f"{self.config.joint_state_timeout_s:g} s): the arm's position is unknown, it was "
            "stopped"
        )

    def _on_stream_error(self) -> None:
        """Nothing more: a publish that failed cannot be followed by a stop that would get
        through, and MoveIt Servo halts by itself once no command comes for its
        ``incoming_command_timeout``; the fault stops the controller."""

    def _twist(self, dq: Vector) -> tuple[Vector, pin.SE3]:
        """(twist of the effector, LOCAL [v; w] in m/s and rad/s, for ``dq``; the pose at q)."""
        state = self._state
        assert state is not None
        J = pin.computeFrameJacobian(self.robot.model, self._data, state.q, self._fid, pin.LOCAL)
        return J.dot(dq), state.T_base_ee

    def _header(self, frame_id: str) -> dict[str, Any]:
        """A header stamped now in the ROS side's time (see the module's docstring)."""
        t = self._wall() + (self.ros_clock_offset_s or 0.0)
        t = max(t, self._last_stamp + 1e-6)  # the estimate may step back; the stamps may not
        self._last_stamp = t
        return {"stamp": stamp(t), "frame_id": frame_id}

    def _joint_jog(self, dq: Vector) -> dict[str, Any]:
        """A JointJog of joint velocities ``dq`` (rad/s) by the arm's joint names."""
        return {
            "header": self._header(self.config.base_frame_id),
            "joint_names": self.joint_names,
            "displacements": [],
            "velocities": [float(v) for v in dq],
            "duration": 0.0,
        }

    def _publish(self, dq: Vector) -> None:
        cfg = self.config
        if cfg.command == "joint":
            self._topic.publish(self._rl.Message(self._joint_jog(dq)))
            self.published += 1
            return
        twist, T_base_ee = self._twist(dq)
        if cfg.command == "twist":
            if cfg.twist_frame == "base":
                R = T_base_ee.rotation  # LOCAL -> base orientation (same point, the effector)
                v, w = R.dot(twist[:3]), R.dot(twist[3:])
                frame = cfg.base_frame_id
            else:
                v, w = twist[:3], twist[3:]
                frame = cfg.effector_frame_id
            message = {
                "header": self._header(frame),
                "twist": {
                    "linear": dict(zip("xyz", map(float, v), strict=True)),
                    "angular": dict(zip("xyz", map(float, w), strict=True)),
                },
            }
        else:
            T_target = T_base_ee * pin.exp6(pin.Motion(twist * cfg.pose_lead_s))
            message = self._pose_message(T_target)
        self._topic.publish(self._rl.Message(message))
        self.published += 1

    def _pose_message(self, T: pin.SE3) -> dict[str, Any]:
        x, y, z, w = pin.Quaternion(T.rotation).coeffs().tolist()  # Pinocchio's xyzw
        p = T.translation.tolist()
        return {
            "header": self._header(self.config.base_frame_id),
            "pose": {
                "position": {"x": p[0], "y": p[1], "z": p[2]},
                "orientation": {"x": x, "y": y, "z": z, "w": w},
            },
        }

    def _publish_stop(self) -> None:
        """Zero twist (Servo halts), or the pose the arm is at; ``_send_lock`` is held."""
        if self._ros is None or self._state is None:
            return
        if self.config.command == "pose" and self._stale_joint_states() is not None:
            # Where the arm is, is unknown: the last pose read would move it back there. Nothing
            # is published, and Servo halts after its incoming_command_timeout.
            return
        if self.config.command == "joint":
            message = self._joint_jog(np.zeros(self._nq))
        elif self.config.command == "twist":
            frame = (
                self.config.base_frame_id
                if self.config.twist_frame == "base"
                else self.config.effector_frame_id
            )
            zero = {"x": 0.0, "y": 0.0, "z": 0.0}
            message = {"header": self._header(frame), "twist": {"linear": zero, "angular": zero}}
        else:
            message = self._pose_message(self._state.T_base_ee)
        try:
            self._topic.publish(self._rl.Message(message))
            self.published += 1
        except Exception as exc:
            self._latch(BackendFault(f"stop not published: {type(exc).__name__}: {exc}"))
