"""Issue 11 end to end, against real ``wand-teleop serve`` processes over HTTP and WebSocket:
the loop survives a failing tick in a fault state, hostile or oversized input is refused
without stalling the loop, the e-stop is latched and seen in every ack, implausible and jumping
poses never move the arm, one hand source at a time, lost input stays lost.
"""

from __future__ import annotations

import contextlib
import json
import socket
import sqlite3
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.data.storage import Store
from tests.e2e.test_serve import HandStreamer, pose_of, state, wait_for, wire

pytestmark = pytest.mark.e2e


def q_of(s: dict[str, Any]) -> np.ndarray:
    return np.array(s["q_rad"])


def events(db_path: Any) -> list[str]:
    store = Store(db_path)
    try:
        return [e.kind for s in store.sessions() for e in store.events(s.id)]
    finally:
        store.close()


@pytest.fixture(scope="module")
def serve_one(serve: Any) -> Any:
    return serve


@pytest.fixture(scope="module")
def api(serve: Any) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=serve.api_url, timeout=30.0) as client:
        yield client


def start_pose(api: httpx.Client) -> dict[str, Any]:
    s = state(api)
    return {"t_s": 0.0, **s["start_hand"]}


# --- 5. no request can stall the loop -----------------------------------------------------------


def _raw_post(port: int, path: str, announced: int, send_bytes: int) -> str:
    """POST announcing ``announced`` body bytes, send ``send_bytes`` of them, read the reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        head = (
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {announced}\r\n\r\n"
        )
        sock.sendall(head.encode())
        # The server may answer and close before all of it arrives.
        with contextlib.suppress(OSError):
            sock.sendall(b"[" * send_bytes)
        return sock.recv(65536).decode(errors="replace")


def test_oversized_and_hostile_requests_are_refused_and_the_loop_keeps_ticking(
    serve: Any, api: httpx.Client
) -> None:
    before = state(api)
    pose = start_pose(api)
    # A 100 000-pose batch (about 5 MB): 413 before parsing.
    big = json.dumps({"poses": [pose] * 100_000})
    assert len(big) > 4_000_000
    r = api.post("/api/poses", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413, r.text
    # 1 001 poses (under the byte limit): 413 too, from the count, before parsing.
    r = api.post("/api/poses", json={"poses": [pose] * 1001})
    assert r.status_code == 413 and "1000 poses" in r.json()["detail"]
    # A 100 MB body: refused on its Content-Length, before the server reads it.
    reply = _raw_post(serve.api_port, "/api/poses", 100_000_000, 1_000_000)
    assert reply.startswith("HTTP/1.1 413"), reply[:200]
    # Deeply nested JSON under the byte limit: the parser stops at its recursion limit, a 400.
    r = api.post("/api/pose", content=b"[" * 500_000, headers={"content-type": "application/json"})
    assert r.status_code == 400 and "parsing the body" in r.json()["detail"]
    # The stream: a binary frame, a huge message and a nested one get error acks; it stays open.
    with connect(serve.ws_url, max_size=2**22) as ws:
        ws.send(b"\x00" * 10_000)
        assert json.loads(ws.recv(timeout=10))["status"] == 415
        ws.send("[" * 50_000)
        assert json.loads(ws.recv(timeout=10))["status"] == 413
        ws.send("{" * 1000 + "}" * 1000)
        assert json.loads(ws.recv(timeout=10))["status"] == 422
        ws.send(json.dumps({**pose, "seq": 5, "source": "api"}))
        ack = json.loads(ws.recv(timeout=10))
        assert ack["ok"] is True and ack["seq"] == 5
    # A 1 MB message is refused from its header: the socket is closed with 1009, cleanly.
    with connect(serve.ws_url, max_size=2**22) as ws:
        ws.send("[" * 1_000_000)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    after = state(api)
    # Nothing was applied but the last good pose, and the loop ticked all along, faultless.
    assert after["loop"]["ticks"] > before["loop"]["ticks"]
    assert after["loop"]["faulted_ticks"] == 0 and after["fault"] is None
    assert "Traceback" not in serve.output()


# --- 4. emergency stop --------------------------------------------------------------------------


def test_while_estopped_acks_say_so_and_no_trial_starts(serve: Any, api: httpx.Client) -> None:
    pose = start_pose(api)
    assert api.post("/api/estop").json()["estopped"] is True
    r = api.post("/api/pose", json=pose)
    assert r.status_code == 200 and r.json()["estopped"] is True
    with connect(serve.ws_url) as ws:
        ws.send(json.dumps({**pose, "seq": 1, "source": "api"}))
        assert json.loads(ws.recv(timeout=10))["estopped"] is True
    assert api.post("/api/trial/start", json={"force": True}).status_code == 409
    assert api.post("/api/trial/start", json={}).status_code == 409
    assert api.post("/api/trial/force-start").status_code == 409
    time.sleep(0.3)
    assert state(api)["state"] == "idle"  # nothing started at or after the stop
    assert api.post("/api/rearm").json()["estopped"] is False
    time.sleep(0.3)
    assert state(api)["state"] == "idle"  # a refused force-start does not fire at the re-arm
    assert api.post("/api/pose", json=pose).json()["estopped"] is False


# --- 2. plausible poses, workspace, jump guard, and 3. one source, lost input ---------------


def test_a_hand_far_away_is_refused_and_never_moves_the_arm(api: httpx.Client) -> None:
    q0 = q_of(state(api))
    for x in (100.0, 1e308, 5e307):
        for _ in range(10):  # 20 Hz for half a second
            r = api.post(
                "/api/pose", json={"t_s": 0.0, "position_m": [x, 0, 0], "wxyz": [1, 0, 0, 0]}
            )
            assert r.status_code == 422 and "farther than" in r.json()["detail"]
            time.sleep(0.05)
    s = state(api)
    assert np.allclose(q_of(s), q0, atol=1e-6) and s["fault"] is None
    ws = s["workspace"]
    assert ws["max_hand_distance_m"] == 1.5 and ws["table_z_m"] < ws["floor_z_m"]


def test_a_trial_with_jumps_a_second_source_and_lost_input(serve: Any, api: httpx.Client) -> None:
    start = pose_of(state(api)["start_hand"])
    hand = HandStreamer(serve.ws_url, start)
    try:
        wait_for(api, "the hand at the start", lambda s: s["hand_at_start"])
        assert api.post("/api/trial/start", json={}).status_code == 200
        s = wait_for(api, "the trial", lambda s: s["state"] == "target_active")
        assert s["hand_source"] == "api"
        # A second named source is refused while the api stream drives the hand.
        other = {"t_s": 0.0, "source": "tracker-2", **s["start_hand"]}
        r = api.post("/api/pose", json=other)
        assert r.status_code == 409 and "api" in r.json()["detail"]
        # A jump of 10 cm in one message is held: the desired effector does not follow it.
        desired = pose_of(wait_for(api, "a desired pose", lambda s: s["desired"])["desired"])
        with connect(serve.ws_url) as ws:
            jumped = hand.pose * pin.SE3(np.eye(3), np.array([0.0, 0.10, 0.0]))
            ws.send(json.dumps({**wire(jumped, 1), "source": "api"}))
            ack = json.loads(ws.recv(timeout=10))
            assert ack["ok"] and ack["held"] is True, ack
        now = pose_of(state(api)["desired"])
        assert np.linalg.norm(now.translation - desired.translation) < 0.02

        # Lost input: the stream stops; the arm rests and stays at rest; nothing takes over.
        hand.close()
        s = wait_for(api, "the input lost", lambda s: s["input_lost"])
        time.sleep(0.5)
        q_rest = q_of(state(api))
        time.sleep(1.5)  # longer than the old 0.5 s after which the gizmo took over
        s = state(api)
        assert np.allclose(q_of(s), q_rest, atol=1e-9), "the arm moved with no input"
        assert s["input_lost"] and s["hand_source"] == "api"
        desired_lost = pose_of(s["desired"])
        # The hand is back, 5 cm from where it was lost: the mapping re-anchors, no jump.
        back = hand.pose * pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.05]))
        hand = HandStreamer(serve.ws_url, back)
        s = wait_for(api, "the input back", lambda s: not s["input_lost"])
        jump = np.linalg.norm(pose_of(s["desired"]).translation - desired_lost.translation)
        assert jump < 0.002, f"the desired pose jumped {jump * 100:.1f} cm at the reconnect"
        assert api.post("/api/trial/stop").status_code == 200
    finally:
        hand.close()
    kinds = events(serve.db_path)
    assert "input_lost" in kinds and "input_restored" in kinds


# --- 1. the control loop never dies silently ------------------------------------------------


def test_a_failing_tick_latches_a_fault_that_the_loop_survives_and_the_experimenter_clears(
    serve: Any, api: httpx.Client
) -> None:
    """The fault drill makes a real control tick raise during a trial: the arm stops, the loop
    keeps ticking in the fault state, poses and trials get 503 until the fault is cleared, and
    the fault and its clearing are events in the database."""
    start = pose_of(state(api)["start_hand"])
    hand = HandStreamer(serve.ws_url, start)
    try:
        wait_for(api, "the hand at the start", lambda s: s["hand_at_start"])
        assert api.post("/api/trial/start", json={}).status_code == 200
        wait_for(api, "the trial", lambda s: s["state"] == "target_active")
        # The hand moves, so the arm is moving when the tick fails.
        hand.set(start * pin.SE3(np.eye(3), np.array([0.0, 0.08, 0.0])))
        time.sleep(0.3)
        assert api.post("/api/fault/drill").json() == {"requested": True}
        s = wait_for(api, "the fault", lambda s: s["fault"] is not None)
        assert "FaultDrill" in s["fault"]["reason"] and s["fault"]["wall"] > 0
        # A second drill now would be dropped (the first fault is kept): refused, not "200
        # requested" for nothing.
        again = api.post("/api/fault/drill")
        assert again.status_code == 409 and "already in the fault state" in again.text
        assert s["state"] == "idle" and not s["trial_running"]  # trial stopped, not completed
        assert s["step_index"] == 0  # the protocol keeps its place
        time.sleep(0.3)
        s = state(api)
        ticks, q = s["loop"]["ticks"], q_of(s)
        time.sleep(0.5)
        s = state(api)
        assert s["loop"]["ticks"] > ticks + 100, "the loop ticks on in the fault state"
        assert np.array_equal(q_of(s), q), "the arm is stopped"
        assert s["loop"]["faulted_ticks"] == 1
        pose = {"t_s": 0.0, **s["start_hand"]}
        for url, body in (("/api/pose", pose), ("/api/trial/start", {})):
            r = api.post(url, json=body)
            assert r.status_code == 503 and "FaultDrill" in r.json()["detail"], r.text
        assert hand.errors and hand.errors[-1]["status"] == 503  # the stream is refused too
        assert api.post("/api/estop").status_code == 200  # the e-stop still answers
        assert api.post("/api/rearm").status_code == 200
        assert "FAULT at" in serve.output()
        r = api.post("/api/fault/clear")
        assert r.status_code == 200 and r.json()["fault"] is None
        assert api.post("/api/fault/clear").status_code == 409
    finally:
        hand.close()
    hand.errors.clear()
    assert api.post("/api/pose", json=pose).status_code == 200
    s = state(api)
    assert np.allclose(q_of(s), q, atol=1e-6)  # it holds where it stopped
    kinds = events(serve.db_path)
    assert "fault" in kinds and "fault_cleared" in kinds and "trial_stopped" in kinds
    # The trial's own rows say a fault ended it (it read as the experimenter's Stop).
    with contextlib.closing(sqlite3.connect(serve.db_path)) as conn:
        (fault_trial,) = conn.execute("SELECT trial_id FROM events WHERE kind = 'fault'").fetchone()
        ended_by = conn.execute(
            "SELECT json_extract(detail_json, '$.ended_by') FROM events "
            "WHERE kind = 'trial_stopped' AND trial_id = ?",
            (fault_trial,),
        ).fetchone()
    assert fault_trial is not None and ended_by == ("fault",)
