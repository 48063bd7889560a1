"""A simulated OptiTrack Motive: NatNet 4.1 packets built byte by byte, served over UDP unicast.

The NatNet input (:mod:`app.inputs.natnet`) is tested and benchmarked against this, and a lab can
pilot the NatNet path without Motive. The layout follows NatNet's published 4.1 format (the SDK's
``NatNetTypes.h`` and its Python sample's unpack functions), little-endian throughout:

- header: uint16 message id, uint16 payload size;
- SERVERINFO (1): the sender (name[256], server version u8[4], NatNet version u8[4]), then the
  high-resolution clock frequency u64, data port u16, multicast flag u8, multicast group u8[4];
- MODELDEF (5): int32 dataset count; per dataset int32 type and (4.1+) int32 byte size; a rigid
  body (type 1) is its name (NUL-terminated), id int32, parent id int32, offset 3 x f32, markers
  (int32 count, positions 3 x f32 each, active labels int32 each, names NUL-terminated each);
- FRAMEOFDATA (7): frame number int32; marker sets, legacy markers, rigid bodies, skeletons,
  assets (4.1+), labelled markers, force plates, devices, each an int32 count and (4.1+) an int32
  byte size; a rigid body is id int32, position 3 x f32, quaternion x, y, z, w f32, mean marker
  error f32, params int16 (bit 0: tracking valid); the suffix is timecode u32, sub-timecode u32,
  timestamp f64, mid-exposure / data-received / transmit stamps u64 each, (4.1+) a precision
  timestamp (u32 seconds, u32 fraction), params int16 (bit 0 recording, bit 1 tracked models
  changed) and a 4-byte end-of-data tag.

Unicast only, as Motive's unicast mode: a client's CONNECT on the command port is answered with
SERVERINFO, and frames are then sent to the address that connected, from the data port that
SERVERINFO advertises (another port than the command port, as Motive's 1511 and 1510). The server
binds to ``127.0.0.1`` on ephemeral ports unless told otherwise; it never sends to multicast or
broadcast addresses (``multicast=True`` only sets SERVERINFO's flag, to play a Motive left in
multicast).
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

from app.inputs.natnet import (
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST_MODELDEF,
    NAT_SERVERINFO,
)

#: Motive's high-resolution clock, ticks per second (what SERVERINFO advertises here).
log = logging.getLogger(__name__)

CLOCK_FREQUENCY_HZ = 10_000_000

_I32 = struct.Struct("<i")


def packet(message_id: int, payload: bytes) -> bytes:
    """A NatNet datagram: the 4-byte header, then ``payload``."""
    return struct.pack("<HH", message_id, len(payload)) + payload


def server_info(
    app_name: str = "Motive",
    server_version: tuple[int, int, int, int] = (3, 1, 0, 0),
    natnet_version: tuple[int, int, int, int] = (4, 1, 0, 0),
    data_port: int = 1511,
    multicast: bool = False,
) -> bytes:
    """A SERVERINFO datagram (``multicast``: the IsMulticast flag, with Motive's default group)."""
    name = app_name.encode()[:255].ljust(256, b"\0")
    body = name + bytes(server_version) + bytes(natnet_version)
    body += struct.pack("<QHB", CLOCK_FREQUENCY_HZ, data_port, int(multicast))
    body += bytes((239, 255, 42, 99)) if multicast else bytes(4)
    return packet(NAT_SERVERINFO, body)


@dataclass(frozen=True)
class RigidBodyModel:
    """A rigid body as Motive describes it (MODELDEF): a name, an id and its markers (m)."""

    name: str
    id: int
    markers: tuple[tuple[float, float, float], ...] = ((0.02, 0.0, 0.0), (0.0, 0.03, 0.0))


def model_definitions(bodies: Sequence[RigidBodyModel]) -> bytes:
    """A MODELDEF datagram (4.1 layout) describing ``bodies``."""
    datasets = []
    for body in bodies:
        data = body.name.encode() + b"\0" + struct.pack("<ii3f", body.id, -1, 0.0, 0.0, 0.0)
        data += _I32.pack(len(body.markers))
        data += b"".join(struct.pack("<3f", *m) for m in body.markers)
        data += b"".join(_I32.pack(i + 1) for i in range(len(body.markers)))
        data += b"".join(f"{body.name}_{i + 1}".encode() + b"\0" for i in range(len(body.markers)))
        datasets.append(struct.pack("<ii", 1, len(data)) + data)
    return packet(NAT_MODELDEF, _I32.pack(len(datasets)) + b"".join(datasets))


@dataclass(frozen=True)
class RigidBodySample:
    """One rigid body in one frame, in Motive's frame (Y-up by default): position m, quaternion
    x, y, z, w (NatNet's order)."""

    id: int
    position: tuple[float, float, float]
    xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    tracking_valid: bool = True
    mean_error_m: float = 0.0002


def frame_of_data(
    frame_number: int,
    bodies: Sequence[RigidBodySample],
    stamps: tuple[int, int, int] = (0, 0, 0),
    models_changed: bool = False,
    recording: bool = False,
    timestamp_s: float = 0.0,
) -> bytes:
    """A FRAMEOFDATA datagram (4.1 layout) with ``bodies`` and no markers, skeletons or devices.

    ``stamps`` are the mid-exposure, data-received and transmit stamps in clock ticks.
    """
    empty = struct.pack("<ii", 0, 0)  # count 0, size 0
    records = b"".join(
        struct.pack("<i3f4ffh", b.id, *b.position, *b.xyzw, b.mean_error_m, int(b.tracking_valid))
        for b in bodies
    )
    body = _I32.pack(frame_number)
    body += empty  # marker sets
    body += empty  # legacy (unlabelled) markers
    body += struct.pack("<ii", len(bodies), len(records)) + records
    body += empty * 5  # skeletons, assets, labelled markers, force plates, devices
    seconds = int(timestamp_s)
    fraction = int((timestamp_s - seconds) * 2**32) & 0xFFFFFFFF
    params = int(recording) | (int(models_changed) << 1)
    body += struct.pack("<IId3QIIh", 0, 0, timestamp_s, *stamps, seconds, fraction, params)
    body += bytes(4)  # end-of-data tag
    return packet(NAT_FRAMEOFDATA, body)


class MotiveSim:
    """A unicast NatNet server on loopback: answers CONNECT and REQUEST_MODELDEF, sends frames.

    Args:
        bodies: the rigid bodies it describes.
        host: address to bind (loopback by default).
        port: command port; 0 picks a free one (see :attr:`address`). The data port is always
            a free one (:attr:`data_address`).
        multicast: say in SERVERINFO that it streams multicast (it still sends nothing there).
    """

    def __init__(
        self,
        bodies: Sequence[RigidBodyModel],
        host: str = "127.0.0.1",
        port: int = 0,
        multicast: bool = False,
    ) -> None:
        self.bodies = list(bodies)
        self.multicast = multicast
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.05)
        self.address: tuple[str, int] = self._sock.getsockname()
        self._data_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._data_sock.bind((host, 0))
        self.data_address: tuple[str, int] = self._data_sock.getsockname()
        self._clients: list[tuple[str, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="motive-sim", daemon=True)
        self.keepalives = 0
        self.errors = 0  # requests it failed to answer (logged)
        self.connected = threading.Event()

    def __enter__(self) -> MotiveSim:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close()
        self._data_sock.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                self._answer_once()
            except Exception:  # a simulator too never ends silently: logged, and it goes on
                log.exception("simulated Motive")
                self.errors += 1

    def _answer_once(self) -> None:
        """Answer one request (CONNECT, REQUEST_MODELDEF, KEEPALIVE, DISCONNECT), if any."""
        try:
            data, client = self._sock.recvfrom(65536)
        except (TimeoutError, OSError):
            return
        if len(data) < 4:
            return
        (message_id,) = struct.unpack_from("<H", data)
        if message_id == NAT_CONNECT:
            with self._lock:
                if client not in self._clients:
                    self._clients.append(client)
            info = server_info(data_port=self.data_address[1], multicast=self.multicast)
            self._sock.sendto(info, client)
            self.connected.set()
        elif message_id == NAT_REQUEST_MODELDEF:
            self._sock.sendto(model_definitions(self.bodies), client)
        elif message_id == NAT_KEEPALIVE:
            self.keepalives += 1
        elif message_id == NAT_DISCONNECT:
            with self._lock:
                if client in self._clients:
                    self._clients.remove(client)

    def send(self, datagram: bytes) -> int:
        """Send one datagram to every connected client, from the data port; how many received
        it."""
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            self._data_sock.sendto(datagram, client)
        return len(clients)

    def stream(self, datagrams: Sequence[bytes], rate_hz: float) -> float:
        """Send ``datagrams`` at ``rate_hz`` on a fixed schedule (as Motive's camera clock);
        returns the seconds the schedule ran late at its worst."""
        period = 1.0 / rate_hz
        t0 = time.perf_counter()
        worst = 0.0
        for k, datagram in enumerate(datagrams):
            due = t0 + k * period
            delay = due - time.perf_counter()
            if delay > 0.0005:
                time.sleep(delay - 0.0005)
            while time.perf_counter() < due:
                pass
            worst = max(worst, time.perf_counter() - due)
            self.send(datagram)
        return worst

    def set_bodies(self, bodies: Sequence[RigidBodyModel]) -> None:
        """Change the model list (as editing assets in Motive); the next MODELDEF describes it."""
        self.bodies = list(bodies)
