"""The participant's view: pose to scene, pose to pixels, frames drawn, server-side latency.

In Debian's Chromium (software WebGL on this machine), against a real ``serve`` and, in the
same run, a bare viser server moving one box from a thread at the viewer's rate (45 Hz) to the
last pose it received over a WebSocket (the baseline), measured the same way:

- **pose to scene**: from sending a hand pose over the WebSocket (``/api/ws/pose``; the
  baseline's own socket) to the first frame the page renders with the blue cube's scene node at
  its new place (a per-frame hook: three.js announces its renderer and scenes to
  ``__THREE_DEVTOOLS__``; the hook wraps ``renderer.render`` and reads the node's position);
- **pose to pixels**: to the first screencast frame (Chrome's ``Page.startScreencast``, frames
  with their swap timestamps, scaled down to ``--cast-width`` pixels, see
  :data:`CAST_WIDTH_PX`) in which the blue cube's centroid (:func:`blue_mask`, also seen
  through the magenta cube; :func:`cube_centroid`) has moved to the new place;
- both as p50/p95 over ``--jumps`` 4 cm jumps of the hand (Direct mode, so the desired cube
  jumps 4 cm too), at 1280x800 and 800x500;
- **frames drawn per second** while a 1 kHz stream moves the hand (render calls counted);
- **arrival to scene message** (server side): from sending a pose to a loopback viser client
  receiving the scene message that carries it (decoded; its position identifies the pose),
  during the 1 kHz stream: an upper bound on arrival-to-leaving-the-process (two loopback hops);
- **missed control ticks** during the 1 kHz stream with the console's page alone and with the
  participant's page open too (what the second viser server costs the control loop).

Goals (issue 13): pose to scene and pose to pixels within 1.2x of the bare baseline at both
sizes; arrival to scene message p99 under one viewer frame (22 ms at 45 Hz). The machine is
shared: the load average is printed with the table.

A second baseline is measured for information, not for the goals: the same bare page with a
grey box beside the cube moved at the viewer's rate (:data:`DRIFT_M`), so that the page keeps
drawing between jumps as the participant's page does while the arm follows a jump (the
paper's servo takes seconds: viser sends the arm's links at the viewer's rate, and viser's page
draws every frame for 250 ms after each message). The goals' baseline draws only on a jump: a
pose finds its page idle. Traced in Chrome at 800x500 (software compositing), the participant's
page missed the main thread's deadline in every scheduler state, the idle bare page in about a
third, and the participant's page kept missing it however cheap its frames were made (its lines
and table hidden: 4.6 ms of main thread a frame instead of 10.3). In the same runs the bare
page's pose to pixels rose 12-13 ms (p50) when it kept drawing, for the same pose to scene.
Run from the worktree::

    PYTHONPATH=. .venv/bin/python benchmarks/view.py
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import os
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import viser
import websockets
from PIL import Image
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest import free_port, spawn_serve, stop, wait_http

from app.console.participant_view import PARTICIPANT_CSS, PARTICIPANT_FOV_DEG
from app.console.scene import DESIRED_RGB, DESIRED_SIZE_M
from app.experiment.layout import default_layout
from tests.viser_client import SceneFrames, viewer

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader"]
VIEWER_HZ = 45.0
JUMP_M = 0.04
HOLD_S = 0.8  # between jumps: the picture settles, the next jump starts from rest
STREAM_RATE_HZ = 1000.0
STREAM_STEP_M = 0.00002  # 2 cm/s at 1 kHz
SIZES = ((1280, 800), (800, 500))
#: The participant page's own CSS as a style sheet (viser's panel and notices hidden), added to
#: the bare page here (and to bare viser pages by ``participant_frames.py``). Without it the
#: bare page's "Software WebGL rendering detected" notice covered its cube (only a sliver
#: showed beside it) and the panel's blue buttons passed the blue mask.
PARTICIPANT_PAGE_CSS = PARTICIPANT_CSS.removeprefix("<style>").removesuffix("</style>")
#: Width of the screencast's frames, pixels (Chrome scales the window's picture down to it).
#: Chrome encodes every frame a page draws while it casts, in the browser, on the machine that
#: draws the page. At the window's size that work loaded the page that redraws all the time (the
#: participant's: the arm follows each jump for seconds) more than the bare one, which draws only
#: on a jump: A/B at 1280x800 in one hour (with the colour mask and bare page as they were
#: then), pose to pixels p50 serve 81 -> 61-64 ms and bare 61 -> 53-56 ms, the participant
#: page's frames/s 41 -> 45-50. The swap timestamps (what is measured) are the window's,
#: whatever the frames' size. ``--cast-width 0`` casts full size.
CAST_WIDTH_PX = 640
#: The drawing baseline's grey box: moved this far (sine, m) beside the cube, one step a viewer's
#: frame, every frame (see the module's docstring).
DRIFT_M = 0.01
DRIFT_RGB = (150, 150, 150)
SCENE_GOAL_RATIO = 1.2
ARRIVAL_GOAL_MS = 22.0


#: The per-frame page hook (see the module docstring). Records [epoch ms, x, y, z] of the
#: dark blue cube's node (the highest node of that colour: its footprint on the table is
#: the same blue) at every render of a scene by a WebGL renderer.
#:
#: Only renderers are wrapped, and every argument is passed on: three.js announces other
#: objects with a ``render`` method too (viser's post-processing passes, whose ``render`` takes
#: the renderer and its buffers). An earlier hook wrapped those as well, dropped their
#: arguments and called ``traverse`` on a renderer, so the pass threw and the page showed the
#: scene under a near-white veil: no blue pixel was ever found (pose to pixels n=0).
def render_hook(init_js: str, on_render_js: str) -> str:
    """A page init script that runs ``on_render_js`` (with ``scene``) after every render of a
    scene by a WebGL renderer, and ``init_js`` once (see the comment above: only renderers are
    wrapped, every argument passed on)."""
    return f"""
(() => {{
  {init_js}
  window.__THREE_DEVTOOLS__ = new EventTarget();
  window.__THREE_DEVTOOLS__.addEventListener('observe', (e) => {{
    const o = e.detail;
    if (!o || !o.isWebGLRenderer || typeof o.render !== 'function' || o.__wandWrapped) return;
    o.__wandWrapped = true;
    const render = o.render;
    o.render = function (scene, camera, ...rest) {{
      const out = render.call(this, scene, camera, ...rest);
      if (scene && scene.isScene) {{ {on_render_js} }}
      return out;
    }};
  }});
}})();
"""


HOOK = render_hook(
    'const hex = "HEX"; window.__wandFrames = [];',
    """let best = null;
      scene.traverse(m => {
        if (m.isMesh && m.material && m.material.color
            && m.material.color.getHexString() === hex && m.parent
            && (best === null || m.parent.position.z > best.position.z)) best = m.parent;
      });
      window.__wandFrames.push([performance.timeOrigin + performance.now(),
        best ? best.position.x : null, best ? best.position.y : null,
        best ? best.position.z : null]);""",
).replace("HEX", "".join(f"{c:02x}" for c in DESIRED_RGB))


def blue_mask(rgb: np.ndarray) -> np.ndarray:
    """The dark blue cube's pixels: its own blue, lit or shaded, and its blue seen through the
    translucent magenta cube (about (100, 60, 152) on this page, its shaded faces down to
    (96, 56, 136)), which is where the cube is whenever the arm is on or near the desired pose.

    Not its footprint on the table (blended with the table, its green is above 90), nor the
    magenta cube over the arm's grey links (its red is as high as its blue). Without the
    blended colour the centroid was that of the part of the cube outside the magenta one, which
    changes as the arm follows a jump: pose to pixels measured the arm's motion as well."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    own = (b > r + 60) & (b > g + 70) & (r < 150) & (g < 130)
    through_magenta = (b > r + 30) & (b > g + 70) & (r < 125) & (g < 85)
    return own | through_magenta


def cube_centroid(mask: np.ndarray) -> np.ndarray | None:
    """The (x, y) centroid of the largest blob of ``mask`` (None under 20 pixels): the cube,
    not the stray pixels of other blends that pass the mask here and there (the blue and
    magenta footprints over each other, JPEG fringes), whose share of a whole-picture centroid
    changed when the footprints' drawing order did. Blobs are joined across 2 pixels first,
    so a magenta edge drawn across the cube does not split it."""
    labels, n = ndimage.label(ndimage.binary_dilation(mask, iterations=2))
    if n == 0:
        return None
    sizes = ndimage.sum(mask, labels, index=np.arange(1, n + 1))
    ys, xs = np.nonzero(mask & (labels == 1 + int(np.argmax(sizes))))
    return np.array([xs.mean(), ys.mean()]) if xs.size > 20 else None


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


# --- the baseline: a bare viser server, one box, moved at the viewer's rate ------------
class BareViser:
    """One box on a bare viser server, moved from a thread at 45 Hz to the last position a
    WebSocket client sent (``{"position_m": [x, y, z]}``); with ``drawing``, a grey box beside
    it moved every frame too (the page never idles: see the module's docstring)."""

    def __init__(self, position: tuple[float, float, float], drawing: bool = False) -> None:
        layout = default_layout()
        self.port, self.pose_port = free_port(), free_port()
        self.server = viser.ViserServer(host="127.0.0.1", port=self.port, verbose=False)
        self.server.scene.set_up_direction("+z")
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = (
            layout.eye_position_world,
            layout.look_at_world,
            (0, 0, 1),
        )
        cam.fov = float(np.radians(PARTICIPANT_FOV_DEG))
        self.box = self.server.scene.add_box(
            "/cubes/desired", color=DESIRED_RGB, dimensions=(DESIRED_SIZE_M,) * 3, position=position
        )
        self.latest: tuple[float, ...] = position
        self._drift_origin = (position[0] + 0.15, position[1], position[2])
        self.drift = (
            self.server.scene.add_box(
                "/drift",
                color=DRIFT_RGB,
                dimensions=(DESIRED_SIZE_M,) * 3,
                position=self._drift_origin,
            )
            if drawing
            else None
        )
        self._stop = threading.Event()
        self._loop = asyncio.new_event_loop()
        threading.Thread(target=self._serve, daemon=True).start()
        threading.Thread(target=self._move, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.port}/"
        self.ws_url = f"ws://127.0.0.1:{self.pose_port}/"
        self.view_ws = f"ws://127.0.0.1:{self.port}/"

    def _serve(self) -> None:
        async def handler(ws: Any) -> None:
            async for message in ws:
                self.latest = tuple(json.loads(message)["position_m"])

        async def main() -> None:
            async with websockets.serve(handler, "127.0.0.1", self.pose_port):
                while not self._stop.is_set():
                    await asyncio.sleep(0.1)

        self._loop.run_until_complete(main())

    def _move(self) -> None:
        sent: tuple[float, ...] | None = None
        tick = 0
        while not self._stop.wait(1.0 / VIEWER_HZ):
            if not self.server.get_clients():
                continue
            if self.latest != sent:
                sent = self.latest
                self.box.position = (sent[0], sent[1], sent[2])
            if self.drift is not None:
                tick += 1
                x, y, z = self._drift_origin
                self.drift.position = (x, y + DRIFT_M * float(np.sin(tick / 20.0)), z)

    def close(self) -> None:
        self._stop.set()
        self.server.stop()


# --- a viser client that records the cube's scene messages -------------------------------------
class SceneTap:
    """A loopback viser client: (receive time in epoch ms, position) of every position message
    of ``/cubes/desired`` it gets."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.received: list[tuple[float, tuple[float, float, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        frames = SceneFrames()
        async with viewer(self.url, compression=None) as ws:
            while not self._stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                now = time.time() * 1000.0
                if not isinstance(data, bytes):
                    continue
                for m in frames.positions(data, "/cubes/desired"):
                    self.received.append((now, tuple(m["position"])))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


# --- the pose sender: 100 Hz holding, jumps, a 1 kHz stream ---------------------------------------
class Sender:
    """Streams the hand (``body(position)`` messages) from its own thread: ``position`` is held
    at 100 Hz (a quiet source would re-anchor the mapping at its next pose, and the desired
    cube would not jump), ``jump`` switches it, ``stream`` runs a 1 kHz ramp along y."""

    def __init__(self, url: str, body: Any, position: np.ndarray) -> None:
        self.url, self.body = url, body
        self.position = position.copy()
        self.jumps: list[float] = []
        self.stream_sent: list[tuple[float, float]] = []  # (epoch ms, y offset)
        self._stream_n = 0
        self._stop = threading.Event()
        #: What ended the sending thread (None: it runs, or was closed): the measuring thread
        #: raises it rather than measure a hand that stopped (serve's watchdog rests the arm).
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except BaseException as exc:  # the top of the thread: kept for check(), and said
            self.error = exc
            print(f"view.py: the hand's sender stopped: {exc!r}", file=sys.stderr, flush=True)

    def check(self) -> None:
        """Raise what stopped the sending thread (RuntimeError naming it), if it stopped."""
        if self.error is not None or (not self._thread.is_alive() and not self._stop.is_set()):
            raise RuntimeError(f"the hand's sender to {self.url} stopped: {self.error!r}")

    async def _connect(self) -> Any:
        """The socket, retried for a while: the bare server's pose socket is opened by its own
        thread, which may not listen yet (a refused first connection ended this thread, and
        with it the baseline's jumps)."""
        deadline = time.monotonic() + 30.0
        while True:
            try:
                return await websockets.connect(self.url, max_size=None)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)

    async def _run(self) -> None:
        async with await self._connect() as ws:

            async def drain() -> None:
                async for _ in ws:
                    pass

            reader = asyncio.create_task(drain())
            origin = None
            while not self._stop.is_set():
                if self._stream_n > 0:
                    if origin is None:
                        origin = self.position.copy()
                        start = time.perf_counter()
                        k = 0
                    k += 1
                    p = origin + np.array([0.0, STREAM_STEP_M * k, 0.0])
                    self.stream_sent.append((time.time() * 1000.0, STREAM_STEP_M * k))
                    await ws.send(json.dumps(self.body(p)))
                    self._stream_n -= 1
                    if self._stream_n == 0:
                        self.position, origin = p, None
                    delay = start + k / STREAM_RATE_HZ - time.perf_counter()
                    await asyncio.sleep(max(0.0, delay))
                    continue
                await ws.send(json.dumps(self.body(self.position)))
                await asyncio.sleep(0.01)
            reader.cancel()

    def jump(self, dy: float) -> None:
        self.check()
        self.position = self.position + np.array([0.0, dy, 0.0])
        self.jumps.append(time.time() * 1000.0)

    def stream(self, seconds: float) -> None:
        """Send the 1 kHz ramp; raises (see :meth:`check`) if the sending thread stops."""
        self.stream_sent.clear()
        self._stream_n = int(seconds * STREAM_RATE_HZ)
        while self._stream_n > 0:
            self.check()  # a stopped sender never empties the count
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@contextmanager
def chromium() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def measure_jumps(
    browser: Any,
    url: str,
    sender: Sender,
    size: tuple[int, int],
    jumps: int,
    cast_width: int = CAST_WIDTH_PX,
    css: str = "",
) -> dict[str, list[float]]:
    """Pose-to-scene and pose-to-pixels (ms) of ``jumps`` jumps, alternating +/- 4 cm, the
    screencast's frames ``cast_width`` pixels wide (0: the window's size), ``css`` added to the
    page."""
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.add_init_script(HOOK)
    page.goto(url)
    page.wait_for_selector("canvas", timeout=180_000)
    if css:
        page.add_style_tag(content=css)
    deadline = time.monotonic() + 180
    while not page.evaluate("() => window.__wandFrames.some(f => f[1] !== null)"):
        assert time.monotonic() < deadline, "the blue cube was never drawn"
        page.wait_for_timeout(200)
    page.wait_for_timeout(2000)
    cdp = page.context.new_cdp_session(page)
    shots: list[tuple[float, str]] = []
    received: list[float] = []
    unacked: list[int] = []

    def on_frame(event: dict[str, Any]) -> None:
        # Acknowledged from the loop below: a CDP call inside Playwright's event handler (sync
        # API) is never answered, and without acknowledgements Chrome sends no further frame.
        received.append(time.time() * 1000.0)
        shots.append((event["metadata"]["timestamp"] * 1000.0, event["data"]))
        unacked.append(event["sessionId"])

    def wait(ms: float) -> None:
        end = time.monotonic() + ms / 1000.0
        while time.monotonic() < end:
            page.wait_for_timeout(5)
            while unacked:
                cdp.send("Page.screencastFrameAck", {"sessionId": unacked.pop()})

    cdp.on("Page.screencastFrame", on_frame)
    cast: dict[str, Any] = {"format": "jpeg", "quality": 70, "everyNthFrame": 1}
    if cast_width:
        cast.update(maxWidth=cast_width, maxHeight=cast_width * size[1] // size[0])
    cdp.send("Page.startScreencast", cast)
    page.evaluate("() => { window.__wandFrames = []; }")
    sender.jumps.clear()
    for k in range(jumps):
        sender.jump(JUMP_M if k % 2 == 0 else -JUMP_M)
        wait(HOLD_S * 1000)
    cdp.send("Page.stopScreencast")
    frames = page.evaluate("() => window.__wandFrames")
    page.close()
    if os.environ.get("VIEW_BENCH_DEBUG"):
        print(
            url,
            size,
            "frames",
            len(frames),
            "with node",
            sum(f[2] is not None for f in frames),
            "shots",
            len(shots),
            frames[:3],
            file=sys.stderr,
        )

    scene: list[float] = []
    pixels: list[float] = []
    centroids: list[tuple[float, np.ndarray]] = []
    # The frames' swap timestamps are on Chrome's own clock (not always the epoch): mapped to
    # the wall clock by the smallest delay between a swap and its frame reaching us, which
    # makes pose to pixels an estimate low by that delay (a few ms at most).
    if shots:
        offset = min(r - t for r, (t, _) in zip(received, shots, strict=True))
        shots = [(t + offset, data) for t, data in shots]
    for t, data in shots:
        image = Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")
        centre = cube_centroid(blue_mask(np.asarray(image, dtype=np.int32)))
        if centre is not None:
            centroids.append((t, centre))
    if os.environ.get("VIEW_BENCH_DEBUG") and shots:
        name = f"/tmp/view_shot_{size[0]}_{len(centroids)}.jpg"
        Path(name).write_bytes(base64.b64decode(shots[len(shots) // 2][1]))
        print(
            "centroids",
            len(centroids),
            [(round(t), c.round(1).tolist()) for t, c in centroids[:4]],
            "jumps",
            [round(j) for j in sender.jumps[:4]],
            "shots t",
            [round(t) for t, _ in shots[:4]],
            file=sys.stderr,
        )
    for k, t_jump in enumerate(sender.jumps):
        t_next = sender.jumps[k + 1] if k + 1 < len(sender.jumps) else t_jump + HOLD_S * 1000
        # Scene: the node within 5 mm of where it settles after the jump (the mapping may turn
        # the hand's 4 cm into another direction, never another length).
        after = [
            np.array(f[1:], dtype=float)
            for f in frames
            if t_jump <= f[0] < t_next and f[1] is not None
        ]
        times = [f[0] for f in frames if t_jump <= f[0] < t_next and f[1] is not None]
        before = [
            np.array(f[1:], dtype=float) for f in frames if f[0] < t_jump and f[1] is not None
        ]
        if before and after and np.linalg.norm(after[-1] - before[-1]) > JUMP_M / 2:
            i = next(i for i, p in enumerate(after) if np.linalg.norm(p - after[-1]) < 0.005)
            scene.append(times[i] - t_jump)
        # Pixels: the centroid past half-way from where it was to where it settles.
        c_before = [c for t, c in centroids if t < t_jump]  # frames come only on repaints
        c_after = [(t, c) for t, c in centroids if t_jump <= t < t_next]
        if c_before and c_after:  # on-demand rendering: one frame may be all there is
            old, new = c_before[-1], c_after[-1][1]
            shift = float(np.linalg.norm(new - old))
            if shift > 3:
                hit = next(t for t, c in c_after if np.linalg.norm(c - old) > shift / 2)
                pixels.append(hit - t_jump)
    return {"scene": scene, "pixels": pixels}


def stream_phase(
    browser: Any,
    urls: list[str],
    sender: Sender,
    tap: SceneTap | None,
    seconds: float,
    state_url: str | None,
    rest: Any = None,
) -> dict[str, float | list[float]]:
    """A 1 kHz stream with ``urls`` open: frames drawn per second (first page), arrival to
    scene message (ms, from ``tap``), missed control ticks (from ``state_url``).

    ``rest()``: where the blue cube rests before the stream (the ramp's origin in the scene),
    read just before it starts: the distance of a message's position from it says which pose
    of the ramp the message carries.
    """
    pages = []
    for url in urls:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.add_init_script(HOOK)
        page.goto(url)
        page.wait_for_selector("canvas", timeout=180_000)
        pages.append(page)
    time.sleep(5.0)  # the initial scene drawn
    before = httpx.get(state_url).json()["loop"] if state_url else None
    pages[0].evaluate("() => { window.__wandFrames = []; }")
    if tap is not None:
        tap.received.clear()
    origin = None if rest is None else np.asarray(rest(), dtype=float)
    t0 = time.time() * 1000.0
    done = threading.Event()
    failed: list[BaseException] = []

    def stream() -> None:
        try:
            sender.stream(seconds)
        except BaseException as exc:  # the top of the thread: raised below, in the caller's
            failed.append(exc)
        finally:
            done.set()

    threading.Thread(target=stream, daemon=True).start()
    while not done.is_set():
        pages[0].wait_for_timeout(100)
    if failed:  # no table from a stream that stopped part-way
        raise RuntimeError("the 1 kHz stream stopped") from failed[0]
    t1 = time.time() * 1000.0
    frames = pages[0].evaluate("() => window.__wandFrames")
    after = httpx.get(state_url).json()["loop"] if state_url else None
    for page in pages:
        page.close()
    drawn = [f for f in frames if t0 <= f[0] <= t1]
    out: dict[str, float | list[float]] = {"fps": len(drawn) / ((t1 - t0) / 1000.0)}
    if before is not None and after is not None:
        ticks = after["ticks"] - before["ticks"]
        out["missed"] = (after["missed_ticks"] - before["missed_ticks"]) / max(ticks, 1.0)
    if tap is not None and sender.stream_sent:
        sent = sender.stream_sent
        times = np.array([t for t, _ in sent])
        offsets = np.array([dy for _, dy in sent])
        latencies = []
        assert origin is not None, "the arrival needs the cube's rest position"
        for t_recv, position in tap.received:
            # The ramp is straight (the mapping turns it, keeps its length): the distance from
            # the rest position says which pose a message carries. (An earlier estimate took
            # the first message as carrying the last pose sent before it; a message is 10-20
            # poses late, so the origin was off by that and few messages matched: n=7.)
            travelled = float(np.linalg.norm(np.array(position, dtype=float) - origin))
            i = int(np.argmin(np.abs(offsets - travelled)))
            if abs(offsets[i] - travelled) < STREAM_STEP_M * 0.6 and times[i] <= t_recv:
                latencies.append(t_recv - times[i])
        out["arrival"] = latencies
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # 60, not the 30 the issue asks at least: the p95 of 30 is the second-slowest jump, one
    # slow frame on a shared machine away from a miss either way.
    parser.add_argument("--jumps", type=int, default=60)
    parser.add_argument("--stream-s", type=float, default=3.0)
    parser.add_argument(
        "--cast-width",
        type=int,
        default=CAST_WIDTH_PX,
        help="width of the screencast's frames, pixels (0: the window's size)",
    )
    args = parser.parse_args()
    load_before = os.getloadavg()
    port = free_port()
    api = f"http://127.0.0.1:{port}"
    rows: dict[Any, Any] = {}
    with tempfile.TemporaryDirectory() as tmp, chromium() as browser:
        serve = spawn_serve(port, Path(tmp) / "view.sqlite")
        bare = drawing = None
        try:
            wait_http(f"{api}/api/state", serve)
            state = httpx.get(f"{api}/api/state").json()
            start = state["start_hand"]
            wxyz = start["wxyz"]

            def serve_body(p: np.ndarray) -> dict[str, Any]:
                return {"t_s": 0.0, "frame": "world", "position_m": p.tolist(), "wxyz": wxyz}

            sender = Sender(
                f"ws://127.0.0.1:{port}/api/ws/pose", serve_body, np.array(start["position_m"])
            )
            time.sleep(1.0)
            # A trial running: the desired effector follows the hand (and is drawn).
            httpx.post(f"{api}/api/trial/start", json={}).raise_for_status()
            httpx.post(f"{api}/api/trial/force-start", json={})
            deadline = time.monotonic() + 30
            while httpx.get(f"{api}/api/state").json()["desired"] is None:
                assert time.monotonic() < deadline, "no desired effector"
                time.sleep(0.2)
            desired = httpx.get(f"{api}/api/state").json()["desired"]["position_m"]

            def bare_body(p: np.ndarray) -> dict[str, Any]:
                return {
                    "position_m": (p - np.array(start["position_m"]) + np.array(desired)).tolist()
                }

            bare = BareViser(tuple(desired))
            bare_sender = Sender(bare.ws_url, bare_body, np.array(start["position_m"]))
            # For information (the module's docstring): the bare page kept drawing.
            drawing = BareViser(tuple(desired), drawing=True)
            drawing_sender = Sender(drawing.ws_url, bare_body, np.array(start["position_m"]))
            for size in SIZES:
                key = f"{size[0]}x{size[1]}"
                rows[("serve", key)] = measure_jumps(
                    browser, f"{api}/participant", sender, size, args.jumps, args.cast_width
                )
                for name, page_server, page_sender in (
                    ("bare", bare, bare_sender),
                    ("drawing", drawing, drawing_sender),
                ):
                    rows[(name, key)] = measure_jumps(
                        browser,
                        page_server.url,
                        page_sender,
                        size,
                        args.jumps,
                        args.cast_width,
                        PARTICIPANT_PAGE_CSS,
                    )
            drawing_sender.close()
            drawing.close()
            drawing = None
            tap = SceneTap(f"ws://127.0.0.1:{port}/participant")
            rows["serve_stream"] = stream_phase(
                browser,
                [f"{api}/participant"],
                sender,
                tap,
                args.stream_s,
                f"{api}/api/state",
                rest=lambda: httpx.get(f"{api}/api/state").json()["desired"]["position_m"],
            )
            tap.close()
            bare_tap = SceneTap(bare.view_ws)
            rows["bare_stream"] = stream_phase(
                browser,
                [bare.url],
                bare_sender,
                bare_tap,
                args.stream_s,
                None,
                rest=lambda: np.array(bare.box.position),
            )
            bare_tap.close()
            # What the participant's page costs the control loop: the console alone, then with it.
            rows["console_only"] = stream_phase(
                browser, [f"{api}/"], sender, None, args.stream_s, f"{api}/api/state"
            )
            rows["console_participant"] = stream_phase(
                browser,
                [f"{api}/", f"{api}/participant"],
                sender,
                None,
                args.stream_s,
                f"{api}/api/state",
            )
            sender.close()
            bare_sender.close()
        finally:
            stop(serve)
            for server in (bare, drawing):
                if server is not None:
                    server.close()
    print_table(rows, args, load_before, os.getloadavg())
    return 0


def print_table(
    rows: dict[Any, Any],
    args: argparse.Namespace,
    load_before: tuple[float, ...],
    load_after: tuple[float, ...],
) -> None:
    cast = f"{args.cast_width} px wide" if args.cast_width else "at the window's size"
    print(
        f"\nbenchmarks/view.py: {args.jumps} jumps of {JUMP_M * 100:.0f} cm per size, "
        f"a {args.stream_s:g} s 1 kHz stream; Chromium (SwiftShader), screencast {cast}; "
        "load average "
        f"{load_before[0]:.2f} before, {load_after[0]:.2f} after (2 CPUs, shared)"
    )
    print(
        f"{'measure':<34}{'serve p50':>10}{'p95':>8}{'bare p50':>10}{'p95':>8}"
        f"{'ratio p50':>10}{'p95':>7}  goal"
    )

    def jump_rows(baseline: str, goal: bool) -> None:
        """Pose to scene and to pixels per size, serve against ``baseline``'s rows."""
        for size in SIZES:
            key = f"{size[0]}x{size[1]}"
            for what, label in (("scene", "pose to scene"), ("pixels", "pose to pixels")):
                s, b = rows[("serve", key)][what], rows[(baseline, key)][what]
                s50, s95 = percentile(s, 50), percentile(s, 95)
                b50, b95 = percentile(b, 50), percentile(b, 95)
                r50, r95 = s50 / b50, s95 / b95
                verdict = ""
                if goal:
                    met = r50 <= SCENE_GOAL_RATIO and r95 <= SCENE_GOAL_RATIO
                    verdict = f"  <= {SCENE_GOAL_RATIO}x {'met' if met else 'NOT met'}"
                print(
                    f"{label + ' ' + key + f' (n={len(s)}/{len(b)})':<34}"
                    f"{s50:>8.0f}ms{s95:>6.0f}ms{b50:>8.0f}ms{b95:>6.0f}ms"
                    f"{r50:>9.2f}x{r95:>6.2f}x{verdict}"
                )

    jump_rows("bare", goal=True)
    print("for information, not the goals: against the bare page that kept drawing (a box moved")
    print("beside the cube at the viewer's rate, as the arm moves on the participant's page)")
    jump_rows("drawing", goal=False)
    s, b = rows["serve_stream"], rows["bare_stream"]
    print(
        f"{'frames drawn / s, 1 kHz stream':<34}{s['fps']:>10.1f}{'':>8}{b['fps']:>10.1f}"
        f"{'':>8}{s['fps'] / max(b['fps'], 1e-9):>9.2f}x"
    )
    sa, ba = s.get("arrival", []), b.get("arrival", [])
    p99 = percentile(sa, 99)
    print(
        f"{'arrival to scene msg (n=' + str(len(sa)) + ')':<34}{percentile(sa, 50):>8.1f}ms"
        f"{percentile(sa, 95):>6.1f}ms{percentile(ba, 50):>8.1f}ms{percentile(ba, 95):>6.1f}ms"
        f"   p99 {p99:.1f} ms (bare {percentile(ba, 99):.1f})  < {ARRIVAL_GOAL_MS:g} ms "
        f"{'met' if p99 < ARRIVAL_GOAL_MS else 'NOT met'}"
    )
    c, cp = rows["console_only"], rows["console_participant"]
    print(
        f"{'missed ticks, 1 kHz stream':<34}console page alone {c['missed'] * 100:.2f} %, "
        f"with the participant's page {cp['missed'] * 100:.2f} % "
        f"(serve stream with the participant page alone {s['missed'] * 100:.2f} %)"
    )


if __name__ == "__main__":
    raise SystemExit(main())
