"""Registration of the tracker (or headset) frame in the console: point pairs, Kabsch, accept.

The experimenter holds the tracked tool's tip on the robot's effector while the console moves
the arm to a few poses around the workspace's centre (:func:`registration_poses`); at each,
one point pair is recorded: the tip in the tracker frame (the mean of the tracked frames of the
last :data:`AVERAGE_S`, refused if the tool moved) and the effector in W, the mean of where the
effector was as each of those frames arrived (the same moments: the arm still creeps inside
its settled band, the servo's time constant being 2 s, and the effector at the click paired
with the frames' mean put a corner of the workspace 1.2 mm off). A marked point may be
given instead (its W and tracker coordinates sent by a script). With at least 3 pairs
(6 recommended) the fit (:func:`app.experiment.registration.register_points`) shows its RMS and
worst residual; the experimenter accepts it or redoes the points.

An accepted registration is used at once for every pose in that frame (the frame registry of
the hand input), stored with the session (``registrations`` row and a ``registration_accepted``
event carrying its date, residuals and matrix), stored again with every later session, and
reused at the next ``serve`` on the same database (the newest accepted one). A registration
whose worst residual exceeds the threshold (5 mm by default) is flagged: trials are refused
(409) until it is redone or the experimenter accepts it anyway (``acknowledge``, not kept
across runs).

This module owns the procedure's state; :class:`app.console.runtime.Runtime` creates one
(``runtime.registration``), the API (``/api/registration``) and the console panel
(:mod:`app.console.registration_panel`) drive it, and ``serve`` feeds it the tracker's frames.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from app.errors import RegistrationError, SessionStateError
from app.experiment.registration import Registration, register_points

if TYPE_CHECKING:
    from app.console.runtime import Runtime

FloatArray = npt.NDArray[np.float64]

#: Worst residual above which a registration is flagged, m.
DEFAULT_THRESHOLD_M = 0.005
#: Offsets (m, in W) of the registration poses from the workspace's centre effector pose:
#: spread in all three axes (never coplanar), the first three already non-collinear.
POSE_OFFSETS_M: tuple[tuple[float, float, float], ...] = (
    (0.06, 0.06, 0.04),
    (0.06, -0.06, -0.04),
    (-0.06, 0.06, -0.04),
    (-0.06, -0.06, 0.04),
    (0.0, 0.0, 0.08),
    (0.0, 0.0, -0.06),
)
RECOMMENDED_POINTS = len(POSE_OFFSETS_M)
MIN_POINTS = 3
MAX_POINTS = 20
#: The tracker point is the mean of the tracked frames this recent, s.
AVERAGE_S = 0.3
#: Newest tracked frame older than this: no tracker point, s.
FRESH_S = 0.2
#: A tip that moved more than this during the averaging window is refused, m.
MAX_SPREAD_M = 0.002
#: The arm is at its registration pose within this distance, m.
SETTLED_M = 0.002
#: Frames a registration may be fitted for (robot_base comes from the layout).
FRAMES = ("tracker", "headset")


def registration_poses(T_world_centre: pin.SE3, n: int) -> list[pin.SE3]:
    """``n`` effector poses (W) for the registration: the centre pose's orientation at the
    first ``n`` of :data:`POSE_OFFSETS_M` from its position."""
    if not MIN_POINTS <= n <= len(POSE_OFFSETS_M):
        raise RegistrationError(
            f"the console moves the arm to {MIN_POINTS} to {len(POSE_OFFSETS_M)} poses, got {n}"
        )
    return [
        pin.SE3(T_world_centre.rotation, T_world_centre.translation + np.array(offset))
        for offset in POSE_OFFSETS_M[:n]
    ]


#: Registration coordinates farther than this from their frame's origin are refused, m.
MAX_COORDINATE_M = 20.0


def _vector(values: object, what: str) -> FloatArray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RegistrationError(f"{what} must be 3 finite numbers (m)") from exc
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise RegistrationError(f"{what} must be 3 finite numbers (m)")
    if float(np.max(np.abs(array))) > MAX_COORDINATE_M:
        raise RegistrationError(
            f"{what} is more than {MAX_COORDINATE_M:g} m from its frame's origin: not a point "
            "of this lab"
        )
    return array


class RegistrationStep:
    """The registration procedure of one console (see the module docstring).

    Args:
        runtime: the console's runtime (session, frame registry, recorder, store, clock).
        threshold_m: worst residual above which a registration is flagged, m.
    """

    def __init__(self, runtime: Runtime, threshold_m: float = DEFAULT_THRESHOLD_M) -> None:
        if not (math.isfinite(threshold_m) and threshold_m > 0):
            raise RegistrationError(f"the residual threshold must be > 0 m, got {threshold_m}")
        self.runtime = runtime
        self.threshold_m = float(threshold_m)
        self._lock = threading.RLock()
        #: (session time, tip in the tracker frame, effector in W then or None) per frame.
        self._frames: deque[tuple[float, FloatArray, FloatArray | None]] = deque(maxlen=2000)
        self._reset_procedure()
        #: The registration in force: (registration, accepted_wall, origin) per frame.
        self._current: dict[str, tuple[Registration, float, str]] = {}
        self._acknowledged: set[str] = set()
        self._stored_in: dict[str, int | None] = {}

    def _reset_procedure(self) -> None:
        self.active = False
        self.frame = "tracker"
        self.tip_m = np.zeros(3)
        self._poses: list[pin.SE3] = []
        self._tracker_pts: list[FloatArray] = []
        self._world_pts: list[FloatArray] = []
        self._fit: Registration | None = None
        self._residuals: list[float] = []

    # --- the tracker's frames ---------------------------------------------------------------
    def observe(self, T_tracker_body: pin.SE3 | None, t: float) -> None:
        """A tracker frame (reader thread): the tool's body pose in the tracker frame (None
        when untracked), at session time ``t``. Cheap: kept for the next recorded point."""
        if T_tracker_body is None:
            return
        # Read before this step's lock: the session's lock is never taken inside it.
        effector = self.runtime.session.effector_position() if self.active else None
        with self._lock:
            tip = T_tracker_body.act(self.tip_m) if self.active else T_tracker_body.translation
            self._frames.append((t, np.array(tip, dtype=np.float64), effector))

    def _tracker_point(self) -> tuple[FloatArray, FloatArray | None]:
        """The tip's mean over the last :data:`AVERAGE_S` of frames, and the effector's over
        the same frames (None when one of them came without it)."""
        now = self.runtime.clock()
        window = [(p, e) for t, p, e in self._frames if now - t <= AVERAGE_S]
        recent = [p for p, _ in window]
        if not self._frames or now - self._frames[-1][0] > FRESH_S or not recent:
            raise RegistrationError(
                f"no tracked frame of the tool in the last {FRESH_S} s: is it tracked, and is "
                f"the tracker input running (NatNet, or the tool's poses in the {self.frame!r} "
                "frame over the API)? A point measured otherwise can be given as tracker_m"
            )
        points = np.array(recent)
        mean = points.mean(axis=0)
        spread = float(np.max(np.linalg.norm(points - mean, axis=1)))
        if spread > MAX_SPREAD_M:
            raise RegistrationError(
                f"the tool's tip moved {spread * 1000:.1f} mm while the point was recorded: "
                "hold it still on the effector and record again"
            )
        effectors = [e for _, e in window]
        paired = None
        if all(e is not None for e in effectors):
            paired = np.mean(np.array(effectors), axis=0)
        return np.asarray(mean, dtype=np.float64), paired

    # --- the procedure ------------------------------------------------------------------------
    def start(
        self, frame: str = "tracker", points: int = RECOMMENDED_POINTS, tip_m: object = None
    ) -> dict[str, Any]:
        """Begin (or restart) the procedure: the arm moves to the first registration pose.

        Args:
            frame: the frame registered (``tracker`` or ``headset``).
            points: the poses the console moves the arm to (3 to 6).
            tip_m: the tool's tip in its rigid body's frame, m (None: the body's origin).

        Raises:
            RegistrationError: an unknown frame, a point count out of range, a bad tip.
            SessionStateError: a trial is waiting or running, or the arm is stopped.
        """
        if frame not in FRAMES:
            raise RegistrationError(f"the console registers {' or '.join(FRAMES)}, not {frame!r}")
        poses = registration_poses(self.runtime.layout.T_world_effector_start, points)
        tip = np.zeros(3) if tip_m is None else _vector(tip_m, "the tool tip")
        with self._lock:
            self._reset_procedure()
            self.frame, self.tip_m, self._poses = frame, tip, poses
            self._frames.clear()  # the tip offset may have changed
            self._move_to_next()
            self.active = True
            return self.status()

    def _move_to_next(self) -> None:
        k = len(self._world_pts)
        if k < len(self._poses):
            self.runtime.session.hold_at(self._poses[k])

    def _require_active(self) -> None:
        if not self.active:
            raise SessionStateError("no registration in progress: start one first", None)

    def record(self, tracker_m: object = None, world_m: object = None) -> dict[str, Any]:
        """Record one point pair; the arm then moves to the next pose.

        ``world_m`` (a marked point's W coordinates) and ``tracker_m`` (the tip measured by
        another program) replace the effector's position and the tracked frames.

        Raises:
            SessionStateError: no procedure, or the arm is not at its pose yet.
            RegistrationError: no fresh tracked frame, the tool moved, bad coordinates, or
                too many points.
        """
        with self._lock:
            self._require_active()
            if len(self._world_pts) >= MAX_POINTS:
                raise RegistrationError(f"at most {MAX_POINTS} points")
            if world_m is None:
                settled, error = self._arm_at_pose()
                if not settled:
                    raise SessionStateError(
                        "the arm is not at the registration pose yet "
                        f"({'no pose to go to' if error is None else f'{error * 1000:.1f} mm'}"
                        "): wait for it, or give the marked point's world coordinates",
                        None,
                    )
            marked = None if world_m is None else _vector(world_m, "world_m")
            paired: FloatArray | None = None
            if tracker_m is None:
                tracker, paired = self._tracker_point()
            else:
                tracker = _vector(tracker_m, "tracker_m")
            if marked is not None:
                world = marked
            elif paired is not None:  # where the effector was over the tracker's frames
                world = paired
            else:  # a tip measured by another program: the effector now
                T_eff = self.runtime.snapshot().T_world_effector
                assert T_eff is not None  # settled implies a robot state
                world = np.array(T_eff.translation, dtype=np.float64)
            self._tracker_pts.append(tracker)
            self._world_pts.append(world)
            self._fit = None
            if len(self._world_pts) >= MIN_POINTS and len(self._world_pts) >= len(self._poses):
                try:
                    self._fit_now()
                except RegistrationError:
                    # A refused point changes nothing: recorded, it left the procedure with
                    # every pose used and no fit (only "Redo" got out of it).
                    self._tracker_pts.pop()
                    self._world_pts.pop()
                    raise
            else:
                self._move_to_next()
            return self.status()

    def _arm_at_pose(self) -> tuple[bool, float | None]:
        k = len(self._world_pts)
        if k >= len(self._poses):
            return False, None
        T_eff = self.runtime.snapshot().T_world_effector
        if T_eff is None:
            return False, None
        error = float(np.linalg.norm(T_eff.translation - self._poses[k].translation))
        return error <= SETTLED_M, error

    def fit(self) -> dict[str, Any]:
        """Fit the points recorded so far (at least 3).

        Raises:
            RegistrationError: fewer than 3 points, or points that fix no rotation.
        """
        with self._lock:
            self._require_active()
            self._fit_now()
            return self.status()

    def _fit_now(self) -> None:
        fit = register_points(self._tracker_pts, self._world_pts, frame=self.frame)
        world = np.array(self._world_pts)
        src = np.array(self._tracker_pts)
        predicted = src @ fit.T_world_frame.rotation.T + fit.T_world_frame.translation
        self._residuals = np.linalg.norm(predicted - world, axis=1).tolist()
        self._fit = fit

    def redo(self) -> dict[str, Any]:
        """Drop the recorded points and start over at the first pose (same frame and tip)."""
        with self._lock:
            self._require_active()
            frame, tip, n = self.frame, self.tip_m, len(self._poses)
        return self.start(frame, n, tip)

    def cancel(self) -> dict[str, Any]:
        """Leave the procedure; the registration in force stays."""
        with self._lock:
            self._reset_procedure()
            return self.status()

    def accept(self) -> dict[str, Any]:
        """Use the fit from now on, store it with the session and for the next ``serve``.

        Raises:
            SessionStateError: no fit to accept, or a trial is waiting or running.
        """
        with self._lock:
            self._require_active()
            if self._fit is None:
                raise SessionStateError("nothing to accept: record points and fit first", None)
            snap = self.runtime.snapshot()
            if snap.trial_running:
                raise SessionStateError(
                    "stop the trial before changing the registration", snap.state.value
                )
            fit, residuals = self._fit, self._residuals
            wall = time.time()
            self._install(fit, wall, "accepted")
            self._record_event(
                "registration_accepted",
                {
                    "registration": fit.to_dict(),
                    "accepted_wall": wall,
                    "residuals_m": residuals,
                    "tracker_points_m": [p.tolist() for p in self._tracker_pts],
                    "world_points_m": [p.tolist() for p in self._world_pts],
                    "tip_m": self.tip_m.tolist(),
                    "threshold_m": self.threshold_m,
                    "flagged": self._flagged(fit),
                },
            )
            self._reset_procedure()
            return self.status()

    def acknowledge(self, frame: str = "tracker") -> dict[str, Any]:
        """The experimenter accepts a flagged registration anyway (for this run).

        Raises:
            SessionStateError: that frame's registration is not flagged.
        """
        with self._lock:
            current = self._current.get(frame)
            if current is None or not self._flagged(current[0]):
                raise SessionStateError(f"the {frame} registration is not flagged", None)
            self._acknowledged.add(frame)
            self._record_event("registration_acknowledged", {"frame": frame})
            return self.status()

    # --- in force, stored, reused -----------------------------------------------------------
    def _flagged(self, registration: Registration) -> bool:
        return registration.worst_m > self.threshold_m

    def _install(self, registration: Registration, wall: float, origin: str) -> None:
        self.runtime.registry.set(registration)
        self._current[registration.frame] = (registration, wall, origin)
        self._acknowledged.discard(registration.frame)
        self._stored_in[registration.frame] = None
        self.store_with_session()

    def store_with_session(self) -> None:
        """Give the current session a ``registrations`` row of every registration in force
        (called at accept, at start-up and when the console switches session)."""
        session_id = self.runtime.session_id
        if session_id is None:
            return
        with self._lock:
            for frame, (registration, _, _) in self._current.items():
                if self._stored_in.get(frame) == session_id:
                    continue
                self.runtime.recorder.add_registration(
                    session_id,
                    frame,
                    np.asarray(registration.T_world_frame.homogeneous),
                    registration.rms_m,
                    registration.worst_m,
                    registration.n_points,
                )
                self._stored_in[frame] = session_id

    def _record_event(self, kind: str, detail: dict[str, Any]) -> None:
        session_id = self.runtime.session_id
        if session_id is not None:
            t = self.runtime.snapshot().t
            self.runtime.recorder.event(session_id, None, t, kind, detail=detail)

    def reuse_stored(self) -> None:
        """Put the newest accepted registration of each frame in this database in force (the
        next ``serve`` reuses the last one; an unreadable stored entry is skipped)."""
        rows = self.runtime.store.connection.execute(
            "SELECT session_id, detail_json FROM events WHERE kind = 'registration_accepted'"
            " ORDER BY id DESC"
        ).fetchall()
        seen: set[str] = set()
        for session_id, detail_json in rows:
            try:
                detail = json.loads(detail_json)
                registration = Registration.from_dict(detail["registration"])
                wall = float(detail["accepted_wall"])
            except (RegistrationError, KeyError, TypeError, ValueError):
                continue
            if registration.frame in seen or registration.frame not in FRAMES:
                continue
            seen.add(registration.frame)
            with self._lock:
                self._install(registration, wall, f"reused from session {session_id}")

    def startup_lines(self) -> list[str]:
        """What ``serve`` prints at its start about each frame's registration in force, and
        whether it holds trials back: a flagged registration reused from an earlier run is
        otherwise first seen when a trial is refused."""
        with self._lock:
            if not self._current:
                return [
                    "registration: none in force (poses in the tracker and headset frames are "
                    "taken as world coordinates)"
                ]
            lines = []
            for frame, (registration, wall, origin) in sorted(self._current.items()):
                when = time.strftime("%Y-%m-%d %H:%M", time.localtime(wall))
                line = (
                    f"registration ({frame}): {origin}, accepted {when}, worst residual "
                    f"{registration.worst_m * 1000:.1f} mm"
                )
                if self._flagged(registration) and frame not in self._acknowledged:
                    line += (
                        f"; FLAGGED (over {self.threshold_m * 1000:.1f} mm): trials are "
                        "refused until it is redone or acknowledged"
                    )
                lines.append(line)
            return lines

    def check_can_start(self) -> None:
        """Refuse a trial while a registration is in progress or flagged and not acknowledged.

        Raises:
            SessionStateError: (409) with what to do.
        """
        with self._lock:
            if self.active:
                raise SessionStateError(
                    "a registration is in progress: accept or cancel it before a trial", None
                )
            for frame, (registration, _, _) in self._current.items():
                if self._flagged(registration) and frame not in self._acknowledged:
                    raise SessionStateError(
                        f"the {frame} registration's worst residual "
                        f"{registration.worst_m * 1000:.1f} mm is over "
                        f"{self.threshold_m * 1000:.1f} mm: redo the registration, or accept "
                        "it anyway (POST /api/registration/acknowledge)",
                        None,
                    )

    # --- what the API and the panel show -------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """GET /api/state's ``registration`` (and GET /api/registration)."""
        with self._lock:
            settled, error = self._arm_at_pose() if self.active else (False, None)
            k = len(self._world_pts)
            procedure = None
            if self.active:
                fit = self._fit
                procedure = {
                    "frame": self.frame,
                    "tip_m": self.tip_m.tolist(),
                    "poses": len(self._poses),
                    "points": k,
                    "pose_index": k if k < len(self._poses) else None,
                    "pose_m": self._poses[k].translation.tolist() if k < len(self._poses) else None,
                    "arm_error_m": error,
                    "arm_settled": settled,
                    "tracker_points_m": [p.tolist() for p in self._tracker_pts],
                    "world_points_m": [p.tolist() for p in self._world_pts],
                    "fit": None
                    if fit is None
                    else {
                        **fit.to_dict(),
                        "residuals_m": list(self._residuals),
                        "flagged": self._flagged(fit),
                    },
                }
            current = {
                frame: {
                    **registration.to_dict(),
                    "accepted_wall": wall,
                    "origin": origin,
                    "flagged": self._flagged(registration),
                    "acknowledged": frame in self._acknowledged,
                }
                for frame, (registration, wall, origin) in self._current.items()
            }
            return {
                "threshold_m": self.threshold_m,
                "in_force": current,
                "procedure": procedure,
                "recommended_points": RECOMMENDED_POINTS,
            }
