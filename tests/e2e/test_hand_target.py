"""A scripted hand that follows ``/api/state``'s ``hand_target`` reaches the targets, in both
modes, against a real ``serve``: the hint is the hand pose for the mapping as anchored now (a
trial anchored 2 cm and 8 deg off the nominal start, then a re-anchor), not the nominal one.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest

from tests.e2e.test_serve import WAIT_S, HandStreamer, pose_of, state, wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def api(serve: Any) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=serve.api_url, timeout=10.0) as client:
        yield client


def follow_hand_target(api: httpx.Client, hand: HandStreamer, targets: int) -> dict[str, Any]:
    """Move the streamed hand to ``hand_target`` as it is now, every poll, until ``targets``
    more targets are reached; the last state."""
    reached = state(api)["targets_reached"]

    def done(s: dict[str, Any]) -> bool:
        if s["hand_target"] is not None:
            hand.set(pose_of(s["hand_target"]))
        return bool(s["targets_reached"] >= reached + targets)

    return wait_for(api, f"{targets} targets reached following hand_target", done)


@pytest.mark.parametrize("mode", ["direct", "wand"])
def test_a_hand_that_follows_hand_target_reaches_the_targets(
    serve: Any, api: httpx.Client, mode: str
) -> None:
    s = state(api)
    if s["trial_running"] or s["state"] == "waiting_for_start":
        assert api.post("/api/trial/stop").status_code == 200
    assert api.put("/api/mode", json={"mode": mode}).status_code == 200
    # The hand within the start tolerance but 2 cm and 8 deg off the nominal start: the trial
    # anchors there, so the nominal hand targets are off by about that much.
    off = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.radians(8.0)])), np.array([0.0, 0.02, 0.0]))
    start = pose_of(s["start_hand"]) * off
    hand = HandStreamer(serve.ws_url, start)
    try:
        wait_for(api, "the hand at the start", lambda s: s["hand_at_start"])
        started = api.post("/api/trial/start", json={"practice": True, "mode": mode})
        assert started.status_code == 200, started.text
        s = wait_for(api, "the trial to begin", lambda s: s["state"] == "target_active")
        assert s["practice"] and s["mode"] == mode
        hint, nominal = pose_of(s["hand_target"]), pose_of(s["hand_target_nominal"])
        apart = float(np.linalg.norm(hint.translation - nominal.translation))
        assert apart > 0.01, "the hint is the anchored hand target, not the nominal one"
        s = follow_hand_target(api, hand, 2)
        # A re-anchor (the clutch) moves the hand target with the mapping: still reached.
        assert api.post("/api/reanchor").status_code == 200
        s = follow_hand_target(api, hand, 1)
        assert s["targets_reached"] >= 3 and s["mode"] == mode
        assert hand.errors == [], "every streamed pose was acknowledged"
    finally:
        hand.close()
        api.post("/api/trial/stop")
    rows = httpx.get(f"{serve.api_url}/api/state", timeout=WAIT_S).json()
    assert rows["last_trial"]["practice"] is True and rows["last_trial"]["targets_reached"] >= 3
