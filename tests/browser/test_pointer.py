"""The phone or headset pointer page in Chromium against a real ``serve --tls --token``.

Chromium's device orientation comes from the DevTools protocol's override
(``DeviceOrientation.setDeviceOrientationOverride``), as a phone's sensors would give it.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import re
import ssl
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pinocchio as pin
import pytest
import websockets

from app.experiment.frames import se3_from_position_wxyz
from tests.browser.test_browser import WAIT_S, chromium_context
from tests.conftest import require, wait_for

pytestmark = pytest.mark.browser


def _pose(state_pose: dict[str, list[float]]) -> pin.SE3:
    return se3_from_position_wxyz(state_pose["position_m"], state_pose["wxyz"])


def _angle_deg(a: pin.SE3, b: pin.SE3) -> float:
    return math.degrees(float(np.linalg.norm(pin.log3(a.rotation.T @ b.rotation))))


def test_the_pointer_page_streams_the_device_orientation_as_the_hand(
    serve_factory: Callable[..., Any], tmp_path: Path
) -> None:
    serve = serve_factory("--tls", "--token")
    pointer_url = re.search(r"^pointer:\s+(\S+)", serve.output(), re.MULTILINE).group(1)  # type: ignore[union-attr]
    assert pointer_url.startswith(f"https://127.0.0.1:{serve.api_port}/pointer?token=")
    pointer_token = pointer_url.split("token=", 1)[1]
    api = serve.api_url
    # The certificate served is the one whose fingerprint serve printed.
    printed = re.search(r"SHA-256 ([0-9A-F:]+)", serve.output()).group(1)  # type: ignore[union-attr]
    der = ssl.PEM_cert_to_DER_cert(ssl.get_server_certificate(("127.0.0.1", serve.api_port)))
    assert hashlib.sha256(der).digest().hex(":").upper() == printed
    # The pointer's token opens the page, its settings and the pose stream, nothing else.
    pointer = {"Authorization": f"Bearer {pointer_token}"}
    with httpx.Client(base_url=api, verify=False, timeout=5) as client:
        assert client.get("/api/pointer", headers=pointer).status_code == 200
        assert client.get("/api/pointer").status_code == 401
        assert client.get("/api/state", headers=pointer).status_code == 403
        assert client.post("/api/trial/start", json={}, headers=pointer).status_code == 403
        assert client.get("/", headers=pointer).status_code == 403
        state = client.get("/api/state", headers=serve.auth).json()
        start = _pose(state["start_hand"])
        r = client.post(
            "/api/trial/start",
            json={"force": True, "mode": "wand", "practice": True},
            headers=serve.auth,
        )
        assert r.status_code == 200, r.text

        def state_now() -> dict[str, Any]:
            return client.get("/api/state", headers=serve.auth).json()

        with chromium_context(tmp_path / "profile", ignore_https_errors=True) as context:
            page = context.new_page()
            cdp = context.new_cdp_session(page)

            def orient(alpha: float, beta: float = 0.0, gamma: float = 0.0) -> None:
                cdp.send(
                    "DeviceOrientation.setDeviceOrientationOverride",
                    {"alpha": alpha, "beta": beta, "gamma": gamma},
                )

            orient(0.0)
            page.goto(pointer_url)
            assert "token=" not in page.url  # moved into the cookie
            assert wait_for(
                lambda: page.evaluate(
                    "document.getElementById('connection').textContent === 'connected'"
                ),
                WAIT_S,
            )
            assert page.evaluate("window.isSecureContext") is True
            assert wait_for(
                lambda: page.evaluate(
                    "document.getElementById('orientation').textContent.startsWith('0.0, 0.0, 0.0')"
                ),
                WAIT_S,
            )
            # Nothing is sent before the hold button is pressed.
            assert state_now()["hand_source"] is None
            box = page.locator("#hold").bounding_box()
            assert box is not None
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.mouse.down()
            assert wait_for(lambda: state_now()["hand_source"] == "pointer", WAIT_S)
            hand = _pose(state_now()["hand"])
            assert _angle_deg(hand, start) < 0.01
            np.testing.assert_allclose(hand.translation, start.translation, atol=1e-9)
            desired0 = np.array(state_now()["desired"]["position_m"])
            # Turning the device 20 deg about its screen's normal turns the hand 20 deg about
            # its z axis; in Wand mode the effector swings on the stick.
            orient(20.0)
            expected = start * pin.SE3(pin.utils.rotate("z", math.radians(20)), np.zeros(3))
            assert wait_for(lambda: _angle_deg(_pose(state_now()["hand"]), expected) < 0.05, 10)
            assert _angle_deg(_pose(state_now()["hand"]), start) == pytest.approx(20, abs=0.05)
            assert wait_for(
                lambda: (
                    np.linalg.norm(np.array(state_now()["desired"]["position_m"]) - desired0) > 0.05
                ),
                10,
            )
            # The round-trip time is shown on the page.
            assert wait_for(
                lambda: page.evaluate(
                    "/^[0-9]+\\.[0-9] ms/.test(document.getElementById('rtt').textContent)"
                ),
                WAIT_S,
            )
            # One source at a time: another stream is refused while the pointer drives.
            pose = {"t_s": 0.0, "position_m": start.translation.tolist(), "wxyz": [1, 0, 0, 0]}
            refused = client.post("/api/pose", json=pose, headers=serve.auth)
            assert refused.status_code == 409 and "pointer" in refused.json()["detail"]
            # A 90 deg jump of the device is held by the jump guard, then followed with a
            # re-anchor: the desired effector does not jump with it.
            desired1 = np.array(state_now()["desired"]["position_m"])
            orient(110.0)
            turned = start * pin.SE3(pin.utils.rotate("z", math.radians(110)), np.zeros(3))
            assert wait_for(lambda: _angle_deg(_pose(state_now()["hand"]), turned) < 0.05, 10)
            desired2 = np.array(state_now()["desired"]["position_m"])
            assert np.linalg.norm(desired2 - desired1) < 0.01
            # Release: nothing is sent any more, the input is lost and the arm rests.
            page.mouse.up()
            assert wait_for(lambda: state_now()["input_lost"], WAIT_S)
            assert state_now()["watchdog_tripped"] is True
            # The experimenter gives the hand to another input: the person holding the
            # device reads why nothing moves in plain words (it read the console's "PUT
            # /api/hand-source"); the console's words stay in the answer's tooltip.
            given = client.put("/api/hand-source", json={"source": "script"}, headers=serve.auth)
            assert given.status_code == 200, given.text
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.mouse.down()
            assert wait_for(
                lambda: "another input drives it" in page.inner_text("#answer"), WAIT_S
            ), page.inner_text("#answer")
            answer = page.locator("#answer")
            assert "/api/" not in answer.inner_text()
            assert (answer.get_attribute("title") or "").startswith("409: ")
            page.mouse.up()
            assert state_now()["hand_source"] == "script"

    # The pointer's token streams as "pointer" only: it cannot pose as another source.
    message = {"seq": 1, "t_s": 0.0, "source": "natnet", **pose}
    ack = asyncio.run(_one_tls_ack(serve.ws_url, pointer_token, message))
    assert ack["ok"] is False and ack["status"] == 403


async def _one_tls_ack(url: str, token: str, message: dict[str, Any]) -> dict[str, Any]:
    """One message over ``wss://`` and its ack, with websockets' asyncio client.

    Not its sync client: over TLS, about 1 connection in 550 of that client waited for a
    handshake response that serve had sent (12 of 6573 in a loop against serve --tls, 3 s
    timeouts; 0 of 13494 with the asyncio client, 0 of 22467 with the sync client without
    TLS). This test failed that way twice.
    """
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    headers = {"Authorization": f"Bearer {token}"}
    async with websockets.connect(url, ssl=ctx, additional_headers=headers) as ws:
        await ws.send(json.dumps(message))
        ack: dict[str, Any] = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
        return ack


#: Meta's Immersive Web Emulation Runtime from npm (tests/browser/xr; `make xr-emulator`).
XR_RUNTIME = Path(__file__).parent / "xr" / "node_modules" / "iwer" / "build" / "iwer.min.js"


def test_a_webxr_controller_drives_the_hand_while_its_trigger_is_held(
    serve_factory: Callable[..., Any], tmp_path: Path
) -> None:
    require(XR_RUNTIME.is_file(), "the emulated WebXR runtime is not installed (make xr-emulator)")
    serve = serve_factory()  # loopback HTTP is a secure context too
    api = serve.api_url
    with httpx.Client(base_url=api, timeout=5) as client:

        def state_now() -> dict[str, Any]:
            return client.get("/api/state").json()

        start = _pose(state_now()["start_hand"])
        r = client.post("/api/trial/start", json={"force": True, "mode": "wand", "practice": True})
        assert r.status_code == 200, r.text
        with chromium_context(tmp_path / "profile") as context:
            context.add_init_script(path=str(XR_RUNTIME))
            context.add_init_script(
                script="window.__xr = new IWER.XRDevice(IWER.metaQuest3);"
                "window.__xr.installRuntime({ forceInstall: true });"
            )
            page = context.new_page()
            page.goto(f"{api}/pointer")
            page.locator("#xr").wait_for(state="visible", timeout=WAIT_S * 1000)
            page.click("#xr")
            page.get_by_text("in VR: hold the trigger to move").wait_for(timeout=WAIT_S * 1000)

            def controller(position: tuple[float, float, float], xyzw: Any, trigger: float) -> None:
                page.evaluate(
                    """([p, q, trigger]) => {
                        const c = window.__xr.controllers.right;
                        c.position.set(p[0], p[1], p[2]);
                        c.quaternion.set(q[0], q[1], q[2], q[3]);
                        c.updateButtonValue("trigger", trigger);
                    }""",
                    [list(position), list(xyzw), trigger],
                )

            # Nothing is sent until the trigger is pressed.
            controller((0.1, 1.2, -0.3), (0, 0, 0, 1), 0.0)
            page.wait_for_timeout(300)
            assert state_now()["hand_source"] is None
            controller((0.1, 1.2, -0.3), (0, 0, 0, 1), 1.0)
            assert wait_for(lambda: state_now()["hand_source"] == "pointer", WAIT_S)
            hand = _pose(state_now()["hand"])
            np.testing.assert_allclose(hand.translation, start.translation, atol=1e-6)
            assert _angle_deg(hand, start) < 0.01
            # 2 cm right, 3 cm up, 4 cm away from the user (WebXR's right-up-back) is 4 cm
            # forward, 2 cm right (-y) and 3 cm up in W.
            controller((0.12, 1.23, -0.34), (0, 0, 0, 1), 1.0)
            moved = start.translation + np.array([0.04, -0.02, 0.03])

            def hand_now() -> pin.SE3:
                return _pose(state_now()["hand"])

            assert wait_for(lambda: np.linalg.norm(hand_now().translation - moved) < 1e-4, 10), (
                hand_now(),
                moved,
            )
            assert _angle_deg(hand_now(), start) < 0.05
            # 20 deg about WebXR's up is 20 deg about W's z (the grip point, off the
            # controller's origin, swings with it).
            half = math.radians(20) / 2
            controller((0.12, 1.23, -0.34), (0, math.sin(half), 0, math.cos(half)), 1.0)
            turned = pin.utils.rotate("z", math.radians(20)) @ start.rotation
            assert wait_for(
                lambda: _angle_deg(hand_now(), pin.SE3(turned, np.zeros(3))) < 0.05, 10
            ), hand_now()
            # Release the trigger: the stream stops, the input is lost and the arm rests.
            controller((0.12, 1.23, -0.34), (0, math.sin(half), 0, math.cos(half)), 0.0)
            assert wait_for(lambda: state_now()["input_lost"], WAIT_S)
            page.get_by_text("in VR: hold the trigger to move").wait_for(timeout=WAIT_S * 1000)
