"""A logged session's hand poses played back as the hand, through the same path as a live input.

``serve --input replay --replay FILE [--replay-participant LABEL] [--session ID] [--trial ID]
[--speed X]`` reads the hand
poses a study database recorded (the ``samples`` table: the hand in W, on the session clock)
and streams them into :class:`app.inputs.hand.HandInput` as the source ``replay``, paced at the
recorded times divided by ``speed``. So a recorded session can be reviewed with the view: the
hand (the gizmo) moves as it did, and during a trial the mapping and the arm follow it as they
would follow a live tracker, under the same rules: one source at a time (an API stream is
refused while the replay drives), the jump guard (a recorded jump is held like a live one),
lost input (a gap in the recording, or the end of the replay, rests the arm), and the
plausibility bound (a recorded hand too far from this layout's start is refused and counted).

Only the hand is replayed: the desired and robot poses of the recording are what the session
computes again from it. The gap between two recorded trials (the experimenter's pause, a
questionnaire) is shortened to :data:`MAX_TRIAL_GAP_S` of recorded time; within a trial the
recorded timing is kept. The ``tracker_frames`` table holds a tracker's timestamps, not its
poses, so the samples' hand is the pose that is replayed whatever its source was.

Without ``--design``, ``serve`` runs the study design the replayed session ran
(:attr:`ReplayTrack.design_text`; the paper's when it stored none), so the session it writes
stores that design.
"""

from __future__ import annotations

import logging
import math
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from app.data.storage import HAND_COLUMNS
from app.errors import InputError, WandError
from app.experiment.frames import se3_from_position_wxyz
from app.inputs.hand import HandInput

log = logging.getLogger(__name__)

#: The hand source name of the replay (one hand source at a time: app.inputs.hand).
REPLAY_SOURCE = "replay"
#: Recorded time between two trials is shortened to this, s.
MAX_TRIAL_GAP_S = 1.0
#: Playback speeds accepted (times real time).
MIN_SPEED, MAX_SPEED = 0.05, 20.0


@dataclass(frozen=True)
class ReplayConfig:
    """What to replay.

    Attributes:
        path: a study database written by ``serve`` or ``simulate`` (read only).
        session_id: the session to replay (None: the last session with samples, of
            ``participant`` when given).
        trial_id: one trial of it (the ``trials.id`` in that file; None: all its trials).
        speed: times real time (1.0: as recorded).
        participant: the participant's label: only their sessions (None: anyone's).
    """

    path: Path
    session_id: int | None = None
    trial_id: int | None = None
    speed: float = 1.0
    participant: str | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and MIN_SPEED <= self.speed <= MAX_SPEED):
            raise InputError(
                f"--speed must be between {MIN_SPEED} and {MAX_SPEED} times real time, "
                f"got {self.speed}"
            )


class ReplayTrack(NamedTuple):
    """The recorded hand of a session: playback offsets (s of recorded time from the first
    pose, trial gaps shortened), positions (N, 3) in W (m), quaternions (N, 4) wxyz, the
    trial id of each pose, and the study design's text the session ran (None: none stored,
    as before schema version 3)."""

    offset_s: npt.NDArray[np.float64]
    position_m: npt.NDArray[np.float64]
    wxyz: npt.NDArray[np.float64]
    trial_id: npt.NDArray[np.int64]
    session_id: int
    design_text: str | None = None


def load_track(config: ReplayConfig) -> ReplayTrack:
    """Read the recorded hand poses of ``config``'s session (and trial).

    The file is opened read only (``mode=ro``): the replay never changes a recording, and a
    recording that another ``serve`` is writing can be replayed.

    Raises:
        InputError: no such file, not a study database, no such session or trial, or no hand
            poses recorded in it (the message lists what the file holds).
    """
    path = Path(config.path)
    if not path.is_file():
        raise InputError(f"--replay {path}: no such file")
    try:
        conn = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise InputError(f"--replay {path}: cannot open it: {exc}") from exc
    try:
        return _read_track(conn, path, config)
    except sqlite3.DatabaseError as exc:
        raise InputError(f"--replay {path} is not a wand-teleop study database: {exc}") from exc
    finally:
        conn.close()


def _read_track(conn: sqlite3.Connection, path: Path, config: ReplayConfig) -> ReplayTrack:
    with_samples = [
        int(r[0])
        for r in conn.execute(
            "SELECT DISTINCT trials.session_id FROM trials JOIN samples"
            " ON samples.trial_id = trials.id ORDER BY trials.session_id"
        )
    ]
    if not with_samples:
        raise InputError(f"--replay {path}: no session in it recorded a hand")
    if config.participant is not None:
        labels = {
            int(sid): str(label)
            for sid, label in conn.execute(
                "SELECT sessions.id, participants.label FROM sessions"
                " JOIN participants ON participants.id = sessions.participant_id"
            )
        }
        theirs = [sid for sid in with_samples if labels.get(sid) == config.participant]
        if not theirs:
            known = sorted({labels[sid] for sid in with_samples if sid in labels})
            raise InputError(
                f"--replay {path}: participant {config.participant!r} recorded no hand; "
                f"participants with one: {', '.join(known)}"
            )
        with_samples = theirs
    session_id = config.session_id if config.session_id is not None else with_samples[-1]
    if session_id not in with_samples:
        raise InputError(
            f"--replay {path}: session {session_id} has no recorded hand; sessions with one: "
            f"{', '.join(map(str, with_samples))}"
        )
    trials = [
        int(r[0])
        for r in conn.execute(
            "SELECT id FROM trials WHERE session_id = ? ORDER BY id", (session_id,)
        )
    ]
    if config.trial_id is not None:
        if config.trial_id not in trials:
            raise InputError(
                f"--replay {path}: session {session_id} has no trial {config.trial_id}; its "
                f"trials: {', '.join(map(str, trials))}"
            )
        trials = [config.trial_id]
    columns = ", ".join(HAND_COLUMNS)
    rows: list[tuple[Any, ...]] = []
    for trial_id in trials:
        rows.extend(
            conn.execute(
                f"SELECT trial_id, t, {columns} FROM samples WHERE trial_id = ? ORDER BY t",
                (trial_id,),
            ).fetchall()
        )
    data = np.array(
        [[np.nan if v is None else float(v) for v in r] for r in rows], dtype=np.float64
    ).reshape(-1, 2 + len(HAND_COLUMNS))
    data = data[np.all(np.isfinite(data), axis=1)]  # samples before the first hand pose
    if not len(data):
        raise InputError(f"--replay {path}: session {session_id} recorded no hand pose")
    trial_ids = data[:, 0].astype(np.int64)
    t = data[:, 1]
    steps = np.diff(t, prepend=t[0])
    new_trial = np.concatenate(([False], trial_ids[1:] != trial_ids[:-1]))
    steps = np.where(new_trial, np.minimum(np.maximum(steps, 0.0), MAX_TRIAL_GAP_S), steps)
    design_text = None
    if "design_text" in {r[1] for r in conn.execute("PRAGMA table_info(sessions)")}:
        row = conn.execute(
            "SELECT design_text FROM sessions WHERE id = ?", (session_id,)
        ).fetchone()
        design_text = None if row is None or row[0] is None else str(row[0])
    return ReplayTrack(
        np.cumsum(steps), data[:, 2:5], data[:, 5:9], trial_ids, session_id, design_text
    )


class ReplayHand:
    """Plays a :class:`ReplayTrack` into a :class:`HandInput` on its own thread.

    Each pose is submitted as a ``world`` stream pose of the source ``replay`` at its time;
    a pose the hand input refuses (another source drives, the jump guard, a pose too far from
    the start) is counted, never raised into the thread. A failure that is not a refusal goes to
    ``on_error`` (``serve`` makes it the fault state), and the replay ends.

    Args:
        track: the recorded hand.
        hand: the console's hand input.
        speed: times real time.
        clock: the monotonic clock the pacing reads.
    """

    def __init__(
        self,
        track: ReplayTrack,
        hand: HandInput,
        speed: float = 1.0,
        on_error: Callable[[Exception], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.track = track
        self.hand = hand
        self.speed = float(speed)
        self._on_error = on_error
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.poses_sent = 0
        self.poses_followed = 0
        self.poses_held = 0
        self.poses_refused = 0
        self.last_refusal = ""
        self.finished = False
        self.error = ""

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="wand-teleop-replay", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        try:
            self.play()
        except Exception as exc:  # the top of a long-lived thread: report, never end silently
            self.error = f"{type(exc).__name__}: {exc}"
            log.exception("replay failed")
            if self._on_error is not None:
                try:
                    self._on_error(exc)
                except Exception:  # the fault path itself failed: said, and the thread ends
                    log.exception("reporting the replay's failure failed")

    def play(self) -> None:
        """Submit every pose at its time (blocks until done or :meth:`close`)."""
        track = self.track
        t0 = self._clock()
        offsets = track.offset_s / self.speed
        for i in range(len(offsets)):
            wait = t0 + float(offsets[i]) - self._clock()
            if (wait > 0 and self._stop.wait(wait)) or self._stop.is_set():
                return
            self.poses_sent += 1
            try:  # a stored row that is no pose (a zero quaternion) is refused like any other
                T = se3_from_position_wxyz(track.position_m[i].tolist(), track.wxyz[i].tolist())
                ack = self.hand.submit_stream([("world", T, float(offsets[i]))], REPLAY_SOURCE)
            except WandError as exc:
                self.poses_refused += 1
                self.last_refusal = str(exc)
                continue
            self.poses_followed += ack.followed
            self.poses_held += ack.held
        self.finished = True

    def status(self) -> dict[str, Any]:
        """GET /api/state's ``inputs.replay``."""
        n = len(self.track.offset_s)
        return {
            "kind": "replay",
            "session_id": self.track.session_id,
            "trials": sorted({int(i) for i in self.track.trial_id}),
            "poses": n,
            "duration_s": float(self.track.offset_s[-1] / self.speed) if n else 0.0,
            "speed": self.speed,
            "poses_sent": self.poses_sent,
            "poses_followed": self.poses_followed,
            "poses_held": self.poses_held,
            "poses_refused": self.poses_refused,
            "last_refusal": self.last_refusal,
            "finished": self.finished,
            "error": self.error,
        }


def add_arguments(parser: Any) -> None:
    """``serve``'s replay flags (``--input replay`` chooses this source)."""
    group = parser.add_argument_group("replay of a recorded session (--input replay)")
    group.add_argument("--replay", type=Path, help="the study database to replay (read only)")
    group.add_argument(
        "--replay-participant",
        metavar="LABEL",
        default=None,
        help="replay this participant's last session (with --session: check it is theirs)",
    )
    group.add_argument(
        "--session", type=int, default=None, help="its session id (default: the last one)"
    )
    group.add_argument(
        "--trial", type=int, default=None, help="one trial id of that session (default: all)"
    )
    group.add_argument(
        "--speed", type=float, default=1.0, help="times real time (0.05 to 20; default 1)"
    )


def config_from_args(args: Any) -> ReplayConfig:
    """The replay of ``serve``'s flags.

    Raises:
        InputError: ``--replay`` missing or a speed out of range.
    """
    if args.replay is None:
        raise InputError("--input replay needs --replay FILE (a study database)")
    return ReplayConfig(args.replay, args.session, args.trial, args.speed, args.replay_participant)
