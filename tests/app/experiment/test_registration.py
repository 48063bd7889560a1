"""Registration of source frames in W: the rigid fit, its refusals, and the JSON file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import RegistrationError, UnknownFrame
from app.experiment.registration import KNOWN_FRAMES, FrameRegistry, Registration, register_points

SETTINGS = settings(max_examples=40, deadline=None)


def random_pose(rng: np.random.Generator) -> pin.SE3:
    return pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-2.0, 2.0, size=3))


def apply(T: pin.SE3, pts: np.ndarray) -> np.ndarray:
    return pts @ T.rotation.T + T.translation


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(3, 12))
def test_exact_points_recover_the_transform(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    T_world_tracker = random_pose(rng)
    src = rng.uniform(-1.0, 1.0, size=(n, 3))
    reg = register_points(src, apply(T_world_tracker, src), frame="tracker")
    assert np.allclose(reg.T_world_frame.homogeneous, T_world_tracker.homogeneous, atol=1e-9)
    assert reg.rms_m < 1e-9 and reg.worst_m < 1e-9
    assert reg.n_points == n and reg.frame == "tracker"
    assert np.linalg.det(reg.T_world_frame.rotation) == pytest.approx(1.0)


def test_planar_points_with_a_reflection_in_the_svd_still_give_a_rotation() -> None:
    # Coplanar points: the naive V U^T can be a reflection; the determinant correction fixes it.
    rng = np.random.default_rng(7)
    T = random_pose(rng)
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.2, 0]], dtype=float)
    reg = register_points(src, apply(T, src), frame="headset")
    assert np.linalg.det(reg.T_world_frame.rotation) == pytest.approx(1.0)
    assert np.allclose(reg.T_world_frame.homogeneous, T.homogeneous, atol=1e-9)


def test_mirrored_points_are_fitted_by_the_best_rotation_not_a_reflection() -> None:
    src = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=float)
    mirrored = src * np.array([1.0, 1.0, -1.0])
    reg = register_points(src, mirrored, frame="tracker")
    assert np.linalg.det(reg.T_world_frame.rotation) == pytest.approx(1.0)
    assert reg.rms_m > 0.1  # a mirror image cannot be matched by a rigid motion


def test_noisy_points_report_rms_and_the_worst_point() -> None:
    rng = np.random.default_rng(3)
    T = random_pose(rng)
    src = rng.uniform(-0.5, 0.5, size=(8, 3))
    dst = apply(T, src)
    dst[5] += np.array([0.0, 0.0, 0.02])  # one point measured 2 cm off
    reg = register_points(src, dst, frame="robot_base")
    assert reg.worst_index == 5
    residuals = np.linalg.norm(apply(reg.T_world_frame, src) - dst, axis=1)
    assert reg.worst_m == pytest.approx(residuals.max())
    assert reg.rms_m == pytest.approx(math.sqrt(np.mean(residuals**2)))
    assert 0.0 < reg.rms_m < reg.worst_m < 0.02


def test_the_fit_is_the_least_squares_optimum() -> None:
    rng = np.random.default_rng(11)
    src = rng.uniform(-0.5, 0.5, size=(10, 3))
    dst = apply(random_pose(rng), src) + rng.normal(scale=0.005, size=(10, 3))
    reg = register_points(src, dst)

    def cost(T: pin.SE3) -> float:
        return float(np.sum((apply(T, src) - dst) ** 2))

    best = cost(reg.T_world_frame)
    for _ in range(50):  # any small perturbation is worse
        delta = pin.exp6(pin.Motion(rng.normal(scale=1e-3, size=6)))
        assert cost(reg.T_world_frame * delta) > best


@pytest.mark.parametrize(
    ("src", "dst", "message"),
    [
        ([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]], "at least 3"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0]], "3 tracker points but 2"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], [[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]],
         "collinear"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
         "world points are collinear"),
        ([[1, 1, 1]] * 3, [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "coincide"),
        ([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "NaN"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0], [0, 1]], "shape"),
        ([["a", 0, 0]] * 3, [[0, 0, 0]] * 3, "numbers"),
    ],
)  # fmt: skip
def test_degenerate_input_is_refused(src: object, dst: object, message: str) -> None:
    with pytest.raises(RegistrationError, match=message):
        register_points(src, dst, frame="tracker")


def test_nearly_collinear_points_are_refused() -> None:
    src = np.array([[0, 0, 0], [1, 0, 0], [2, 1e-5, 0], [3, 0, 0]], dtype=float)
    with pytest.raises(RegistrationError, match="collinear"):
        register_points(src, src)


def test_frames_are_checked() -> None:
    pts = np.eye(3)
    with pytest.raises(UnknownFrame, match="known frames: headset, robot_base, tracker, world"):
        register_points(pts, pts, frame="kinect")
    with pytest.raises(RegistrationError, match="reference frame"):
        register_points(pts, pts, frame="world")


def test_registry_converts_poses_to_world() -> None:
    rng = np.random.default_rng(5)
    T_world_tracker = random_pose(rng)
    registry = FrameRegistry([Registration.from_transform("tracker", T_world_tracker)])
    T_tracker_hand = random_pose(rng)
    expected = T_world_tracker * T_tracker_hand
    assert np.allclose(
        registry.to_world("tracker", T_tracker_hand).homogeneous, expected.homogeneous
    )
    # world poses, and frames not registered yet (identity), pass through unchanged
    for frame in ("world", "headset"):
        converted = registry.to_world(frame, T_tracker_hand)
        assert np.allclose(converted.homogeneous, T_tracker_hand.homogeneous)
    assert registry.registration("headset") is None
    assert registry.registration("tracker") is not None
    assert registry.frames == KNOWN_FRAMES


def test_unknown_frame_lists_the_known_ones() -> None:
    with pytest.raises(UnknownFrame) as info:
        FrameRegistry().to_world("optitrack", pin.SE3.Identity())
    assert info.value.frame == "optitrack"
    assert info.value.known == sorted(KNOWN_FRAMES)
    assert "known frames: headset, robot_base, tracker, world" in str(info.value)


def test_set_replaces_a_registration() -> None:
    registry = FrameRegistry()
    registry.set(Registration.from_transform("tracker", pin.SE3.Identity()))
    T = pin.SE3(np.eye(3), np.array([1.0, 2.0, 3.0]))
    registry.set(Registration.from_transform("tracker", T))
    assert len(registry.registrations) == 1
    assert np.allclose(registry.T_world_frame("tracker").translation, [1.0, 2.0, 3.0])


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    src = rng.uniform(-0.5, 0.5, size=(6, 3))
    dst = apply(random_pose(rng), src) + rng.normal(scale=0.001, size=(6, 3))
    fitted = register_points(src, dst, frame="tracker")
    given_T = Registration.from_transform("robot_base", random_pose(rng))
    path = tmp_path / "registration.json"
    FrameRegistry([fitted, given_T]).save(path)

    data = json.loads(path.read_text())
    assert [entry["frame"] for entry in data] == ["tracker", "robot_base"]
    assert set(data[0]) == {"frame", "matrix", "rms_m", "worst_m", "worst_index", "n_points"}
    assert np.array(data[0]["matrix"]).shape == (4, 4)

    loaded = FrameRegistry.load(path)
    for original in (fitted, given_T):
        back = loaded.registration(original.frame)
        assert back is not None
        assert np.allclose(
            back.T_world_frame.homogeneous, original.T_world_frame.homogeneous, atol=1e-12
        )
        assert (back.rms_m, back.worst_m, back.worst_index, back.n_points) == (
            original.rms_m,
            original.worst_m,
            original.worst_index,
            original.n_points,
        )


def test_to_dict_from_dict_round_trip() -> None:
    reg = register_points(np.eye(3) * 0.3, np.eye(3) * 0.3 + 1.0, frame="headset")
    back = Registration.from_dict(json.loads(json.dumps(reg.to_dict())))
    assert back.frame == "headset" and back.n_points == 3 and back.worst_index == reg.worst_index
    assert np.allclose(back.T_world_frame.homogeneous, reg.T_world_frame.homogeneous)


def _valid_entry() -> dict[str, object]:
    return Registration.from_transform("tracker", pin.SE3.Identity()).to_dict()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("not json", "not valid JSON"),
        ('{"frame": "tracker"}', "must hold a list"),
        (json.dumps([{"frame": "tracker"}]), "entry 0: registration is missing matrix"),
        (json.dumps([{**_valid_entry(), "matrix": [[1, 0], [0, 1]]}]), "entry 0: .*shape"),
        (json.dumps([{**_valid_entry(), "matrix": (2 * np.eye(4)).tolist()}]),
         "entry 0: .*last row"),
        (json.dumps([{**_valid_entry(), "frame": "kinect"}]), "entry 0: unknown frame 'kinect'"),
        (json.dumps([{**_valid_entry(), "frame": "world"}]), "entry 0: 'world' is the reference"),
        (json.dumps([{**_valid_entry(), "n_points": "many"}]), "n_points must be an integer"),
        (json.dumps([{**_valid_entry(), "rms_m": -1.0}]), ">= 0"),
        (json.dumps([_valid_entry(), _valid_entry()]), "registered twice"),
    ],
)  # fmt: skip
def test_bad_files_give_a_clear_error(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(RegistrationError, match=message) as info:
        FrameRegistry.load(path)
    assert str(path) in str(info.value)


def test_missing_file_gives_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RegistrationError, match="cannot read registration file"):
        FrameRegistry.load(tmp_path / "absent.json")
