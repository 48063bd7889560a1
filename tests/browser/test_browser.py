"""Drive Debian's Chromium through Playwright against the console (view and questionnaire).

The console runs in this process (the same Runtime, viser server, viewer and FastAPI app that
``serve`` wires together) so the test can read the viewer's server-side scene handles as well
as the pixels the browser drew. Screenshots go to ``test-output/browser/``.

Chromium missing: the test is skipped, except under ``CI=true`` where it fails.
"""

from __future__ import annotations

import base64
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
import pinocchio as pin
import pytest
from PIL import Image

from app.experiment.frames import position_wxyz_from_se3

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--enable-unsafe-swiftshader",
]
OUTPUT = Path(__file__).resolve().parents[2] / "test-output" / "browser"
#: Software WebGL on a loaded 2-core machine can take tens of seconds to draw the first frame.
WAIT_S = 120.0
#: The part of the 1280x800 viewport where only the 3-D scene is drawn.
SCENE_LEFT_PX, SCENE_RIGHT_PX, SCENE_BOTTOM_PX = 80, 920, 720


def _require_chromium() -> None:
    if Path(CHROMIUM).exists() or shutil.which("chromium"):
        return
    message = f"Debian's chromium is not installed at {CHROMIUM} (make chromium)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message + "; the browser tests are required under CI")
    pytest.skip(message)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Console:
    runtime: Any
    viewer: Any
    api_url: str
    viser_url: str


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    import uvicorn
    import viser

    from app.console.api import create_app
    from app.console.runtime import Runtime, RuntimeConfig
    from app.console.viewer import ConsoleViewer

    runtime = Runtime(
        RuntimeConfig(db_path=tmp_path_factory.mktemp("db") / "study.sqlite", participant="B01")
    )
    runtime.start()
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    viewer = ConsoleViewer(server, runtime)
    viewer.start()
    api_port = _free_port()
    api = uvicorn.Server(
        uvicorn.Config(create_app(runtime), host="127.0.0.1", port=api_port, log_level="warning")
    )
    thread = threading.Thread(target=api.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + WAIT_S
    while not api.started:
        assert time.monotonic() < deadline, "the API did not start"
        time.sleep(0.05)
    try:
        yield Console(
            runtime, viewer, f"http://127.0.0.1:{api_port}", f"http://127.0.0.1:{server.get_port()}"
        )
    finally:
        api.should_exit = True
        thread.join(timeout=10)
        viewer.stop()
        runtime.close()
        server.stop()


@pytest.fixture(scope="module")
def browser_context(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    _require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
        )
        try:
            yield context
        finally:
            context.close()


def dark_blue_pixels(path: Path) -> int:
    """Pixels of the desired effector's dark blue (lit or shaded), in the 3-D view's area."""
    rgb: npt.NDArray[np.int32] = np.asarray(Image.open(path).convert("RGB"), dtype=np.int32)
    # Leave out the GUI panel on the right (its plot is blue) and the axes at the bottom left.
    rgb = rgb[:SCENE_BOTTOM_PX, SCENE_LEFT_PX:SCENE_RIGHT_PX]
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mask = (b >= 50) & (b > 2 * r + 20) & (b > 2 * g) & (r < 90) & (g < 110)
    return int(mask.sum())


def test_questionnaire_form_is_filled_and_submitted(console: Console, browser_context: Any) -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    page = browser_context.new_page()
    page.goto(f"{console.api_url}/questionnaire")
    page.wait_for_function("document.getElementById('participant').value === 'B01'")
    page.select_option("#mode", "wand")
    page.select_option("#feedback", "false")
    answers = [-3, -1, 0, 1, 2, 3]
    for n, value in enumerate(answers, start=1):
        suffix = f"m{-value}" if value < 0 else str(value)
        page.click(f"label[for=q{n}_{suffix}]")  # the large touch target, not the radio dot
    page.screenshot(path=str(OUTPUT / "questionnaire_filled.png"), full_page=True)
    page.click("#submit")
    page.wait_for_selector("#status.ok")
    assert "saved" in page.inner_text("#status")
    page.screenshot(path=str(OUTPUT / "questionnaire_submitted.png"), full_page=True)
    rows = httpx.get(f"{console.api_url}/api/questionnaires", params={"participant": "B01"}).json()
    assert [(r["mode"], r["feedback"], r["answers"]) for r in rows] == [("wand", False, answers)]
    # A second submission of the same condition is refused and says why.
    for n, value in enumerate(answers, start=1):
        suffix = f"m{-value}" if value < 0 else str(value)
        page.click(f"label[for=q{n}_{suffix}]")
    page.click("#submit")
    page.wait_for_selector("#status.error")
    assert "already answered" in page.inner_text("#status")
    page.close()


def _wait_until(done: Any) -> None:
    deadline = time.monotonic() + WAIT_S
    while not done():
        assert time.monotonic() < deadline, "the viewer did not update"
        time.sleep(0.05)


def _poll_screenshot(page: Any, path: Path, done: Any) -> int:
    """Screenshots until ``done(blue pixel count)`` (or the wait runs out); the last count.

    Chrome's own capture (CDP) is used: Playwright's screenshot waits for web fonts, which a
    page busy rendering WebGL in software may not report for a long time.
    """
    cdp = page.context.new_cdp_session(page)
    deadline = time.monotonic() + WAIT_S
    while True:
        data = cdp.send("Page.captureScreenshot", {"format": "png"})["data"]
        path.write_bytes(base64.b64decode(data))
        count = dark_blue_pixels(path)
        if done(count) or time.monotonic() > deadline:
            return count
        time.sleep(0.5)


def test_removing_feedback_hides_the_blue_cube(console: Console, browser_context: Any) -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    api = httpx.Client(base_url=console.api_url, timeout=10.0)
    rt = console.runtime
    # A running trial (the hand streamed at the start point), the hand then moved 12 cm in
    # 1 cm steps (a continuous motion: the jump guard holds jumps) so that the desired cube is
    # not inside the magenta effector, and the arm stopped at once so that it stays apart.
    start = rt.snapshot().T_world_start_hand

    def body(T: pin.SE3) -> dict[str, Any]:
        p, q = position_wxyz_from_se3(T)
        return {"t_s": 0.0, "frame": "world", "position_m": p.tolist(), "wxyz": q.tolist()}

    assert api.post("/api/pose", json=body(start)).status_code == 200
    assert api.post("/api/trial/start", json={}).status_code == 200
    deadline = time.monotonic() + WAIT_S
    while rt.snapshot().state.value != "target_active":
        assert time.monotonic() < deadline, rt.state()
        time.sleep(0.05)
    steps = [start * pin.SE3(np.eye(3), np.array([0.0, 0.01 * k, 0.0])) for k in range(13)]
    moved = api.post("/api/poses", json={"poses": [body(T) for T in steps]})
    assert moved.status_code == 200 and moved.json()["held"] == 0, moved.text
    assert api.post("/api/estop").status_code == 200

    page = browser_context.new_page()
    page.goto(console.viser_url)
    page.wait_for_selector("canvas", timeout=WAIT_S * 1000)
    shown = _poll_screenshot(page, OUTPUT / "view_feedback_shown.png", lambda n: n > 200)
    assert console.viewer.desired.visible is True
    assert shown > 200, "the dark blue desired cube is drawn"

    assert api.put("/api/feedback", json={"visible": False}).json()["feedback"] is False
    _wait_until(lambda: not console.viewer.desired.visible)
    hidden = _poll_screenshot(page, OUTPUT / "view_feedback_removed.png", lambda n: n < 20)
    assert hidden < max(20, shown // 50), (shown, hidden)
    # Everything else is still drawn: the magenta effector and the red target stay visible.
    assert console.viewer.effector.visible and console.viewer.target.visible

    # Wand mode draws the stick from the hand to the desired cube, hidden with the feedback.
    assert api.put("/api/mode", json={"mode": "wand"}).json()["mode"] == "wand"
    assert api.put("/api/feedback", json={"visible": True}).status_code == 200
    _wait_until(lambda: console.viewer.wand.visible and console.viewer.held_stick_grip.visible)
    time.sleep(3.0)  # let the software renderer catch up before the picture (no assertion)
    wand = _poll_screenshot(page, OUTPUT / "view_wand_mode.png", lambda n: n > 200)
    assert wand > 200, "the blue cube and the wand are drawn"
    assert api.put("/api/feedback", json={"visible": False}).status_code == 200
    _wait_until(lambda: not console.viewer.wand.visible and not console.viewer.desired.visible)
    assert console.viewer.held_stick_grip.visible, "the held stick stays"
    page.close()
    api.post("/api/rearm")
    api.close()


def _pixels_near(path: Path, rgb: tuple[int, int, int], tol: int, scene_only: bool) -> int:
    image: npt.NDArray[np.int32] = np.asarray(Image.open(path).convert("RGB"), dtype=np.int32)
    if scene_only:
        image = image[:SCENE_BOTTOM_PX, SCENE_LEFT_PX:SCENE_RIGHT_PX]
    close = np.all(np.abs(image - np.array(rgb)) <= tol, axis=-1)
    return int(close.sum())


def test_space_stops_the_arm_and_a_fault_shows_a_red_banner_until_cleared(
    console: Console, browser_context: Any
) -> None:
    from app.console.viewer import WORKSPACE_RGB

    OUTPUT.mkdir(parents=True, exist_ok=True)
    api = httpx.Client(base_url=console.api_url, timeout=10.0)
    rt = console.runtime
    if rt.snapshot().estopped:
        api.post("/api/rearm")
    page = browser_context.new_page()
    page.goto(console.viser_url)
    page.wait_for_selector("canvas", timeout=WAIT_S * 1000)
    # The keyboard e-stop: the space bar, anywhere in the console.
    page.mouse.move(500, 400)
    deadline = time.monotonic() + WAIT_S
    while not rt.snapshot().estopped:
        page.keyboard.press("Space")
        assert time.monotonic() < deadline, "the space bar did not stop the arm"
        time.sleep(0.5)
    assert api.get("/api/state").json()["estopped"] is True
    assert api.post("/api/rearm").status_code == 200

    # A tick failure, reported as the control loop reports it: a red banner with the reason.
    rt._on_fault(OSError("disk full (browser test)"), rt.snapshot().t)
    page.wait_for_selector("#wand-fault", state="visible", timeout=WAIT_S * 1000)
    assert "disk full (browser test)" in page.inner_text("#wand-fault")
    shot = OUTPUT / "view_fault_banner.png"
    # Software WebGL on a loaded machine may draw the scene seconds after the panel: poll.
    cdp = page.context.new_cdp_session(page)
    deadline = time.monotonic() + WAIT_S
    while True:
        data = cdp.send("Page.captureScreenshot", {"format": "png"})["data"]
        shot.write_bytes(base64.b64decode(data))
        red = _pixels_near(shot, (192, 20, 28), 12, scene_only=False)
        # The workspace box's edges are drawn in the scene (light blue lines).
        edges = _pixels_near(shot, WORKSPACE_RGB, 40, scene_only=True)
        if (red > 2000 and edges > 100) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert red > 2000, f"the red banner is drawn ({red} red pixels)"
    assert edges > 100, f"the workspace box is drawn ({edges} pixels)"
    assert api.post("/api/fault/clear").status_code == 200
    page.wait_for_selector("#wand-fault", state="detached", timeout=WAIT_S * 1000)
    page.close()
    api.close()
