"""The NatNet input against a simulated Motive on loopback (unicast UDP, ephemeral ports)."""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pinocchio as pin
import pytest
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.version import Version

from app.errors import InputError
from app.experiment.registration import FrameRegistry, Registration
from app.inputs import motive_sim as ms
from app.inputs.hand import HandInput
from app.inputs.natnet import (
    NatNetConfig,
    NatNetHand,
    NatNetSource,
    TrackerFrame,
    suffix_params,
)
from tests.conftest import wait_for as shared_wait_for

HAND = ms.RigidBodyModel("hand", 3)
OTHER = ms.RigidBodyModel("cup", 5)
Q45Z = (0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8))  # xyzw, 45 deg about Motive's z


wait_for = functools.partial(shared_wait_for, timeout_s=3.0)


class Received:
    def __init__(self) -> None:
        self.frames: list[TrackerFrame] = []
        self.lock = threading.Lock()

    def __call__(self, frame: TrackerFrame) -> None:
        with self.lock:
            self.frames.append(frame)

    def __len__(self) -> int:
        with self.lock:
            return len(self.frames)


@pytest.fixture
def motive() -> Iterator[ms.MotiveSim]:
    with ms.MotiveSim([OTHER, HAND]) as sim:
        yield sim


def connect(
    sim: ms.MotiveSim, consumer: Callable[[TrackerFrame], None], **config: object
) -> NatNetSource:
    host, port = sim.address
    cfg = NatNetConfig(server=host, command_port=port, local_address="127.0.0.1", **config)  # type: ignore[arg-type]
    source = NatNetSource(cfg, consumer)
    source.start()
    assert wait_for(lambda: source.status()["rigid_body_id"] is not None)
    return source


def test_frames_of_the_rigid_body_arrive_in_the_z_up_tracker_frame(motive: ms.MotiveSim) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="hand")
    try:
        status = source.status()
        assert status["connected"] and status["natnet_version"] == "4.1.0.0"
        assert status["rigid_body_id"] == 3  # the name resolved from the model list
        body = ms.RigidBodySample(3, (0.1, 1.2, -0.3), Q45Z)
        decoy = ms.RigidBodySample(5, (9.0, 9.0, 9.0))
        motive.send(ms.frame_of_data(41, [decoy, body], stamps=(1000, 1500, 2200)))
        assert wait_for(lambda: len(received) == 1)
        frame = received.frames[0]
        assert frame.frame_number == 41
        # Motive's y (up) is the tracker's z; Motive's z is the tracker's -y.
        T = frame.T_tracker_body
        assert T is not None
        np.testing.assert_allclose(T.translation, [0.1, 0.3, 1.2], atol=1e-6)
        R_motive = pin.Quaternion(Q45Z[3], *Q45Z[:3]).toRotationMatrix()  # w, x, y, z
        R_expected = pin.utils.rotate("x", math.pi / 2) @ R_motive
        np.testing.assert_allclose(T.rotation, R_expected, atol=1e-6)
        # The timestamps the lab needs for its latency, as sent.
        assert (frame.stamp_mid_exposure, frame.stamp_data_received, frame.stamp_transmit) == (
            1000,
            1500,
            2200,
        )
        assert frame.clock_frequency_hz == ms.CLOCK_FREQUENCY_HZ
        assert frame.motive_latency_s == pytest.approx(1200 / ms.CLOCK_FREQUENCY_HZ)
        assert source.status()["frames_applied"] == 1
    finally:
        source.close()


def test_z_up_takes_motive_positions_as_they_are_and_an_id_needs_no_model_list(
    motive: ms.MotiveSim,
) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="5", up_axis="z")
    try:
        motive.send(ms.frame_of_data(1, [ms.RigidBodySample(5, (0.4, -0.2, 0.9))]))
        assert wait_for(lambda: len(received) == 1)
        T = received.frames[0].T_tracker_body
        assert T is not None
        np.testing.assert_allclose(T.translation, [0.4, -0.2, 0.9], atol=1e-6)
    finally:
        source.close()


def test_invalid_tracking_and_a_missing_body_give_no_pose(motive: ms.MotiveSim) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="hand")
    try:
        lost = ms.RigidBodySample(3, (0.1, 0.2, 0.3), tracking_valid=False)
        motive.send(ms.frame_of_data(1, [lost]))
        motive.send(ms.frame_of_data(2, [ms.RigidBodySample(5, (0.0, 0.0, 0.0))]))
        motive.send(ms.frame_of_data(3, [ms.RigidBodySample(3, (0.1, 0.2, 0.3))]))
        assert wait_for(lambda: len(received) == 3)
        poses = [f.T_tracker_body for f in received.frames]
        assert poses[0] is None and poses[1] is None and poses[2] is not None
        assert source.status()["frames_not_tracked"] == 2
    finally:
        source.close()


def test_dropped_frames_show_as_gaps_and_nothing_else_changes(motive: ms.MotiveSim) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="hand")
    try:
        sent = [n for n in range(1, 41) if n % 7 != 0]  # every 7th frame lost on the way
        for n in sent:
            motive.send(ms.frame_of_data(n, [ms.RigidBodySample(3, (0.01 * n, 0.0, 0.0))]))
            time.sleep(0.001)
        assert wait_for(lambda: len(received) == len(sent))
        assert [f.frame_number for f in received.frames] == sent
        for frame in received.frames:
            assert frame.T_tracker_body is not None
            assert frame.T_tracker_body.translation[0] == pytest.approx(
                0.01 * frame.frame_number, abs=1e-6
            )
    finally:
        source.close()


@pytest.mark.parametrize(
    "bad",
    [
        b"\x07\x00",  # shorter than a header
        struct.pack("<HH", 7, 500) + bytes(20),  # the header's size is not the datagram's
        struct.pack("<HH", 7, 12) + bytes(12),  # a frame cut short
        struct.pack("<HH", 7, 6) + b"\xff" * 6,  # garbage counts
        ms.packet(7, ms.frame_of_data(9, [ms.RigidBodySample(3, (0.0, 0.0, 0.0))])[4:-20]),
    ],
    ids=["short", "size-mismatch", "cut-frame", "garbage", "truncated-suffix"],
)
def test_a_malformed_datagram_is_counted_and_the_stream_goes_on(
    motive: ms.MotiveSim, bad: bytes
) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="hand")
    try:
        motive.send(bad)
        motive.send(ms.frame_of_data(10, [ms.RigidBodySample(3, (0.5, 0.0, 0.0))]))
        assert wait_for(lambda: len(received) == 1)
        assert received.frames[0].frame_number == 10
        status = source.status()
        assert status["malformed"] == 1
        assert "malformed" in status["last_error"]
    finally:
        source.close()


def test_a_changed_model_list_is_asked_for_again_and_the_name_follows_its_new_id(
    motive: ms.MotiveSim,
) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="hand")
    try:
        motive.set_bodies([ms.RigidBodyModel("hand", 8), OTHER])  # re-created in Motive
        old_id = ms.RigidBodySample(3, (1.0, 0.0, 0.0))
        new_id = ms.RigidBodySample(8, (0.2, 0.0, 0.0))
        motive.send(ms.frame_of_data(1, [old_id, new_id], models_changed=True))
        assert wait_for(lambda: source.status()["rigid_body_id"] == 8)
        motive.send(ms.frame_of_data(2, [old_id, new_id]))
        assert wait_for(lambda: len(received) == 2)
        T = received.frames[1].T_tracker_body
        assert T is not None and T.translation[0] == pytest.approx(0.2, abs=1e-6)
        assert source.status()["model_changes"] == 1
    finally:
        source.close()


def test_an_unknown_rigid_body_name_is_reported_with_the_names_motive_has(
    motive: ms.MotiveSim,
) -> None:
    host, port = motive.address
    cfg = NatNetConfig(server=host, command_port=port, local_address="127.0.0.1", rigid_body="wand")
    received = Received()
    source = NatNetSource(cfg, received)
    source.start()
    try:
        assert wait_for(lambda: "not in Motive's model list" in source.status()["last_error"])
        assert "cup, hand" in source.status()["last_error"]
        motive.send(ms.frame_of_data(1, [ms.RigidBodySample(3, (0.0, 0.0, 0.0))]))
        time.sleep(0.1)
        assert len(received) == 0  # no guessing: nothing is the hand
    finally:
        source.close()


def test_an_exception_in_the_consumer_never_ends_the_reader(motive: ms.MotiveSim) -> None:
    calls: list[int] = []

    def flaky(frame: TrackerFrame) -> None:
        calls.append(frame.frame_number)
        if frame.frame_number == 1:
            raise RuntimeError("session refused it")

    reported: list[Exception] = []
    host, port = motive.address
    cfg = NatNetConfig(server=host, command_port=port, local_address="127.0.0.1", rigid_body="3")
    source = NatNetSource(cfg, flaky, on_error=reported.append)
    source.start()
    try:
        motive.send(ms.frame_of_data(1, [ms.RigidBodySample(3, (0.0, 0.0, 0.0))]))
        motive.send(ms.frame_of_data(2, [ms.RigidBodySample(3, (0.0, 0.0, 0.0))]))
        assert wait_for(lambda: calls == [1, 2])
        status = source.status()
        assert status["callback_errors"] == 1 and status["frames_applied"] == 1
        assert "session refused it" in status["last_error"]
        # Not bad input: reported (serve turns it into the fault state), once.
        assert [str(e) for e in reported] == ["session refused it"]
    finally:
        source.close()


def test_a_unicast_client_keeps_the_connection_alive(motive: ms.MotiveSim) -> None:
    source = connect(motive, Received(), rigid_body="hand", keepalive_s=0.05)
    try:
        assert wait_for(lambda: motive.keepalives >= 3)
    finally:
        source.close()


def test_no_motive_is_a_clear_error_within_the_timeout() -> None:
    # A bound socket that never answers: nothing else listens on its port.
    with ms.MotiveSim([HAND]) as silent:
        silent.close()  # closed: CONNECT goes nowhere
        cfg = NatNetConfig(
            server="127.0.0.1",
            command_port=silent.address[1],
            local_address="127.0.0.1",
            rigid_body="hand",
            connect_timeout_s=0.5,
        )
        t0 = time.monotonic()
        with pytest.raises(InputError, match="no answer from Motive"):
            NatNetSource(cfg, Received()).start()
        assert time.monotonic() - t0 < 2.0


def test_suffix_params_read_the_field_that_the_package_misreads_at_4_1() -> None:
    data = ms.frame_of_data(5, [], models_changed=True, recording=True, timestamp_s=3.75)
    buffer = PacketBuffer(data)
    buffer.pointer = 4
    frame = DataFrame.read_from_buffer(buffer, Version(4, 1))
    # The package reads params from the precision timestamp's seconds (3): wrong flags.
    assert frame.suffix.param == 3 and frame.suffix.tracked_models_changed
    data_quiet = ms.frame_of_data(5, [], timestamp_s=3.75)
    b2 = PacketBuffer(data_quiet)
    b2.pointer = 4
    quiet = DataFrame.read_from_buffer(b2, Version(4, 1))
    assert quiet.suffix.tracked_models_changed  # the package's false positive
    assert suffix_params(data, buffer.pointer, Version(4, 1)) == 0b11
    assert suffix_params(data_quiet, b2.pointer, Version(4, 1)) == 0


def test_natnet_frames_reach_the_session_through_the_hand_input(motive: ms.MotiveSim) -> None:
    # The path serve uses: tracker frame -> HandInput (registration to W) -> the session's sink.
    T_world_tracker = pin.SE3(pin.utils.rotate("z", 0.3), np.array([1.0, -0.5, 0.2]))
    registry = FrameRegistry([Registration.from_transform("tracker", T_world_tracker)])
    got: list[tuple[pin.SE3, float]] = []
    hand = HandInput(registry, lambda T, t, reanchor: got.append((T, t)) or False, time.monotonic)

    def to_hand(frame: TrackerFrame) -> None:
        if frame.T_tracker_body is not None:
            hand.submit_stream(
                [("tracker", frame.T_tracker_body, frame.t_arrival_s)], source="natnet"
            )

    source = connect(motive, to_hand, rigid_body="hand")
    try:
        motive.send(ms.frame_of_data(1, [ms.RigidBodySample(3, (0.1, 0.2, 0.3))]))
        assert wait_for(lambda: len(got) == 1)
        T_tracker_hand = pin.SE3(np.eye(3), np.array([0.1, 0.2, 0.3]))
        T_tracker_hand = pin.SE3(pin.utils.rotate("x", math.pi / 2), np.zeros(3)) * T_tracker_hand
        assert got[0][0].isApprox(T_world_tracker * T_tracker_hand, 1e-6)
    finally:
        source.close()


def test_a_malformed_datagram_is_no_failure_to_report(motive: ms.MotiveSim) -> None:
    # Bad input is refused and counted; only failures on our side reach on_error.
    reported: list[Exception] = []
    host, port = motive.address
    cfg = NatNetConfig(server=host, command_port=port, local_address="127.0.0.1", rigid_body="3")
    source = NatNetSource(cfg, Received(), on_error=reported.append)
    source.start()
    try:
        motive.send(struct.pack("<HH", 7, 6) + b"\xff" * 6)
        assert wait_for(lambda: source.status()["malformed"] == 1)
        assert reported == []
    finally:
        source.close()


# --- only Motive's address is listened to ---------------------------------------------------
FORGER = "127.0.0.2"  # another sender on loopback (another host on the lab network, in the lab)


def forge(datagram: bytes, to: str) -> None:
    """Send ``datagram`` from FORGER to the reader's ``local`` address ("ip:port")."""
    host, port = to.rsplit(":", 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as forger:
        forger.bind((FORGER, 0))
        forger.sendto(datagram, (host, int(port)))


def test_a_frame_from_another_address_is_refused_counted_and_moves_no_hand(
    motive: ms.MotiveSim, caplog: pytest.LogCaptureFixture
) -> None:
    got: list[pin.SE3] = []
    registry = FrameRegistry([Registration.from_transform("tracker", pin.SE3.Identity())])
    hand = HandInput(registry, lambda T, t, reanchor: got.append(T) or False, time.monotonic)
    host, port = motive.address
    cfg = NatNetConfig(server=host, command_port=port, rigid_body="hand")
    natnet_hand = NatNetHand(cfg, hand)
    natnet_hand.start()
    try:
        local = natnet_hand.status()["local"]
        forged = ms.frame_of_data(7, [ms.RigidBodySample(3, (0.9, 0.9, 0.9))])
        with caplog.at_level(logging.WARNING, logger="app.inputs.natnet"):
            forge(forged, local)
            forge(forged, local)
            # Motive's own frame, sent from its data port (not its command port): accepted.
            assert motive.data_address[1] != port
            motive.send(ms.frame_of_data(8, [ms.RigidBodySample(3, (0.1, 0.2, 0.3))]))
            assert wait_for(lambda: len(got) == 1)  # the forged ones came first, on one socket
        T_expected = pin.SE3(pin.utils.rotate("x", math.pi / 2), np.zeros(3)) * pin.SE3(
            np.eye(3), np.array([0.1, 0.2, 0.3])
        )
        assert got[0].isApprox(T_expected, 1e-6)  # the only pose the hand took is Motive's
        status = natnet_hand.status()
        assert status["refused"] == 2 and status["refused_by_sender"] == {FORGER: 2}
        assert status["frames_received"] == 1 and status["malformed"] == 0
        assert FORGER in status["last_error"] and "--natnet-server" in status["last_error"]
        assert len([r for r in caplog.records if FORGER in r.getMessage()]) == 1  # logged once
    finally:
        natnet_hand.close()


def test_a_forged_serverinfo_or_model_list_changes_neither_the_version_nor_the_body(
    motive: ms.MotiveSim,
) -> None:
    received = Received()
    source = connect(motive, received, rigid_body="hand")
    try:
        local = source.status()["local"]
        forge(ms.server_info(natnet_version=(3, 0, 0, 0)), local)
        forge(ms.model_definitions([ms.RigidBodyModel("hand", 9)]), local)
        motive.send(ms.frame_of_data(1, [ms.RigidBodySample(3, (0.1, 0.2, 0.3))]))
        assert wait_for(lambda: len(received) == 1)
        status = source.status()
        assert status["natnet_version"] == "4.1.0.0" and status["rigid_body_id"] == 3
        assert status["refused"] == 2 and status["malformed"] == 0
        assert received.frames[0].T_tracker_body is not None  # parsed as 4.1, as Motive sends
    finally:
        source.close()


def test_the_reader_binds_to_the_interface_that_reaches_motive_by_default(
    motive: ms.MotiveSim,
) -> None:
    host, port = motive.address
    source = NatNetSource(NatNetConfig(server=host, command_port=port, rigid_body="3"), Received())
    source.start()
    try:
        assert source.status()["local"].startswith("127.0.0.1:")  # not 0.0.0.0: all of them
    finally:
        source.close()


def test_answers_from_another_address_at_start_are_named_in_the_error() -> None:
    # A Motive that answers from another address than the one given (two network adapters).
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as given,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other,
    ):
        given.bind(("127.0.0.1", 0))
        given.settimeout(2.0)
        other.bind((FORGER, 0))

        def answer_from_the_other_address() -> None:
            with contextlib.suppress(OSError):
                _, client = given.recvfrom(1024)
                other.sendto(ms.server_info(), client)

        answerer = threading.Thread(target=answer_from_the_other_address, daemon=True)
        answerer.start()
        cfg = NatNetConfig(
            server="127.0.0.1",
            command_port=given.getsockname()[1],
            rigid_body="hand",
            connect_timeout_s=0.5,
        )
        with pytest.raises(InputError, match=f"came from {FORGER} instead.*--natnet-server"):
            NatNetSource(cfg, Received()).start()
        answerer.join(timeout=2.0)


# --- a Motive left in multicast ---------------------------------------------------------------
def sdk_server_info(multicast: bool, data_port: int = 1511) -> bytes:
    """SERVERINFO as the NatNet SDK lays it out (NatNetTypes.h, sSender_Server, packed)."""
    payload = struct.pack(
        "<256s4B4BQHB4B",
        b"Motive",
        *(3, 1, 0, 0),  # Motive's version
        *(4, 1, 0, 0),  # NatNet's
        ms.CLOCK_FREQUENCY_HZ,
        data_port,
        int(multicast),  # IsMulticast, payload byte 274
        *((239, 255, 42, 99) if multicast else (0, 0, 0, 0)),
    )
    assert len(payload) == 279
    return struct.pack("<HH", 1, len(payload)) + payload


def test_the_simulator_s_serverinfo_is_the_sdk_s_layout() -> None:
    assert ms.server_info(multicast=True) == sdk_server_info(True)
    assert ms.server_info(data_port=4321) == sdk_server_info(False, 4321)


def test_a_serverinfo_saying_multicast_is_no_connection_and_says_what_to_change() -> None:
    source = NatNetSource(NatNetConfig("127.0.0.1", "hand"), Received())
    source.handle_datagram(sdk_server_info(multicast=True), 0.0)
    status = source.status()
    assert status["connected"] is False and status["natnet_version"] == "4.1.0.0"
    assert "Transmission Type to Unicast" in status["last_error"]
    unicast = NatNetSource(NatNetConfig("127.0.0.1", "hand"), Received())
    unicast.handle_datagram(sdk_server_info(multicast=False, data_port=1511), 0.0)
    assert unicast.status()["connected"] is True
    assert unicast.status()["motive_data_port"] == 1511


def test_motive_in_multicast_is_a_clear_error_at_start() -> None:
    with ms.MotiveSim([HAND], multicast=True) as sim:
        host, port = sim.address
        cfg = NatNetConfig(
            server=host, command_port=port, rigid_body="hand", connect_timeout_s=30.0
        )
        t0 = time.monotonic()
        with pytest.raises(InputError, match=r"Motive streams multicast: .*Transmission Type"):
            NatNetSource(cfg, Received()).start()
        assert time.monotonic() - t0 < 10.0  # at its answer, not after the connect timeout
