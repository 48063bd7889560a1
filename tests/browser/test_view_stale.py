"""A real ``serve`` and Debian's Chromium: a view that stops being updated says "view stale"
over the scene within about 0.5 s, and the words go away when updates come back.

The serve process is frozen with SIGSTOP (its drawing thread, viser and the API all stop, the
way a dead drawing thread stops the scene while the socket stays open) and resumed with
SIGCONT. Screenshots go to ``test-output/browser/``.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.browser.test_browser import OUTPUT, WAIT_S, chromium_context
from tests.conftest import ServeProcess, start_serve

pytestmark = pytest.mark.browser

STALE = ".wand-view-stale"


@pytest.fixture
def serve_proc(tmp_path: Path) -> Iterator[ServeProcess]:
    process = start_serve(tmp_path)
    try:
        yield process
    finally:
        if process.process.poll() is None:
            process.process.send_signal(signal.SIGCONT)
        process.stop()


def _visibility(page: Any) -> str:
    result: str = page.evaluate(
        "() => { const e = document.querySelector('.wand-view-stale');"
        " return e ? getComputedStyle(e).visibility : 'absent'; }"
    )
    return result


def _wait_visibility(page: Any, wanted: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _visibility(page) == wanted:
            return True
        time.sleep(0.05)
    return _visibility(page) == wanted


#: Times (the page's clock, ms) of each heartbeat (a new overlay element) and of each time the
#: overlay turned visible (its animation started, after its delay): what the page itself saw.
WATCH_JS = """() => {
  window.__beats = []; window.__shown = []; let last = null;
  new MutationObserver(() => {
    const e = document.querySelector('.wand-view-stale');
    if (e && e !== last) { last = e; window.__beats.push(performance.now()); }
  }).observe(document.body, {childList: true, subtree: true});
  document.addEventListener('animationstart', (ev) => {
    if (ev.animationName === 'wand-view-stale') window.__shown.push(performance.now());
  }, true);
}"""


@pytest.mark.parametrize("which", ["console", "participant"])
def test_a_frozen_view_says_view_stale_over_the_scene(
    serve_proc: ServeProcess, tmp_path: Path, which: str
) -> None:
    """Both pages: the participant's hides everything of viser's but the scene and its
    overlays, and hid this one too (its scene froze with no word when serve stopped)."""
    OUTPUT.mkdir(parents=True, exist_ok=True)
    url = serve_proc.viser_url if which == "console" else serve_proc.participant_url
    with chromium_context(tmp_path / "chromium-profile") as context:
        page = context.new_page()
        page.goto(url)
        page.wait_for_selector(STALE, state="attached", timeout=WAIT_S * 1000)
        page.evaluate(WATCH_JS)
        # Updated: the heartbeat keeps the words hidden (they may show for a moment while
        # the page loads, before the first heartbeat arrives).
        assert _wait_visibility(page, "hidden", WAIT_S), _visibility(page)
        page.screenshot(path=str(OUTPUT / f"view_live_{which}.png"))
        time.sleep(1.0)
        # Stays hidden while updates come (on a loaded machine serve may really stall for
        # half a second, which the overlay then rightly shows, for that moment only).
        assert _wait_visibility(page, "hidden", 2.0), _visibility(page)

        serve_proc.process.send_signal(signal.SIGSTOP)
        try:
            assert _wait_visibility(page, "visible", 10.0)
            page.screenshot(path=str(OUTPUT / f"view_stale_{which}.png"))
            box = page.locator(f"{STALE} span").bounding_box()
            text = page.locator(f"{STALE} span").inner_text()
        finally:
            serve_proc.process.send_signal(signal.SIGCONT)
        assert "view stale" in text
        # Over the scene (left of the panel), not inside the panel.
        assert box is not None and box["x"] < 900, box
        # Not before 0.5 s without updates: from the last heartbeat the page received (on a
        # loaded machine serve may have stalled before it was frozen, so the time since the
        # freeze can be shorter; the page's own clock says what it saw).
        beats, shown = page.evaluate("() => [window.__beats, window.__shown]")
        assert beats and shown, (beats, shown)
        last_beat = max(b for b in beats if b <= shown[-1])
        assert 450.0 <= shown[-1] - last_beat <= 1500.0, (shown[-1], last_beat)
        print(f"overlay shown {shown[-1] - last_beat:.0f} ms after the last heartbeat")

        assert _wait_visibility(page, "hidden", WAIT_S), "updates came back"


def _blank_share(png: Path) -> float:
    """The share of a screenshot's pixels that are white (the page's background: no scene)."""
    from PIL import Image

    rgb = np.asarray(Image.open(png).convert("RGB"))
    return float((rgb.min(axis=2) > 250).mean())


def test_the_participants_page_comes_back_by_itself_after_a_crash_and_restart(
    tmp_path: Path,
) -> None:
    """serve killed mid-session and started again with its console token (--token-file): the
    participant's screen says "view stale", then shows the scene again without anyone touching
    it (its link's token is derived from the console's; it was new at every start, and the
    screen stayed frozen until someone opened the new link)."""
    token_file = tmp_path / "console.token"
    token_file.write_text("a-lab-token-kept-between-starts\n")
    first = start_serve(tmp_path, "--token-file", str(token_file))
    second = None
    try:
        with chromium_context(tmp_path / "chromium-profile") as context:
            page = context.new_page()
            page.goto(first.participant_url)
            page.wait_for_selector(STALE, state="attached", timeout=WAIT_S * 1000)
            assert _wait_visibility(page, "hidden", WAIT_S), _visibility(page)
            page.screenshot(path=str(OUTPUT / "participant_before_kill.png"))
            first.process.send_signal(signal.SIGKILL)
            first.process.wait(timeout=30)
            assert _wait_visibility(page, "visible", 10.0)
            second = start_serve(tmp_path, "--token-file", str(token_file), api_port=first.api_port)
            assert second.participant_url == first.participant_url
            assert _wait_visibility(page, "hidden", 60.0), "the page did not come back"
            shot = OUTPUT / "participant_after_restart.png"
            deadline = time.monotonic() + 20.0
            page.screenshot(path=str(shot))
            while _blank_share(shot) >= 0.9 and time.monotonic() < deadline:
                time.sleep(0.5)  # the scene arrives with the page's first messages
                page.screenshot(path=str(shot))
            assert _blank_share(shot) < 0.9, "the scene is not drawn after the restart"
    finally:
        first.stop()
        if second is not None:
            second.stop()
