"""A fake rosbridge server: rosbridge's v2 JSON protocol over a WebSocket on 127.0.0.1.

It implements the operations a client of MoveIt Servo uses (``advertise``, ``unadvertise``,
``publish``, ``subscribe``, ``unsubscribe``), checks what MoveIt Servo needs of its input (the
message type a topic was advertised with, the header's frame id, a stamp that is fresh and
increasing; the gaps between messages while moving are kept in ``gaps``, for the tests to
compare with Servo's 0.1 s incoming timeout), and plays
``sensor_msgs/JointState`` back at ``joint_rate_hz`` from a simulated arm that follows the
commands (a twist, through the model's Jacobian; a pose, approached as Servo's pose tracking
does, here at a fixed gain; a JointJog's velocities, rad/s by joint name, as they are).
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from websockets.asyncio.server import ServerConnection, serve

from robot.model import RobotModel

TWIST_TYPES = {"geometry_msgs/msg/TwistStamped", "geometry_msgs/TwistStamped"}
POSE_TYPES = {"geometry_msgs/msg/PoseStamped", "geometry_msgs/PoseStamped"}
JOINT_STATE_TYPES = {"sensor_msgs/msg/JointState", "sensor_msgs/JointState"}
JOINT_JOG_TYPES = {"control_msgs/msg/JointJog", "control_msgs/JointJog"}


@dataclass
class Received:
    """One published message as the server got it."""

    t: float  # monotonic arrival time, s
    topic: str
    msg: dict[str, Any]


@dataclass
class FakeRosbridge:
    """The server and its simulated arm; ``start()`` it, read ``received`` and ``problems``."""

    robot: RobotModel
    frame_ids: set[str] = field(default_factory=lambda: {"base_link", "end_effector_link"})
    joint_rate_hz: float = 100.0
    joint_names: list[str] | None = None  # default: the model's
    pose_gain: float = 10.0  # 1/s, pose tracking
    port: int = 0
    received: list[Received] = field(default_factory=list)
    advertised: dict[str, str] = field(default_factory=dict)
    subscribed: dict[str, str] = field(default_factory=dict)
    ops: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    gaps: list[float] = field(default_factory=list)  # s between messages while moving
    play_joint_states: bool = True
    #: Set: the joint states stop (the connection stays up), as when the arm's driver stalls.
    joint_states_paused: bool = False
    #: The ROS side's clock minus this machine's, s (another machine's clock, or a simulation's
    #: time): the joint states are stamped with it and the commands' stamps checked against it.
    clock_offset_s: float = 0.0

    def __post_init__(self) -> None:
        self.q = self.robot.q_home.copy()
        self._data = self.robot.new_data()
        self._twist: tuple[str, np.ndarray] | None = None  # (frame id, [v; w])
        self._pose: pin.SE3 | None = None
        self._jog: np.ndarray | None = None  # rad/s, the model's joint order
        self._last_stamp: dict[str, float] = {}
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._connections: set[ServerConnection] = set()
        names = self.robot.model.names
        self.names = self.joint_names or [names[j] for j in range(1, self.robot.model.njoints)]

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> FakeRosbridge:
        self._thread = threading.Thread(target=self._run, name="fake-rosbridge", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0):
            raise RuntimeError("fake rosbridge did not start")
        return self

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop_event.set)
        if self._thread is not None:
            self._thread.join(10.0)

    def drop_clients(self) -> None:
        """Close every client's connection (rosbridge going away)."""
        assert self._loop is not None
        for ws in list(self._connections):
            asyncio.run_coroutine_threadsafe(ws.close(), self._loop)

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        async with serve(self._handle, "127.0.0.1", self.port) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop_event.wait()

    # --- protocol -----------------------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        self._connections.add(ws)
        player: asyncio.Task[None] | None = None
        try:
            async for raw in ws:
                op = json.loads(raw)
                self.ops.append(op.get("op", "?"))
                kind = op.get("op")
                if kind == "advertise":
                    self.advertised[op["topic"]] = op["type"]
                elif kind == "unadvertise":
                    self.advertised.pop(op["topic"], None)
                elif kind == "publish":
                    self._on_publish(op["topic"], op["msg"])
                elif kind == "subscribe":
                    self.subscribed[op["topic"]] = op.get("type", "")
                    if op.get("type") not in JOINT_STATE_TYPES:
                        self.problems.append(f"subscribe to {op['topic']} as {op.get('type')}")
                    if player is None and self.play_joint_states:
                        player = asyncio.create_task(self._play(ws, op["topic"]))
                elif kind == "unsubscribe":
                    self.subscribed.pop(op["topic"], None)
        except Exception:  # a client dropping its socket ends only its handler
            pass
        finally:
            self._connections.discard(ws)
            if player is not None:
                player.cancel()

    def _on_publish(self, topic: str, msg: dict[str, Any]) -> None:
        now = time.monotonic()
        kind = self.advertised.get(topic)
        if kind is None:
            self.problems.append(f"publish on {topic} before advertise")
            return
        previous = [r for r in self.received[-1:] if r.topic == topic]
        self.received.append(Received(now, topic, msg))
        header = msg.get("header", {})
        frame = header.get("frame_id")
        if frame not in self.frame_ids:
            self.problems.append(f"{topic}: frame_id {frame!r} not one of {self.frame_ids}")
        st = header.get("stamp", {})
        if set(st) != {"sec", "nanosec"}:
            self.problems.append(f"{topic}: stamp {st} is not builtin_interfaces/Time")
            return
        t_stamp = st["sec"] + st["nanosec"] * 1e-9
        ros_now = time.time() + self.clock_offset_s
        if abs(t_stamp - ros_now) > 0.5:
            self.problems.append(f"{topic}: stale stamp {t_stamp} (ROS time now {ros_now})")
        if t_stamp <= self._last_stamp.get(topic, -1.0):
            self.problems.append(f"{topic}: stamp not increasing")
        self._last_stamp[topic] = t_stamp
        if previous and self._moving(previous[0].msg):
            self.gaps.append(now - previous[0].t)  # while moving: Servo's timeout is 0.1 s
        with self._lock:
            if kind in TWIST_TYPES:
                t = msg["twist"]
                v = [t["linear"][a] for a in "xyz"] + [t["angular"][a] for a in "xyz"]
                self._twist, self._pose = (frame, np.array(v, dtype=float)), None
                self._jog = None
            elif kind in JOINT_JOG_TYPES:
                names, velocities = msg.get("joint_names", []), msg.get("velocities", [])
                if sorted(names) != sorted(self.names) or len(velocities) != len(names):
                    self.problems.append(f"{topic}: joint names {names} / velocities {velocities}")
                    return
                by_name = dict(zip(names, velocities, strict=True))
                self._jog = np.array([float(by_name[n]) for n in self.names])
                self._twist = self._pose = None
            elif kind in POSE_TYPES:
                p, o = msg["pose"]["position"], msg["pose"]["orientation"]
                quat = pin.Quaternion(o["w"], o["x"], o["y"], o["z"])
                self._pose = pin.SE3(quat.normalized().matrix(), np.array([p[a] for a in "xyz"]))
                self._twist = self._jog = None
            else:
                self.problems.append(f"{topic}: unexpected type {kind}")

    @staticmethod
    def _moving(msg: dict[str, Any]) -> bool:
        if "velocities" in msg:
            return any(abs(v) > 0.0 for v in msg["velocities"])
        t = msg.get("twist")
        if t is None:
            return True
        return any(abs(t[k][a]) > 0.0 for k in ("linear", "angular") for a in "xyz")

    # --- the simulated arm --------------------------------------------------------------------
    def _joint_velocity(self) -> np.ndarray:
        model, data, fid = self.robot.model, self._data, self.robot.ee_frame_id
        if self._jog is not None:
            return self._jog.copy()
        if self._twist is None and self._pose is None:
            return np.zeros(self.robot.nq)
        pin.forwardKinematics(model, data, self.q)
        T = pin.updateFramePlacement(model, data, fid)
        J = pin.computeFrameJacobian(model, data, self.q, fid, pin.LOCAL)
        if self._twist is not None:
            frame, v = self._twist
            if frame == "base_link":  # base-frame twist -> the effector's LOCAL frame
                R = T.rotation
                v = np.concatenate([R.T.dot(v[:3]), R.T.dot(v[3:])])
            local = v
        else:
            assert self._pose is not None
            local = self.pose_gain * pin.log6(T.actInv(self._pose)).vector
        return np.linalg.lstsq(J, local, rcond=None)[0]

    async def _play(self, ws: ServerConnection, topic: str) -> None:
        period = 1.0 / self.joint_rate_hz
        last = time.monotonic()
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            with self._lock:
                dq = self._joint_velocity()
                self.q = self.q + dq * (now - last)
                q = self.q.copy()
            last = now
            if self.joint_states_paused:
                continue
            ns = time.time_ns() + round(self.clock_offset_s * 1e9)
            msg = {
                "header": {
                    "stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9},
                    "frame_id": "",
                },
                "name": ["gripper_finger", *self.names],  # other joints are ignored
                "position": [0.0, *q.tolist()],
                "velocity": [0.0, *dq.tolist()],
                "effort": [],
            }
            await ws.send(json.dumps({"op": "publish", "topic": topic, "msg": msg}))

    def command_messages(self, topic: str) -> list[Received]:
        return [r for r in self.received if r.topic == topic]

    def typical_gap_s(self) -> float:
        """The median gap between messages while moving, s (0 if none): what MoveIt Servo's
        incoming timeout (0.1 s) is measured against. A median, so that one late wake-up of a
        thread on a loaded machine is not taken for the stream's rate."""
        return float(np.median(self.gaps)) if self.gaps else 0.0
