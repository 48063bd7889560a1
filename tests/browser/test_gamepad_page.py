"""The hybrid controls in Debian's Chromium against a real ``serve --token``: the gamepad page
(its buttons choose the mode, its axis slides the wand; the gamepad is the page's
``navigator.getGamepads()``, given a scripted pad since there is no device here), and the
console's mode control and wand length slider following it. A screenshot of the console with
the new controls goes to ``test-output/browser/hybrid_console.png``."""

from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.browser.test_browser import OUTPUT, WAIT_S, chromium_context
from tests.browser.test_console_panel import _shot
from tests.conftest import ServeProcess, start_serve
from tests.conftest import wait_for as shared_wait_for
from tests.e2e.test_serve import HandStreamer, pose_of

pytestmark = pytest.mark.browser

_wait_for = functools.partial(shared_wait_for, timeout_s=WAIT_S)
MS = WAIT_S * 1000

#: A standard-mapping pad the page reads through navigator.getGamepads().
_FAKE_PAD = """
window.__pad = {
  id: "scripted pad (standard)", index: 0, connected: true, mapping: "standard",
  axes: [0, 0, 0, 0],
  buttons: Array.from({length: 16}, () => ({pressed: false, touched: false, value: 0})),
};
navigator.getGamepads = () => [window.__pad, null, null, null];
"""


@pytest.fixture
def served(tmp_path: Path) -> Iterator[ServeProcess]:
    process = start_serve(tmp_path, "--token")
    try:
        yield process
    finally:
        process.stop()


def _mode_input(page: Any) -> list[list[Any]]:
    found: list[list[Any]] = page.evaluate(
        "() => [...document.querySelectorAll('input')]"
        ".filter(i => i.type !== 'hidden')"
        ".filter(i => ['Direct', 'Wand', 'Scaled', 'Velocity'].includes(i.value))"
        ".map(i => [i.value, i.disabled])"
    )
    return found


def _press(page: Any, button: int) -> None:
    page.evaluate(f"() => {{ window.__pad.buttons[{button}].pressed = true; }}")
    page.wait_for_timeout(300)  # a few animation frames see it held
    page.evaluate(f"() => {{ window.__pad.buttons[{button}].pressed = false; }}")


def test_the_gamepad_page_switches_modes_and_slides_the_wand(
    served: ServeProcess, tmp_path: Path
) -> None:
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)

    def state() -> dict[str, Any]:
        return dict(api.get("/api/state").json())

    OUTPUT.mkdir(parents=True, exist_ok=True)
    hand = HandStreamer(f"{served.ws_url}?token={served.token}", pose_of(state()["start_hand"]))
    try:
        r = api.post("/api/trial/start", json={"practice": True, "mode": "wand", "force": True})
        assert r.status_code == 200, r.text
        assert _wait_for(lambda: state()["trial_running"])
        with chromium_context(tmp_path / "chromium-profile") as context:
            console = context.new_page()
            console.set_default_timeout(MS)
            console.goto(served.console_url)
            console.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=MS)
            assert _wait_for(lambda: _mode_input(console) == [["Wand", False]])

            pad_page = context.new_page()
            pad_page.set_default_timeout(MS)
            pad_page.add_init_script(_FAKE_PAD)
            # The console's link, on the gamepad page: the token moves into the cookie.
            pad_page.goto(served.console_url.replace("/?", "/gamepad?"))
            pad_page.get_by_text("scripted pad (standard)").wait_for(timeout=MS)
            assert "token=" not in pad_page.url

            for button, mode in ((3, "velocity"), (2, "scaled"), (1, "wand")):
                _press(pad_page, button)
                assert _wait_for(lambda mode=mode: state()["mode"] == mode), state()
                label = mode.capitalize()
                assert _wait_for(lambda label=label: _mode_input(console) == [[label, False]])

            before = state()
            length0 = before["wand_length_target_m"]
            pad_page.evaluate("() => { window.__pad.axes[3] = -1.0; }")  # stick up: longer
            assert _wait_for(lambda: state()["wand_length_target_m"] > length0 + 0.1)
            pad_page.evaluate("() => { window.__pad.axes[3] = 0.0; }")
            pad_page.wait_for_timeout(500)
            target = state()["wand_length_target_m"]
            s = state()
            assert _wait_for(lambda: abs(state()["wand_length_m"] - target) < 1e-6), (
                target,
                state()["wand_length_m"],
            )
            assert s["mode"] == "wand" and s["trial_running"]

            # The console's slider shows the length set (to its 1 cm step): viser's slider
            # has a text box beside it.
            def slider_shows(length: float) -> bool:
                values: list[str] = console.evaluate(
                    "() => [...document.querySelectorAll('input')]"
                    ".filter(i => i.type === 'text').map(i => i.value)"
                )
                numbers = [float(v) for v in values if v.replace(".", "", 1).isdigit()]
                return any(abs(v - length) < 0.006 for v in numbers)

            assert _wait_for(lambda: slider_shows(target))
            console.bring_to_front()
            shot = _shot(console, "hybrid_console.png")
            assert shot.stat().st_size > 10_000
            # The mode control open: the four modes, the current one selected.
            mode_box = console.locator("input:not([type=hidden])[value='Wand']")
            mode_box.click()
            for label in ("Direct", "Scaled", "Velocity"):
                console.get_by_role("option", name=label).wait_for(timeout=MS)
            selected = console.get_by_role("option", name="Wand")
            assert selected.get_attribute("aria-selected") == "true"
            _shot(console, "hybrid_console_modes.png")
            console.keyboard.press("Escape")

    finally:
        hand.close()
        api.close()


def test_the_gamepad_page_shows_why_a_protocol_trial_refuses_it(
    served: ServeProcess, tmp_path: Path
) -> None:
    api = httpx.Client(base_url=served.api_url, headers=served.auth, timeout=10.0)
    try:
        assert api.post("/api/trial/start", json={"force": True}).status_code == 200
        with chromium_context(tmp_path / "chromium-profile") as context:
            page = context.new_page()
            page.set_default_timeout(MS)
            page.add_init_script(_FAKE_PAD)
            page.goto(served.console_url.replace("/?", "/gamepad?"))
            page.get_by_text("scripted pad (standard)").wait_for(timeout=MS)
            assert _wait_for(lambda: api.get("/api/state").json()["trial_running"])
            _press(page, 3)
            page.get_by_text("409: the mode is fixed by the protocol").wait_for(timeout=MS)
            page.evaluate("() => { window.__pad.axes[3] = -1.0; }")
            page.get_by_text("409: the wand length is fixed by the protocol").wait_for(timeout=MS)
            page.evaluate("() => { window.__pad.axes[3] = 0.0; }")
            s = api.get("/api/state").json()
            assert s["mode"] == "direct" and s["wand_length_target_m"] == 0.45
    finally:
        api.close()
