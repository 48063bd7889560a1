"""The experimenter's panel in Debian's Chromium, as an experimenter uses it.

Against a real ``serve --token``: the mode and feedback controls show the session's condition
(also after a change over the API) and lock with the reason during a protocol trial, practice
trials have their own button and are stored as practice, stopping a running trial and
re-arming ask first, the state reads in words, the error plot fits a 1280x800 screen, and the
questionnaire link opens in a new tab. In this process (the console as serve wires it, to read
the viewer's camera): "Hand to start" and a drag on the gizmo's up arrow, which moves the hand
by what the cursor moved along it. Screenshots at 1280x800 and 1920x1080 go to
``test-output/browser/``.
"""

from __future__ import annotations

import base64
import functools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest

from app.data.storage import Recorder, Store
from app.experiment.protocol import Protocol
from tests.browser.test_browser import OUTPUT, WAIT_S, _console, chromium_context
from tests.conftest import ServeProcess, start_serve
from tests.conftest import wait_for as shared_wait_for
from tests.e2e.test_serve import HandStreamer, pose_of

pytestmark = pytest.mark.browser

_wait_for = functools.partial(shared_wait_for, timeout_s=WAIT_S)
MS = WAIT_S * 1000


@pytest.fixture
def served(tmp_path: Path) -> Iterator[ServeProcess]:
    db = tmp_path / "study.sqlite"
    with Recorder(db) as rec:  # P01 (Direct first) is new; P03 completed a trial earlier
        rec.ensure_participant("P01", 0)
        pid = rec.ensure_participant("P03", 2)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        first = Protocol.for_participant(2).trials[0]
        rec.end_trial(rec.start_trial(sid, first.mode, first.number, first.feedback, 0.0), 1, True)
        rec.end_session(sid)
    process = start_serve(tmp_path, "--db", str(db), "--participant", "P01", "--token")
    try:
        yield process
    finally:
        process.stop()


def _condition_inputs(page: Any) -> list[list[Any]]:
    """[value, disabled] of the mode dropdown's input (viser's inputs carry no name)."""
    found: list[list[Any]] = page.evaluate(
        "() => [...document.querySelectorAll('input')]"
        ".filter(i => i.type !== 'hidden' && ['Direct', 'Wand'].includes(i.value))"
        ".map(i => [i.value, i.disabled])"
    )
    return found


def _shot(page: Any, name: str) -> Path:
    """Chrome's own capture (Playwright's waits for fonts a busy software renderer delays)."""
    cdp = page.context.new_cdp_session(page)
    path = OUTPUT / name
    path.write_bytes(base64.b64decode(cdp.send("Page.captureScreenshot")["data"]))
    return path


def test_the_protocol_cannot_be_broken_from_the_panel(served: ServeProcess, tmp_path: Path) -> None:
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)
    state: Callable[[], dict[str, Any]] = lambda: api.get("/api/state").json()  # noqa: E731
    OUTPUT.mkdir(parents=True, exist_ok=True)
    with chromium_context(tmp_path / "chromium-profile") as context:
        page = context.new_page()
        page.set_default_timeout(MS)  # software WebGL on a loaded machine: slow answers
        page.goto(served.console_url)
        page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=MS)
        page.get_by_text("Ready: start a trial").wait_for(timeout=MS)
        assert _wait_for(lambda: _condition_inputs(page) == [["Direct", False]])
        # A change over the API is shown as the selection.
        assert api.put("/api/mode", json={"mode": "wand"}).status_code == 200
        assert _wait_for(lambda: _condition_inputs(page) == [["Wand", False]])
        page.get_by_role("button", name="Practice: wand, feedback shown").wait_for(timeout=MS)

        # The protocol's button names its step, and that step sets and locks the condition.
        page.get_by_role("button", name="Start direct trial 1 (feedback shown)").click()
        assert _wait_for(lambda: state()["state"] == "waiting_for_start"), state()
        assert _wait_for(lambda: _condition_inputs(page) == [["Direct", True]])
        page.get_by_text("fixed by the protocol during direct trial 1 of 7").first.wait_for(
            timeout=MS
        )
        page.get_by_text("Bring the hand to the start").wait_for(timeout=MS)
        refused = api.put("/api/mode", json={"mode": "wand"})
        assert refused.status_code == 409
        assert "fixed by the protocol during direct trial 1 of 7" in refused.json()["detail"]
        page.get_by_role("button", name="Begin now").click()
        assert _wait_for(lambda: state()["trial_running"])
        # A tracker streams the hand (at the start): the trial goes on.
        hand = HandStreamer(f"{served.ws_url}?token={served.token}", pose_of(state()["start_hand"]))
        page.get_by_text("Reach the target").wait_for(timeout=MS)
        # Not "next step: trial 1" while trial 1 runs.
        page.get_by_text("then: direct trial 2 of 7").wait_for(timeout=MS)
        uplot = page.locator(".uplot").first
        uplot.wait_for(timeout=MS)
        box = uplot.bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, box
        assert box["x"] + box["width"] <= 1280, box

        # Stop asks before discarding the running trial.
        page.get_by_role("button", name="Stop trial").click()
        page.get_by_text("Stop direct trial 1?").wait_for(timeout=MS)
        _shot(page, "panel_stop_asks_1280x800.png")
        page.set_viewport_size({"width": 1920, "height": 1080})
        time.sleep(1.0)
        _shot(page, "panel_stop_asks_1920x1080.png")
        page.set_viewport_size({"width": 1280, "height": 800})
        page.get_by_role("button", name="Keep it running").click()
        time.sleep(1.0)
        assert state()["trial_running"]
        page.get_by_role("button", name="Stop trial").click()
        page.get_by_role("button", name="Stop the trial", exact=True).click()
        assert _wait_for(lambda: state()["state"] == "idle")
        hand.close()
        assert hand.errors == []
        page.get_by_text("Last trial, direct trial 1, stopped (not completed").wait_for(timeout=MS)
        assert _wait_for(lambda: _condition_inputs(page) == [["Direct", False]])
        # The next trial, after one ended: its lock's note and the status fill the panel, and
        # the plot still fits (the last trial's summary waits for this one to end).
        assert api.post("/api/trial/start", json={"force": True}).status_code == 200
        assert _wait_for(lambda: state()["trial_running"])
        page.get_by_text("then: direct trial 2 of 7").wait_for(timeout=MS)
        page.get_by_text("Last trial, direct trial 1").wait_for(state="hidden", timeout=MS)
        box = uplot.bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, box
        _shot(page, "panel_second_trial_1280x800.png")
        assert api.post("/api/trial/stop").status_code == 200
        page.get_by_text("Last trial, direct trial 1, stopped (not completed").wait_for(timeout=MS)

    served.stop()
    with Store(served.db_path) as store:
        rows = [(t.mode, t.trial_number, t.completed) for t in store.trials()]
    # P03's earlier trial, then this serve's protocol step, stopped (not completed) twice.
    assert rows == [("direct", 1, True), ("direct", 1, False), ("direct", 1, False)]


def _open_console(context: Any, served: ServeProcess) -> Any:
    page = context.new_page()
    page.set_default_timeout(MS)  # software WebGL on a loaded machine: slow answers
    page.goto(served.console_url)
    page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=MS)
    return page


def test_practice_is_its_own_button_and_the_estop_asks_before_re_arming(
    served: ServeProcess, tmp_path: Path
) -> None:
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)
    state: Callable[[], dict[str, Any]] = lambda: api.get("/api/state").json()  # noqa: E731
    OUTPUT.mkdir(parents=True, exist_ok=True)
    with chromium_context(tmp_path / "chromium-profile") as context:
        page = _open_console(context, served)
        # Practice has its own button; in the next step's very condition it stays practice.
        page.get_by_role("button", name="Practice: direct, feedback shown").click()
        assert _wait_for(lambda: state()["state"] == "waiting_for_start"), state()
        assert state()["practice"] and _condition_inputs(page) == [["Direct", False]]
        page.get_by_role("button", name="Begin now").click()
        assert _wait_for(lambda: state()["trial_running"]), state()
        page.get_by_text("Now: practice (direct, feedback shown)").wait_for(timeout=MS)
        _shot(page, "panel_practice_1280x800.png")
        page.get_by_role("button", name="Stop trial").click()
        page.get_by_role("button", name="Stop the trial", exact=True).click()
        assert _wait_for(lambda: state()["state"] == "idle")

        # The e-stop button says it is engaged, and asks before re-arming.
        page.get_by_role("button", name="EMERGENCY STOP").click()
        page.get_by_role("button", name="E-STOPPED, re-arm").wait_for(timeout=MS)
        assert state()["estopped"]
        _shot(page, "panel_estopped_1280x800.png")
        page.get_by_role("button", name="E-STOPPED, re-arm").click()
        page.get_by_role("button", name="Stay stopped").click()
        time.sleep(0.5)
        assert state()["estopped"]
        page.get_by_role("button", name="E-STOPPED, re-arm").click()
        page.get_by_role("dialog").get_by_role("button", name="Re-arm", exact=True).click()
        assert _wait_for(lambda: not state()["estopped"])

        # The questionnaire link opens in a new tab, with the tablet's token.
        page.get_by_role("tab", name="Tablet").click()
        link = page.locator("#wand-questionnaire-link")
        assert link.get_attribute("target") == "_blank"
        assert link.get_attribute("href") == served.tablet_url
        with context.expect_page() as opened:
            link.click()
        tablet = opened.value
        tablet.wait_for_function("document.getElementById('participant').value === 'P01'")
        assert "/questionnaire" in tablet.url and "token=" not in tablet.url
        tablet.close()
        assert page.url.rstrip("/").endswith(str(served.api_port))  # the console stayed
        page.get_by_role("tab", name="Trial").click()
        page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=MS)
    served.stop()
    with Store(served.db_path) as store:
        rows = [(t.mode, t.trial_number, t.completed) for t in store.trials()]
    # P03's earlier trial, then this serve's practice trial in the next step's condition.
    assert rows == [("direct", 1, True), ("direct", 0, False)]


def _project(camera: Any, point: np.ndarray, width: int, height: int) -> np.ndarray:
    """A world point's pixel in the client's view (viser's camera: OpenCV axes, vertical fov)."""
    w, x, y, z = camera.wxyz
    R = pin.Quaternion(np.array([x, y, z, w])).toRotationMatrix()
    p = R.T @ (point - np.asarray(camera.position))
    f = (height / 2) / np.tan(camera.fov / 2)
    return np.array([width / 2 + f * p[0] / p[2], height / 2 + f * p[1] / p[2]])


def test_hand_to_start_and_a_drag_on_the_up_arrow_moves_the_hand_as_aimed(
    tmp_path: Path,
) -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    with _console(tmp_path, tokens=False) as console, chromium_context(tmp_path / "p") as ctx:
        rt, viewer = console.runtime, console.viewer
        page = ctx.new_page()
        page.set_default_timeout(MS)
        page.goto(console.console_link)
        page.wait_for_selector("canvas", timeout=MS)
        page.get_by_role("tab", name="Hand").click()
        page.get_by_role("button", name="Hand to start (gizmo)").click()
        assert _wait_for(lambda: (rt.state()["hand_source"] or "").startswith("gizmo:"))
        start = rt.layout.T_world_hand_start
        assert _wait_for(lambda: rt.snapshot().T_world_hand is not None)
        assert rt.snapshot().T_world_hand.isApprox(start, 1e-9)
        # The handles stand along the world axes; the hand keeps its own rotation.
        assert np.allclose(viewer.gizmo.wxyz, (1.0, 0.0, 0.0, 0.0))
        (client,) = viewer.server.get_clients().values()
        assert _wait_for(lambda: client.camera.fov > 0)
        time.sleep(5.0)  # software WebGL: let the gizmo be drawn before grabbing it
        # Grab the up (z) arrow 80 % along it and move the cursor to where 5 cm up would be.
        origin = np.asarray(viewer.gizmo.position, dtype=np.float64)
        up = np.array([0.0, 0.0, 1.0])
        grab = origin + 0.8 * 0.15 * up
        a = _project(client.camera, grab, 1280, 800)
        b = _project(client.camera, grab + 0.05 * up, 1280, 800)
        page.mouse.move(*a)
        time.sleep(0.5)
        page.mouse.down()
        for k in range(1, 21):
            page.mouse.move(*(a + (b - a) * k / 20))
            time.sleep(0.05)
        page.mouse.up()
        assert _wait_for(lambda: not viewer._gizmo_dragging)
        time.sleep(0.5)
        moved = rt.snapshot().T_world_hand.translation - start.translation
        _shot(page, "panel_gizmo_drag_1280x800.png")
        assert moved[2] == pytest.approx(0.05, abs=0.006), moved
        assert np.linalg.norm(moved[:2]) < 0.003, moved
        assert np.allclose(rt.snapshot().T_world_hand.rotation, start.rotation, atol=1e-6)
        page.close()
