"""The panel's "Use participant" in Debian's Chromium against a real ``serve``: choosing a
participant shows their progress from the database and asks before switching; one chosen
there continues where the database says, switching away and back keeps the place, and the
panel shows the next step.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.data.storage import Recorder, Store
from app.experiment.protocol import Protocol
from tests.browser.test_browser import OUTPUT, WAIT_S, chromium_context
from tests.conftest import ServeProcess, start_serve
from tests.conftest import wait_for as shared_wait_for

pytestmark = pytest.mark.browser


_wait_for = functools.partial(shared_wait_for, timeout_s=WAIT_S)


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


def _use_participant(page: Any, label: str, current: str, confirm: bool = True) -> None:
    """Type ``label`` in the Participant tab, ask for it, and answer the confirmation."""
    page.get_by_role("tab", name="Participant").click()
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
    answer = f"Switch to {label}" if confirm else f"Stay with {current}"
    page.get_by_role("button", name=answer).click()


def test_the_panel_continues_a_participant_where_the_database_says(
    served: tuple[ServeProcess, Path], tmp_path: Path
) -> None:
    serve, db = served
    state: Callable[[], dict[str, Any]] = lambda: httpx.get(  # noqa: E731
        f"{serve.api_url}/api/state", timeout=10
    ).json()
    spec = Protocol.for_participant(4).trials[3]
    shown = f"Next step: {spec.mode.value} trial {spec.number} of 7"
    OUTPUT.mkdir(parents=True, exist_ok=True)
    with chromium_context(tmp_path / "chromium-profile") as context:
        page = context.new_page()
        page.goto(serve.viser_url)
        page.get_by_role("button", name="EMERGENCY STOP").wait_for(timeout=WAIT_S * 1000)
        # The panel asks first, with the participant's progress read from the database; a
        # "stay" switches nothing.
        _use_participant(page, "P05", "P01", confirm=False)
        progress = "P05: 3 of 14 trials done, next: direct trial 4 of 7, feedback removed"
        page.get_by_text(progress).first.wait_for(timeout=WAIT_S * 1000)
        assert state()["participant"] == "P01"
        _use_participant(page, "P05", "P01")
        assert _wait_for(lambda: state()["participant"] == "P05"), state()
        assert state()["step_index"] == 3
        page.get_by_role("tab", name="Trial").click()
        page.get_by_text(shown).wait_for(timeout=WAIT_S * 1000)
        page.screenshot(path=str(OUTPUT / "panel_participant_resumed.png"))

        _use_participant(page, "P01", "P05")
        assert _wait_for(lambda: state()["participant"] == "P01")
        assert state()["step_index"] == 0
        _use_participant(page, "P05", "P01")
        assert _wait_for(lambda: state()["participant"] == "P05")
        assert state()["step_index"] == 3
    serve.stop()
    with Store(db) as store:
        assert sorted(p.label for p in store.participants()) == ["P01", "P05"]
        assert len(store.trials()) == 3  # switching recorded no trial
