"""``serve --input natnet`` against a simulated Motive in this process (loopback UDP only)."""

from __future__ import annotations

import itertools
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.data.storage import Store
from app.inputs import motive_sim as ms
from tests.conftest import REPO, free_port

pytestmark = pytest.mark.e2e


def _natnet_flags(sim: ms.MotiveSim, *extra: str) -> tuple[str, ...]:
    host, port = sim.address
    return (
        "--input", "natnet", "--natnet-server", host, "--natnet-port", str(port),
        "--natnet-local", "127.0.0.1", "--rigid-body", "hand", *extra,
    )  # fmt: skip


def test_motive_frames_drive_the_hand_in_serve(serve_factory: Callable[..., Any]) -> None:
    with ms.MotiveSim([ms.RigidBodyModel("cup", 2), ms.RigidBodyModel("hand", 7)]) as sim:
        serve = serve_factory(*_natnet_flags(sim))
        state = httpx.get(f"{serve.api_url}/api/state", timeout=5).json()
        natnet = state["inputs"]["natnet"]
        assert natnet["connected"] and natnet["rigid_body_id"] == 7
        # Motive Y-up: (x, y, z) -> tracker (x, -z, y); the tracker frame is unregistered here,
        # so it coincides with W.
        motive_position = (0.40, 0.35, -0.10)
        for n in range(1, 51):
            body = ms.RigidBodySample(7, motive_position, tracking_valid=n != 20)
            sim.send(ms.frame_of_data(n, [body], stamps=(n * 100, n * 100 + 30, n * 100 + 70)))
            time.sleep(0.01)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            state = httpx.get(f"{serve.api_url}/api/state", timeout=5).json()
            if state["inputs"]["natnet"]["frames_received"] >= 50:
                break
            time.sleep(0.05)
        natnet = state["inputs"]["natnet"]
        assert natnet["frames_received"] == 50
        assert natnet["frames_not_tracked"] == 1
        assert natnet["frames_applied"] == 50 and natnet["poses_refused"] == 0
        np.testing.assert_allclose(state["hand"]["position_m"], [0.40, 0.10, 0.35], atol=1e-5)
        assert state["external_stream"] is True
        assert natnet["log_errors"] == 0
    # Every frame is in the study database with Motive's stamps and whether it was tracked.
    serve.stop()
    with Store(serve.db_path) as store:
        (session,) = store.sessions()
        frames = store.tracker_frames(session.id)
    assert [f.frame_number for f in frames] == list(range(1, 51))
    assert [f.frame_number for f in frames if not f.tracked] == [20]
    assert all(f.source == "natnet" and f.clock_hz == ms.CLOCK_FREQUENCY_HZ for f in frames)
    assert frames[9].stamp_mid_exposure == 1000 and frames[9].stamp_transmit == 1070
    assert frames[9].tracker_latency_s == pytest.approx(70 / ms.CLOCK_FREQUENCY_HZ)
    assert all(b.t > a.t for a, b in itertools.pairwise(frames))


def test_serve_without_motive_says_so_and_exits_2(tmp_path: Path) -> None:
    silent = ms.MotiveSim([])
    port = silent.address[1]
    silent.close()  # nothing answers on that port any more
    cmd = [
        sys.executable, "-m", "app.cli", "serve", "--port", str(free_port()),
        "--db", str(tmp_path / "s.sqlite"),
        "--input", "natnet", "--natnet-server", "127.0.0.1", "--natnet-port", str(port),
        "--rigid-body", "hand",
    ]  # fmt: skip
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "no answer from Motive at 127.0.0.1" in out.stderr
    assert "Traceback" not in out.stderr


def test_natnet_needs_its_server_and_rigid_body(tmp_path: Path) -> None:
    cmd = [
        sys.executable, "-m", "app.cli", "serve", "--port", str(free_port()),
        "--db", str(tmp_path / "s.sqlite"), "--input", "natnet",
    ]  # fmt: skip
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip() == (
        "wand-teleop serve: --input natnet needs --natnet-server and --rigid-body"
    )
    # Read before the database is opened: a wrong option creates no database.
    assert not (tmp_path / "s.sqlite").exists()
