"""The console's arm backends (app/console/arms.py) in a Runtime: the flags build the backend,
and a command the arm refuses becomes the fault state (the arm stopped, the reason shown)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.console import arms
from app.console.runtime import Runtime, RuntimeConfig
from robot.backends.kortex import KortexArm
from robot.errors import BackendUnavailable
from tests.conftest import wait_for
from tests.robot.backends.test_kortex import forget_kortex_api

FAKES = Path(__file__).resolve().parents[2] / "fakes"


@pytest.fixture
def fake_kortex(monkeypatch: pytest.MonkeyPatch) -> Iterator[Any]:
    monkeypatch.syspath_prepend(str(FAKES))
    forget_kortex_api()
    from kortex_api import _fake

    _fake.ARMS.clear()
    yield _fake
    _fake.ARMS.clear()
    forget_kortex_api()


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robot", default="gen3")
    parser.add_argument("--wand-length", type=float, default=0.45)
    arms.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_the_envelope_is_on_by_default_with_the_layouts_table() -> None:
    config = arms.servo_config(_args())
    assert config.envelope is not None and config.reduced_speed_mps is None
    # The Gen3's table is 30 cm below its base plane (layout: GEN3_TABLE_Z_M, base at W's origin).
    assert config.envelope.table_normal == (0.0, 0.0, 1.0)
    assert config.envelope.table_offset_m == pytest.approx(-0.30)
    assert (config.envelope.slow_distance_m, config.envelope.stop_distance_m) == (0.02, 0.01)
    off = arms.servo_config(_args("--collision-envelope", "off", "--reduced-speed"))
    assert off.envelope is None and off.reduced_speed_mps == 0.25
    assert off.tool_length_m == 0.0
    tool = arms.servo_config(_args("--reduced-speed", "--tool-length", "0.12"))
    assert tool.reduced_speed_mps == 0.25 and tool.tool_length_m == 0.12


def test_the_runtime_servoes_with_the_flags_options(tmp_path: Path) -> None:
    config = arms.servo_config(_args("--reduced-speed"))
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", servo_config=config))
    try:
        servo = runtime.session._controller.servo
        assert servo.envelope is not None and servo.config.reduced_speed_mps == 0.25
        assert runtime.state()["servo"] == {
            "collision_envelope": True,
            "reduced_speed_mps": 0.25,
            "tool_length_m": 0.0,
        }
    finally:
        runtime.close()


def test_sim_is_the_default() -> None:
    assert arms.backend_factory(_args()) is None


def test_the_kortex_flags_reach_the_backend(fake_kortex: Any) -> None:
    factory = arms.backend_factory(
        _args(
            "--robot-backend", "kortex", "--kortex-address", "127.0.0.1",
            "--kortex-session-timeout", "30", "--kortex-connection-timeout", "1",
            "--kortex-command", "twist", "--kortex-rate", "25",
        )
    )  # fmt: skip
    assert factory is not None
    from robot import load_robot

    arm = factory(load_robot("gen3"))
    try:
        assert isinstance(arm, KortexArm)
        assert arm.config.command == "twist" and arm.config.rate_hz == 25.0
        sessions = fake_kortex.ARMS["127.0.0.1"].calls("CreateSession")
        assert all(c[3:] == (30000, 1000) for c in sessions) and len(sessions) == 2
    finally:
        arm.close()


def test_the_ros_joint_state_timeout_flag_reaches_the_backend() -> None:
    from robot import load_robot
    from robot.backends.ros import JOINT_STATE_TIMEOUT_S, RosServoArm
    from tests.fakes.rosbridge import FakeRosbridge

    assert _args().ros_joint_state_timeout == JOINT_STATE_TIMEOUT_S
    gen3 = load_robot("gen3")
    bridge = FakeRosbridge(gen3).start()
    try:
        args = ("--ros-port", str(bridge.port), "--ros-joint-state-timeout", "0.5")
        factory = arms.backend_factory(_args("--robot-backend", "ros", *args))
        assert factory is not None
        arm = factory(gen3)
        try:
            assert isinstance(arm, RosServoArm) and arm.config.joint_state_timeout_s == 0.5
        finally:
            arm.close()
    finally:
        bridge.stop()


def test_a_refused_command_is_the_fault_state(fake_kortex: Any, tmp_path: Path) -> None:
    factory = arms.backend_factory(
        _args("--robot-backend", "kortex", "--kortex-address", "127.0.0.1")
    )
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", backend_factory=factory))
    fake_arm = fake_kortex.ARMS["127.0.0.1"]
    try:
        runtime.start()
        assert runtime.state()["backend"]["backend"] == "kortex"
        assert wait_for(lambda: len(fake_arm.calls("SendJointSpeedsCommand")) >= 1, 10.0)
        fake_arm.refuse_next = 1
        assert wait_for(lambda: runtime.state()["fault"] is not None, 10.0)
        assert "refused" in runtime.state()["fault"]["reason"]
        names = [c[0] for c in fake_arm.calls()]
        refused = max(i for i, n in enumerate(names) if n == "SendJointSpeedsCommand")
        assert "Stop" in names[refused:]
        np.testing.assert_array_equal(fake_arm.speeds_deg, 0.0)
    finally:
        runtime.close()
    assert [c[0] for c in fake_arm.calls()][-5:] == [
        "Stop", "CloseSession", "CloseSession", "disconnect", "disconnect",
    ]  # fmt: skip


def test_an_unreachable_arm_closes_the_database_again(fake_kortex: Any, tmp_path: Path) -> None:
    factory = arms.backend_factory(
        _args("--robot-backend", "kortex", "--kortex-address", "192.0.2.7")
    )
    with pytest.raises(BackendUnavailable, match=r"192\.0\.2\.7"):
        Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", backend_factory=factory))
    # The writer lock is released: another runtime opens the same file.
    Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite")).close()
