"""OptiTrack Motive over NatNet (unicast) as the hand's pose source.

The wire format is parsed by the ``natnet`` package from PyPI (0.3.0: pure Python, unicast
capable, parses NatNet 3.x and 4.x). It was chosen over ``new-natnet-client`` (its 6.x needs
Python 3.12; its 4.1.2 sends CONNECT before it is running and fails on rigid-body descriptions
with markers) and ``natnetsdk`` (the SDK sample repackaged, printing as it parses). Only its
parsers are used (``ServerInfo``, ``DataDescriptions``, ``DataFrame``): its client's threads end
on the first malformed packet and it sends a keepalive per received packet, so the socket, the
thread and the keepalive cadence are ours. One known defect of its 4.1 parsing is corrected
here: it skips the frame suffix's precision timestamp, so its suffix ``param`` (recording,
models changed) is read 8 bytes early; :func:`suffix_params` reads the real field.

What this module gives the console: :class:`TrackerFrame` records, one per Motive frame, with
the chosen rigid body's pose in the tracker frame (``None`` when Motive marks it not tracked, or
it is absent) and the frame's timestamps (Motive's mid-exposure, data-received and transmit
stamps, and the host's arrival time), so tracking latency can be logged with the samples.

The tracker frame is Z-up: Motive streams Y-up by default, converted here by a rotation of
+90 deg about x (Motive's y becomes z, its z becomes -y); ``up_axis="z"`` takes Motive's Z-up
option as it is. The registration (:mod:`app.experiment.registration`) then maps the tracker
frame to the world frame W.

Only Motive's address is listened to: a datagram from any other address (another host on the lab
network, a second Motive) is refused before it is parsed, counted by sender in :meth:`status` and
logged once per sender, so nothing else can move the hand or change the parsed protocol version
or rigid-body id. The check is on the address, not the port: Motive answers commands from its
command port and streams frames from its data port. A Motive set to multicast answers CONNECT but
never streams to this socket: that is refused at start with what to change in Motive.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import pinocchio as pin
from natnet.data_descriptions import DataDescriptions
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.server_info import ServerInfo
from natnet.version import Version

from app.errors import InputError, WandError
from app.experiment.frames import se3_from_position_xyzw
from app.inputs.hand import HandInput

log = logging.getLogger(__name__)

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10

#: Motive's tracker frame (Y-up) in our Z-up tracker frame: +90 deg about x.
T_TRACKER_MOTIVE_YUP = pin.SE3(pin.utils.rotate("x", math.pi / 2), np.zeros(3))

_HEADER = struct.Struct("<HH")
_PARAMS = struct.Struct("<h")
#: SERVERINFO's payload is the NatNet SDK's ``sSender_Server`` (``NatNetTypes.h``, packed): the
#: sender (name[256], version u8[4], NatNet version u8[4]: 264 bytes), then the high-resolution
#: clock frequency u64, the data port u16, IsMulticast (a bool, one byte) and the multicast group
#: u8[4]. The SDK's Python sample reads only the first 264 bytes.
_SENDER_BYTES = 264
_SERVER_TAIL = struct.Struct("<QHB")

#: Refusing a datagram from another sender than Motive: the senders counted one by one in the
#: status; any further ones are counted together under OTHER_SENDERS (a flood of forged source
#: addresses must not grow the status, or the log, without bound).
MAX_REFUSED_SENDERS = 16
OTHER_SENDERS = "other"

#: What a Motive in multicast needs (Motive 3's Settings > Streaming; Motive 2's Data Streaming
#: pane calls the setting Type).
MULTICAST_ERROR = (
    "Motive streams multicast: set its Streaming > Transmission Type to Unicast "
    "(Settings > Streaming in Motive 3, the Data Streaming pane's Type in Motive 2)"
)


@dataclass(frozen=True)
class NatNetConfig:
    """Where Motive is and which rigid body is the hand.

    Attributes:
        server: Motive's address (unicast only).
        rigid_body: the rigid body's name in Motive, or its streaming id as digits.
        command_port: Motive's command port (1510 by default).
        local_address: the local address to bind ("" for the one the routing table uses to
            reach ``server``).
        up_axis: Motive's up axis ("y", Motive's default, or "z").
        keepalive_s: period of the keepalives a unicast client sends, s.
        connect_timeout_s: how long to wait for Motive's SERVERINFO at start, s.
    """

    server: str
    rigid_body: str
    command_port: int = 1510
    local_address: str = ""
    up_axis: Literal["y", "z"] = "y"
    keepalive_s: float = 1.0
    connect_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not self.rigid_body.strip():
            raise InputError("--rigid-body needs a name or an id")
        if self.up_axis not in ("y", "z"):
            raise InputError(f"up axis must be 'y' or 'z', got {self.up_axis!r}")
        if not 0 < self.command_port < 65536:
            raise InputError(f"command port must be 1-65535, got {self.command_port}")


class TrackerFrame(NamedTuple):
    """One Motive frame, as the hand source sees it.

    Attributes:
        frame_number: Motive's frame counter.
        T_tracker_body: the rigid body's pose in the (Z-up) tracker frame; None when Motive
            reports it not tracked or it is missing from the frame.
        t_arrival_s: the host clock (the ``clock`` given to :class:`NatNetSource`) when the
            datagram arrived, s.
        stamp_mid_exposure: Motive's mid-exposure stamp, clock ticks.
        stamp_data_received: Motive's stamp of the camera data's arrival, clock ticks.
        stamp_transmit: Motive's stamp of the frame's transmission, clock ticks.
        clock_frequency_hz: ticks per second of those stamps (0 if Motive did not say).
    """

    frame_number: int
    T_tracker_body: pin.SE3 | None
    t_arrival_s: float
    stamp_mid_exposure: int
    stamp_data_received: int
    stamp_transmit: int
    clock_frequency_hz: int

    @property
    def motive_latency_s(self) -> float | None:
        """Mid-exposure to transmit inside Motive, s (None without a clock frequency)."""
        if not self.clock_frequency_hz:
            return None
        return (self.stamp_transmit - self.stamp_mid_exposure) / self.clock_frequency_hz


def suffix_params(data: bytes, parsed_end: int, version: Version) -> int:
    """The frame suffix's params field of a FRAMEOFDATA datagram.

    ``parsed_end`` is where the ``natnet`` parser stopped. From 4.1 the suffix holds an 8-byte
    precision timestamp before params, which that parser does not read: the real field is 8
    bytes on from where it read it (the last 2 bytes it consumed).
    """
    offset = parsed_end - 2
    if version >= Version(4, 1):
        offset += 8
    if offset + 2 > len(data):
        raise InputError("frame suffix is truncated")
    return int(_PARAMS.unpack_from(data, offset)[0])


def _server_ipv4(server: str, port: int) -> str:
    """Motive's IPv4 address (``server`` may be a host name): the one address listened to."""
    try:
        infos = socket.getaddrinfo(server, port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as exc:
        raise InputError(
            f"NatNet: cannot resolve Motive's address {server!r} ({exc}): give its IPv4 "
            "address as --natnet-server"
        ) from exc
    return str(infos[0][4][0])


def _local_address_towards(server_ip: str, port: int) -> str:
    """The local address the routing table uses to reach Motive. Connecting a UDP socket
    sends nothing: it only asks the kernel for the route."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((server_ip, port))
        return str(probe.getsockname()[0])
    except OSError as exc:
        raise InputError(
            f"NatNet: no route to Motive at {server_ip} ({exc}): check this machine's network, "
            "or give the local address to receive on as --natnet-local"
        ) from exc
    finally:
        probe.close()


def _body_pose(position: Any, xyzw: Any, up_axis: str) -> pin.SE3:
    T_motive_body = se3_from_position_xyzw(position, xyzw)  # NatNet sends x, y, z, w
    return T_TRACKER_MOTIVE_YUP * T_motive_body if up_axis == "y" else T_motive_body


class NatNetSource:
    """Connects to Motive (unicast), follows one rigid body, hands every frame to ``on_frame``.

    The reader thread never ends on bad input: a malformed or truncated datagram is counted and
    logged and the next one is read; an exception in ``on_frame`` is counted, logged and shown
    in :meth:`status`. A frame announcing that the tracked models changed asks Motive for the
    model list again (the rigid body's name may now map to another id).

    Args:
        config: where Motive is and which rigid body.
        on_frame: called on the reader thread with each frame of the rigid body.
        clock: the host clock for arrival times (the session clock under ``serve``).
    """

    def __init__(
        self,
        config: NatNetConfig,
        on_frame: Callable[[TrackerFrame], None],
        clock: Callable[[], float] = time.monotonic,
        on_error: Callable[[Exception], None] | None = None,
    ) -> None:
        self.config = config
        self._on_frame = on_frame
        self._clock = clock
        self._on_error = on_error
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._version: Version | None = None
        self._server_app = ""
        self._clock_hz = 0
        self._data_port: int | None = None
        self._multicast = False
        self._server_ip = ""  # resolved at start
        self._local = ""
        self._refused_by_sender: dict[str, int] = {}
        self.refused = 0
        self._names: dict[str, int] = {}
        self._body_id: int | None = int(config.rigid_body) if config.rigid_body.isdigit() else None
        self._last_keepalive = -math.inf
        self.frames_received = 0
        self.frames_applied = 0
        self.frames_not_tracked = 0
        self.malformed = 0
        self.model_changes = 0
        self.callback_errors = 0
        self.last_error = ""
        self._server_info = threading.Event()

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Connect, wait for Motive's SERVERINFO, ask for the model list, start reading.

        Raises:
            InputError: no SERVERINFO within ``connect_timeout_s``, Motive in multicast, its
                address cannot be resolved or reached, or the socket cannot be made.
        """
        cfg = self.config
        self._server_ip = _server_ipv4(cfg.server, cfg.command_port)
        # Bound to the interface that reaches Motive rather than to all of them: nothing sent to
        # this machine's other addresses reaches the reader (the sender check is the guard; this
        # narrows what it has to refuse).
        local = cfg.local_address or _local_address_towards(self._server_ip, cfg.command_port)
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((local, 0))
        except OSError as exc:
            raise InputError(
                f"NatNet: cannot open a UDP socket on {local or 'any interface'}: {exc}"
            ) from exc
        self._local = "{}:{}".format(*sock.getsockname())
        # Room for bursts (a 1 kHz stream while this thread waits for the GIL): 4 MiB asked, the
        # kernel caps it at net.core.rmem_max.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        sock.settimeout(0.05)
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name="wand-teleop-natnet", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + cfg.connect_timeout_s
        while not self._server_info.is_set() and time.monotonic() < deadline:
            self._send(NAT_CONNECT, b"Ping\0")
            self._server_info.wait(0.25)
        if not self._server_info.is_set():
            self.close()
            with self._lock:
                others = [s for s in self._refused_by_sender if s != OTHER_SENDERS]
            hint = (
                f"; datagrams came from {', '.join(others)} instead (if that is Motive, give "
                "that address as --natnet-server)"
                if others
                else ""
            )
            raise InputError(
                f"NatNet: no answer from Motive at {cfg.server}:{cfg.command_port} within "
                f"{cfg.connect_timeout_s:g} s (is streaming on, in unicast, to this address?)"
                f"{hint}"
            )
        if self._multicast:  # it answered, but its frames go to the multicast group
            self.close()
            raise InputError(f"NatNet: {MULTICAST_ERROR}")
        self._send(NAT_REQUEST_MODELDEF)

    def close(self) -> None:
        """Say goodbye to Motive, stop the reader thread, close the socket. Idempotent."""
        if self._sock is None:
            return
        with contextlib.suppress(OSError):
            self._send(NAT_DISCONNECT)
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._sock.close()
        self._sock = None

    def status(self) -> dict[str, Any]:
        """What the console shows: the connection, the counters and the last problem."""
        with self._lock:
            return {
                "server": f"{self.config.server}:{self.config.command_port}",
                "local": self._local or None,
                "connected": self._server_info.is_set() and not self._multicast,
                "motive": self._server_app,
                "motive_data_port": self._data_port,
                "natnet_version": str(self._version) if self._version else None,
                "rigid_body": self.config.rigid_body,
                "rigid_body_id": self._body_id,
                "frames_received": self.frames_received,
                "frames_applied": self.frames_applied,
                "frames_not_tracked": self.frames_not_tracked,
                "malformed": self.malformed,
                "model_changes": self.model_changes,
                "callback_errors": self.callback_errors,
                "refused": self.refused,
                "refused_by_sender": dict(self._refused_by_sender),
                "last_error": self.last_error,
            }

    # --- the reader thread -------------------------------------------------------------------
    def _send(self, message_id: int, payload: bytes = b"\0") -> None:
        if self._sock is not None:
            address = (self._server_ip, self.config.command_port)
            self._sock.sendto(_HEADER.pack(message_id, len(payload)) + payload, address)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._read_once()
            except Exception as exc:  # never end silently: log, report, go on reading
                log.exception("NatNet reader")
                self._problem(f"reader: {type(exc).__name__}: {exc}")
                self._report(exc)
                time.sleep(0.01)

    def _report(self, exc: Exception) -> None:
        """A failure that is not bad input (a bug on the way to the session, the socket):
        ``on_error`` (serve: the fault state, which stops the arm and shows and records it)."""
        if self._on_error is None:
            return
        try:
            self._on_error(exc)
        except Exception:  # the reporter failing must not end the reader either
            log.exception("NatNet: reporting a failure")

    def _read_once(self) -> None:
        sock = self._sock
        if sock is None:
            return
        now = time.monotonic()
        if self._server_info.is_set() and now - self._last_keepalive >= self.config.keepalive_s:
            self._last_keepalive = now
            self._send(NAT_KEEPALIVE)
        try:
            data, (sender, _port) = sock.recvfrom(65536)
        except (TimeoutError, BlockingIOError):
            return
        except ConnectionRefusedError:  # ICMP port unreachable: nothing listens at Motive's port
            self._problem(f"Motive unreachable at {self.config.server}:{self.config.command_port}")
            time.sleep(0.05)
            return
        except OSError:
            if self._stop.is_set():
                return
            raise
        if sender != self._server_ip:
            self._refuse(sender)
            return
        self.handle_datagram(data, self._clock())

    def _refuse(self, sender: str) -> None:
        """A datagram not from Motive's address: counted, never parsed; the first from each
        sender is logged and shown as the last problem (a flood logs once per sender)."""
        message = None
        with self._lock:
            refused = self._refused_by_sender
            known = sender in refused or len(refused) < MAX_REFUSED_SENDERS
            key = sender if known else OTHER_SENDERS
            if key not in refused:
                who = sender if known else f"{sender} and further senders"
                message = self.last_error = (
                    f"refused datagrams from {who}: not Motive at {self._server_ip} (if Motive "
                    f"is at {sender}, give that address as --natnet-server)"
                )
            refused[key] = refused.get(key, 0) + 1
            self.refused += 1
        if message is not None:
            log.warning("NatNet: %s", message)

    def _problem(self, message: str) -> None:
        with self._lock:
            self.last_error = message

    def handle_datagram(self, data: bytes, t_arrival_s: float) -> TrackerFrame | None:
        """Parse one datagram; a frame of the rigid body goes to ``on_frame`` and is returned.

        Malformed datagrams are counted (``malformed``) and return None; nothing raises. The
        sender is checked before this, by the reader (a datagram from elsewhere never gets here).
        """
        try:
            if len(data) < 4:
                raise InputError(f"datagram of {len(data)} bytes")
            message_id, size = _HEADER.unpack_from(data)
            if size != len(data) - 4:
                raise InputError(f"header says {size} bytes, datagram has {len(data) - 4}")
            if message_id == NAT_SERVERINFO:
                self._on_server_info(data)
                return None
            if message_id == NAT_MODELDEF:
                self._on_model_definitions(data)
                return None
            if message_id != NAT_FRAMEOFDATA or self._version is None:
                return None
            frame = self._on_frame_of_data(data, t_arrival_s)
        except Exception as exc:  # a malformed datagram: counted, logged, skipped
            with self._lock:
                self.malformed += 1
                self.last_error = f"malformed datagram: {type(exc).__name__}: {exc}"
            log.warning("NatNet: %s", self.last_error)
            return None
        if frame is None:
            return None
        try:
            self._on_frame(frame)
        except Exception as exc:
            with self._lock:
                self.callback_errors += 1
                self.last_error = f"applying a frame: {type(exc).__name__}: {exc}"
            log.warning("NatNet: %s", self.last_error)
            self._report(exc)
            return frame
        with self._lock:
            self.frames_applied += 1
        return frame

    def _on_server_info(self, data: bytes) -> None:
        buffer = PacketBuffer(data)
        buffer.pointer = 4
        info = ServerInfo.read_from_buffer(buffer, Version(0))
        clock_hz, data_port, multicast = 0, None, False
        tail = 4 + _SENDER_BYTES
        if len(data) >= tail + _SERVER_TAIL.size:
            clock_hz, data_port, is_multicast = _SERVER_TAIL.unpack_from(data, tail)
            multicast = bool(is_multicast)
        elif len(data) >= tail + 8:  # a server that sends the clock and no connection info
            (clock_hz,) = struct.unpack_from("<Q", data, tail)
        with self._lock:
            self._version = info.nat_net_protocol_version
            self._server_app = info.application_name
            self._clock_hz = int(clock_hz)
            self._data_port = data_port
            self._multicast = multicast
            if multicast:
                self.last_error = MULTICAST_ERROR
        self._server_info.set()

    def _on_model_definitions(self, data: bytes) -> None:
        if self._version is None:
            return
        buffer = PacketBuffer(data)
        buffer.pointer = 4
        descriptions = DataDescriptions.read_from_buffer(buffer, self._version)
        names = {rb.name: rb.id_num for rb in descriptions.rigid_bodies if rb.name is not None}
        with self._lock:
            self._names = names
            wanted = self.config.rigid_body
            if not wanted.isdigit():
                self._body_id = names.get(wanted)
                if self._body_id is None:
                    known = ", ".join(sorted(names)) or "none"
                    self.last_error = (
                        f"rigid body {wanted!r} is not in Motive's model list ({known})"
                    )

    def _on_frame_of_data(self, data: bytes, t_arrival_s: float) -> TrackerFrame | None:
        version = self._version
        assert version is not None
        buffer = PacketBuffer(data)
        buffer.pointer = 4
        frame = DataFrame.read_from_buffer(buffer, version)
        params = suffix_params(data, buffer.pointer, version)
        with self._lock:
            self.frames_received += 1
        if params & 0x02:  # tracked models changed: ask for the model list again
            with self._lock:
                self.model_changes += 1
            self._send(NAT_REQUEST_MODELDEF)
        body_id = self._body_id
        if body_id is None:
            return None
        T: pin.SE3 | None = None
        for rb in frame.rigid_bodies:
            if rb.id_num == body_id:
                if rb.tracking_valid:
                    T = _body_pose(rb.pos, rb.rot, self.config.up_axis)
                break
        if T is None:
            with self._lock:
                self.frames_not_tracked += 1
        suffix = frame.suffix
        return TrackerFrame(
            frame.prefix.frame_number,
            T,
            t_arrival_s,
            int(suffix.stamp_camera_mid_exposure or 0),
            int(suffix.stamp_data_received or 0),
            int(suffix.stamp_transmit or 0),
            self._clock_hz,
        )


#: The hand source name of the NatNet input (one hand source at a time: app.inputs.hand).
NATNET_SOURCE = "natnet"


class NatNetHand:
    """The NatNet rigid body as the operator's hand: tracker frames into a :class:`HandInput`.

    A failure on the reader thread that is not bad input (the session raising something other
    than a refusal, the socket) goes to ``on_error``: ``serve`` makes it the fault state.
    Every frame also goes to ``log`` when given (``serve`` logs them in the study database's
    ``tracker_frames`` table with Motive's stamps, so the lab can read its tracking latency).

    A tracked frame is submitted as a stream pose in the ``tracker`` frame (converted to W by the
    registration, then the session); a frame without the body submits nothing, so the stream
    goes stale and the session's lost-input handling takes over. A pose the session refuses is
    counted in the source's status, never raised into the reader thread.
    """

    def __init__(
        self,
        config: NatNetConfig,
        hand: HandInput,
        clock: Callable[[], float] = time.monotonic,
        log: Callable[[TrackerFrame], None] | None = None,
        on_error: Callable[[Exception], None] | None = None,
    ) -> None:
        self.hand = hand
        self.source = NatNetSource(config, self._on_frame, clock=clock, on_error=on_error)
        self._log = log
        self.poses_refused = 0
        self.last_refusal = ""
        self.log_errors = 0

    def _on_frame(self, frame: TrackerFrame) -> None:
        if self._log is not None:
            try:  # every frame, tracked or not, with Motive's stamps (the study database's log)
                self._log(frame)
            except WandError as exc:
                self.log_errors += 1
                self.last_refusal = f"logging the frame: {exc}"
        if frame.T_tracker_body is None:
            return
        try:
            self.hand.submit_stream(
                [("tracker", frame.T_tracker_body, frame.t_arrival_s)], source=NATNET_SOURCE
            )
        except WandError as exc:
            self.poses_refused += 1
            self.last_refusal = str(exc)

    def start(self) -> None:
        """Connect to Motive (raises InputError when it does not answer)."""
        self.source.start()

    def close(self) -> None:
        self.source.close()

    def status(self) -> dict[str, Any]:
        """The source's status plus the poses the session refused."""
        return {
            "kind": "natnet",
            **self.source.status(),
            "poses_refused": self.poses_refused,
            "last_refusal": self.last_refusal,
            "log_errors": self.log_errors,
        }


def add_arguments(parser: Any) -> None:
    """``serve``'s NatNet flags (``--input natnet`` chooses this source)."""
    group = parser.add_argument_group("OptiTrack Motive over NatNet (--input natnet)")
    group.add_argument("--natnet-server", help="Motive's address (unicast)")
    group.add_argument("--natnet-port", type=int, default=1510, help="Motive's command port")
    group.add_argument("--rigid-body", help="the hand's rigid body in Motive: its name or id")
    group.add_argument(
        "--natnet-up", choices=("y", "z"), default="y", help="Motive's up axis (Y by default)"
    )
    group.add_argument(
        "--natnet-local",
        default="",
        help="local address to receive on (default: the one that reaches Motive)",
    )


def config_from_args(args: Any) -> NatNetConfig:
    """The NatNet configuration of ``serve``'s flags.

    Raises:
        InputError: ``--natnet-server`` or ``--rigid-body`` missing.
    """
    missing = [
        f
        for f, v in (("--natnet-server", args.natnet_server), ("--rigid-body", args.rigid_body))
        if not v
    ]
    if missing:
        raise InputError(f"--input natnet needs {' and '.join(missing)}")
    return NatNetConfig(
        server=args.natnet_server,
        rigid_body=str(args.rigid_body),
        command_port=args.natnet_port,
        local_address=args.natnet_local,
        up_axis=args.natnet_up,
    )
