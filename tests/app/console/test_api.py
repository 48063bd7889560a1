"""The API in process (FastAPI's TestClient) on a real Runtime whose loop we step by hand."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from fastapi.testclient import TestClient

from app.console.api import WEB_ASSETS, create_app
from app.console.runtime import Runtime, RuntimeConfig
from app.experiment.frames import position_wxyz_from_se3, se3_from_position_wxyz
from app.experiment.registration import Registration
from tests.conftest import owing_every_questionnaire


@pytest.fixture
def runtime(tmp_path: Path) -> Iterator[Runtime]:
    rt = Runtime(RuntimeConfig(db_path=tmp_path / "study.sqlite", participant="P01"))
    rt.loop.step_n(5)  # simulated ticks: a first robot state, no real-time thread
    try:
        yield rt
    finally:
        rt.close()


@pytest.fixture
def client(runtime: Runtime) -> TestClient:
    return TestClient(create_app(runtime))


def pose_body(T: pin.SE3, frame: str = "world", t_s: float = 1.0) -> dict[str, Any]:
    p, q = position_wxyz_from_se3(T)
    return {"t_s": t_s, "frame": frame, "position_m": p.tolist(), "wxyz": q.tolist()}


def running(runtime: Runtime, client: TestClient, practice: bool = False) -> dict[str, Any]:
    """A trial running (the protocol's next step, or a practice one) with the hand at the
    start point."""
    start = runtime.layout.T_world_hand_start
    assert client.post("/api/pose", json=pose_body(start)).status_code == 200
    body = {"force": True, "practice": practice}
    assert client.post("/api/trial/start", json=body).status_code == 200
    runtime.loop.step_n(3)
    state = client.get("/api/state").json()
    assert state["state"] == "target_active"
    return state


def world(state_pose: dict[str, list[float]]) -> pin.SE3:
    return se3_from_position_wxyz(state_pose["position_m"], state_pose["wxyz"])


def test_a_pose_reaches_the_session_in_world_coordinates(
    runtime: Runtime, client: TestClient
) -> None:
    T = pin.SE3(pin.exp3(np.array([0.1, -0.2, 0.3])), np.array([0.9, 0.1, 0.4]))
    response = client.post("/api/pose", json=pose_body(T))
    assert response.status_code == 200, response.text
    assert response.json()["accepted"] == 1
    hand = world(client.get("/api/state").json()["hand"])
    assert hand.isApprox(T, 1e-9)


def test_a_matrix_pose_and_a_registered_frame_are_converted_to_world(
    runtime: Runtime, client: TestClient
) -> None:
    R = pin.exp3(np.array([0.0, 0.0, math.pi / 2]))
    T_world_tracker = pin.SE3(R, np.array([1.0, 0.5, 0.1]))
    runtime.registry.set(Registration.from_transform("tracker", T_world_tracker))
    T_tracker_hand = pin.SE3(pin.exp3(np.array([0.2, 0.0, 0.0])), np.array([0.3, -0.1, 0.2]))
    body = {"t_s": 2.0, "frame": "tracker", "matrix": T_tracker_hand.homogeneous.tolist()}
    assert client.post("/api/pose", json=body).status_code == 200
    hand = world(client.get("/api/state").json()["hand"])
    assert hand.isApprox(T_world_tracker * T_tracker_hand, 1e-9)


def test_the_openapi_schema_states_the_quaternion_order(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    assert {"/api/pose", "/api/poses", "/api/state", "/api/questionnaires"} <= set(schema["paths"])
    description = schema["components"]["schemas"]["PoseIn"]["properties"]["wxyz"]["description"]
    assert "w, x, y, z" in description
    assert client.get("/docs").status_code == 200


BAD_POSES = {
    "nan position": {"t_s": 1.0, "position_m": [float("nan"), 0, 0], "wxyz": [1, 0, 0, 0]},
    "inf quaternion": {"t_s": 1.0, "position_m": [0, 0, 0], "wxyz": [float("inf"), 0, 0, 0]},
    "short position": {"t_s": 1.0, "position_m": [0, 0], "wxyz": [1, 0, 0, 0]},
    "long quaternion": {"t_s": 1.0, "position_m": [0, 0, 0], "wxyz": [1, 0, 0, 0, 0]},
    "non-unit quaternion": {"t_s": 1.0, "position_m": [0, 0, 0], "wxyz": [2, 0, 0, 0]},
    "zero quaternion": {"t_s": 1.0, "position_m": [0, 0, 0], "wxyz": [0, 0, 0, 0]},
    "unknown frame": {"t_s": 1.0, "frame": "moon", "position_m": [0, 0, 0], "wxyz": [1, 0, 0, 0]},
    "no orientation": {"t_s": 1.0, "position_m": [0, 0, 0]},
    "both forms": {
        "t_s": 1.0,
        "position_m": [0, 0, 0],
        "wxyz": [1, 0, 0, 0],
        "matrix": np.eye(4).tolist(),
    },
    "3x3 matrix": {"t_s": 1.0, "matrix": np.eye(3).tolist()},
    "scaled matrix": {"t_s": 1.0, "matrix": (2 * np.eye(4)).tolist()},
    "negative time": {"t_s": -1.0, "position_m": [0, 0, 0], "wxyz": [1, 0, 0, 0]},
    "string numbers": {"t_s": 1.0, "position_m": ["a", 0, 0], "wxyz": [1, 0, 0, 0]},
}


@pytest.mark.parametrize("name", sorted(BAD_POSES))
def test_a_malformed_pose_is_a_422_and_moves_nothing(
    name: str, runtime: Runtime, client: TestClient
) -> None:
    before = running(runtime, client)
    # json.dumps writes NaN and Infinity tokens (httpx's json= refuses them).
    response = client.post(
        "/api/pose",
        content=json.dumps(BAD_POSES[name]),
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 422, response.text
    assert response.json()["detail"]
    runtime.loop.step_n(10)
    after = client.get("/api/state").json()
    assert after["hand"] == before["hand"]
    assert after["desired"] == before["desired"]


def test_a_nan_sent_as_a_json_token_is_a_422(client: TestClient) -> None:
    text = '{"t_s": 1.0, "position_m": [NaN, 0, 0], "wxyz": [1, 0, 0, 0]}'
    response = client.post("/api/pose", content=text, headers={"content-type": "application/json"})
    assert response.status_code == 422


def test_a_batch_with_one_bad_pose_applies_none(runtime: Runtime, client: TestClient) -> None:
    before = running(runtime, client)
    good = pose_body(runtime.layout.T_world_hand_start * pin.SE3(np.eye(3), np.array([0, 0, 0.05])))
    bad = dict(good, wxyz=[0.5, 0, 0, 0])
    response = client.post("/api/poses", json={"poses": [good, bad]})
    assert response.status_code == 422
    assert client.get("/api/state").json()["hand"] == before["hand"]
    response = client.post("/api/poses", json={"poses": [good, dict(good, t_s=0.5)]})
    assert response.status_code == 422, "timestamps going backwards are refused"
    response = client.post("/api/poses", json={"poses": [good, dict(good, t_s=1.5)]})
    assert response.status_code == 200
    assert response.json()["accepted"] == 2


def test_session_errors_become_http_codes(runtime: Runtime, client: TestClient) -> None:
    response = client.post("/api/trial/stop")
    assert response.status_code == 409, "no trial to stop"
    assert "no trial" in response.json()["detail"]
    assert client.post("/api/rearm").status_code == 409
    assert client.put("/api/mode", json={"mode": "joystick"}).status_code == 422
    response = client.get("/api/questionnaires", params={"participant": "nobody"})
    assert response.status_code == 404


def test_the_protocol_fixes_the_condition_of_its_trials_and_says_so(
    runtime: Runtime, client: TestClient
) -> None:
    state = running(runtime, client)
    assert state["trial_number"] == 1 and not state["practice"]
    assert state["protocol_lock"].startswith("fixed by the protocol during direct trial 1")
    for path, body in (("/api/mode", {"mode": "wand"}), ("/api/feedback", {"visible": False})):
        response = client.put(path, json=body)
        assert response.status_code == 409, path
        assert "fixed by the protocol during direct trial 1 of 7" in response.json()["detail"]
    after = client.get("/api/state").json()
    assert (after["mode"], after["feedback"], after["state"]) == ("direct", True, "target_active")
    # Another condition than the next step's, without "practice": refused, saying why.
    assert client.post("/api/trial/stop").status_code == 200
    response = client.post("/api/trial/start", json={"mode": "wand"})
    assert response.status_code == 409
    assert "next step is direct trial 1 of 7" in response.json()["detail"]
    assert client.get("/api/state").json()["state"] == "idle"
    # A practice trial in the next step's very condition is practice.
    state = client.post("/api/trial/start", json={"practice": True, "force": True}).json()
    runtime.loop.step_n(3)
    state = client.get("/api/state").json()
    assert state["practice"] and state["trial_number"] == 0 and state["protocol_lock"] is None


def test_the_progress_of_a_participant_is_read_from_the_database(
    runtime: Runtime, client: TestClient
) -> None:
    from app.experiment.protocol import Protocol

    rec = runtime.recorder  # P03 completed their first trial in an earlier session
    pid = rec.ensure_participant("P03", 2)
    sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
    first = Protocol.for_participant(2).trials[0]
    rec.end_trial(rec.start_trial(sid, first.mode, first.number, first.feedback, 0.0), 1.0, True)
    rec.end_trial(rec.start_trial(sid, first.mode, 0, first.feedback, 2.0), 3.0, True)  # practice
    progress = client.get("/api/participants/P03/progress").json()
    assert progress["summary"] == (
        "P03: 1 of 14 trials done, next: direct trial 2 of 7, feedback shown"
    )
    assert progress["next_step"] == {"mode": "direct", "number": 2, "feedback": True}
    new = client.get("/api/participants/Q09/progress").json()
    assert new["known"] is False and new["summary"].startswith("Q09 (new): 0 of 14")
    assert client.get("/api/participants/%3Cimg%3E/progress").status_code == 422


def test_mode_feedback_estop_and_rearm(runtime: Runtime, client: TestClient) -> None:
    running(runtime, client, practice=True)
    state = client.put("/api/mode", json={"mode": "wand"}).json()
    assert state["mode"] == "wand"
    state = client.put("/api/feedback", json={"visible": False}).json()
    assert state["feedback"] is False
    assert client.post("/api/reanchor").status_code == 200
    assert client.post("/api/estop").json()["estopped"] is True
    assert client.post("/api/rearm").json()["estopped"] is False
    assert client.post("/api/trial/stop").json()["state"] == "idle"


ANSWERS = [3, -3, 0, 1, 2, -1]


def test_questionnaires_round_trip(runtime: Runtime, client: TestClient) -> None:
    due = owing_every_questionnaire(runtime, "P02")
    body = {"participant": "P02", **due[0], "answers": ANSWERS}
    response = client.post("/api/questionnaires", json=body)
    assert response.status_code == 201, response.text
    duplicate = client.post("/api/questionnaires", json=body)
    assert duplicate.status_code == 409
    # The participant's label, not the database's id.
    assert duplicate.json()["detail"].startswith("participant P02 already answered")
    rows = client.get("/api/questionnaires", params={"participant": "P02"}).json()
    assert [(r["mode"], r["feedback"], r["answers"]) for r in rows] == [
        (due[0]["mode"], due[0]["feedback"], ANSWERS)
    ]
    for answers in ([4, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0.5, 0, 0, 0, 0, 0]):
        bad = dict(body, **due[1], answers=answers)
        assert client.post("/api/questionnaires", json=bad).status_code == 422
    unknown = dict(body, participant="P99")
    assert client.post("/api/questionnaires", json=unknown).status_code == 404
    assert len(client.get("/api/questionnaires").json()) == 1


def test_a_questionnaire_that_is_not_due_is_refused_saying_what_is_due(
    runtime: Runtime, client: TestClient
) -> None:
    # P01 (selected, no trial done) and P02 (known, no trial done) owe nothing.
    assert client.put("/api/participant", json={"label": "P02"}).status_code == 200
    assert client.put("/api/participant", json={"label": "P01"}).status_code == 200
    for participant, mode, feedback in (("P02", "velocity", False), ("P01", "direct", True)):
        body = {"participant": participant, "mode": mode, "feedback": feedback, "answers": [0] * 6}
        r = client.post("/api/questionnaires", json=body)
        assert r.status_code == 409, body
        shown = "shown" if feedback else "removed"
        assert r.json()["detail"] == (
            f"the questionnaire for {mode}, feedback {shown} is not due for {participant}: its "
            "trials are not done yet or it is not in their protocol; due now: none"
        )
    assert client.get("/api/questionnaires").json() == []
    assert runtime.state()["state"] == "idle"
    # P03 is done with every trial (P01 still selected): theirs are due, from the database;
    # a condition outside their protocol is refused, naming the ones due.
    due = owing_every_questionnaire(runtime, "P03", select=False)
    r = client.post(
        "/api/questionnaires",
        json={"participant": "P03", "mode": "velocity", "feedback": True, "answers": [0] * 6},
    )
    assert r.status_code == 409
    words = [f"{d['mode']}, feedback {'shown' if d['feedback'] else 'removed'}" for d in due]
    assert r.json()["detail"].endswith("due now: " + "; ".join(words))
    for condition in due:
        body = {"participant": "P03", **condition, "answers": [1] * 6}
        assert client.post("/api/questionnaires", json=body).status_code == 201, condition
    rows = client.get("/api/questionnaires", params={"participant": "P03"}).json()
    assert [{"mode": r["mode"], "feedback": r["feedback"]} for r in rows] == due
    assert client.get("/api/participants/P03/progress").json()["questionnaires_owed"] == 0


def test_the_questionnaire_page_is_self_contained(client: TestClient) -> None:
    response = client.get("/questionnaire")
    assert response.status_code == 200
    html = response.text
    assert html == (WEB_ASSETS / "questionnaire.html").read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", html), "no external resources"
    for words in ("physical effort", "cognitive effort", "control", "intuitive", "extension"):
        assert words in html
    assert "very little" in html and "very much" in html


def test_selecting_a_participant_creates_it_and_a_new_session(
    runtime: Runtime, client: TestClient
) -> None:
    state = client.put("/api/participant", json={"label": "P07"}).json()
    assert state["participant"] == "P07"
    assert [p.label for p in runtime.store.participants()] == ["P01", "P07"]
    running(runtime, client)
    assert client.put("/api/participant", json={"label": "P08"}).status_code == 409


def test_booleans_are_json_booleans_only_and_errors_have_one_shape(
    runtime: Runtime, client: TestClient
) -> None:
    for body in ({"force": 0}, {"force": "true"}, {"feedback": 1}):
        r = client.post("/api/trial/start", json=body)
        assert r.status_code == 422, body
        assert isinstance(r.json()["detail"], str) and r.json()["errors"][0]["loc"][0] == "body"
    assert client.put("/api/feedback", json={"visible": 0}).status_code == 422
    assert runtime.state()["feedback"] is True and not runtime.state()["trial_running"]
    # A refusal of the session (not of the body) has the same shape, and is documented.
    r = client.post("/api/trial/stop")
    assert r.status_code == 409 and isinstance(r.json()["detail"], str)
    schema = client.get("/openapi.json").json()
    responses = schema["paths"]["/api/trial/stop"]["post"]["responses"]
    assert {"400", "401", "403", "409", "415", "422"} <= set(responses)


def test_answers_may_be_integral_json_numbers_and_labels_follow_the_rule(
    runtime: Runtime, client: TestClient
) -> None:
    due = owing_every_questionnaire(runtime, "P02")
    body = {"participant": "P02", **due[0], "answers": [1.0, 2, 3, 0, -1, -3]}
    assert client.post("/api/questionnaires", json=body).json()["answers"] == [1, 2, 3, 0, -1, -3]
    again = {**body, **due[1], "answers": [1.5] * 6}
    assert client.post("/api/questionnaires", json=again).status_code == 422
    hostile = {**body, **due[1], "participant": "<b>x</b>"}
    assert client.post("/api/questionnaires", json=hostile).status_code == 422
    assert client.put("/api/participant", json={"label": "=1+1"}).status_code == 422
    assert client.get("/api/state").json()["participant"] == "P02"


def test_a_wrong_method_names_every_method_of_the_path(client: TestClient) -> None:
    r = client.request("OPTIONS", "/api/questionnaires")
    assert r.status_code == 405
    assert set(r.headers["allow"].split(", ")) == {"GET", "POST"}
    assert client.delete("/api/state").headers["allow"] == "GET"


def test_the_due_questionnaire_names_the_condition(runtime: Runtime, client: TestClient) -> None:
    due = client.get("/api/questionnaires/due").json()
    assert due == {"participant": "P01", "mode": "direct", "feedback": True, "due": False}
    # What the tablet's page does: answer what is due, ask again, answer the next one.
    owed = owing_every_questionnaire(runtime, "P02")
    assert len(owed) == 4
    for condition in owed:
        due = client.get("/api/questionnaires/due").json()
        assert due == {"participant": "P02", **condition, "due": True}
        body = {"participant": "P02", **condition, "answers": [0] * 6}
        assert client.post("/api/questionnaires", json=body).status_code == 201, condition
    due = client.get("/api/questionnaires/due").json()
    assert due["participant"] == "P02" and due["due"] is False
    assert runtime.state()["state"] == "finished"


# --- issue 11: faults, request limits, e-stop, plausibility, one source ---------------------


def test_a_fault_refuses_poses_and_trials_with_503_until_cleared(
    runtime: Runtime, client: TestClient
) -> None:
    running(runtime, client)
    runtime._on_fault(OSError("disk full"), runtime.session.snapshot().t)  # as the loop does
    state = client.get("/api/state").json()
    assert state["fault"]["reason"] == "OSError: disk full"
    assert state["fault"]["wall"] is not None and state["state"] == "idle"
    start = pose_body(runtime.layout.T_world_hand_start)
    for method, url, body in (
        ("post", "/api/pose", start),
        ("post", "/api/poses", {"poses": [start]}),
        ("post", "/api/trial/start", {}),
    ):
        r = client.request(method, url, json=body)
        assert r.status_code == 503 and "disk full" in r.json()["detail"], url
    with client.websocket_connect("/api/ws/pose") as ws:
        ws.send_text(json.dumps({**start, "seq": 4}))
        ack = json.loads(ws.receive_text())
        assert ack == {"seq": 4, "ok": False, "status": 503, "error": ack["error"]}
    assert client.post("/api/estop").status_code == 200  # the e-stop is never refused
    assert client.post("/api/fault/clear").status_code == 200
    assert client.post("/api/fault/clear").status_code == 409
    assert client.get("/api/state").json()["fault"] is None
    assert client.post("/api/rearm").status_code == 200
    assert client.post("/api/pose", json=start).status_code == 200


def test_a_failing_input_thread_is_the_fault_state(runtime: Runtime, client: TestClient) -> None:
    # What serve's NatNet reader reports when applying a frame fails on our side.
    running(runtime, client)
    runtime.input_fault("natnet", RuntimeError("boom"))
    state = client.get("/api/state").json()
    assert state["fault"]["reason"] == "InputError: natnet input: RuntimeError: boom"
    assert not state["trial_running"]
    r = client.post("/api/pose", json=pose_body(runtime.layout.T_world_hand_start))
    assert r.status_code == 503 and "natnet input" in r.json()["detail"]
    runtime.recorder.flush()
    assert "fault" in [e.kind for e in runtime.store.events()]
    assert client.post("/api/fault/clear").status_code == 200


def test_bodies_over_1_mb_and_batches_over_1000_poses_get_413_before_parsing(
    runtime: Runtime, client: TestClient
) -> None:
    start = pose_body(runtime.layout.T_world_hand_start)
    hand_before = client.get("/api/state").json()["hand"]
    batch = {"poses": [start] * 1001}
    r = client.post("/api/poses", json=batch)
    assert r.status_code == 413 and "1000 poses" in r.json()["detail"]
    r = client.post(
        "/api/poses", content=b"x" * 1_000_001, headers={"content-type": "application/json"}
    )
    assert r.status_code == 413
    # Chunked (no Content-Length): counted as it arrives.
    r = client.post("/api/pose", content=iter([b"{" * 600_000, b"}" * 600_000]))
    assert r.status_code == 413
    r = client.post(
        "/api/pose", content=b"[" * 50_000, headers={"content-type": "application/json"}
    )
    assert r.status_code == 400 and "parsing the body" in r.json()["detail"]  # json: recursion
    assert client.get("/api/state").json()["hand"] == hand_before  # nothing applied
    assert client.post("/api/poses", json={"poses": [start] * 1000}).status_code == 200


def test_the_stream_acks_binary_oversized_and_nested_messages_and_stays_open(
    runtime: Runtime, client: TestClient
) -> None:
    start = pose_body(runtime.layout.T_world_hand_start)
    with client.websocket_connect("/api/ws/pose") as ws:
        ws.send_bytes(b"\x00\x01binary")
        ack = json.loads(ws.receive_text())
        assert not ack["ok"] and ack["status"] == 415 and "binary" in ack["error"]
        ws.send_text("[" * 100_000)
        assert json.loads(ws.receive_text())["status"] == 413
        ws.send_text("[" * 5_000 + "]" * 5_000)
        assert json.loads(ws.receive_text())["status"] == 422
        ws.send_text(json.dumps({**start, "seq": 9}))  # the stream is still open
        assert json.loads(ws.receive_text()) == {
            "seq": 9,
            "ok": True,
            "held": False,
            "estopped": False,
        }


def test_while_estopped_acks_say_so_and_trial_starts_are_409(
    runtime: Runtime, client: TestClient
) -> None:
    start = pose_body(runtime.layout.T_world_hand_start)
    assert client.post("/api/estop").status_code == 200
    r = client.post("/api/pose", json=start)
    assert r.status_code == 200 and r.json()["estopped"] is True
    with client.websocket_connect("/api/ws/pose") as ws:
        # The same source as the REST poses above (an unnamed stream would be another one).
        ws.send_text(json.dumps({**start, "seq": 1, "source": "api"}))
        assert json.loads(ws.receive_text())["estopped"] is True
    assert client.post("/api/trial/start", json={"force": True}).status_code == 409
    assert client.post("/api/rearm").status_code == 200
    assert client.post("/api/pose", json=start).json()["estopped"] is False


def test_a_hand_100_m_away_is_a_422(runtime: Runtime, client: TestClient) -> None:
    body = {"t_s": 1.0, "position_m": [100.0, 0.0, 0.0], "wxyz": [1.0, 0.0, 0.0, 0.0]}
    for x in (100.0, 1e308, 5e307):
        body["position_m"] = [x, 0.0, 0.0]
        r = client.post("/api/pose", json=body)
        assert r.status_code == 422 and "farther than 1.5 m" in r.json()["detail"]
    assert client.get("/api/state").json()["hand"] is None


def test_two_unnamed_streams_never_share_the_hand(runtime: Runtime, client: TestClient) -> None:
    start = pose_body(runtime.layout.T_world_hand_start)
    with (
        client.websocket_connect("/api/ws/pose") as first,
        client.websocket_connect("/api/ws/pose") as second,
    ):
        first.send_text(json.dumps({**start, "seq": 1}))
        assert json.loads(first.receive_text())["ok"] is True
        claimed = client.get("/api/state").json()["hand_source"]
        assert claimed.startswith("ws:")
        second.send_text(json.dumps({**start, "seq": 1}))
        ack = json.loads(second.receive_text())
        assert ack["ok"] is False and ack["status"] == 409 and claimed in ack["error"]
        # Refused before its pose is converted and checked: a hand 100 m away from the second
        # is a 409 too, and the answer echoes its sequence number.
        second.send_text(json.dumps({**start, "seq": 7, "position_m": [100.0, 0.0, 0.0]}))
        ack = json.loads(second.receive_text())
        assert ack == {"seq": 7, "ok": False, "status": 409, "error": ack["error"]}
        assert claimed in ack["error"]
        second.send_text(json.dumps({**start, "seq": 8, "wxyz": [2.0, 0.0, 0.0, 0.0]}))
        ack = json.loads(second.receive_text())  # a malformed pose is a 422 from anyone
        assert ack["seq"] == 8 and ack["status"] == 422
        first.send_text(json.dumps({**start, "seq": 2}))  # the first goes on driving
        assert json.loads(first.receive_text())["ok"] is True
        first.send_text(json.dumps({**start, "seq": 3, "wxyz": [2.0, 0.0, 0.0, 0.0]}))
        ack = json.loads(first.receive_text())  # the active one's bad pose is a pose error
        assert ack["seq"] == 3 and ack["status"] == 422 and "unit norm" in ack["error"]
    assert client.get("/api/state").json()["hand_source"] == claimed


def test_one_hand_source_at_a_time(runtime: Runtime, client: TestClient) -> None:
    start = pose_body(runtime.layout.T_world_hand_start)
    assert client.post("/api/pose", json={**start, "source": "tracker-a"}).status_code == 200
    r = client.post("/api/pose", json={**start, "source": "tracker-b"})
    assert r.status_code == 409 and "tracker-a" in r.json()["detail"]
    assert client.get("/api/state").json()["hand_source"] == "tracker-a"
    r = client.put("/api/hand-source", json={"source": "tracker-b"})
    assert r.status_code == 200 and r.json()["hand_source"] == "tracker-b"
    assert client.post("/api/pose", json={**start, "source": "tracker-b"}).status_code == 200
    assert client.post("/api/pose", json={**start, "source": "tracker-a"}).status_code == 409


def test_the_hand_source_is_only_a_name_a_pose_can_carry(
    runtime: Runtime, client: TestClient
) -> None:
    start = pose_body(runtime.layout.T_world_hand_start)
    assert client.post("/api/pose", json={**start, "source": "tracker-a"}).status_code == 200
    for name in ("bad name!", "x" * 65, "t" * 80, "", "gizmo:<1>"):
        r = client.put("/api/hand-source", json={"source": name})
        assert r.status_code == 422, name
        assert r.json()["errors"][0]["loc"] == ["body", "source"], name
        assert r.json()["detail"].startswith("source: "), name
        assert (
            "is no source a pose can name: a hand source is 1 to 64 letters" in (r.json()["detail"])
        ), name
        # Nothing moved: the hand is still the source's that had it, and it still drives.
        assert client.get("/api/state").json()["hand_source"] == "tracker-a", name
        assert client.post("/api/pose", json={**start, "source": "tracker-a"}).status_code == 200
    longest = "a" * 64  # the longest name a pose may carry
    r = client.put("/api/hand-source", json={"source": longest})
    assert r.status_code == 200 and r.json()["hand_source"] == longest
    assert client.post("/api/pose", json={**start, "source": longest}).status_code == 200
    assert client.put("/api/hand-source", json={"source": None}).status_code == 200
