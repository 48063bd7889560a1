"""Drive Debian's Chromium through Playwright against the console (view and questionnaire).

The console runs in this process (the same Runtime, viser server, viewer and FastAPI app that
``serve`` wires together) so the test can read the viewer's server-side scene handles as well
as the pixels the browser drew. Screenshots go to ``test-output/browser/``.

Chromium missing: the test is skipped, except under ``CI=true`` where it fails.
"""

from __future__ import annotations

import base64
import contextlib
import shutil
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
from tests.conftest import free_port, owing_every_questionnaire, require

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
    # A DNS-rebinding page: evil.example resolves to the console's loopback address.
    "--host-resolver-rules=MAP evil.example 127.0.0.1",
]
OUTPUT = Path(__file__).resolve().parents[2] / "test-output" / "browser"
#: Software WebGL on a loaded 2-core machine can take tens of seconds to draw the first frame.
WAIT_S = 120.0
#: The part of the 1280x800 viewport where only the 3-D scene is drawn.
SCENE_LEFT_PX, SCENE_RIGHT_PX, SCENE_BOTTOM_PX = 80, 920, 720


def _require_chromium() -> None:
    available = Path(CHROMIUM).exists() or shutil.which("chromium") is not None
    require(available, f"Debian's chromium is not installed at {CHROMIUM} (make chromium)")


@contextlib.contextmanager
def chromium_context(profile: Path, **options: Any) -> Iterator[Any]:
    """Debian's Chromium, headless, with a fresh profile, at 1280x800 (the browser tests');
    ``options`` go to Playwright's ``launch_persistent_context``."""
    _require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
            **options,
        )
        try:
            yield context
        finally:
            context.close()


@dataclass
class Console:
    runtime: Any
    viewer: Any
    api_url: str
    #: The links serve would print: the console's and the tablet's, each with its token.
    console_link: str
    tablet_link: str
    token: str | None

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}


@contextlib.contextmanager
def _console(db_dir: Path, tokens: bool) -> Iterator[Console]:
    """The console as ``serve`` wires it (one port, viser relayed; with tokens: ``--token``)."""
    import uvicorn

    from app.console.relay import PrivateViser
    from app.console.runtime import Runtime, RuntimeConfig
    from app.console.security import Access, host_names, new_token
    from app.console.server import console_app
    from app.console.viewer import ConsoleViewer

    runtime = Runtime(RuntimeConfig(db_path=db_dir / "study.sqlite", participant="B01"))
    runtime.start()
    view = PrivateViser()
    api_port = free_port()
    token, tablet = (new_token(), new_token()) if tokens else (None, None)
    access = Access(host_names("127.0.0.1"), api_port, token, tablet)
    tablet_link = access.link("127.0.0.1", "/questionnaire", tablet=True)
    viewer = ConsoleViewer(view.server, runtime, questionnaire_url=tablet_link)
    viewer.start()
    api = uvicorn.Server(
        uvicorn.Config(
            console_app(runtime, access, view.socket_path),
            host="127.0.0.1",
            port=api_port,
            log_level="warning",
            ws_per_message_deflate=False,
        )
    )
    thread = threading.Thread(target=api.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + WAIT_S
    while not api.started:
        assert time.monotonic() < deadline, "the API did not start"
        time.sleep(0.05)
    try:
        yield Console(
            runtime,
            viewer,
            f"http://127.0.0.1:{api_port}",
            access.link("127.0.0.1", "/"),
            tablet_link,
            token,
        )
    finally:
        api.should_exit = True
        thread.join(timeout=10)
        viewer.stop()
        runtime.close()
        view.stop()


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """``serve --token``: the tokens and the Origin checks."""
    with _console(tmp_path_factory.mktemp("db"), tokens=True) as c:
        yield c


@pytest.fixture(scope="module")
def open_console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """``serve`` on loopback without ``--token``: the Host and Origin checks alone."""
    with _console(tmp_path_factory.mktemp("db-open"), tokens=False) as c:
        yield c


@pytest.fixture(scope="module")
def browser_context(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    with chromium_context(tmp_path_factory.mktemp("chromium-profile")) as context:
        yield context


def dark_blue_pixels(path: Path) -> int:
    """Pixels of the desired effector's dark blue (lit or shaded), in the 3-D view's area."""
    rgb: npt.NDArray[np.int32] = np.asarray(Image.open(path).convert("RGB"), dtype=np.int32)
    # Leave out the GUI panel on the right (its plot is blue) and the axes at the bottom left.
    rgb = rgb[:SCENE_BOTTOM_PX, SCENE_LEFT_PX:SCENE_RIGHT_PX]
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    mask = (b >= 50) & (b > 2 * r + 20) & (b > 2 * g) & (r < 90) & (g < 110)
    return int(mask.sum())


def _answer(page: Any, answers: list[int]) -> None:
    for n, value in enumerate(answers, start=1):
        suffix = f"m{-value}" if value < 0 else str(value)
        page.click(f"label[for=q{n}_{suffix}]")  # the large touch target, not the radio dot


def _shows(page: Any, participant: str, mode: str, feedback: bool) -> None:
    """Wait until the form shows this condition, as the one due."""
    words = f"Due now: {participant}, {mode}, feedback {'shown' if feedback else 'removed'}."
    page.wait_for_function(
        "([p, m, f, words]) => document.getElementById('participant').value === p"
        " && document.getElementById('mode').value === m"
        " && document.getElementById('feedback').value === f"
        " && document.getElementById('due').textContent === words",
        arg=[participant, mode, "true" if feedback else "false", words],
        timeout=WAIT_S * 1000,
    )


def test_questionnaire_form_is_filled_and_submitted(console: Console, browser_context: Any) -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    page = browser_context.new_page()
    page.goto(console.tablet_link)  # the tablet's own link: the questionnaire and nothing else
    # B01 has done no trial: the page says nothing is due (and shows the current condition).
    page.wait_for_function("document.getElementById('participant').value === 'B01'")
    page.wait_for_function("document.getElementById('due').textContent.startsWith('No quest')")
    assert page.inner_text("#due") == (
        "No questionnaire is due now for B01. Wait for the console to say one is due."
    )
    # B02 finished every trial: the page, asking again, shows the first due condition.
    due = [(c["mode"], c["feedback"]) for c in owing_every_questionnaire(console.runtime, "B02")]
    try:
        _shows(page, "B02", *due[0])
        answers = [[-3, -1, 0, 1, 2, 3], [2, 2, 1, 0, -1, -2]]
        _answer(page, answers[0])
        page.screenshot(path=str(OUTPUT / "questionnaire_filled.png"), full_page=True)
        page.click("#submit")
        page.wait_for_selector("#status.ok")
        assert "saved" in page.inner_text("#status")
        # Once saved, the page asks what is due and shows the next condition: it is saved too.
        _shows(page, "B02", *due[1])
        page.screenshot(path=str(OUTPUT / "questionnaire_submitted.png"), full_page=True)
        assert page.eval_on_selector_all(".scale input:checked", "els => els.length") == 0
        _answer(page, answers[1])
        page.click("#submit")
        _shows(page, "B02", *due[2])  # saved (the rows below), and the third one is shown
        rows = httpx.get(
            f"{console.api_url}/api/questionnaires",
            params={"participant": "B02"},
            headers=console.auth,
        ).json()
        assert [(r["mode"], r["feedback"], r["answers"]) for r in rows] == [
            (*due[0], answers[0]),
            (*due[1], answers[1]),
        ]
        # The researcher picks an answered condition by hand: refused, and the page says why.
        page.select_option("#mode", due[0][0])
        page.select_option("#feedback", "true" if due[0][1] else "false")
        _answer(page, answers[0])
        page.click("#submit")
        page.wait_for_selector("#status.error")
        assert "participant B02 already answered" in page.inner_text("#status")
    finally:
        page.close()
        console.runtime.set_participant("B01")  # the other tests run B01's trials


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
    api = httpx.Client(base_url=console.api_url, timeout=10.0, headers=console.auth)
    rt = console.runtime
    # A running trial (the hand streamed at the start point), the hand then moved 12 cm in
    # 1 cm steps (a continuous motion: the jump guard holds jumps) so that the desired cube is
    # not inside the magenta effector, and the arm stopped at once so that it stays apart.
    start = rt.snapshot().T_world_start_hand

    def body(T: pin.SE3) -> dict[str, Any]:
        p, q = position_wxyz_from_se3(T)
        return {"t_s": 0.0, "frame": "world", "position_m": p.tolist(), "wxyz": q.tolist()}

    assert api.post("/api/pose", json=body(start)).status_code == 200
    # A practice trial: the protocol's own trials fix their mode and feedback.
    assert api.post("/api/trial/start", json={"practice": True}).status_code == 200
    deadline = time.monotonic() + WAIT_S
    while rt.snapshot().state.value != "target_active":
        assert time.monotonic() < deadline, rt.state()
        time.sleep(0.05)
    steps = [start * pin.SE3(np.eye(3), np.array([0.0, 0.01 * k, 0.0])) for k in range(13)]
    moved = api.post("/api/poses", json={"poses": [body(T) for T in steps]})
    assert moved.status_code == 200 and moved.json()["held"] == 0, moved.text
    assert api.post("/api/estop").status_code == 200

    page = browser_context.new_page()
    page.goto(console.console_link)  # the printed URL: its token becomes a cookie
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


class _AttackerSite:
    """A web server on 127.0.0.2 serving one harmless-looking page (another origin)."""

    def __init__(self) -> None:
        import http.server
        import socketserver

        requests: list[str] = []
        self.requests = requests

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                requests.append(f"GET {self.path}")
                body = b"<!doctype html><html><body>cute cats</body></html>"
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: Any) -> None:
                pass

        self.server = socketserver.TCPServer(("127.0.0.2", 0), Handler)
        self.origin = f"http://127.0.0.2:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


#: The attacks of issue 12, run by a page of another origin (127.0.0.2) in the browser that
#: holds the experimenter's console cookie. Resolves to what the page could observe.
ATTACKS_JS = """
async ([base, wsBase, viserProtocol, pose]) => {
  const seen = {opened: [], read: [], posted: 0};
  const post = (path, body) => fetch(base + path, {
    method: "POST", mode: "no-cors", credentials: "include",
    headers: {"Content-Type": "text/plain"}, body: body,
  }).then(() => { seen.posted += 1; }).catch(() => {});
  for (const path of ["/api/trial/start", "/api/trial/force-start", "/api/trial/stop",
                      "/api/reanchor", "/api/estop", "/api/rearm"]) {
    await post(path, JSON.stringify({force: true}));
  }
  await post("/api/pose", JSON.stringify(pose));
  for (const [method, path, body] of [["PUT", "/api/mode", {mode: "wand"}],
                                       ["PUT", "/api/feedback", {visible: false}],
                                       ["PUT", "/api/participant", {label: "EVIL"}]]) {
    await fetch(base + path, {method: method, credentials: "include",
      headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)}).catch(() => {});
  }
  // A plain HTML form post (no script needed in a real attack).
  const frame = document.createElement("iframe");
  frame.name = "sink"; document.body.appendChild(frame);
  const form = document.createElement("form");
  form.method = "POST"; form.action = base + "/api/estop"; form.target = "sink";
  form.enctype = "text/plain";
  const input = document.createElement("input");
  input.name = '{"a":"'; input.value = '"}'; form.appendChild(input);
  document.body.appendChild(form); form.submit();
  // Reading the state (CORS: refused).
  try { await (await fetch(base + "/api/state", {credentials: "include"})).json();
        seen.read.push("state"); } catch (e) {}
  // Both WebSockets: the pose stream (50 poses 8 cm along x) and viser's.
  const socket = (url, protocols, onopen) => new Promise(resolve => {
    let ws;
    try { ws = new WebSocket(url, protocols); } catch (e) { resolve(); return; }
    ws.onopen = () => { seen.opened.push(url); onopen(ws); };
    ws.onmessage = () => { seen.read.push(url); };
    ws.onerror = () => resolve(); ws.onclose = () => resolve();
    setTimeout(resolve, 5000);
  });
  await socket(wsBase + "/api/ws/pose", [], ws => {
    for (let i = 0; i < 50; i++) {
      const p = {...pose, seq: i, position_m: [pose.position_m[0] + 0.08 * i / 49,
                                              pose.position_m[1], pose.position_m[2]]};
      ws.send(JSON.stringify(p));
    }
  });
  await socket(wsBase + "/", [viserProtocol], () => {});
  // Framing the console to trick a click on its buttons.
  const shown = document.createElement("iframe");
  shown.src = base + "/"; shown.id = "console"; document.body.appendChild(shown);
  await new Promise(r => setTimeout(r, 3000));
  return seen;
}
"""


@pytest.mark.parametrize("guarded", [False, True], ids=["loopback-no-token", "token"])
def test_a_page_of_another_origin_cannot_drive_the_robot(
    guarded: bool, request: pytest.FixtureRequest, browser_context: Any
) -> None:
    import viser

    console: Console = request.getfixturevalue("console" if guarded else "open_console")
    rt = console.runtime
    if rt.state()["trial_running"]:  # left by an earlier test
        rt.stop_trial()
    if rt.state()["estopped"]:
        rt.rearm()
    # The experimenter has the console open (so the browser holds its cookie).
    own = browser_context.new_page()
    own.goto(console.console_link)
    own.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=WAIT_S * 1000)
    before = rt.state()
    assert not before["estopped"] and not before["trial_running"]
    relayed_before = rt.snapshot().T_world_hand

    # The attacker's page comes from a real server on 127.0.0.2 (a page served by Playwright
    # itself would have no address, and Chromium would refuse its requests to loopback for
    # that reason alone, so the test would prove nothing about the console).
    attacker = _AttackerSite()
    attacker_origin = attacker.origin
    page = browser_context.new_page()
    page.goto(f"{attacker_origin}/index.html")
    start = before["start_hand"]
    pose = {"t_s": 0.0, "frame": "world", "position_m": start["position_m"], "wxyz": start["wxyz"]}
    ws_base = console.api_url.replace("http://", "ws://")
    seen = page.evaluate(
        ATTACKS_JS, [console.api_url, ws_base, f"viser-v{viser.__version__}", pose]
    )
    time.sleep(1.0)

    assert seen["opened"] == [], "no WebSocket opened"
    assert seen["read"] == [], "nothing read"
    after = rt.state()
    assert not after["estopped"], "the foreign page e-stopped the robot"
    assert not after["trial_running"] and after["state"] == before["state"]
    assert after["mode"] == before["mode"] and after["feedback"] == before["feedback"]
    assert after["participant"] == "B01"
    assert not rt.external_stream_active(), "a foreign pose stream drove the hand"
    hand = rt.snapshot().T_world_hand
    if relayed_before is not None and hand is not None:
        assert np.linalg.norm(hand.translation - relayed_before.translation) < 1e-3
    # The framed console was not rendered (X-Frame-Options / frame-ancestors).
    element = page.query_selector("#console")
    framed = element.content_frame() if element is not None else None
    assert framed is not None, "the page framed the console"
    # Chromium shows its error page in place of a console that refuses to be framed.
    assert framed.url.startswith("chrome-error://"), framed.url
    assert framed.query_selector("canvas") is None and framed.query_selector("button") is None

    # DNS rebinding: the attacker's name resolves to the console's address: 400, no content.
    port = console.api_url.rsplit(":", 1)[1]
    for path in ("/", "/questionnaire", "/api/state", "/docs"):
        response = page.goto(f"http://evil.example:{port}{path}")
        assert response is not None and response.status == 400, path
        assert "viser" not in response.text().lower()
    page.close()
    attacker.close()
    assert "GET /index.html" in attacker.requests, "the page came from the attacker's site"

    # The experimenter's console, opened through its printed URL, still drives the robot.
    own.get_by_role("button", name="EMERGENCY STOP").click()
    _wait_until(lambda: rt.state()["estopped"])
    own.get_by_role("button", name="Re-arm", exact=True).click()
    _wait_until(lambda: not rt.state()["estopped"])
    own.close()


def test_a_hostile_label_typed_in_the_console_is_refused_and_shown_as_text(
    console: Console, browser_context: Any
) -> None:
    page = browser_context.new_page()
    page.goto(console.console_link)
    page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=WAIT_S * 1000)
    page.get_by_role("tab", name="Participant").click(no_wait_after=True)
    hostile = '<img src=x onerror="window.__pwned=1"><style>button{display:none!important}</style>'
    box = page.evaluate_handle(
        "() => [...document.querySelectorAll('input')].find(i => i.value === 'B01')"
    ).as_element()
    assert box is not None, "the participant box shows the current label"
    box.fill(hostile)
    _wait_until(lambda: console.viewer.participant_text.value == hostile)
    page.get_by_role("button", name="Use participant (new or existing)").click()
    page.get_by_text("invalid participant label", exact=False).wait_for(timeout=WAIT_S * 1000)
    assert page.evaluate("window.__pwned") is None, "the label ran script"
    assert page.get_by_role("button", name="EMERGENCY STOP").is_visible(), "the label hid buttons"
    assert console.runtime.state()["participant"] == "B01"
    assert "<img" in page.inner_text("body"), "the refused label is shown as typed"
    page.close()


def _pixels_near(path: Path, rgb: tuple[int, int, int], tol: int, scene_only: bool) -> int:
    image: npt.NDArray[np.int32] = np.asarray(Image.open(path).convert("RGB"), dtype=np.int32)
    if scene_only:
        image = image[:SCENE_BOTTOM_PX, SCENE_LEFT_PX:SCENE_RIGHT_PX]
    close = np.all(np.abs(image - np.array(rgb)) <= tol, axis=-1)
    return int(close.sum())


def test_space_stops_the_arm_and_a_fault_shows_a_red_banner_until_cleared(
    console: Console, browser_context: Any
) -> None:
    from app.console.scene import WORKSPACE_RGB

    OUTPUT.mkdir(parents=True, exist_ok=True)
    api = httpx.Client(base_url=console.api_url, timeout=10.0, headers=console.auth)
    rt = console.runtime
    if rt.snapshot().estopped:
        api.post("/api/rearm")
    page = browser_context.new_page()
    page.goto(console.console_link)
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
