"""End to end over real HTTP and WebSocket against a running ``wand-teleop serve``.

The tests of this module share one serve process (and its session) and run in file order: a
trial is started with the hand streamed at the start point, then the mapping, the robot's
convergence on targets, mode and feedback switches and malformed input are checked on it.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest
from websockets.sync.client import connect

from app.console.server import VIEW_NICE, VIEW_THREAD_NAME
from app.data.storage import Store
from app.experiment.frames import position_wxyz_from_se3, se3_from_position_wxyz
from app.experiment.mapping import DirectMapping, WandMapping
from tests.conftest import seed_participant

pytestmark = pytest.mark.e2e

#: Generous bound for waits on the real-time robot (gain 0.5 1/s, 1 s dwell).
WAIT_S = 60.0


def pose_of(state_pose: dict[str, list[float]]) -> pin.SE3:
    return se3_from_position_wxyz(state_pose["position_m"], state_pose["wxyz"])


def wire(T: pin.SE3, seq: int | None = None, frame: str = "world") -> dict[str, Any]:
    p, q = position_wxyz_from_se3(T)
    msg: dict[str, Any] = {"t_s": time.time(), "frame": frame, "position_m": p.tolist()}
    msg["wxyz"] = q.tolist()
    if seq is not None:
        msg["seq"] = seq
    return msg


#: The streamed hand moves towards the pose it is set to by at most this much per message
#: (a real hand moves continuously; a jump would be held by the server's jump guard).
STEP_M = 0.01
STEP_RAD = 0.05


def step_towards(T: pin.SE3, goal: pin.SE3) -> pin.SE3:
    """One message's worth of motion from ``T`` towards ``goal`` (``goal`` once close)."""
    twist = pin.log6(T.actInv(goal)).vector
    fraction = min(
        1.0,
        STEP_M / max(float(np.linalg.norm(twist[:3])), 1e-12),
        STEP_RAD / max(float(np.linalg.norm(twist[3:])), 1e-12),
    )
    return goal.copy() if fraction >= 1.0 else T * pin.exp6(fraction * twist)


class HandStreamer:
    """Streams a settable hand pose over /api/ws/pose at ~200 Hz, like a tracker; the hand
    moves to a new pose continuously (1 cm, 3 deg per message at most)."""

    def __init__(self, url: str, T_world_hand: pin.SE3) -> None:
        self._T = T_world_hand
        self._sent = T_world_hand.copy()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.acks = 0
        self.errors: list[dict[str, Any]] = []
        self._ws = connect(url)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def pose(self) -> pin.SE3:
        with self._lock:
            return self._T.copy()

    def set(self, T_world_hand: pin.SE3) -> None:
        with self._lock:
            self._T = T_world_hand.copy()

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            self._sent = step_towards(self._sent, self.pose)
            # A named source ("api", as REST poses default to): it may reconnect and go on.
            self._ws.send(json.dumps({**wire(self._sent, seq), "source": "api"}))
            ack = json.loads(self._ws.recv(timeout=10))
            if ack.get("ok") and ack.get("seq") == seq:
                self.acks += 1
            else:
                self.errors.append(ack)
            seq += 1
            time.sleep(0.005)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._ws.close()


def state(api: httpx.Client) -> dict[str, Any]:
    response = api.get("/api/state")
    assert response.status_code == 200
    return dict(response.json())


def wait_for(api: httpx.Client, what: str, done: Callable[[dict[str, Any]], bool]) -> dict:
    deadline = time.monotonic() + WAIT_S
    s = state(api)
    while not done(s):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}; last state: {s}")
        time.sleep(0.05)
        s = state(api)
    return s


@pytest.fixture(scope="module")
def api(serve: Any) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=serve.api_url, timeout=10.0) as client:
        yield client


@pytest.fixture(scope="module")
def hand(serve: Any, api: httpx.Client) -> Iterator[HandStreamer]:
    start = pose_of(state(api)["start_hand"])
    streamer = HandStreamer(serve.ws_url, start)
    try:
        yield streamer
    finally:
        streamer.close()
    assert streamer.errors == [], "every streamed pose was acknowledged"


def test_the_docs_and_the_questionnaire_page_are_served(serve: Any) -> None:
    assert httpx.get(f"{serve.api_url}/docs").status_code == 200
    page = httpx.get(f"{serve.api_url}/questionnaire")
    assert page.status_code == 200 and "<form" in page.text
    assert httpx.get(serve.viser_url).status_code == 200


def test_a_trial_starts_when_the_streamed_hand_is_at_the_start_point(
    api: httpx.Client, hand: HandStreamer
) -> None:
    wait_for(api, "the stream to be seen", lambda s: s["external_stream"] and s["hand_at_start"])
    response = api.post("/api/trial/start", json={})
    assert response.status_code == 200, response.text
    s = wait_for(api, "the trial to start", lambda s: s["state"] == "target_active")
    assert s["mode"] == "direct" and s["trial_number"] == 1 and s["feedback"] is True
    assert s["target_index"] == 0


def test_the_desired_pose_is_the_direct_mapping_of_the_hand(
    api: httpx.Client, hand: HandStreamer
) -> None:
    s = state(api)
    mapping = DirectMapping()
    mapping.anchor(pose_of(s["hand"]), pose_of(s["desired"]))
    moved = hand.pose * pin.SE3(pin.exp3(np.array([0.0, 0.1, 0.05])), np.array([0.02, 0.03, -0.01]))
    hand.set(moved)
    s = wait_for(api, "the moved hand", lambda s: pose_of(s["hand"]).isApprox(moved, 1e-9))
    assert pose_of(s["desired"]).isApprox(mapping.desired(moved), 1e-6)


def reached_more_than(k: int, s: dict[str, Any]) -> bool:
    return bool(s["targets_reached"] > k)


def test_the_arm_converges_and_reaches_targets(api: httpx.Client, hand: HandStreamer) -> None:
    for _ in range(2):  # the centre point and an outer target
        s = state(api)
        k = s["target_index"]
        mapping = DirectMapping()
        mapping.anchor(pose_of(s["hand"]), pose_of(s["desired"]))
        hand.set(mapping.hand_for(pose_of(s["target"])))
        s = wait_for(api, f"target {k} reached", partial(reached_more_than, k))
        assert s["target_index"] == k + 1
    assert len(s["recent_target_times_s"]) == 2
    # The arm converged on the desired pose it was last given.
    s = wait_for(
        api,
        "the arm to converge",
        lambda s: (
            s["errors"]["position_to_desired_m"] < 0.005
            and s["errors"]["angle_to_desired_deg"] < 1.0
        ),
    )


def test_switching_to_wand_mode_re_anchors_without_a_jump(
    api: httpx.Client, hand: HandStreamer
) -> None:
    # The protocol's trial fixes its mode: refused, saying why, and nothing changes.
    refused = api.put("/api/mode", json={"mode": "wand"})
    assert refused.status_code == 409
    assert "fixed by the protocol during direct trial 1 of 7" in refused.json()["detail"]
    assert state(api)["mode"] == "direct" and state(api)["trial_number"] == 1
    # A switch mid-trial is for a practice trial.
    assert api.post("/api/trial/stop").status_code == 200
    started = api.post("/api/trial/start", json={"practice": True, "force": True})
    assert started.status_code == 200, started.text
    wait_for(api, "the practice trial", lambda s: s["state"] == "target_active" and s["practice"])
    before = state(api)
    s = api.put("/api/mode", json={"mode": "wand"}).json()
    assert s["mode"] == "wand"
    assert pose_of(s["desired"]).isApprox(pose_of(before["desired"]), 1e-6)
    mapping = WandMapping()
    mapping.anchor(pose_of(s["hand"]), pose_of(s["desired"]))
    # A hand rotation of a about the palm, about an axis square to the stick, moves the tip
    # by 2 L sin(a / 2).
    tip = mapping.T_hand_tip.translation
    axis = np.cross(tip, [0.0, 0.0, 1.0])
    axis = axis / np.linalg.norm(axis)
    a = 0.2
    turned = hand.pose * pin.SE3(pin.exp3(a * axis), np.zeros(3))
    hand.set(turned)
    s = wait_for(api, "the turned hand", lambda s: pose_of(s["hand"]).isApprox(turned, 1e-9))
    desired = pose_of(s["desired"])
    assert desired.isApprox(mapping.desired(turned), 1e-6)
    moved = np.linalg.norm(desired.translation - pose_of(before["desired"]).translation)
    assert moved == pytest.approx(2 * np.linalg.norm(tip) * np.sin(a / 2), abs=1e-6)


def test_removing_feedback_keeps_the_robot_behaviour(api: httpx.Client, hand: HandStreamer) -> None:
    s = api.put("/api/feedback", json={"visible": False}).json()
    assert s["feedback"] is False
    mapping = WandMapping()
    mapping.anchor(pose_of(s["hand"]), pose_of(s["desired"]))
    moved = hand.pose * pin.SE3(np.eye(3), np.array([0.0, 0.02, 0.0]))
    hand.set(moved)
    s = wait_for(api, "the moved hand", lambda s: pose_of(s["hand"]).isApprox(moved, 1e-9))
    assert pose_of(s["desired"]).isApprox(mapping.desired(moved), 1e-6)
    assert api.put("/api/feedback", json={"visible": True}).json()["feedback"] is True


def test_malformed_poses_are_refused_and_the_robot_does_not_move(
    serve: Any, api: httpx.Client, hand: HandStreamer
) -> None:
    wait_for(api, "the arm to settle", lambda s: s["errors"]["position_to_desired_m"] < 1e-3)
    hand.close()  # from now on the hand pose comes only from the requests below
    time.sleep(0.3)  # the controller's watchdog brings the arm to rest
    s = state(api)
    valid = wire(pose_of(s["hand"]) * pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0])))
    bad = [
        dict(valid, position_m=[float("nan"), 0.0, 0.0]),
        dict(valid, position_m=[0.0, 0.0]),
        dict(valid, wxyz=[0.7, 0.0, 0.0, 0.0]),
        dict(valid, frame="moon"),
        {k: v for k, v in valid.items() if k != "wxyz"} | {"matrix": [[1, 0, 0], [0, 1, 0]]},
    ]
    headers = {"content-type": "application/json"}
    for body in bad:
        response = api.post("/api/pose", content=json.dumps(body), headers=headers)
        assert response.status_code == 422, body
        assert response.json()["detail"]
    with connect(serve.ws_url) as ws:
        for seq, body in enumerate(bad):
            ws.send(json.dumps(dict(body, seq=seq)))
            ack = json.loads(ws.recv(timeout=10))
            assert ack["ok"] is False and ack["status"] == 422 and ack["seq"] == seq, ack
            assert ack["error"]
        ws.send("not json")
        assert json.loads(ws.recv(timeout=10))["ok"] is False
        time.sleep(0.3)
        after = state(api)
        # (Once the stream stopped the viewer's gizmo took over as the hand, at the same pose.)
        assert pose_of(after["hand"]).isApprox(pose_of(s["hand"]), 1e-9)
        assert pose_of(after["desired"]).isApprox(pose_of(s["desired"]), 1e-9)
        moved = np.linalg.norm(
            pose_of(after["effector"]).translation - pose_of(s["effector"]).translation
        )
        assert moved < 1e-3
        # The stream is still open and a valid pose is still accepted.
        ws.send(json.dumps(dict(valid, seq=99, source="api")))
        assert json.loads(ws.recv(timeout=10)) == {
            "seq": 99,
            "ok": True,
            "held": False,
            "estopped": False,
        }


ANSWERS = [1, 2, 3, -1, 0, 2]


def test_questionnaire_submitted_and_read_back(
    api: httpx.Client, tmp_path: Path, serve_factory: Callable[..., Any]
) -> None:
    # This module's participant has done no trial: it owes no questionnaire, and one is refused.
    label = state(api)["participant"]
    undue = {"participant": label, "mode": "direct", "feedback": True, "answers": ANSWERS}
    refused = api.post("/api/questionnaires", json=undue)
    assert refused.status_code == 409 and "due now: none" in refused.json()["detail"]
    assert api.get("/api/questionnaires", params={"participant": label}).json() == []
    # A participant who did every trial in an earlier serve owes their four, in order.
    db = tmp_path / "done.sqlite"
    seed_participant(db, "Q01", 0, steps=14)
    served = serve_factory("--db", str(db), "--participant", "Q01")
    with httpx.Client(base_url=served.api_url, timeout=10.0) as done:
        answered = []
        for _ in range(4):
            due = done.get("/api/questionnaires/due").json()
            assert due["participant"] == "Q01" and due["due"] is True, due
            body = {"participant": "Q01", "mode": due["mode"], "feedback": due["feedback"]}
            response = done.post("/api/questionnaires", json={**body, "answers": ANSWERS})
            assert response.status_code == 201, response.text
            answered.append((due["mode"], due["feedback"], ANSWERS))
            again = done.post("/api/questionnaires", json={**body, "answers": ANSWERS})
            assert again.status_code == 409
            assert again.json()["detail"].startswith("participant Q01 already answered")
        assert len({(mode, feedback) for mode, feedback, _ in answered}) == 4
        rows = done.get("/api/questionnaires", params={"participant": "Q01"}).json()
        assert [(r["mode"], r["feedback"], r["answers"]) for r in rows] == answered
        assert done.get("/api/questionnaires/due").json()["due"] is False
        assert state(done)["state"] == "finished"
        assert done.post("/api/questionnaires", json=dict(body, answers=[9] * 6)).status_code == 422


def test_sigterm_stops_serve_cleanly_and_leaves_the_database_consistent(
    serve_factory: Callable[..., Any],
) -> None:
    serve = serve_factory("--mode", "wand", "--participant", "T01", "--wand-length", "0.3")
    with httpx.Client(base_url=serve.api_url, timeout=10.0) as api:
        s = state(api)
        assert (s["mode"], s["participant"]) == ("wand", "T01")
        assert api.post("/api/trial/start", json={"force": True}).status_code == 200
        wait_for(api, "the trial to start", lambda s: s["state"] == "target_active")
    assert serve.stop(signal.SIGTERM) == 0, serve.output()
    assert "stopped; database closed" in serve.output()
    with Store(serve.db_path) as store:
        (session,) = store.sessions()
        assert session.ended_wall is not None and session.wand_length_m == 0.3
        (trial,) = store.trials(session.id)
        assert trial.t_end is not None and not trial.completed
        assert store.sample_count([trial.id]) > 0


def test_the_view_runs_below_the_loop_and_the_api(serve: Any) -> None:
    """serve raises its threads' priority (as root, as CI runs) and gives the view's threads
    (the drawing thread and both viser servers' senders, named for the OS) the default one back,
    so that the event loop answering poses preempts their bursts."""
    pid = serve.process.pid
    threads = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        # After the command's closing parenthesis: field 3 (state) first, nice is field 19.
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        threads[int(task.name)] = ((task / "comm").read_text().strip(), int(fields[16]))
    main_nice = threads[pid][1]
    view = [nice for name, nice in threads.values() if name == VIEW_THREAD_NAME]
    # The drawing thread and at least one thread per viser server (console, participant).
    assert len(view) >= 3, threads
    if main_nice >= VIEW_NICE:
        # serve could not raise its priority (no CAP_SYS_NICE): the view is not lowered below
        # the rest either, and nothing is announced.
        assert set(view) == {main_nice}, threads
        assert "priorities:" not in serve.output()
        return
    assert set(view) == {VIEW_NICE}, threads
    assert f"control loop and API at nice {main_nice}, the view's threads at 0" in serve.output()
