"""The participant's page (``/participant``) against a real ``serve --token`` in Debian's
Chromium: the scene alone (no panel, no notices, no e-stop button), the three cubes each seen
at the moments they used to hide (the robot on its desired pose; a target in tolerance), the
latched E-STOPPED banner over both views, the title, and nothing the page sends drives
anything. Screenshots go to ``test-output/browser/``.
"""

from __future__ import annotations

import asyncio
import base64
import functools
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
import pinocchio as pin
import pytest
from PIL import Image

from app.experiment.frames import position_wxyz_from_se3, se3_from_position_wxyz
from tests.browser.test_browser import OUTPUT, WAIT_S, chromium_context
from tests.conftest import ServeProcess, start_serve
from tests.conftest import wait_for as shared_wait_for
from tests.viser_client import client_message, viewer

pytestmark = pytest.mark.browser

_wait_for = functools.partial(shared_wait_for, timeout_s=WAIT_S)
Pixels = npt.NDArray[np.int32]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    process = start_serve(tmp_path_factory.mktemp("participant"), "--token")
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as context:
        yield context


# --- colours, in the participant's picture (the whole window is scene) --------------------------
def blue(rgb: Pixels) -> Pixels:
    """The desired cube's dark blue, lit or shaded (the workspace box's light blue edges are
    not: their green is high). Not its blue seen through the magenta shell, about
    (98, 57, 152), which these thresholds reject: the count is of the blue that shows outside
    the shell, the stricter test."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (b > r + 60) & (b > g + 70) & (r < 150) & (g < 130)


def magenta(rgb: Pixels) -> Pixels:
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (r > 180) & (b > 150) & (g < r - 45) & (g < b - 20)


def red(rgb: Pixels) -> Pixels:
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (r > 150) & (g < 80) & (b < 80)


def green(rgb: Pixels) -> Pixels:
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (g > 120) & (g > r + 60) & (g > b + 40)


#: Enough pixels of a colour to call the cube seen. Measured at 1280x800: this look gave, on
#: the desired pose, blue 4108 / magenta 2532 / red 2047, in tolerance blue 2869 / magenta 1019 /
#: green 3897; the look before issue 13 (equal 6 cm cubes, an opaque wrist) blue 515 and
#: magenta 174 on the desired pose, which this threshold fails.
SEEN_PX = 800


def counts(path: Path) -> dict[str, int]:
    rgb: Pixels = np.asarray(Image.open(path).convert("RGB"), dtype=np.int32)
    return {
        name: int(f(rgb).sum())
        for name, f in (("blue", blue), ("magenta", magenta), ("red", red), ("green", green))
    }


def capture(page: Any, path: Path) -> dict[str, int]:
    cdp = page.context.new_cdp_session(page)
    data = cdp.send("Page.captureScreenshot", {"format": "png"})["data"]
    path.write_bytes(base64.b64decode(data))
    return counts(path)


def poll(page: Any, path: Path, done: Callable[[dict[str, int]], bool]) -> dict[str, int]:
    """Screenshots until ``done(counts)`` (software WebGL may lag by seconds); the last."""
    deadline = time.monotonic() + WAIT_S
    while True:
        seen = capture(page, path)
        if done(seen) or time.monotonic() > deadline:
            return seen
        time.sleep(0.5)


# --- driving the hand through the API -----------------------------------------------------------
def _body(T: pin.SE3) -> dict[str, Any]:
    p, q = position_wxyz_from_se3(T)
    return {"t_s": 0.0, "frame": "world", "position_m": p.tolist(), "wxyz": q.tolist()}


def _pose(entry: dict[str, Any]) -> pin.SE3:
    return se3_from_position_wxyz(entry["position_m"], entry["wxyz"])


def _glide(api: httpx.Client, T_from: pin.SE3, T_to: pin.SE3) -> None:
    """Stream the hand from one pose to another in 5 mm / 2 deg steps (the jump guard holds
    larger ones), 20 ms apart."""
    motion = pin.log6(T_from.inverse() * T_to).vector
    steps = max(
        1,
        math.ceil(
            max(np.linalg.norm(motion[:3]) / 0.005, np.degrees(np.linalg.norm(motion[3:])) / 2.0)
        ),
    )
    for k in range(1, steps + 1):
        T = T_from * pin.exp6(motion * k / steps)
        assert api.post("/api/pose", json=_body(T)).status_code == 200
        time.sleep(0.02)


def _stream(api: httpx.Client, T: pin.SE3, duration_s: float) -> None:
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        api.post("/api/pose", json=_body(T))
        time.sleep(0.02)


def _state(api: httpx.Client) -> dict[str, Any]:
    state: dict[str, Any] = api.get("/api/state").json()
    return state


def _distance(a: dict[str, Any] | None, b: dict[str, Any] | None) -> float:
    if a is None or b is None:
        return math.inf
    return float(np.linalg.norm(np.subtract(a["position_m"], b["position_m"])))


def test_the_participant_page_shows_each_cube_when_they_coincide(
    served: ServeProcess, browser: Any
) -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)
    start = _pose(_state(api)["start_hand"])
    assert api.post("/api/pose", json=_body(start)).status_code == 200
    assert api.post("/api/trial/start", json={}).status_code == 200
    assert _wait_for(lambda: _state(api)["state"] == "target_active"), _state(api)

    page = browser.new_page()
    page.goto(served.participant_url)  # its own token, made a cookie by the link
    page.wait_for_selector("canvas", timeout=WAIT_S * 1000)
    assert page.title() == "wand-teleop"
    # The scene alone: no panel, no button, no notice over it.
    assert page.get_by_role("button", name="EMERGENCY STOP").count() == 0
    panels = page.evaluate(
        "() => [...document.querySelectorAll('[data-floating-window]')]"
        ".map(e => getComputedStyle(e).visibility)"
    )
    assert all(v == "hidden" for v in panels), panels
    assert page.get_by_text("Software WebGL rendering detected").count() == 0

    # 1. The robot sits on its desired pose (the hand still at the start, streamed as a
    # tracker does): blue inside magenta, both at the wrist, the red target elsewhere.
    tracking = threading.Event()
    tracking.set()
    track_failed: list[BaseException] = []

    def track() -> None:
        try:
            while tracking.is_set():
                api.post("/api/pose", json=_body(start)).raise_for_status()
                time.sleep(0.02)
        except BaseException as exc:  # the top of the thread: raised below, in the test's
            track_failed.append(exc)

    tracker = threading.Thread(target=track, daemon=True)
    tracker.start()

    def on_desired() -> bool:
        state = _state(api)
        return _distance(state["effector"], state["desired"]) < 0.003

    assert _wait_for(on_desired), _state(api)
    time.sleep(1.0)
    seen = poll(
        page,
        OUTPUT / "participant_on_desired.png",
        lambda c: c["blue"] > SEEN_PX and c["magenta"] > SEEN_PX and c["red"] > SEEN_PX,
    )
    print("on the desired pose:", seen)
    assert seen["blue"] > SEEN_PX, f"the desired cube shows at the wrist: {seen}"
    assert seen["magenta"] > SEEN_PX, f"the current effector shows at the wrist: {seen}"
    assert seen["red"] > SEEN_PX, f"the target shows: {seen}"
    assert page.locator("#wand-estop").count() == 0, "no banner while the hand is tracked"
    # The tracker loses the hand: the participant reads why the arm waits (it showed nothing).
    tracking.clear()
    tracker.join()
    assert not track_failed, f"the tracker's stream stopped early: {track_failed}"
    page.wait_for_selector("#wand-estop", state="visible", timeout=WAIT_S * 1000)
    assert "TRACKING LOST" in page.inner_text("#wand-estop")
    page.screenshot(path=str(OUTPUT / "participant_tracking_lost.png"))

    # 2. The target in tolerance: the hand moved so that the desired effector sits on the
    # target (Direct: T_desired = A T_hand, so T_hand' = T_hand T_desired^-1 T_target).
    # The hand is streamed on (a quiet source lets the watchdog rest the arm) until then.
    # Closed loop, as a person would: the goal is taken again from the state each round, since
    # a gap in the stream on a loaded machine (lost input, then a re-anchor) moves the mapping.
    deadline = time.monotonic() + 30.0
    while True:
        state = _state(api)
        T_hand, T_des, T_target = (_pose(state[k]) for k in ("hand", "desired", "target"))
        T_goal = T_hand * T_des.inverse() * T_target
        if state["in_tolerance"] or time.monotonic() > deadline:
            break
        _glide(api, T_hand, T_goal)
        for _ in range(25):  # the robot follows the desired pose (0.5 s)
            assert api.post("/api/pose", json=_body(T_goal)).status_code == 200
            time.sleep(0.02)
    assert state["in_tolerance"], (state["errors"], state["target_index"])
    hold = threading.Thread(target=_stream, args=(api, T_goal, 0.6), daemon=True)
    hold.start()  # keeps it there while the picture is taken (the dwell is 1 s)
    seen = poll(
        page,
        OUTPUT / "participant_in_tolerance.png",
        lambda c: c["green"] > SEEN_PX and c["blue"] > SEEN_PX and c["magenta"] > SEEN_PX,
    )
    print("in tolerance:", seen)
    assert seen["green"] > SEEN_PX, f"the reached target shows green: {seen}"
    assert seen["blue"] > SEEN_PX, f"the desired cube shows inside it: {seen}"
    assert seen["magenta"] > SEEN_PX, f"the current effector shows inside it: {seen}"
    hold.join()
    page.close()
    api.post("/api/trial/stop", json={})
    api.close()


def test_an_estop_shows_a_latched_banner_over_both_views(
    served: ServeProcess, browser: Any
) -> None:
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)
    console = browser.new_page()
    console.goto(served.console_url)
    console.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=WAIT_S * 1000)
    assert console.title() == "wand-teleop"
    participant = browser.new_page()
    participant.goto(served.participant_url)
    participant.wait_for_selector("canvas", timeout=WAIT_S * 1000)
    # The console links to the participant's page (with its own token), in a new tab.
    link = console.locator("a", has_text="Participant view")
    link.wait_for(timeout=WAIT_S * 1000)
    assert link.get_attribute("href") == served.participant_url
    assert link.get_attribute("target") == "_blank"
    assert console.locator("#wand-depth-map svg").count() == 1, "the top/side view is drawn"

    assert api.post("/api/estop").status_code == 200
    for page, name in ((console, "console"), (participant, "participant")):
        page.wait_for_selector("#wand-estop", state="visible", timeout=WAIT_S * 1000)
        assert "E-STOPPED" in page.inner_text("#wand-estop")
        box = page.locator("#wand-estop").bounding_box()
        assert box is not None and box["x"] < 900, f"over the scene in the {name} view: {box}"
    time.sleep(2.0)  # latched: still there while nobody re-arms
    shot = OUTPUT / "participant_estopped.png"
    participant.screenshot(path=str(shot))
    console.screenshot(path=str(OUTPUT / "console_estopped.png"))
    assert participant.locator("#wand-estop").is_visible()
    assert console.locator("#wand-estop").is_visible()
    assert api.post("/api/rearm").status_code == 200
    # A fault keeps the participant's "STOPPED" up: say which (from serve's state and log).
    assert _state(api)["fault"] is None, (_state(api)["fault"], served.log_path.read_text()[-3000:])
    for page in (console, participant):
        page.wait_for_selector("#wand-estop", state="detached", timeout=WAIT_S * 1000)
    console.close()
    participant.close()
    api.close()


#: The scene's canvas (three.js marks its renderer's with data-engine): its WebGL context's
#: antialias attribute and the canvas's drawn and CSS widths.
_CANVAS_JS = """() => {
  const c = document.querySelector('canvas[data-engine]');
  const gl = c && (c.getContext('webgl2') || c.getContext('webgl'));
  return gl ? [gl.getContextAttributes().antialias, c.width, c.clientWidth] : null;
}"""


def _canvas(page: Any, url: str, width_ratio: float) -> tuple[bool, int, int]:
    """The page's canvas (antialias, drawn width, CSS width) once it is drawn at
    ``width_ratio`` of its CSS width."""
    page.goto(url)
    page.wait_for_selector("canvas[data-engine]", timeout=WAIT_S * 1000)
    seen: list[Any] = []

    def sized() -> bool:
        seen[:] = [page.evaluate(_CANVAS_JS)]
        return seen[0] is not None and abs(seen[0][1] - width_ratio * seen[0][2]) <= 1

    _wait_for(sized)
    antialias, width, css_width = seen[0]
    return bool(antialias), int(width), int(css_width)


def test_the_participant_page_draws_without_multisampling_within_its_pixel_budget(
    served: ServeProcess, browser: Any
) -> None:
    """Software WebGL draws the participant's scene without multisampling, at 0.75 of the
    window's pixels in a small window and within 320 000 canvas pixels in a large one (issue
    13's frame rate and latency); ``?fixedDpr=1`` gives the full resolution back, a GPU
    (``?webgl=gpu``: this Chromium has none) keeps viser's own settings, as the console's view
    does."""
    page = browser.new_page()
    page.set_viewport_size({"width": 800, "height": 500})
    antialias, width, css_width = _canvas(page, served.participant_url, 0.75)
    renderer, software = page.evaluate("() => [self.wandRenderer, self.wandSoftwareWebGL]")
    assert "SwiftShader" in renderer and software is True, (renderer, software)
    assert not antialias, "the participant page's context is not multisampled"
    assert abs(width - 0.75 * css_width) <= 1, (width, css_width)
    assert "fixedDpr=0.75" in page.url
    page.close()
    page = browser.new_page()  # the context's 1280x800
    antialias, width, css_width = _canvas(page, served.participant_url, 0.56)
    assert not antialias and "fixedDpr=0.56" in page.url, page.url
    height = page.evaluate("() => document.querySelector('canvas[data-engine]').height")
    assert width * height <= 320_000 * 1.01, (width, height)
    base = served.participant_url.split("?")[0]  # the token is a cookie by now
    antialias, width, css_width = _canvas(page, f"{base}?fixedDpr=1", 1.0)
    assert (antialias, width) == (False, css_width), "the URL's pixel ratio is kept"
    antialias, width, css_width = _canvas(page, f"{base}?webgl=gpu", 1.0)
    assert antialias and width == css_width, "on a GPU the page draws at full quality"
    console = browser.new_page()
    antialias, width, css_width = _canvas(console, served.console_url, 1.0)
    assert antialias and width == css_width, "the console keeps viser's antialiasing"
    page.close()
    console.close()


def test_on_a_phone_the_participant_page_shows_the_scene_alone(
    served: ServeProcess, browser: Any
) -> None:
    """viser lays a phone's page out with a bottom sheet ("Connected", the settings with Reset
    View): the participant's page hides it as it hides the desktop's panel."""
    page = browser.new_page()
    page.set_viewport_size({"width": 390, "height": 844})
    page.goto(served.participant_url)
    page.wait_for_selector("canvas[data-engine]", timeout=WAIT_S * 1000)
    assert page.locator("canvas[data-engine]").is_visible()
    connected = page.get_by_text("Connected")
    _wait_for(lambda: connected.count() > 0)  # viser's sheet is there, and not seen
    assert not any(connected.nth(i).is_visible() for i in range(connected.count()))
    assert page.locator("button:visible").count() == 0
    page.screenshot(path=str(OUTPUT / "participant_phone.png"))
    page.close()


def test_the_participant_token_opens_the_participant_page_only(served: ServeProcess) -> None:
    token = served.participant_url.split("token=", 1)[1]
    assert token and token != served.token
    viewer = {"Authorization": f"Bearer {token}"}
    base = served.api_url
    assert httpx.get(f"{base}/participant", headers=viewer).status_code == 200
    for path in ("/", "/api/state", "/questionnaire", "/docs"):
        assert httpx.get(f"{base}{path}", headers=viewer).status_code == 403, path
    assert httpx.post(f"{base}/api/estop", headers=viewer).status_code == 403
    assert httpx.get(f"{base}/participant").status_code == 401
    # The console's token opens it too; the tablet's does not.
    assert httpx.get(f"{base}/participant", headers=served.auth).status_code == 200
    tablet = {"Authorization": f"Bearer {served.tablet_url.split('token=', 1)[1]}"}
    assert httpx.get(f"{base}/participant", headers=tablet).status_code == 403


async def _send_as_viser_client(url: str, token: str, messages: list[bytes]) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    async with viewer(url, additional_headers=headers) as ws:
        for message in messages:
            await ws.send(message)
        await asyncio.sleep(1.5)  # let viser handle them before the socket closes


def _as_viser_client(url: str, token: str, messages: list[bytes]) -> None:
    # In a thread of its own: Playwright's sync API keeps an event loop running in this one.
    errors: list[BaseException] = []

    def run() -> None:
        try:
            asyncio.run(_send_as_viser_client(url, token, messages))
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join(timeout=60)
    assert not errors, errors


def test_nothing_the_participant_page_sends_moves_the_hand_or_changes_the_session(
    served: ServeProcess,
) -> None:
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)
    api.post("/api/trial/stop", json={})
    assert api.put("/api/hand-source", json={"source": None}).status_code == 200
    before = _state(api)
    start = _pose(before["start_hand"])
    moved = start * pin.SE3(np.eye(3), np.array([0.0, 0.03, 0.0]))
    p, q = position_wxyz_from_se3(moved)
    drag = [
        client_message("TransformControlsDragStartMessage", name="/gizmo_hand"),
        client_message(
            "TransformControlsUpdateMessage",
            name="/gizmo_hand",
            wxyz=q.tolist(),
            position=p.tolist(),
        ),
    ]
    # Everything a viser page can send that could act: the gizmo's drag, clicks on GUI and
    # scene nodes, a command (the e-stop's hotkey), garbage.
    hostile = [
        *drag,
        client_message("GuiUpdateMessage", uuid="any", updates={"value": True}),
        client_message(
            "SceneNodeClickMessage",
            name="/cubes/target",
            instance_index=None,
            ray_origin=[0, 0, 0],
            ray_direction=[1, 0, 0],
            screen_pos=[0, 0],
        ),
        b"\xff\x00 not msgpack",
    ]
    participant_ws = served.api_url.replace("http://", "ws://") + "/participant"
    token = served.participant_url.split("token=", 1)[1]
    _as_viser_client(participant_ws, token, hostile)
    after = _state(api)
    assert after["hand"] == before["hand"], "the participant page moved the hand"
    assert after["hand_source"] is None, "the participant page claimed the hand"
    for key in ("state", "mode", "feedback", "estopped", "participant", "trial_running"):
        assert after[key] == before[key], key

    # The same drag on the console's own socket does move the hand: the messages are real.
    console_ws = served.api_url.replace("http://", "ws://") + "/"
    _as_viser_client(console_ws, served.token or "", drag)
    assert _wait_for(lambda: _state(api)["hand"] is not None, timeout_s=10.0)
    state = _state(api)
    assert str(state["hand_source"]).startswith("gizmo:"), (state["hand_source"], state["fault"])
    assert _distance(state["hand"], {"position_m": p.tolist()}) < 1e-3
    api.close()
