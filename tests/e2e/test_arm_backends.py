"""``serve --robot-backend kortex|ros``: a real serve driving the fake Kortex API (on its path)
and the fake rosbridge (in this process, on 127.0.0.1); Stop on the e-stop, a fault and exit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from robot import load_robot
from tests.conftest import REPO, ServeProcess, free_port, wait_for
from tests.fakes.rosbridge import FakeRosbridge

pytestmark = pytest.mark.e2e
FAKES = REPO / "tests" / "fakes"


def _state(serve: ServeProcess) -> dict[str, Any]:
    response = httpx.get(f"{serve.api_url}/api/state", timeout=10.0)
    assert response.status_code == 200, response.text
    result: dict[str, Any] = response.json()
    return result


def _log(path: Path) -> list[list[Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_kortex_without_kortex_api_is_one_line_saying_how_to_install(tmp_path: Path) -> None:
    cmd = [
        sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(free_port()),
        "--db", str(tmp_path / "db.sqlite"), "--robot-backend", "kortex",
    ]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "kortex_api" in lines[0] and "pip install" in lines[0]


def test_serve_drives_the_gen3_through_kortex_and_stops_it_on_every_path(
    serve_factory: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "kortex.jsonl"
    monkeypatch.setenv("PYTHONPATH", f"{FAKES}{os.pathsep}{REPO}")
    monkeypatch.setenv("FAKE_KORTEX_LOG", str(log))
    serve = serve_factory("--robot-backend", "kortex", "--kortex-address", "127.0.0.1")
    state = _state(serve)
    assert state["backend"]["backend"] == "kortex"
    np.testing.assert_allclose(state["q_rad"], load_robot("gen3").q_home, atol=1e-6)
    names = [e[0] for e in _log(log)]
    assert names[:7] == [
        "connect", "connect", "CreateSession", "CreateSession",
        "GetActuatorCount", "GetArmState", "SetServoingMode",
    ]  # fmt: skip
    # The controller commands (zero at rest) at every tick; the arm gets them at ~40 Hz.
    assert wait_for(lambda: "SendJointSpeedsCommand" in [e[0] for e in _log(log)], 30.0)
    n = len(_log(log))
    assert httpx.post(f"{serve.api_url}/api/estop", timeout=10.0).status_code == 200
    assert "Stop" in [e[0] for e in _log(log)[n:]]
    assert httpx.post(f"{serve.api_url}/api/rearm", timeout=10.0).status_code == 200
    # A fault (the drill: the same path as a failure) stops the arm too.
    n = len(_log(log))
    assert httpx.post(f"{serve.api_url}/api/fault/drill", timeout=10.0).status_code == 200
    assert wait_for(lambda: _state(serve)["fault"] is not None, 30.0)
    assert "Stop" in [e[0] for e in _log(log)[n:]]
    assert serve.stop(signal.SIGINT) == 0
    tail = [e[0] for e in _log(log)][-5:]
    assert tail == ["Stop", "CloseSession", "CloseSession", "disconnect", "disconnect"]


def test_serve_drives_a_ros_arm_through_moveit_servo(serve_factory: Any) -> None:
    bridge = FakeRosbridge(load_robot("gen3")).start()
    try:
        serve = serve_factory("--robot-backend", "ros", "--ros-port", str(bridge.port))
        state = _state(serve)
        assert state["backend"]["backend"] == "ros"
        np.testing.assert_allclose(state["q_rad"], load_robot("gen3").q_home, atol=1e-6)
        topic = "/servo_node/delta_twist_cmds"
        assert wait_for(lambda: len(bridge.command_messages(topic)) >= 20, 30.0)
        assert httpx.post(f"{serve.api_url}/api/estop", timeout=10.0).status_code == 200
        assert wait_for(lambda: not FakeRosbridge._moving(bridge.command_messages(topic)[-1].msg))
        assert serve.stop(signal.SIGINT) == 0
        assert bridge.problems == []
        assert not FakeRosbridge._moving(bridge.command_messages(topic)[-1].msg)
    finally:
        bridge.stop()
