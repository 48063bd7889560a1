"""Frame registration: express the tracker, headset and robot-base frames in the world frame W.

A registration is the rigid transform ``T_world_frame`` fitted by least squares to points
measured both in the source frame and in W (Kabsch/Umeyama without scale). Every pose that
enters the system in a source frame is converted to W once, at the edge, through
:meth:`FrameRegistry.to_world`.

Saved registration files are JSON: a list of objects
``{"frame", "matrix" (4x4, rows), "rms_m", "worst_m", "worst_index", "n_points"}``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import InvalidPose, RegistrationError, UnknownFrame
from app.experiment.frames import se3_from_matrix

FloatArray = npt.NDArray[np.float64]

WORLD = "world"
#: Frames that poses may arrive in. ``world`` is the reference and is never registered.
KNOWN_FRAMES: tuple[str, ...] = (WORLD, "tracker", "headset", "robot_base")
REGISTRABLE_FRAMES: tuple[str, ...] = tuple(f for f in KNOWN_FRAMES if f != WORLD)

#: Below this ratio of the second to the first singular value of the centred points, the points
#: are taken as collinear: the rotation about their line would be decided by noise.
COLLINEARITY_RATIO = 1e-3
#: Points whose spread (largest singular value of the centred points) is below this, in metres,
#: are taken as coincident.
MIN_SPREAD_M = 1e-6

_DICT_KEYS = ("frame", "matrix", "rms_m", "worst_m", "worst_index", "n_points")


@dataclass(frozen=True)
class Registration:
    """The pose of a source frame in the world, with the quality of its fit.

    Attributes:
        frame: the source frame (one of :data:`REGISTRABLE_FRAMES`).
        T_world_frame: maps source-frame coordinates to world coordinates.
        rms_m: root-mean-square residual of the fitted points, metres.
        worst_m: the largest point residual, metres.
        worst_index: index of that point in the input, ``None`` when no points were fitted.
        n_points: how many corresponding points were fitted (0 for a given transform).
    """

    frame: str
    T_world_frame: pin.SE3
    rms_m: float = 0.0
    worst_m: float = 0.0
    worst_index: int | None = None
    n_points: int = 0

    def __post_init__(self) -> None:
        _check_registrable(self.frame)
        if not (math.isfinite(self.rms_m) and math.isfinite(self.worst_m)):
            raise RegistrationError(f"registration of {self.frame!r}: residuals must be finite")
        if self.rms_m < 0 or self.worst_m < 0 or self.n_points < 0:
            raise RegistrationError(
                f"registration of {self.frame!r}: residuals and point count must be >= 0"
            )

    @classmethod
    def from_transform(cls, frame: str, T_world_frame: pin.SE3) -> Registration:
        """A registration given directly as a transform (no fitted points)."""
        return cls(frame, T_world_frame.copy())

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready form (the format of a saved registration file's entries)."""
        return {
            "frame": self.frame,
            "matrix": np.asarray(self.T_world_frame.homogeneous).tolist(),
            "rms_m": float(self.rms_m),
            "worst_m": float(self.worst_m),
            "worst_index": self.worst_index,
            "n_points": int(self.n_points),
        }

    @classmethod
    def from_dict(cls, data: object) -> Registration:
        """Inverse of :meth:`to_dict`, validating every field.

        Raises:
            RegistrationError: a missing key, a value of the wrong type, or a matrix that is not
                a rigid transform.
            UnknownFrame: a frame that cannot be registered.
        """
        if not isinstance(data, dict):
            raise RegistrationError(f"a registration must be an object, got {type(data).__name__}")
        missing = [k for k in _DICT_KEYS if k not in data]
        if missing:
            raise RegistrationError(f"registration is missing {', '.join(missing)}")
        frame = data["frame"]
        if not isinstance(frame, str):
            raise RegistrationError(f"registration frame must be a string, got {frame!r}")
        try:
            T = se3_from_matrix(data["matrix"])
        except InvalidPose as exc:
            raise RegistrationError(f"registration of {frame!r}: {exc}") from exc
        worst_index = data["worst_index"]
        n_points = data["n_points"]
        if worst_index is not None and (
            not isinstance(worst_index, int) or isinstance(worst_index, bool)
        ):
            raise RegistrationError(f"registration of {frame!r}: worst_index must be an integer")
        if not isinstance(n_points, int) or isinstance(n_points, bool):
            raise RegistrationError(f"registration of {frame!r}: n_points must be an integer")
        try:
            rms_m = float(data["rms_m"])
            worst_m = float(data["worst_m"])
        except (TypeError, ValueError) as exc:
            raise RegistrationError(
                f"registration of {frame!r}: rms_m and worst_m must be numbers"
            ) from exc
        return cls(frame, T, rms_m, worst_m, worst_index, n_points)


def _check_registrable(frame: str) -> None:
    if frame == WORLD:
        raise RegistrationError("'world' is the reference frame; it cannot be registered")
    if frame not in REGISTRABLE_FRAMES:
        raise UnknownFrame(frame, list(KNOWN_FRAMES))


def _points(values: object, what: str) -> FloatArray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RegistrationError(f"{what} must be numbers") from exc
    if array.ndim != 2 or array.shape[1] != 3:
        raise RegistrationError(f"{what} must have shape (N, 3), got {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = sorted({int(i) for i in np.argwhere(~np.isfinite(array))[:, 0]})
        raise RegistrationError(f"{what} contain NaN or infinity (points {bad})")
    return array


def _check_spread(centred: FloatArray, what: str) -> None:
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[0] < MIN_SPREAD_M:
        raise RegistrationError(f"{what} all coincide; measure at least 3 distinct points")
    if singular[1] < COLLINEARITY_RATIO * singular[0]:
        raise RegistrationError(
            f"{what} are collinear (singular values {singular.round(6).tolist()}): the rotation "
            "about their line is undetermined; add a point off that line"
        )


def register_points(source_pts: object, world_pts: object, frame: str = "tracker") -> Registration:
    """Least-squares rigid transform taking ``source_pts`` onto ``world_pts``.

    Minimises ``sum_i |R p_i + t - w_i|^2`` over rotations R and translations t (Kabsch, without
    scale): the SVD of the cross-covariance of the centred points, with the sign of the last
    singular direction corrected so that the result is a rotation, never a reflection.

    Args:
        source_pts: (N, 3) points in ``frame``, metres.
        world_pts: (N, 3) the same points measured in the world frame, metres.
        frame: the source frame being registered.

    Returns:
        the registration ``T_world_frame`` with its RMS and worst residual.

    Raises:
        RegistrationError: fewer than 3 points, different counts, NaN, coincident or collinear
            points.
        UnknownFrame: ``frame`` is not a registrable frame.
    """
    _check_registrable(frame)
    if (
        isinstance(source_pts, list | tuple)
        and isinstance(world_pts, list | tuple)
        and len(source_pts) == len(world_pts) < 3
    ):  # said before the shape's words (no points at all has no shape (N, 3))
        raise RegistrationError(
            f"{len(source_pts)} corresponding points; a rigid transform needs at least 3 "
            "non-collinear points"
        )
    src = _points(source_pts, f"{frame} points")
    dst = _points(world_pts, "world points")
    if src.shape[0] != dst.shape[0]:
        raise RegistrationError(
            f"{src.shape[0]} {frame} points but {dst.shape[0]} world points: every point must be "
            "measured in both frames"
        )
    if src.shape[0] < 3:
        raise RegistrationError(
            f"{src.shape[0]} corresponding points; a rigid transform needs at least 3 "
            "non-collinear points"
        )
    src_mean = src.mean(axis=0)
    dst_mean = dst.mean(axis=0)
    src_c = src - src_mean
    dst_c = dst - dst_mean
    _check_spread(src_c, f"the {frame} points")
    _check_spread(dst_c, "the world points")

    # H = sum_i s_i w_i^T; with H = U S V^T the best rotation is V D U^T, D = diag(1, 1, d).
    u, _, vt = np.linalg.svd(src_c.T @ dst_c)
    d = 1.0 if np.linalg.det(vt.T @ u.T) > 0 else -1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    translation = dst_mean - rotation @ src_mean

    residuals = np.linalg.norm(src @ rotation.T + translation - dst, axis=1)
    worst = int(np.argmax(residuals))
    return Registration(
        frame=frame,
        T_world_frame=pin.SE3(rotation, translation),
        rms_m=float(np.sqrt(np.mean(residuals**2))),
        worst_m=float(residuals[worst]),
        worst_index=worst,
        n_points=int(src.shape[0]),
    )


class FrameRegistry:
    """The source frames and their registrations in W.

    Every frame of :data:`KNOWN_FRAMES` is known; a frame without a registration is taken as
    coinciding with W (identity), which is the simulated setup where every device shares W.
    Use :meth:`registration` to tell a registered frame from that default.
    """

    def __init__(self, registrations: Iterable[Registration] = ()) -> None:
        self._registrations: dict[str, Registration] = {}
        for registration in registrations:
            if registration.frame in self._registrations:
                raise RegistrationError(f"frame {registration.frame!r} is registered twice")
            self.set(registration)

    @property
    def frames(self) -> tuple[str, ...]:
        """The frames poses may be given in."""
        return KNOWN_FRAMES

    @property
    def registrations(self) -> tuple[Registration, ...]:
        """The registrations set so far, in :data:`KNOWN_FRAMES` order."""
        return tuple(self._registrations[f] for f in KNOWN_FRAMES if f in self._registrations)

    def set(self, registration: Registration) -> None:
        """Register (or re-register) ``registration.frame``."""
        _check_registrable(registration.frame)
        self._registrations[registration.frame] = registration

    def registration(self, frame: str) -> Registration | None:
        """The registration of ``frame``, ``None`` when it is unregistered (identity) or W.

        Raises:
            UnknownFrame: ``frame`` is not one of :data:`KNOWN_FRAMES`.
        """
        self._check_known(frame)
        return self._registrations.get(frame)

    def T_world_frame(self, frame: str) -> pin.SE3:
        """The pose of ``frame`` in W.

        Raises:
            UnknownFrame: ``frame`` is not one of :data:`KNOWN_FRAMES`.
        """
        registration = self.registration(frame)
        return pin.SE3.Identity() if registration is None else registration.T_world_frame.copy()

    def to_world(self, frame: str, T_frame_x: pin.SE3) -> pin.SE3:
        """A pose given in ``frame`` expressed in W: ``T_world_frame * T_frame_x``.

        Raises:
            UnknownFrame: ``frame`` is not one of :data:`KNOWN_FRAMES`.
        """
        registration = self.registration(frame)
        if registration is None:  # W itself: a copy, not a product with the identity
            return T_frame_x.copy()
        return registration.T_world_frame * T_frame_x

    def to_dicts(self) -> list[dict[str, Any]]:
        """The registrations as JSON-ready dicts (see :meth:`Registration.to_dict`)."""
        return [r.to_dict() for r in self.registrations]

    def save(self, path: str | Path) -> None:
        """Write the registrations to a JSON file."""
        Path(path).write_text(json.dumps(self.to_dicts(), indent=2) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> FrameRegistry:
        """Read a registry written by :meth:`save`.

        Raises:
            RegistrationError: the file is missing, is not JSON, is not a list of registrations,
                or holds an invalid or duplicated entry (the message names the file and entry).
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise RegistrationError(f"cannot read registration file {path}: {exc}") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RegistrationError(f"registration file {path} is not valid JSON: {exc}") from exc
        if not isinstance(data, list):
            raise RegistrationError(
                f"registration file {path} must hold a list of registrations, "
                f"got {type(data).__name__}"
            )
        registrations = []
        for i, entry in enumerate(data):
            try:
                registrations.append(Registration.from_dict(entry))
            except (RegistrationError, UnknownFrame) as exc:
                raise RegistrationError(f"registration file {path}, entry {i}: {exc}") from exc
        try:
            return cls(registrations)
        except RegistrationError as exc:
            raise RegistrationError(f"registration file {path}: {exc}") from exc

    def _check_known(self, frame: str) -> None:
        if frame not in KNOWN_FRAMES:
            raise UnknownFrame(frame, list(KNOWN_FRAMES))
