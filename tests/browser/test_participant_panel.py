"""The panel's "Use participant" in Debian's Chromium against a real ``serve``: a participant
chosen there continues where the database says, switching away and back keeps the place, and
the panel shows the next step.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.data.storage import Recorder, Store
from app.experiment.protocol import Protocol
from tests.browser.test_browser import CHROMIUM, CHROMIUM_ARGS, OUTPUT, WAIT_S, _require_chromium
from tests.conftest import ServeProcess, start_serve

pytestmark = pytest.mark.browser


def _wait_for(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[ServeProcess, Path]]:
    db = tmp_path / "study.sqlite"
    with Recorder(db) as rec:  # P05 completed the protocol's first three trials earlier
        pid = rec.ensure_participant("P05", 4)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        for i, spec in enumerate(Protocol.for_participant(4).trials[:3]):
            trial = rec.start_trial(sid, spec.mode, spec.number, spec.feedback, float(i))
            rec.end_trial(trial, i + 0.5, True)
        rec.end_session(sid)
    process = start_serve(tmp_path, "--db", str(db), "--participant", "P01")
    try:
        yield process, db
    finally:
        process.stop()


def _use_participant(page: Any, label: str, current: str) -> None:
    # viser's text inputs carry no name: the participant's is the one showing the current label.
    page.evaluate(
        "(current) => { for (const e of document.querySelectorAll('input')) {"
        " if (e.value === current) e.setAttribute('data-participant', ''); } }",
        current,
    )
    box = page.locator("input[data-participant]").first
    box.fill(label)
    box.press("Enter")
    page.get_by_role("button", name="Use participant (new or existing)").click()


def test_the_panel_continues_a_participant_where_the_database_says(
    served: tuple[ServeProcess, Path], tmp_path: Path
) -> None:
    _require_chromium()
    from playwright.sync_api import sync_playwright

    serve, db = served
    state: Callable[[], dict[str, Any]] = lambda: httpx.get(  # noqa: E731
        f"{serve.api_url}/api/state", timeout=10
    ).json()
    spec = Protocol.for_participant(4).trials[3]
    shown = f"Next step: {spec.mode.value} trial {spec.number} of 7"
    OUTPUT.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
        )
        try:
            page = context.new_page()
            page.goto(serve.viser_url)
            page.get_by_role("button", name="Use participant (new or existing)").wait_for(
                timeout=WAIT_S * 1000
            )
            _use_participant(page, "P05", "P01")
            assert _wait_for(lambda: state()["participant"] == "P05"), state()
            assert state()["step_index"] == 3
            page.get_by_text(shown).wait_for(timeout=WAIT_S * 1000)
            page.screenshot(path=str(OUTPUT / "panel_participant_resumed.png"))

            _use_participant(page, "P01", "P05")
            assert _wait_for(lambda: state()["participant"] == "P01")
            assert state()["step_index"] == 0
            _use_participant(page, "P05", "P01")
            assert _wait_for(lambda: state()["participant"] == "P05")
            assert state()["step_index"] == 3
        finally:
            context.close()
    serve.stop()
    with Store(db) as store:
        assert sorted(p.label for p in store.participants()) == ["P01", "P05"]
        assert len(store.trials()) == 3  # switching recorded no trial
