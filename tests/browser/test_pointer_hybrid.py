"""The head-pointer case in Chromium against a real ``serve --tls --token``: the phone or
headset pointer page is the hand (its orientation from the DevTools override, as a phone's
sensors give it), its rotations swing the Wand's tip, and a longer wand set live over the API
(as the slider or the gamepad would) makes the same turn move the tip farther."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest

from app.experiment.frames import se3_from_position_wxyz
from tests.browser.test_browser import WAIT_S, chromium_context
from tests.conftest import wait_for

pytestmark = pytest.mark.browser


def _pose(state_pose: dict[str, list[float]]) -> pin.SE3:
    return se3_from_position_wxyz(state_pose["position_m"], state_pose["wxyz"])


def _angle_deg(a: pin.SE3, b: pin.SE3) -> float:
    return math.degrees(float(np.linalg.norm(pin.log3(a.rotation.T @ b.rotation))))


def test_the_pointers_rotations_swing_a_wand_whose_length_changes_live(
    serve_factory: Callable[..., Any], tmp_path: Path
) -> None:
    serve = serve_factory("--tls", "--token", "--wand-length-rate-m-s", "0.25")
    found = re.search(r"^pointer:\s+(\S+)", serve.output(), re.MULTILINE)
    assert found is not None
    pointer_url = found.group(1)
    with httpx.Client(base_url=serve.api_url, verify=False, timeout=5) as client:

        def state() -> dict[str, Any]:
            return dict(client.get("/api/state", headers=serve.auth).json())

        start = _pose(state()["start_hand"])
        r = client.post(
            "/api/trial/start",
            json={"force": True, "mode": "wand", "practice": True},
            headers=serve.auth,
        )
        assert r.status_code == 200, r.text
        with chromium_context(tmp_path / "profile", ignore_https_errors=True) as context:
            page = context.new_page()
            cdp = context.new_cdp_session(page)

            def orient(alpha: float) -> None:
                cdp.send(
                    "DeviceOrientation.setDeviceOrientationOverride",
                    {"alpha": alpha, "beta": 0.0, "gamma": 0.0},
                )

            orient(0.0)
            page.goto(pointer_url)
            assert wait_for(
                lambda: page.evaluate(
                    "document.getElementById('connection').textContent === 'connected'"
                ),
                WAIT_S,
            )
            box = page.locator("#hold").bounding_box()
            assert box is not None
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.mouse.down()
            assert wait_for(lambda: state()["hand_source"] == "pointer", WAIT_S)
            assert wait_for(lambda: not state()["awaiting_hand"], WAIT_S)

            def swing(alpha_from: float, alpha_to: float) -> float:
                """How far the tip moves when the device turns from one heading to another,
                a degree every 50 ms (a stall of the stream on this loaded machine trips the
                watchdog, and the next pose re-anchors: a turn made at once could be lost)."""
                orient(alpha_from)
                turned = start * pin.SE3(
                    pin.utils.rotate("z", math.radians(alpha_from)), np.zeros(3)
                )
                assert wait_for(lambda: _angle_deg(_pose(state()["hand"]), turned) < 0.05, 10)
                before = np.array(state()["desired"]["position_m"])
                step = 1.0 if alpha_to > alpha_from else -1.0
                for k in range(1, int(abs(alpha_to - alpha_from)) + 1):
                    orient(alpha_from + step * k)
                    page.wait_for_timeout(50)
                turned = start * pin.SE3(pin.utils.rotate("z", math.radians(alpha_to)), np.zeros(3))
                assert wait_for(lambda: _angle_deg(_pose(state()["hand"]), turned) < 0.05, 10)
                return float(np.linalg.norm(np.array(state()["desired"]["position_m"]) - before))

            def lever() -> float:
                """The tip's distance from the hand's z axis (the axis the device turns about)."""
                s = state()
                r = (_pose(s["hand"]).inverse() * _pose(s["desired"])).translation
                return float(np.linalg.norm(r[:2]))

            # (The forced start anchors the wand on the robot where it is: about 45 cm.)
            length0 = state()["wand_length_m"]
            assert 0.3 < length0 < 0.6
            lever0 = lever()
            # The chord 2 L sin(10 deg) (exact in the mapping's tests; a re-anchor after a
            # stall may lose a degree here).
            assert swing(0.0, 20.0) == pytest.approx(
                2 * lever0 * math.sin(math.radians(10)), rel=0.15
            )
            # A longer wand, set while the pointer streams: the tip slides out to 0.7 m.
            r = client.put("/api/wand-length", json={"length_m": 0.7}, headers=serve.auth)
            assert r.status_code == 200, r.text
            assert wait_for(lambda: abs(state()["wand_length_m"] - 0.7) < 1e-9, WAIT_S)
            s = state()
            tip = np.linalg.norm(_pose(s["desired"]).translation - _pose(s["hand"]).translation)
            assert tip == pytest.approx(0.7, abs=1e-6)
            # The same 20 deg turn now moves the tip on the longer lever.
            # (the tip slid along the stick: the lever grew with the length)
            lever1 = lever()
            assert lever1 == pytest.approx(lever0 * 0.7 / length0, rel=1e-3)
            assert swing(20.0, 0.0) == pytest.approx(
                2 * lever1 * math.sin(math.radians(10)), rel=0.15
            )
            page.mouse.up()
            assert wait_for(lambda: state()["input_lost"], WAIT_S)
