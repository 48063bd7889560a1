"""The hybrid modes end to end over real HTTP and WebSocket against a running ``serve --token``.

One serve process; the tests run in file order on its session: a practice trial in each new mode
driven by a streamed hand, live switches between all four modes over the API, the wand's
length changed over the API (the tip slides, rate-limited), what the database records, and
the gamepad page's access rules.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest

from app.data.storage import Store
from tests.conftest import ServeProcess, start_serve
from tests.e2e.test_serve import HandStreamer, pose_of, state, wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    # A gain of serve's own (the hybrid parameters are serve flags).
    process = start_serve(tmp_path_factory.mktemp("hybrid"), "--token", "--scaled-gain", "2.5")
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def api(served: ServeProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0) as client:
        yield client


@pytest.fixture(scope="module")
def hand(served: ServeProcess, api: httpx.Client) -> Iterator[HandStreamer]:
    start = pose_of(state(api)["start_hand"])
    streamer = HandStreamer(f"{served.ws_url}?token={served.token}", start)
    try:
        yield streamer
    finally:
        streamer.close()
    assert streamer.errors == [], "every streamed pose was acknowledged"


def _practice(api: httpx.Client, hand: HandStreamer, mode: str) -> dict[str, Any]:
    """A practice trial in ``mode``, with the hand back at the start."""
    s = state(api)
    if s["trial_running"]:
        assert api.post("/api/trial/stop").status_code == 200
    start = pose_of(s["start_hand"])
    hand.set(start)
    wait_for(api, "the hand at the start", lambda s: pose_of(s["hand"]).isApprox(start, 1e-9))
    r = api.post("/api/trial/start", json={"practice": True, "mode": mode, "force": True})
    assert r.status_code == 200, r.text
    return wait_for(api, f"a {mode} trial", lambda s: s["trial_running"] and s["mode"] == mode)


def _desired(s: dict[str, Any]) -> pin.SE3:
    assert s["desired"] is not None
    return pose_of(s["desired"])


def _along_hand_x(T: pin.SE3, metres: float) -> pin.SE3:
    return T * pin.SE3(np.eye(3), np.array([metres, 0.0, 0.0]))


def test_the_velocity_mode_moves_the_effector_while_the_hand_is_held_off_its_anchor(
    api: httpx.Client, hand: HandStreamer
) -> None:
    s = _practice(api, hand, "velocity")
    start = pose_of(s["start_hand"])
    at_rest = _desired(s)
    time.sleep(0.3)
    assert _desired(state(api)).isApprox(at_rest, 1e-9), "the hand at its anchor moves nothing"
    hand.set(_along_hand_x(start, 0.05))  # 4 cm past the 1 cm deadband: 8 cm/s
    s1 = wait_for(api, "the hand held off", lambda s: pose_of(s["hand"]).isApprox(hand.pose))
    time.sleep(0.5)
    s2 = state(api)
    moved = float(np.linalg.norm(_desired(s2).translation - _desired(s1).translation))
    speed = moved / (s2["t_s"] - s1["t_s"])
    assert 0.06 < speed < 0.10, speed  # 8 cm/s on the session clock (the box may clamp later)
    # Back at the anchor: the effector stays where it went.
    hand.set(start)
    s3 = wait_for(api, "the hand back", lambda s: pose_of(s["hand"]).isApprox(start, 1e-9))
    time.sleep(0.3)
    assert _desired(state(api)).isApprox(_desired(s3), 1e-9)


def test_the_scaled_mode_moves_the_effector_by_its_gain_times_the_hands_translation(
    api: httpx.Client, hand: HandStreamer
) -> None:
    s = _practice(api, hand, "scaled")
    start = pose_of(s["start_hand"])
    before = _desired(s)
    hand.set(_along_hand_x(start, 0.03))
    s = wait_for(api, "the hand moved", lambda s: pose_of(s["hand"]).isApprox(hand.pose, 1e-9))
    moved = before.inverse() * _desired(s)
    assert np.allclose(moved.translation, [0.075, 0.0, 0.0], atol=1e-6)  # --scaled-gain 2.5
    assert np.allclose(moved.rotation, np.eye(3), atol=1e-6)


@pytest.mark.parametrize(
    ("first", "second"), list(itertools.permutations(["direct", "wand", "scaled", "velocity"], 2))
)
def test_a_live_switch_between_any_two_modes_keeps_the_desired_pose(
    api: httpx.Client, hand: HandStreamer, first: str, second: str
) -> None:
    s = state(api)
    if not (s["trial_running"] and s["practice"] and s["mode"] == first):
        s = _practice(api, hand, first)
        start = pose_of(s["start_hand"])
        # Somewhere off the start (the velocity mode moves there, then rests inside its
        # deadband), so that a jump would show.
        hand.set(_along_hand_x(start, 0.04))
        time.sleep(0.4)
        hand.set(_along_hand_x(start, 0.005) if first == "velocity" else hand.pose)
        wait_for(api, "the hand held", lambda s: pose_of(s["hand"]).isApprox(hand.pose, 1e-9))
    before = _desired(state(api))
    r = api.put("/api/mode", json={"mode": second})
    assert r.status_code == 200, r.text
    assert r.json()["mode"] == second
    assert _desired(r.json()).isApprox(before, 1e-9)
    time.sleep(0.2)  # the hand held still: nothing moves after the switch either
    assert _desired(state(api)).isApprox(before, 1e-9)


def test_the_wand_length_slides_over_the_api_and_is_checked(
    api: httpx.Client, hand: HandStreamer
) -> None:
    s = _practice(api, hand, "wand")
    # The forced start anchors on the robot where it is: about the layout's 45 cm.
    assert s["wand_length_m"] == pytest.approx(0.45, abs=0.05)
    r = api.put("/api/wand-length", json={"length_m": 0.6})
    assert r.status_code == 200, r.text
    assert r.json()["wand_length_target_m"] == 0.6
    assert r.json()["wand_length_m"] < 0.6  # it slides (0.1 m/s by default)
    s = wait_for(api, "the wand at 0.6 m", lambda s: s["wand_length_m"] == pytest.approx(0.6))
    tip = np.linalg.norm(_desired(s).translation - pose_of(s["hand"]).translation)
    assert tip == pytest.approx(0.6, abs=1e-6)
    for bad in (2.0, 0.0, "0.5", None):
        r = api.put("/api/wand-length", json={"length_m": bad})
        assert r.status_code == 422, r.text
    assert state(api)["wand_length_target_m"] == 0.6


def test_a_protocol_trial_refuses_a_mode_or_wand_length_change(
    api: httpx.Client, hand: HandStreamer
) -> None:
    assert api.post("/api/trial/stop").status_code == 200
    r = api.post("/api/trial/start", json={"force": True})
    assert r.status_code == 200, r.text
    s = wait_for(api, "the protocol trial", lambda s: s["trial_running"])
    assert not s["practice"]
    r = api.put("/api/wand-length", json={"length_m": 0.3})
    assert r.status_code == 409 and "fixed by the protocol" in r.json()["detail"]
    r = api.put("/api/mode", json={"mode": "velocity"})
    assert r.status_code == 409 and "fixed by the protocol" in r.json()["detail"]
    assert api.post("/api/trial/stop").status_code == 200


def test_the_database_records_each_trials_mapping(served: ServeProcess) -> None:
    deadline = time.monotonic() + 30
    while True:
        with Store(served.db_path) as store:
            trials = store.trials()
            events = store.events()
        modes = {t.mode for t in trials}
        if {"velocity", "scaled", "wand"} <= modes or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    by_mode = {t.mode: t for t in trials if t.trial_number == 0}
    assert by_mode["velocity"].mapping is not None
    assert by_mode["velocity"].mapping["params"]["velocity_gain"] == 2.0
    assert by_mode["scaled"].mapping == {
        "mode": "scaled",
        "params": {"scaled_gain": 2.5, "scaled_rotation_gain": 1.0},
    }
    changed = [e.detail for e in events if e.kind == "mode_changed"]
    assert {(d["from"], d["to"]) for d in changed if d} >= {("velocity", "direct")}
    assert any(e.kind == "wand_length_changed" for e in events)


def test_the_gamepad_page_opens_with_the_consoles_token_only(served: ServeProcess) -> None:
    url = f"{served.api_url}/gamepad"
    assert httpx.get(url).status_code == 401
    assert httpx.get(url, params={"token": "x" * 43}).status_code == 401
    tablet = httpx.get(served.tablet_url.replace("/questionnaire", "/gamepad"))
    assert tablet.status_code == 403
    page = httpx.get(url, headers=served.auth)
    assert page.status_code == 200 and "navigator.getGamepads" in page.text
    assert "connect-src 'self'" in page.headers["content-security-policy"]
    # A foreign page's request with the console's token is refused (Origin check).
    foreign = httpx.put(
        f"{served.api_url}/api/wand-length",
        json={"length_m": 0.5},
        headers={**served.auth, "Origin": "http://evil.example"},
    )
    assert foreign.status_code == 403


def test_serve_refuses_a_parameter_out_of_range(tmp_path: Path) -> None:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--db",
            str(tmp_path / "s.db"),
            "--velocity-gain",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode != 0
    assert "velocity_gain must be a positive number" in done.stderr
    assert not (tmp_path / "s.db").exists()


def test_no_stray_output(served: ServeProcess) -> None:
    assert "Traceback" not in served.output()
    assert Path(served.db_path).exists()
