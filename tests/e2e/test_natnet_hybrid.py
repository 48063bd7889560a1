"""The velocity mode fed by Motive: ``serve --input natnet --mode velocity`` against a simulated
Motive in this process (loopback UDP only). A tracked hand held off its anchor moves the
effector at the mode's rate; when the frames stop, the effector stops."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import httpx
import numpy as np
import pytest

from app.experiment.frames import se3_from_position_wxyz
from app.inputs import motive_sim as ms

pytestmark = pytest.mark.e2e


class MotiveHand:
    """Streams the rigid body "hand" (id 7) at ~100 Hz at a settable world position (the
    tracker frame is unregistered, so it is W; Motive is Y-up: W (x, y, z) is Motive (x, z, -y))."""

    def __init__(self, sim: ms.MotiveSim, world_m: np.ndarray) -> None:
        self.sim = sim
        self.world_m = np.array(world_m, dtype=np.float64)
        self.sending = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set():
            if self.sending:
                n += 1
                x, y, z = self.world_m.tolist()
                body = ms.RigidBodySample(7, (x, z, -y))
                self.sim.send(ms.frame_of_data(n, [body], stamps=(n, n + 1, n + 2)))
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def test_motive_drives_the_velocity_mode(serve_factory: Callable[..., Any]) -> None:
    with ms.MotiveSim([ms.RigidBodyModel("hand", 7)]) as sim:
        host, port = sim.address
        serve = serve_factory(
            "--input", "natnet", "--natnet-server", host, "--natnet-port", str(port),
            "--natnet-local", "127.0.0.1", "--rigid-body", "hand", "--mode", "velocity",
        )  # fmt: skip
        api = httpx.Client(base_url=serve.api_url, timeout=5)

        def state() -> dict[str, Any]:
            return dict(api.get("/api/state").json())

        def desired() -> np.ndarray:
            return np.array(state()["desired"]["position_m"])

        start = np.array(state()["start_hand"]["position_m"])
        hand = MotiveHand(sim, start)
        try:
            deadline = time.monotonic() + 10
            while state()["hand"] is None and time.monotonic() < deadline:
                time.sleep(0.05)
            r = api.post("/api/trial/start", json={"practice": True, "force": True})
            assert r.status_code == 200 and r.json()["mode"] == "velocity", r.text
            deadline = time.monotonic() + 10
            while not state()["trial_running"] and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)
            rest = desired()
            time.sleep(0.3)
            np.testing.assert_allclose(desired(), rest, atol=1e-9)  # at its anchor: at rest
            # Off the anchor by 5 cm along W x (the hand's x: identity orientation), 1 mm per
            # frame (a tracked hand moves; a jump would be held by the jump guard).
            for _ in range(50):
                hand.world_m = hand.world_m + np.array([0.001, 0.0, 0.0])
                time.sleep(0.01)
            time.sleep(0.2)
            s1 = state()
            time.sleep(0.5)
            s2 = state()
            moved = np.linalg.norm(
                np.array(s2["desired"]["position_m"]) - s1["desired"]["position_m"]
            )
            speed = float(moved) / (s2["t_s"] - s1["t_s"])
            assert 0.06 < speed < 0.10, speed  # 2 1/s x (5 - 1 cm): 8 cm/s
            # The direction is the hand's x read in the effector's frame.
            R_des = se3_from_position_wxyz(**_pose_args(s1["desired"])).rotation
            step = np.array(s2["desired"]["position_m"]) - s1["desired"]["position_m"]
            assert float(np.dot(R_des[:, 0], step / np.linalg.norm(step))) > 0.99
            # The frames stop: the effector stops, the input is lost.
            hand.sending = False
            deadline = time.monotonic() + 10
            while not state()["input_lost"] and time.monotonic() < deadline:
                time.sleep(0.05)
            assert state()["input_lost"]
            stopped = desired()
            time.sleep(0.5)
            np.testing.assert_allclose(desired(), stopped, atol=1e-9)
        finally:
            hand.close()
            api.close()


def _pose_args(pose: dict[str, list[float]]) -> dict[str, list[float]]:
    return {"position_m": pose["position_m"], "wxyz": pose["wxyz"]}
