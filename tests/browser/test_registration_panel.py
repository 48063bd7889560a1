"""The console's Registration folder in Chromium against a real serve."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.browser.test_browser import OUTPUT, WAIT_S, chromium_context
from tests.conftest import wait_for

pytestmark = pytest.mark.browser


def test_the_registration_folder_drives_the_procedure(
    serve_factory: Callable[..., Any], tmp_path: Path
) -> None:
    serve = serve_factory()

    def registration() -> dict[str, Any]:
        return httpx.get(f"{serve.api_url}/api/registration", timeout=10).json()

    OUTPUT.mkdir(parents=True, exist_ok=True)
    with chromium_context(tmp_path / "chromium-profile") as context:
        page = context.new_page()
        page.goto(serve.viser_url)
        page.get_by_text("Registration", exact=True).click(timeout=WAIT_S * 1000)
        page.get_by_text("In force: none").wait_for(timeout=WAIT_S * 1000)
        # Recording before starting is refused, and the panel says why.
        page.get_by_role("button", name="Record point (tip on the effector)").click()
        page.get_by_text("no registration in progress").wait_for(timeout=WAIT_S * 1000)
        page.get_by_role("button", name="Start registration (moves the arm)").click()
        assert wait_for(lambda: registration()["procedure"] is not None, WAIT_S)
        assert registration()["procedure"]["poses"] == 6
        page.get_by_text("Pose 1 of 6").wait_for(timeout=WAIT_S * 1000)
        # No tracker runs here: recording at the pose is refused with the reason shown.
        assert wait_for(lambda: registration()["procedure"]["arm_settled"], 40)
        page.get_by_role("button", name="Refresh status").click()
        page.get_by_text("at the pose: hold the tip on the effector").wait_for(
            timeout=WAIT_S * 1000
        )
        page.get_by_role("button", name="Record point (tip on the effector)").click()
        page.get_by_text("no tracked frame of the tool").wait_for(timeout=WAIT_S * 1000)
        page.screenshot(path=str(OUTPUT / "panel_registration.png"))
        page.get_by_role("button", name="Cancel").click()
        assert wait_for(lambda: registration()["procedure"] is None, WAIT_S)
