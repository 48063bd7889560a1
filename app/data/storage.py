"""The study database: SQLite in WAL mode, schema version 3 (``docs/architecture.md``).

Two ways in:

- :class:`Store`: one connection, synchronous, for everything that is not the control loop
  (participants, questionnaires from the API, the analysis and the export reading the data).
- :class:`Recorder`: the session's writer. The control loop only appends rows to an in-memory
  buffer; a background thread owns a second connection and inserts them in batches, one
  transaction per batch, so the loop never waits for the disk.

Units and frames: every ``t`` is seconds on the session clock, every ``*_wall`` a Unix time;
poses are stored in the world frame W as position (m) and a unit quaternion in **wxyz** order.
Joint positions ``q`` are stored as a BLOB of little-endian float64 values (rad).
"""

from __future__ import annotations

import atexit
import concurrent.futures
import fcntl
import itertools
import json
import numbers
import os
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from app.data.recording import MODES, row7, sample_row
from app.errors import (
    DuplicateAnswer,
    InvalidAnswer,
    InvalidPose,
    NotFound,
    StorageError,
    say_failure,
)

SCHEMA_VERSION = 3
#: Versions this program opens: older files are upgraded when opened writable (version 2 adds
#: the tracker_frames table; version 3 lets ``trials.mode`` hold the hybrid mappings, adds
#: ``trials.mapping_json`` and the sessions' design columns); read-only, they are read as they
#: are.
READABLE_SCHEMA_VERSIONS = (1, 2, 3)

# Version 3's addition to sessions: the study design each session ran (app.experiment.design):
# the file's text and its SHA-256.
_DESIGN_COLUMNS = (
    "ALTER TABLE sessions ADD COLUMN design_text TEXT;"
    "ALTER TABLE sessions ADD COLUMN design_sha256 TEXT"
)

# Version 2's addition: one row per tracker frame (a NatNet source's frames with Motive's stamps).
_TRACKER_FRAMES_SCHEMA = """
CREATE TABLE IF NOT EXISTS tracker_frames(
    session_id INTEGER NOT NULL REFERENCES sessions(id), t REAL NOT NULL, source TEXT NOT NULL,
    frame_number INTEGER NOT NULL, tracked INTEGER NOT NULL, stamp_mid_exposure INTEGER,
    stamp_data_received INTEGER, stamp_transmit INTEGER, clock_hz INTEGER);
CREATE INDEX IF NOT EXISTS tracker_frames_session_t ON tracker_frames(session_id, t)
"""

TARGET_KINDS = ("centre", "outer")
EVENT_KINDS = (
    "trial_started",
    "trial_ended",
    "trial_stopped",
    "target_shown",
    "entered_tolerance",
    "left_tolerance",
    "target_reached",
    "feedback_changed",
    "mode_changed",
    "reanchored",
    "estop",
    "rearmed",
    "watchdog_tripped",
    "watchdog_cleared",
    "trial_interrupted",
    "session_interrupted",
    "fault",
    "fault_cleared",
    "input_lost",
    "input_restored",
    "registration_accepted",
    "registration_acknowledged",
    "wand_length_changed",
)
#: Key of ``sessions.config_json`` that holds the session clock (s) when the row was made, so
#: that an interrupted session's ``ended_wall`` can be put at its last sample.
CLOCK_AT_START_KEY = "clock_at_start_s"
N_QUESTIONS = 6
LIKERT_MIN, LIKERT_MAX = -3, 3

_POSE = ("px", "py", "pz", "qw", "qx", "qy", "qz")


def _pose_columns(prefix: str) -> list[str]:
    return [f"{prefix}_{c}" for c in _POSE]


HAND_COLUMNS = _pose_columns("hand")
DES_COLUMNS = _pose_columns("des")
ROB_COLUMNS = _pose_columns("rob")
EFF_COLUMNS = _pose_columns("eff")
#: Columns of ``samples`` in table order (``q`` is the BLOB of joint positions).
SAMPLE_COLUMNS = (
    "trial_id",
    "t",
    "target_index",
    "feedback",
    "mode",
    *HAND_COLUMNS,
    *DES_COLUMNS,
    *ROB_COLUMNS,
    "q",
)


def _real(columns: Sequence[str]) -> str:
    return ", ".join(f"{c} REAL" for c in columns)


# Version 3's trials: the mode any of the mappings, and the mapping's parameters at the start.
_TRIALS_TABLE = (
    """CREATE TABLE {name}(
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id),
    mode TEXT NOT NULL CHECK(mode IN ("""
    + ",".join(f"'{m}'" for m in MODES)
    + """)), trial_number INTEGER NOT NULL,
    feedback INTEGER NOT NULL, t_start REAL NOT NULL, t_end REAL,
    completed INTEGER NOT NULL DEFAULT 0, mapping_json TEXT)"""
)

_SCHEMA = (
    f"""
CREATE TABLE schema_version(version INTEGER NOT NULL);
CREATE TABLE participants(
    id INTEGER PRIMARY KEY, label TEXT UNIQUE NOT NULL, participant_index INTEGER NOT NULL,
    simulated INTEGER NOT NULL, params_json TEXT, created_wall REAL NOT NULL);
CREATE TABLE sessions(
    id INTEGER PRIMARY KEY, participant_id INTEGER NOT NULL REFERENCES participants(id),
    robot TEXT NOT NULL, wand_length_m REAL NOT NULL, control_period_s REAL NOT NULL,
    sample_rate_hz REAL NOT NULL, seed INTEGER, config_json TEXT, started_wall REAL NOT NULL,
    ended_wall REAL, design_text TEXT, design_sha256 TEXT);
CREATE TABLE registrations(
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id),
    frame TEXT NOT NULL, matrix_json TEXT NOT NULL, rms_m REAL, worst_m REAL, n_points INTEGER);
{_TRIALS_TABLE.format(name="trials")};
CREATE TABLE targets(
    id INTEGER PRIMARY KEY, trial_id INTEGER NOT NULL REFERENCES trials(id),
    target_index INTEGER NOT NULL, kind TEXT NOT NULL CHECK(kind IN ('centre','outer')),
    {_real(HAND_COLUMNS)},
    {_real(EFF_COLUMNS)},
    t_shown REAL, t_reached REAL, UNIQUE(trial_id, target_index));
CREATE TABLE events(
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL, trial_id INTEGER, t REAL NOT NULL,
    kind TEXT NOT NULL, target_index INTEGER, detail_json TEXT);
CREATE TABLE samples(
    trial_id INTEGER NOT NULL, t REAL NOT NULL, target_index INTEGER NOT NULL,
    feedback INTEGER NOT NULL, mode TEXT NOT NULL,
    {_real(HAND_COLUMNS)},
    {_real(DES_COLUMNS)},
    {_real(ROB_COLUMNS)},
    q BLOB NOT NULL);
CREATE INDEX samples_trial_t ON samples(trial_id, t);
CREATE TABLE questionnaires(
    id INTEGER PRIMARY KEY, participant_id INTEGER NOT NULL REFERENCES participants(id),
    mode TEXT NOT NULL, feedback INTEGER NOT NULL,
    {", ".join(f"q{i} INTEGER NOT NULL CHECK(q{i} BETWEEN -3 AND 3)" for i in range(1, 7))},
    submitted_wall REAL NOT NULL, UNIQUE(participant_id, mode, feedback));
-- Indexes beyond the documented schema: the foreign keys the analysis joins on.
CREATE INDEX trials_session ON trials(session_id);
CREATE INDEX events_session ON events(session_id, t);
"""
    + _TRACKER_FRAMES_SCHEMA
)

_INSERT_SAMPLE = (
    f"INSERT INTO samples({', '.join(SAMPLE_COLUMNS)}) "
    f"VALUES ({', '.join('?' * len(SAMPLE_COLUMNS))})"
)
_INSERT_TARGET = (
    "INSERT INTO targets(trial_id, target_index, kind, "
    f"{', '.join(HAND_COLUMNS)}, {', '.join(EFF_COLUMNS)}) VALUES ({', '.join('?' * 17)})"
)


# --------------------------------------------------------------------------------------------
# Rows


@dataclass(frozen=True)
class Participant:
    """A participant (real or simulated); ``label`` is unique, ``participant_index`` 0-based."""

    id: int
    label: str
    participant_index: int
    simulated: bool
    params: dict[str, Any] | None
    created_wall: float


@dataclass(frozen=True)
class SessionRow:
    """One run of the console or the simulator for one participant."""

    id: int
    participant_id: int
    robot: str
    wand_length_m: float
    control_period_s: float
    sample_rate_hz: float
    seed: int | None
    config: dict[str, Any] | None
    started_wall: float
    ended_wall: float | None
    design_text: str | None = None
    design_sha256: str | None = None


@dataclass(frozen=True)
class Registration:
    """``matrix`` (4x4, m) maps coordinates of ``frame`` to the world W."""

    id: int
    session_id: int
    frame: str
    matrix: tuple[tuple[float, ...], ...]
    rms_m: float | None
    worst_m: float | None
    n_points: int | None


@dataclass(frozen=True)
class Trial:
    """A trial; ``t_start``/``t_end`` in seconds on the session clock."""

    id: int
    session_id: int
    mode: str
    trial_number: int
    feedback: bool
    t_start: float
    t_end: float | None
    completed: bool
    #: The mapping at the start: {"mode", "params"} (None: a trial from before schema 3).
    mapping: dict[str, Any] | None = None


@dataclass(frozen=True)
class Target:
    """A target of a trial: hand and effector poses in W as (px, py, pz, qw, qx, qy, qz)."""

    id: int
    trial_id: int
    target_index: int
    kind: str
    hand: tuple[float, ...]
    eff: tuple[float, ...]
    t_shown: float | None
    t_reached: float | None


@dataclass(frozen=True)
class Event:
    """Something that happened at ``t`` (session clock); ``kind`` is one of :data:`EVENT_KINDS`."""

    id: int
    session_id: int
    trial_id: int | None
    t: float
    kind: str
    target_index: int | None
    detail: dict[str, Any] | None


class TrackerFrameRow(NamedTuple):
    """One logged tracker frame (see :meth:`Recorder.tracker_frame`); stamps in clock ticks."""

    session_id: int
    t: float
    source: str
    frame_number: int
    tracked: int
    stamp_mid_exposure: int | None
    stamp_data_received: int | None
    stamp_transmit: int | None
    clock_hz: int | None

    @property
    def tracker_latency_s(self) -> float | None:
        """Mid-exposure to transmit inside the tracker, s (None without a clock)."""
        if not self.clock_hz or self.stamp_transmit is None or self.stamp_mid_exposure is None:
            return None
        return (self.stamp_transmit - self.stamp_mid_exposure) / self.clock_hz


@dataclass(frozen=True)
class Questionnaire:
    """Six answers in [-3, 3] for one participant, mode and feedback condition."""

    id: int
    participant_id: int
    mode: str
    feedback: bool
    answers: tuple[int, int, int, int, int, int]
    submitted_wall: float


# --------------------------------------------------------------------------------------------
# Validation shared by Store and Recorder


def _mode(mode: Any) -> str:
    # Accepts app.experiment.mapping.Mode as well as "direct"/"wand".
    value = getattr(mode, "value", mode)
    if value not in MODES:
        raise InvalidAnswer(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return str(value)


def _json(value: dict[str, Any] | None) -> str | None:
    return None if value is None else json.dumps(value, sort_keys=True, default=_json_default)


def _json_default(value: Any) -> Any:
    # numpy scalars and arrays (np.int64 is not a Python int) as plain numbers and lists.
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} cannot be stored as JSON: {value!r}")


def _unjson(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _matrix_json(matrix: Any) -> str:
    array = np.asarray(matrix, dtype=np.float64)
    if array.shape != (4, 4) or not np.all(np.isfinite(array)):
        raise InvalidPose(f"a registration matrix must be a finite 4x4 array, got {array.shape}")
    return json.dumps(array.tolist())


def _answers(answers: Iterable[Any]) -> tuple[int, int, int, int, int, int]:
    values = list(answers)
    if len(values) != N_QUESTIONS:
        raise InvalidAnswer(f"a questionnaire has exactly {N_QUESTIONS} answers, got {len(values)}")
    out: list[int] = []
    for i, value in enumerate(values, start=1):
        # bool is an int in Python, but True is not a Likert answer.
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
            raise InvalidAnswer(f"answer to question {i} must be an integer, got {value!r}")
        if not LIKERT_MIN <= int(value) <= LIKERT_MAX:
            raise InvalidAnswer(
                f"answer to question {i} must be in [{LIKERT_MIN}, {LIKERT_MAX}], got {value}"
            )
        out.append(int(value))
    return (out[0], out[1], out[2], out[3], out[4], out[5])


def _feedback(feedback: Any) -> int:
    if isinstance(feedback, bool | np.bool_) or feedback in (0, 1):
        return int(bool(feedback))
    raise InvalidAnswer(f"feedback must be a bool, got {feedback!r}")


# --------------------------------------------------------------------------------------------
# Connection and the SQL both classes run


def _connect(path: str | os.PathLike[str], read_only: bool = False) -> sqlite3.Connection:
    """Open (creating if needed) the database file, tuned and checked against the schema;
    ``read_only``: an existing study only, opened by SQLite read-only (nothing created or
    upgraded: the readers, export and replay, never change the file they read)."""
    file = Path(path)
    if str(path) == ":memory:" or file.is_dir():
        raise StorageError(f"{path}: the study database must be a file path")
    if read_only and not file.is_file():
        raise StorageError(f"no study database at {file}: give the path of an existing study")
    try:
        if read_only:
            conn = sqlite3.connect(
                f"file:{file.resolve()}?mode=ro", uri=True, isolation_level=None,
                check_same_thread=False, timeout=30.0,
            )  # fmt: skip
        else:
            file.parent.mkdir(parents=True, exist_ok=True)
            # isolation_level=None: we issue BEGIN/COMMIT ourselves, one transaction per batch.
            conn = sqlite3.connect(
                file, isolation_level=None, check_same_thread=False, timeout=30.0
            )
    except (OSError, sqlite3.Error) as exc:
        raise StorageError(_open_failure(file, exc)) from exc
    try:
        if not read_only:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StorageError(f"{file}: cannot switch the database to WAL mode (got {mode})")
            conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute("PRAGMA foreign_keys=ON")
        conn.execute("PRAGMA temp_store=MEMORY")
        conn.execute("PRAGMA cache_size=-65536")  # 64 MiB page cache: the samples index
        if not read_only:
            # Fewer, larger checkpoints: copying the WAL back every 4 MB slows bulk inserts.
            conn.execute("PRAGMA wal_autocheckpoint=10000")
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not tables and read_only:
            raise StorageError(f"{file} is not a wand-teleop study database (it is empty)")
        if not tables:
            conn.execute("BEGIN IMMEDIATE")
            # Another process may have created the schema between our check and the lock.
            if conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] == 0:
                for statement in _SCHEMA.split(";"):
                    if statement.strip():
                        conn.execute(statement)
                conn.execute("INSERT INTO schema_version(version) VALUES (?)", (SCHEMA_VERSION,))
            conn.execute("COMMIT")
            tables = {
                r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
        if "schema_version" not in tables:
            raise StorageError(
                f"{file} is an SQLite database but not a wand-teleop study database "
                f"(no schema_version table; tables: {', '.join(sorted(tables))}); "
                "choose another file"
            )
        versions = [r[0] for r in conn.execute("SELECT version FROM schema_version")]
        if len(versions) != 1 or versions[0] not in READABLE_SCHEMA_VERSIONS:
            readable = ", ".join(map(str, READABLE_SCHEMA_VERSIONS))
            raise StorageError(
                f"{file} has schema version {versions or 'none'}, this program reads versions "
                f"{readable}; use the wand-teleop release that wrote it or a new file"
            )
        if versions[0] < SCHEMA_VERSION and not read_only and not _read_only(file):
            _upgrade(conn)
            conn.execute("PRAGMA foreign_keys=ON")
    except sqlite3.DatabaseError as exc:
        conn.close()
        if (not read_only and _read_only(file)) or isinstance(exc, sqlite3.OperationalError):
            raise StorageError(_open_failure(file, exc)) from exc
        raise StorageError(f"{file} is not a wand-teleop study database: {exc}") from exc
    except BaseException:
        conn.close()
        raise
    return conn


def _upgrade(conn: sqlite3.Connection) -> None:
    """Up to the current version, in one transaction. 1 -> 2: add the tracker_frames table.
    2 -> 3: rebuild ``trials`` (SQLite cannot change a CHECK in place) with the hybrid modes
    allowed and a ``mapping_json`` column (NULL for the older trials, all Direct or Wand), and
    add the sessions' design columns (NULL: old sessions ran the paper's design)."""
    conn.execute("PRAGMA foreign_keys=OFF")  # the rebuild drops the table targets refer to
    conn.execute("BEGIN IMMEDIATE")
    try:
        # Another process may have upgraded it between our check and the lock.
        version = conn.execute("SELECT version FROM schema_version").fetchone()[0]
        if version < 2:
            for statement in _TRACKER_FRAMES_SCHEMA.split(";"):
                if statement.strip():
                    conn.execute(statement)
        if version < 3:
            conn.execute(_TRIALS_TABLE.format(name="trials_v3"))
            conn.execute(
                "INSERT INTO trials_v3(id, session_id, mode, trial_number, feedback, t_start,"
                " t_end, completed) SELECT id, session_id, mode, trial_number, feedback, t_start,"
                " t_end, completed FROM trials"
            )
            conn.execute("DROP TABLE trials")
            conn.execute("ALTER TABLE trials_v3 RENAME TO trials")
            conn.execute("CREATE INDEX IF NOT EXISTS trials_session ON trials(session_id)")
            broken = conn.execute("PRAGMA foreign_key_check").fetchall()
            if broken:
                raise StorageError(f"the upgrade to schema 3 left broken references: {broken}")
            columns = {r[1] for r in conn.execute("PRAGMA table_info(sessions)")}
            if "design_text" not in columns:
                for statement in _DESIGN_COLUMNS.split(";"):
                    conn.execute(statement)
        conn.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION,))
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


def _read_only(file: Path) -> bool:
    """Whether this process cannot write the file (or, for WAL's side files, its folder)."""
    folder = file.parent if file.parent.exists() else file.parent.parent
    return (file.exists() and not os.access(file, os.W_OK)) or not os.access(folder, os.W_OK)


def _open_failure(file: Path, exc: BaseException) -> str:
    """One line saying why ``file`` could not be opened for the study."""
    reason = str(exc).replace("\n", " ")
    if _read_only(file):
        return (
            f"{file}: the study database is read-only ({reason}); it must be writable, with "
            "its folder (SQLite writes the -wal and -shm files beside it): fix the permissions "
            "or the mount, or choose another file"
        )
    return f"{file}: cannot open the study database ({reason})"


class _Transaction:
    """``with _Transaction(conn):`` BEGIN ... COMMIT, ROLLBACK on any exception."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        # IMMEDIATE takes the write lock now, waiting up to the busy timeout if the other
        # connection (Recorder vs Store) is writing; a deferred BEGIN that reads and then writes
        # would fail at once with "database is locked" instead.
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        elif self.conn.in_transaction:
            self.conn.execute("ROLLBACK")


def _ensure_participant(
    conn: sqlite3.Connection,
    label: str,
    participant_index: int,
    simulated: bool,
    params: dict[str, Any] | None,
) -> int:
    if not isinstance(label, str) or not label.strip():
        raise InvalidAnswer(f"a participant label must be a non-empty string, got {label!r}")
    row = conn.execute("SELECT id FROM participants WHERE label = ?", (label,)).fetchone()
    if row is not None:
        return int(row[0])
    cursor = conn.execute(
        "INSERT INTO participants(label, participant_index, simulated, params_json, created_wall)"
        " VALUES (?, ?, ?, ?, ?)",
        (label, int(participant_index), int(bool(simulated)), _json(params), time.time()),
    )
    return int(cursor.lastrowid or 0)


def _insert_session(
    conn: sqlite3.Connection,
    session_id: int | None,
    participant_id: int,
    robot: str,
    wand_length_m: float,
    control_period_s: float,
    sample_rate_hz: float,
    seed: int | None,
    config: dict[str, Any] | None,
    design: tuple[str, str] | None = None,
) -> int:
    if (
        conn.execute("SELECT 1 FROM participants WHERE id = ?", (participant_id,)).fetchone()
        is None
    ):
        raise NotFound(f"no participant with id {participant_id}; create it first")
    cursor = conn.execute(
        "INSERT INTO sessions(id, participant_id, robot, wand_length_m, control_period_s,"
        " sample_rate_hz, seed, config_json, started_wall, design_text, design_sha256)"
        " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (
            session_id,
            int(participant_id),
            str(robot),
            float(wand_length_m),
            float(control_period_s),
            float(sample_rate_hz),
            None if seed is None else int(seed),
            _json(config),
            time.time(),
            None if design is None else str(design[0]),
            None if design is None else str(design[1]),
        ),
    )
    return int(cursor.lastrowid or 0)


def _end_session(conn: sqlite3.Connection, session_id: int, wall: float) -> None:
    cursor = conn.execute("UPDATE sessions SET ended_wall = ? WHERE id = ?", (wall, session_id))
    if cursor.rowcount == 0:
        raise NotFound(f"no session with id {session_id}")


class Interrupted(NamedTuple):
    """What :func:`close_interrupted` closed: ids of trials and sessions left open by a process
    that died (``kill -9``, a power cut) and the participants' labels of those sessions."""

    trials: tuple[int, ...]
    sessions: tuple[int, ...]
    participants: tuple[str, ...]


_INTERRUPTED_REASON = "the process writing it stopped without closing it (a crash or a kill)"


def close_interrupted(conn: sqlite3.Connection) -> Interrupted:
    """Close every trial and session left open, as interrupted, in one transaction.

    A trial's ``t_end`` becomes its last sample's ``t`` (else its last event's, else its
    ``t_start``), ``completed`` stays 0, and a ``trial_interrupted`` event at that time says so.
    A session's ``ended_wall`` is put at its last sample or event: ``started_wall`` plus the
    session clock elapsed since the row was made (``config_json``'s
    :data:`CLOCK_AT_START_KEY`; without it, ``started_wall``); a ``session_interrupted`` event
    is stamped with that last ``t``. Only the file's single writer may call this (the
    :class:`Recorder` does, once it holds the file's lock), or it would close another
    process's running trial.
    """
    closed_trials: list[int] = []
    closed_sessions: list[int] = []
    labels: list[str] = []
    with _Transaction(conn):
        open_trials = conn.execute(
            "SELECT id, session_id, t_start FROM trials WHERE t_end IS NULL ORDER BY id"
        ).fetchall()
        for trial_id, session_id, t_start in open_trials:
            last = conn.execute(
                "SELECT max(t) FROM samples WHERE trial_id = ?", (trial_id,)
            ).fetchone()[0]
            if last is None:
                last = conn.execute(
                    "SELECT max(t) FROM events WHERE trial_id = ?", (trial_id,)
                ).fetchone()[0]
            t_end = float(t_start if last is None else max(last, t_start))
            conn.execute(
                "UPDATE trials SET t_end = ?, completed = 0 WHERE id = ?", (t_end, trial_id)
            )
            conn.execute(
                "INSERT INTO events(session_id, trial_id, t, kind, detail_json)"
                " VALUES (?, ?, ?, ?, ?)",
                (
                    session_id,
                    trial_id,
                    t_end,
                    "trial_interrupted",
                    _json({"reason": _INTERRUPTED_REASON}),
                ),
            )
            closed_trials.append(int(trial_id))
        open_sessions = conn.execute(
            "SELECT s.id, s.started_wall, s.config_json, p.label FROM sessions s"
            " JOIN participants p ON p.id = s.participant_id WHERE s.ended_wall IS NULL"
            " ORDER BY s.id"
        ).fetchall()
        for session_id, started_wall, config_json, label in open_sessions:
            last_sample = conn.execute(
                "SELECT max(s.t) FROM samples s JOIN trials t ON t.id = s.trial_id"
                " WHERE t.session_id = ?",
                (session_id,),
            ).fetchone()[0]
            last_event = conn.execute(
                "SELECT max(t) FROM events WHERE session_id = ?", (session_id,)
            ).fetchone()[0]
            lasts = [x for x in (last_sample, last_event) if x is not None]
            clock0 = (_unjson(config_json) or {}).get(CLOCK_AT_START_KEY)
            last_t = max(lasts) if lasts else (clock0 if clock0 is not None else 0.0)
            ended = float(started_wall)
            if clock0 is not None and lasts:
                ended += max(0.0, float(last_t) - float(clock0))
            conn.execute("UPDATE sessions SET ended_wall = ? WHERE id = ?", (ended, session_id))
            conn.execute(
                "INSERT INTO events(session_id, trial_id, t, kind, detail_json)"
                " VALUES (?, NULL, ?, ?, ?)",
                (
                    session_id,
                    float(last_t),
                    "session_interrupted",
                    _json({"reason": _INTERRUPTED_REASON}),
                ),
            )
            closed_sessions.append(int(session_id))
            labels.append(str(label))
    return Interrupted(tuple(closed_trials), tuple(closed_sessions), tuple(dict.fromkeys(labels)))


class Progress(NamedTuple):
    """A participant's place in the protocol, from the database: the protocol trials completed
    (mode, trial number 1..7, feedback), in the order they ended, and the questionnaires
    answered (mode, feedback). Practice trials (number 0) and stopped trials do not count."""

    completed: tuple[tuple[str, int, bool], ...]
    answered: tuple[tuple[str, bool], ...]


def _progress(conn: sqlite3.Connection, participant_id: int) -> Progress:
    trials = conn.execute(
        "SELECT t.mode, t.trial_number, t.feedback FROM trials t"
        " JOIN sessions s ON s.id = t.session_id"
        " WHERE s.participant_id = ? AND t.completed = 1 AND t.trial_number > 0"
        " ORDER BY t.t_end, t.id",
        (int(participant_id),),
    ).fetchall()
    answered = conn.execute(
        "SELECT mode, feedback FROM questionnaires WHERE participant_id = ? ORDER BY id",
        (int(participant_id),),
    ).fetchall()
    return Progress(
        tuple(dict.fromkeys((str(m), int(n), bool(f)) for m, n, f in trials)),
        tuple((str(m), bool(f)) for m, f in answered),
    )


def _lock_holder(path: Path) -> str:
    """Best effort: 'pid N' of the process holding a flock on ``path`` (Linux /proc/locks)."""
    try:
        inode = os.stat(path).st_ino
        with open("/proc/locks", encoding="ascii") as locks:
            for line in locks:
                fields = line.split()
                if len(fields) > 5 and fields[1] == "FLOCK" and fields[5].endswith(f":{inode}"):
                    return f"pid {fields[4]}"
    except OSError:
        pass
    return "another process"


def being_written(path: str | os.PathLike[str]) -> bool:
    """Whether a Recorder (a serve or a simulate) holds the file's writer lock now: a reader
    can then tell a trial still running from one a stopped process left open. Never blocks,
    never takes the lock."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops the shared lock taken, if it was
    return False


def _take_writer_lock(path: Path) -> int:
    """An exclusive ``flock`` on the database file itself, held while its Recorder is open.

    SQLite locks with POSIX record locks, which on Linux are independent of ``flock``, so this
    lock means only "one writer of trials and samples" and never blocks a reader. The kernel
    drops it when the process dies, ``kill -9`` included, so a crash never leaves it behind.

    Raises:
        StorageError: another Recorder (this process or another) holds it.
    """
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise StorageError(
            f"{path} is already being written by {_lock_holder(path)} (another wand-teleop "
            "serve or simulate); stop it first or choose another database file"
        ) from None
    except BaseException:
        os.close(fd)
        raise
    return fd


def _registration_row(
    session_id: int,
    frame: str,
    matrix: Any,
    rms_m: float | None,
    worst_m: float | None,
    n_points: int | None,
) -> tuple[Any, ...]:
    return (
        int(session_id),
        str(frame),
        _matrix_json(matrix),
        None if rms_m is None else float(rms_m),
        None if worst_m is None else float(worst_m),
        None if n_points is None else int(n_points),
    )


_INSERT_REGISTRATION = (
    "INSERT INTO registrations(session_id, frame, matrix_json, rms_m, worst_m, n_points)"
    " VALUES (?, ?, ?, ?, ?, ?)"
)


def _participant(row: sqlite3.Row) -> Participant:
    return Participant(
        id=row["id"],
        label=row["label"],
        participant_index=row["participant_index"],
        simulated=bool(row["simulated"]),
        params=_unjson(row["params_json"]),
        created_wall=row["created_wall"],
    )


# --------------------------------------------------------------------------------------------
# Store


class Store:
    """Synchronous access to the study database file.

    One connection; every method takes a lock, so a Store may be shared between threads (the
    API's worker threads, for instance), though one Store per thread is the simpler use.
    Read access for the analysis: :attr:`connection` for queries, :meth:`iter_samples` to
    stream the samples table in chunks. ``read_only``: an existing study, which is never
    changed (no schema created in an empty file, no upgrade of an older one); its writes fail.
    """

    def __init__(self, path: str | os.PathLike[str], read_only: bool = False) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()
        self._conn = _connect(path, read_only)
        self._conn.row_factory = sqlite3.Row

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Store:
        """Open or create the database at ``path``; same as ``Store(path)``."""
        return cls(path)

    @property
    def connection(self) -> sqlite3.Connection:
        """The connection, for read-only queries (rows are :class:`sqlite3.Row`)."""
        return self._conn

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- participants and sessions -------------------------------------------------------------

    def ensure_participant(
        self,
        label: str,
        participant_index: int,
        simulated: bool = False,
        params: dict[str, Any] | None = None,
    ) -> int:
        """The id of the participant ``label``, created if it does not exist yet."""
        with self._lock, _Transaction(self._conn) as conn:
            return _ensure_participant(conn, label, participant_index, simulated, params)

    def progress(self, participant_id: int) -> Progress:
        """The participant's completed protocol trials and answered questionnaires (the
        Recorder's :meth:`Recorder.progress`, for a reader)."""
        with self._lock:
            return _progress(self._conn, participant_id)

    def participant(self, label_or_id: str | int) -> Participant:
        """The participant with this label (str) or id (int); :class:`NotFound` otherwise."""
        column = "label" if isinstance(label_or_id, str) else "id"
        key = label_or_id if isinstance(label_or_id, str) else int(label_or_id)
        with self._lock:
            row = self._conn.execute(
                f"SELECT * FROM participants WHERE {column} = ?", (key,)
            ).fetchone()
        if row is None:
            raise NotFound(f"no participant with {column} {label_or_id!r}")
        return _participant(row)

    def participants(self) -> list[Participant]:
        with self._lock:
            rows = self._conn.execute("SELECT * FROM participants ORDER BY id").fetchall()
        return [_participant(r) for r in rows]

    def create_session(
        self,
        participant_id: int,
        robot: str,
        wand_length_m: float,
        control_period_s: float,
        sample_rate_hz: float,
        seed: int | None = None,
        config: dict[str, Any] | None = None,
        design: tuple[str, str] | None = None,
    ) -> int:
        """A new session row (started now); :class:`NotFound` for an unknown participant.
        ``design``: the study design's (text, SHA-256)."""
        with self._lock, _Transaction(self._conn) as conn:
            return _insert_session(
                conn,
                None,
                participant_id,
                robot,
                wand_length_m,
                control_period_s,
                sample_rate_hz,
                seed,
                config,
                design,
            )

    def end_session(self, session_id: int) -> None:
        """Stamp the session's ``ended_wall`` with the current Unix time."""
        with self._lock, _Transaction(self._conn) as conn:
            _end_session(conn, session_id, time.time())

    def _select(self, table: str, order_by: str = "id", **equal: int | None) -> list[sqlite3.Row]:
        """``SELECT *`` from ``table`` where every column given equals its value (a None value
        is no filter), ordered; the readers below build their rows from it."""
        filters = [(column, value) for column, value in equal.items() if value is not None]
        where = " AND ".join(f"{column} = ?" for column, _ in filters)
        sql = f"SELECT * FROM {table} {'WHERE ' + where if where else ''} ORDER BY {order_by}"
        with self._lock:
            return self._conn.execute(sql, [value for _, value in filters]).fetchall()

    def sessions(self, participant_id: int | None = None) -> list[SessionRow]:
        return [
            SessionRow(
                id=r["id"],
                participant_id=r["participant_id"],
                robot=r["robot"],
                wand_length_m=r["wand_length_m"],
                control_period_s=r["control_period_s"],
                sample_rate_hz=r["sample_rate_hz"],
                seed=r["seed"],
                config=_unjson(r["config_json"]),
                started_wall=r["started_wall"],
                ended_wall=r["ended_wall"],
                design_text=r["design_text"] if "design_text" in r.keys() else None,  # noqa: SIM118
                design_sha256=r["design_sha256"] if "design_sha256" in r.keys() else None,  # noqa: SIM118
            )
            for r in self._select("sessions", participant_id=participant_id)
        ]

    def add_registration(
        self,
        session_id: int,
        frame: str,
        matrix: Any,
        rms_m: float | None,
        worst_m: float | None,
        n_points: int | None,
    ) -> int:
        """Store the 4x4 transform (m) from ``frame`` to W and its residuals (m)."""
        row = _registration_row(session_id, frame, matrix, rms_m, worst_m, n_points)
        with self._lock, _Transaction(self._conn) as conn:
            if (
                conn.execute("SELECT 1 FROM sessions WHERE id = ?", (session_id,)).fetchone()
                is None
            ):
                raise NotFound(f"no session with id {session_id}")
            return int(conn.execute(_INSERT_REGISTRATION, row).lastrowid or 0)

    def registrations(self, session_id: int | None = None) -> list[Registration]:
        return [
            Registration(
                id=r["id"],
                session_id=r["session_id"],
                frame=r["frame"],
                matrix=tuple(tuple(row) for row in json.loads(r["matrix_json"])),
                rms_m=r["rms_m"],
                worst_m=r["worst_m"],
                n_points=r["n_points"],
            )
            for r in self._select("registrations", session_id=session_id)
        ]

    # -- questionnaires ------------------------------------------------------------------------

    def add_questionnaire(
        self,
        participant_id: int,
        mode: Any,
        feedback: bool,
        answers: Iterable[int] | npt.NDArray[Any],
    ) -> int:
        """Store one questionnaire; raises InvalidAnswer, NotFound or DuplicateAnswer."""
        mode_value = _mode(mode)
        feedback_value = _feedback(feedback)
        values = _answers(answers)
        with self._lock, _Transaction(self._conn) as conn:
            participant = conn.execute(
                "SELECT label FROM participants WHERE id = ?", (participant_id,)
            ).fetchone()
            if participant is None:
                raise NotFound(f"no participant with id {participant_id}")
            try:
                cursor = conn.execute(
                    "INSERT INTO questionnaires(participant_id, mode, feedback, q1, q2, q3, q4, q5,"
                    " q6, submitted_wall) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (participant_id, mode_value, feedback_value, *values, time.time()),
                )
            except sqlite3.IntegrityError as exc:
                raise DuplicateAnswer(
                    f"participant {participant['label']} already answered the questionnaire for "
                    f"{mode_value} mode {'with' if feedback_value else 'without'} feedback"
                ) from exc
            return int(cursor.lastrowid or 0)

    def questionnaires(self, participant_id: int | None = None) -> list[Questionnaire]:
        return [
            Questionnaire(
                id=r["id"],
                participant_id=r["participant_id"],
                mode=r["mode"],
                feedback=bool(r["feedback"]),
                answers=(r["q1"], r["q2"], r["q3"], r["q4"], r["q5"], r["q6"]),
                submitted_wall=r["submitted_wall"],
            )
            for r in self._select("questionnaires", participant_id=participant_id)
        ]

    # -- trials, targets, events (written by the Recorder; read here) --------------------------

    def trials(self, session_id: int | None = None) -> list[Trial]:
        return [
            Trial(
                id=r["id"],
                session_id=r["session_id"],
                mode=r["mode"],
                trial_number=r["trial_number"],
                feedback=bool(r["feedback"]),
                t_start=r["t_start"],
                t_end=r["t_end"],
                completed=bool(r["completed"]),
                # A row of a file not upgraded (read-only) has no mapping_json.
                mapping=_unjson(r["mapping_json"]) if "mapping_json" in r.keys() else None,  # noqa: SIM118
            )
            for r in self._select("trials", session_id=session_id)
        ]

    def targets(self, trial_id: int | None = None) -> list[Target]:
        return [
            Target(
                id=r["id"],
                trial_id=r["trial_id"],
                target_index=r["target_index"],
                kind=r["kind"],
                hand=tuple(r[c] for c in HAND_COLUMNS),
                eff=tuple(r[c] for c in EFF_COLUMNS),
                t_shown=r["t_shown"],
                t_reached=r["t_reached"],
            )
            for r in self._select("targets", "trial_id, target_index", trial_id=trial_id)
        ]

    def events(self, session_id: int | None = None, trial_id: int | None = None) -> list[Event]:
        return [
            Event(
                id=r["id"],
                session_id=r["session_id"],
                trial_id=r["trial_id"],
                t=r["t"],
                kind=r["kind"],
                target_index=r["target_index"],
                detail=_unjson(r["detail_json"]),
            )
            for r in self._select("events", session_id=session_id, trial_id=trial_id)
        ]

    def tracker_frames(self, session_id: int) -> list[TrackerFrameRow]:
        """The tracker frames logged in a session, in arrival order (none in a version 1 file
        opened read-only, which has no such table)."""
        try:
            rows = self._select("tracker_frames", order_by="t, rowid", session_id=session_id)
        except sqlite3.OperationalError as exc:
            if "no such table" in str(exc):
                return []
            raise
        return [TrackerFrameRow(*tuple(r)) for r in rows]

    def sample_count(self, trial_ids: Iterable[int] | None = None) -> int:
        with self._lock:
            if trial_ids is None:
                return int(self._conn.execute("SELECT count(*) FROM samples").fetchone()[0])
            return sum(
                int(
                    self._conn.execute(
                        "SELECT count(*) FROM samples WHERE trial_id = ?", (int(i),)
                    ).fetchone()[0]
                )
                for i in trial_ids
            )

    def iter_samples(
        self, trial_ids: Iterable[int] | None = None, chunk_rows: int = 100_000
    ) -> Iterator[dict[str, npt.NDArray[Any]]]:
        """Stream samples ordered by (trial_id, t), at most ``chunk_rows`` rows per chunk.

        Each chunk is a dict of numpy columns named as in the ``samples`` table: ``trial_id``,
        ``target_index`` (int64), ``t`` and the pose columns (float64; W, m, wxyz), ``feedback``
        (bool), ``mode`` (str), and ``q`` decoded to float64 of shape (rows, nq) in rad. A chunk
        never mixes joint counts, so it may be shorter than ``chunk_rows`` where nq changes.
        Only one chunk is in memory at a time: a 50-million-row table streams in constant memory.
        """
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
        select = f"SELECT {', '.join(SAMPLE_COLUMNS)} FROM samples"
        # A plain cursor (tuples, not sqlite3.Row) on its own: faster, and the Row factory of
        # the shared connection is not needed for column-wise conversion.
        if trial_ids is None:
            queries: Iterable[tuple[str, tuple[int, ...]]] = [
                (f"{select} ORDER BY trial_id, t", ())
            ]
        else:
            queries = ((f"{select} WHERE trial_id = ? ORDER BY t", (int(i),)) for i in trial_ids)
        pending: list[tuple[Any, ...]] = []
        for sql, args in queries:
            cursor = self._conn.cursor()
            cursor.row_factory = None
            with self._lock:
                cursor.execute(sql, args)
            while True:
                with self._lock:
                    rows = cursor.fetchmany(chunk_rows - len(pending))
                if not rows:
                    break
                pending.extend(rows)
                if len(pending) >= chunk_rows:
                    yield from _sample_chunks(pending)
                    pending = []
        if pending:
            yield from _sample_chunks(pending)


def _sample_chunks(rows: list[tuple[Any, ...]]) -> Iterator[dict[str, npt.NDArray[Any]]]:
    """Column arrays for ``rows``, split where the length of the ``q`` BLOB changes."""
    q_index = len(SAMPLE_COLUMNS) - 1
    start = 0
    for _, group in itertools.groupby(rows, key=lambda r: len(r[q_index])):
        n = sum(1 for _ in group)
        yield _columns(rows[start : start + n])
        start += n


def _columns(rows: list[tuple[Any, ...]]) -> dict[str, npt.NDArray[Any]]:
    """Rows of one joint count -> numpy columns (see :meth:`Store.iter_samples`)."""
    nbytes = len(rows[0][-1])
    if nbytes == 0:  # numpy has no zero-width bytes field
        return _columns_slow(rows)
    # numpy converts a list of tuples into a structured array in C, about 3x faster than
    # column-wise conversion; the q BLOBs land as fixed-width bytes and are reinterpreted.
    fields = [(name, _FIELD_TYPES.get(name, "<f8")) for name in SAMPLE_COLUMNS[:-1]]
    try:
        table = np.array(rows, dtype=[*fields, ("q", f"S{nbytes}")])
    except (TypeError, ValueError):  # NULLs in a pose column (a file not written by us)
        return _columns_slow(rows)
    out: dict[str, npt.NDArray[Any]] = {
        name: np.ascontiguousarray(table[name]) for name, _ in fields
    }
    out["feedback"] = out["feedback"].astype(bool)
    out["q"] = (
        np.ascontiguousarray(table["q"]).view("<f8").astype(np.float64).reshape(len(rows), -1)
    )
    return out


_FIELD_TYPES = {"trial_id": "<i8", "target_index": "<i8", "feedback": "<i8", "mode": "U16"}


def _columns_slow(rows: list[tuple[Any, ...]]) -> dict[str, npt.NDArray[Any]]:
    columns = list(zip(*rows, strict=True))
    out: dict[str, npt.NDArray[Any]] = {}
    for name, values in zip(SAMPLE_COLUMNS, columns, strict=True):
        if name in ("trial_id", "target_index"):
            out[name] = np.array(values, dtype=np.int64)
        elif name == "feedback":
            out[name] = np.array(values, dtype=bool)
        elif name == "mode":
            out[name] = np.array(values, dtype=str)
        elif name == "q":
            q = np.frombuffer(b"".join(values), dtype="<f8").astype(np.float64)
            out[name] = q.reshape(len(rows), -1)
        else:
            out[name] = np.array(values, dtype=np.float64)  # NULL -> NaN
    return out


def decode_q(blob: bytes) -> npt.NDArray[np.float64]:
    """Joint positions (rad) from a ``samples.q`` BLOB."""
    return np.frombuffer(blob, dtype="<f8").astype(np.float64)


def encode_q(q: npt.ArrayLike) -> bytes:
    """The ``samples.q`` BLOB for joint positions ``q`` (rad): little-endian float64."""
    return np.ascontiguousarray(q, dtype="<f8").tobytes()


# --------------------------------------------------------------------------------------------
# Recorder


# A queued operation: (sql, rows) run with executemany, or a callable(conn) whose result goes
# to a Future (synchronous calls), or a marker Event set once everything before it is committed.
_Op = tuple[str, Any]

#: Default bound on the sample rows a Recorder holds in memory while the file cannot be written:
#: 20 minutes at 100 Hz, about 105 MB (a row is about 880 bytes of Python objects).
DEFAULT_MAX_HELD_ROWS = 120_000


class StorageHealth(NamedTuple):
    """Whether the Recorder's rows reach the file, and what waits in memory.

    Attributes:
        ok: the last write (or there was none yet) succeeded.
        error: while failing, what the database said (``"database or disk is full"``,
            ``"attempt to write a readonly database"``, ``"database is locked"``, ...).
        held_rows: sample rows recorded and not yet committed (held in memory; written in
            order once the file can be written again).
        max_held_rows: the bound on ``held_rows`` while failing; past it new samples are
            dropped (counted in ``dropped_rows``); trials, targets and events are always held.
        dropped_rows: sample rows dropped since the Recorder opened because the bound was hit.
        failing_since_wall: Unix time of the first failed write of this failure, or None.
        last_commit_wall: Unix time of the last committed transaction, or None.
        recorded_rows: sample rows recorded since the Recorder opened (committed, held or
            dropped): with nothing held, the file has ``recorded_rows - dropped_rows`` of them.
    """

    ok: bool
    error: str | None
    held_rows: int
    max_held_rows: int
    dropped_rows: int
    failing_since_wall: float | None
    last_commit_wall: float | None
    recorded_rows: int

    def as_json(self) -> dict[str, Any]:
        return self._asdict()


def _sample_rows(op: _Op) -> int:
    kind, payload = op
    return len(payload[1]) if kind == "sql" and payload[0] == _INSERT_SAMPLE else 0


class Recorder:
    """The session's non-blocking writer to the study database.

    ``sample`` and the other per-trial calls only append to memory; a daemon writer thread owns
    its own connection and inserts everything in the order it was called, one transaction per
    batch (``executemany``). Samples are handed to the writer every ``batch_rows`` rows or
    ``flush_interval_s`` seconds (50 ms), whichever comes first, and events at once, so a
    process killed mid-trial loses at most about 100 ms of rows. ``ensure_participant``,
    ``create_session`` and ``progress`` wait for the writer (they are called outside the
    control loop).

    One writer per file: the Recorder holds an exclusive ``flock`` on the database file while it
    is open, and a second Recorder on the same file (another ``serve``, say) is refused with a
    :class:`StorageError`. Holding the lock, it first closes what a dead writer left open
    (:func:`close_interrupted`; :attr:`interrupted` says what). It allocates the ids of
    sessions and trials in memory (``MAX(id)`` at start) so that ``start_trial`` returns at once.

    The file becoming unwritable (disk full, read-only, locked by another program for longer
    than ``busy_timeout_s``, an I/O error: SQLite's OperationalError) never raises into the
    caller: the rows are held in memory, in order, up to ``max_held_rows`` sample rows, and
    written again every ``retry_interval_s``; :meth:`health` (and ``on_health``, called from
    the writer thread on each change between ok and failing) says what failed and how much is
    held. Synchronous calls fail at once with a :class:`StorageError` meanwhile.

    Any other exception in the writer thread (a constraint violated by one statement) is not
    lost: it is raised, as a :class:`StorageError` whose ``__cause__`` is the original, by the
    next call, ``flush`` or ``close``. The failing statement is rolled back alone; everything
    else is still written.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        batch_rows: int = 2000,
        flush_interval_s: float = 0.05,
        max_held_rows: int = DEFAULT_MAX_HELD_ROWS,
        retry_interval_s: float = 0.25,
        busy_timeout_s: float = 1.0,
        on_health: Callable[[StorageHealth], None] | None = None,
        close_interrupted_rows: bool = True,
    ) -> None:
        self.path = Path(path)
        self._conn = _connect(path)  # used by the writer thread only after this constructor
        try:
            self._lock_fd = _take_writer_lock(self.path)
        except BaseException:
            self._conn.close()
            raise
        try:
            # A file locked by another program: fail (and hold the rows) after this long rather
            # than the 30 s a Store waits.
            self._conn.execute(f"PRAGMA busy_timeout={max(0, int(busy_timeout_s * 1000))}")
            self.interrupted = (
                close_interrupted(self._conn) if close_interrupted_rows else Interrupted((), (), ())
            )
            self._next_session = self._max_id("sessions")
            self._next_trial = self._max_id("trials")
        except sqlite3.Error as exc:
            self._release()
            raise StorageError(_open_failure(self.path, exc)) from exc
        except BaseException:
            self._release()
            raise
        self._batch_rows = max(1, int(batch_rows))
        self._flush_interval_s = float(flush_interval_s)
        self._retry_interval_s = float(retry_interval_s)
        self._max_held_rows = max(0, int(max_held_rows))
        self._on_health = on_health
        self._lock = threading.Lock()
        self._samples: list[tuple[Any, ...]] = []
        self._samples_since = time.monotonic()
        self._queue: queue.SimpleQueue[_Op] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._closed = False
        self._abandon = threading.Event()  # close() gave up waiting for a failing file
        # Health, written by the writer thread, read under self._lock.
        self._uncommitted = 0  # sample rows handed to the writer and not committed or dropped
        self._dropped = 0
        self._recorded = 0
        self._failure: str | None = None
        self._failing_since: float | None = None
        self._last_commit: float | None = None
        self._thread = threading.Thread(target=self._run, name="wand-teleop-recorder", daemon=True)
        self._thread.start()
        # A caller that dies (KeyboardInterrupt, an exception) still leaves a consistent file.
        atexit.register(self.close)

    def _max_id(self, table: str) -> int:
        return int(self._conn.execute(f"SELECT coalesce(max(id), 0) FROM {table}").fetchone()[0])

    def _release(self) -> None:
        self._conn.close()
        os.close(self._lock_fd)  # drops the flock

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the caller's side ---------------------------------------------------------------------

    def health(self) -> StorageHealth:
        """Whether rows reach the file, and how many wait in memory (cheap; any thread)."""
        with self._lock:
            return self._health_locked()

    def _health_locked(self) -> StorageHealth:
        return StorageHealth(
            ok=self._failure is None,
            error=self._failure,
            held_rows=self._uncommitted + len(self._samples),
            max_held_rows=self._max_held_rows,
            dropped_rows=self._dropped,
            failing_since_wall=self._failing_since,
            last_commit_wall=self._last_commit,
            recorded_rows=self._recorded,
        )

    def _check(self) -> None:
        if self._closed:
            raise StorageError(f"the recorder of {self.path} is closed")
        error, self._error = self._error, None
        if error is not None:
            raise StorageError(f"writing to {self.path} failed: {error}") from error

    def _hand_off_locked(self) -> None:
        if self._samples:
            self._uncommitted += len(self._samples)
            self._queue.put(("sql", (_INSERT_SAMPLE, self._samples)))
            self._samples = []
        self._samples_since = time.monotonic()

    def _put(self, sql: str, rows: list[tuple[Any, ...]]) -> None:
        self._check()
        with self._lock:
            if self._closed:  # closed by another thread since the check
                raise StorageError(f"the recorder of {self.path} is closed")
            self._hand_off_locked()  # samples recorded before this call are written before it
            if sql == _INSERT_SAMPLE:
                self._uncommitted += len(rows)
                self._recorded += len(rows)
            self._queue.put(("sql", (sql, rows)))

    def _call(self, fn: Callable[[sqlite3.Connection], Any]) -> Any:
        self._check()
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise StorageError(f"the recorder of {self.path} is closed")
            self._hand_off_locked()
            self._queue.put(("call", (fn, future)))
        while True:
            try:
                return future.result(timeout=0.5)
            except concurrent.futures.TimeoutError:
                if not self._thread.is_alive():  # nobody will ever answer (see _run)
                    raise StorageError(
                        f"the writer thread of {self.path} has stopped ({self._failure})"
                    ) from None

    def ensure_participant(
        self,
        label: str,
        participant_index: int,
        simulated: bool = False,
        params: dict[str, Any] | None = None,
    ) -> int:
        """The participant's id, created if needed (waits for the writer)."""
        return int(
            self._call(
                lambda conn: _ensure_participant(conn, label, participant_index, simulated, params)
            )
        )

    def progress(self, participant_id: int) -> Progress:
        """The participant's completed protocol trials and answered questionnaires, read after
        everything recorded so far is written (waits for the writer)."""
        result: Progress = self._call(lambda conn: _progress(conn, participant_id))
        return result

    def create_session(
        self,
        participant_id: int,
        robot: str,
        wand_length_m: float,
        control_period_s: float,
        sample_rate_hz: float,
        seed: int | None = None,
        config: dict[str, Any] | None = None,
        design: tuple[str, str] | None = None,
    ) -> int:
        """A new session; waits for the insert, so an unknown participant raises NotFound.
        ``design``: the study design's (text, SHA-256)."""
        with self._lock:
            self._next_session += 1
            session_id = self._next_session
        self._call(
            lambda conn: _insert_session(
                conn,
                session_id,
                participant_id,
                robot,
                wand_length_m,
                control_period_s,
                sample_rate_hz,
                seed,
                config,
                design,
            )
        )
        return session_id

    def end_session(self, session_id: int) -> None:
        """Stamp ``ended_wall`` with the current Unix time (queued)."""
        self._put("UPDATE sessions SET ended_wall = ? WHERE id = ?", [(time.time(), session_id)])

    def add_registration(
        self,
        session_id: int,
        frame: str,
        matrix: Any,
        rms_m: float | None,
        worst_m: float | None,
        n_points: int | None,
    ) -> None:
        """Queue the 4x4 transform (m) from ``frame`` to W and its residuals (m)."""
        row = _registration_row(session_id, frame, matrix, rms_m, worst_m, n_points)
        self._put(_INSERT_REGISTRATION, [row])

    def start_trial(
        self,
        session_id: int,
        mode: Any,
        trial_number: int,
        feedback: bool,
        t_start: float,
        mapping: dict[str, Any] | None = None,
    ) -> int:
        """The new trial's id, at once; the row is inserted by the writer. ``mapping``: the
        mapping's mode and parameters ({"mode", "params"}), stored as ``mapping_json``."""
        row_mode = _mode(mode)
        mapping_json = _json(mapping)
        self._check()
        with self._lock:
            self._next_trial += 1
            trial_id = self._next_trial
        self._put(
            "INSERT INTO trials(id, session_id, mode, trial_number, feedback, t_start,"
            " mapping_json) VALUES (?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    trial_id,
                    session_id,
                    row_mode,
                    int(trial_number),
                    int(bool(feedback)),
                    t_start,
                    mapping_json,
                )
            ],
        )
        return trial_id

    def add_targets(self, trial_id: int, targets: Iterable[tuple[int, str, Any, Any]]) -> None:
        """Queue the trial's targets: (target_index, kind, hand_row7, eff_row7), poses in W."""
        rows = []
        for target_index, kind, hand, eff in targets:
            if kind not in TARGET_KINDS:
                raise InvalidAnswer(f"target kind must be one of {TARGET_KINDS}, got {kind!r}")
            rows.append(
                (
                    trial_id,
                    int(target_index),
                    kind,
                    *row7(hand, "hand target"),
                    *row7(eff, "effector target"),
                )
            )
        self._put(_INSERT_TARGET, rows)

    def target_shown(self, trial_id: int, target_index: int, t: float) -> None:
        self._put(
            "UPDATE targets SET t_shown = ? WHERE trial_id = ? AND target_index = ?",
            [(float(t), trial_id, int(target_index))],
        )

    def target_reached(self, trial_id: int, target_index: int, t: float) -> None:
        self._put(
            "UPDATE targets SET t_reached = ? WHERE trial_id = ? AND target_index = ?",
            [(float(t), trial_id, int(target_index))],
        )

    def end_trial(self, trial_id: int, t_end: float, completed: bool) -> None:
        self._put(
            "UPDATE trials SET t_end = ?, completed = ? WHERE id = ?",
            [(float(t_end), int(bool(completed)), trial_id)],
        )

    def event(
        self,
        session_id: int,
        trial_id: int | None,
        t: float,
        kind: str,
        target_index: int | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        """Queue an event; ``kind`` must be one of :data:`EVENT_KINDS`."""
        if kind not in EVENT_KINDS:
            raise StorageError(f"unknown event kind {kind!r}; known: {', '.join(EVENT_KINDS)}")
        self._put(
            "INSERT INTO events(session_id, trial_id, t, kind, target_index, detail_json)"
            " VALUES (?, ?, ?, ?, ?, ?)",
            [
                (
                    session_id,
                    trial_id,
                    float(t),
                    kind,
                    None if target_index is None else int(target_index),
                    _json(detail),
                )
            ],
        )

    def tracker_frame(
        self,
        session_id: int,
        t: float,
        source: str,
        frame_number: int,
        tracked: bool,
        stamps: tuple[int, int, int],
        clock_hz: int,
    ) -> None:
        """Queue one tracker frame: its arrival time ``t`` (session clock), the frame number,
        whether the hand's body was tracked, and the tracker's mid-exposure, data-received and
        transmit stamps (ticks of ``clock_hz``), so the tracking latency can be read beside the
        samples."""
        self._put(
            "INSERT INTO tracker_frames(session_id, t, source, frame_number, tracked, "
            "stamp_mid_exposure, stamp_data_received, stamp_transmit, clock_hz) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    session_id, float(t), source, int(frame_number), int(bool(tracked)),
                    *(int(v) for v in stamps), int(clock_hz),
                )
            ],
        )  # fmt: skip

    def sample(
        self,
        trial_id: int,
        t: float,
        target_index: int,
        feedback: bool,
        mode: Any,
        hand_row7: Any,
        des_row7: Any,
        rob_row7: Any,
        q: npt.ArrayLike,
    ) -> None:
        """Append one sample (poses in W as px, py, pz, qw, qx, qy, qz; q in rad). Never blocks
        on the disk: the row goes to memory and the batch to the writer thread."""
        if self._error is not None or self._closed:
            self._check()
        row = sample_row(
            trial_id, t, target_index, feedback, mode, hand_row7, des_row7, rob_row7, q
        )
        with self._lock:
            self._samples.append(row)
            self._recorded += 1
            if (
                len(self._samples) >= self._batch_rows
                or time.monotonic() - self._samples_since >= self._flush_interval_s
            ):
                self._hand_off_locked()

    def add_sample_rows(self, rows: list[tuple[Any, ...]]) -> None:
        """Queue rows built by :func:`sample_row`, in order, after everything recorded so far
        (``simulate`` holds a trial's rows and hands them over between trials)."""
        if rows:
            self._put(_INSERT_SAMPLE, rows)

    def flush(self) -> None:
        """Block until everything recorded so far is committed; raise a writer error if any,
        or a :class:`StorageError` while the file cannot be written (the rows stay held)."""
        self._check()
        done = threading.Event()
        with self._lock:
            self._hand_off_locked()
            self._queue.put(("mark", done))
        self._wait(done, fail_on_failure=True)
        self._check()

    def _wait(self, done: threading.Event, fail_on_failure: bool = False) -> None:
        while not done.wait(0.05 if fail_on_failure else 0.5):
            if not self._thread.is_alive():  # cannot happen unless the interpreter is dying
                raise StorageError(f"the writer thread of {self.path} has stopped")
            if fail_on_failure:
                health = self.health()
                if not health.ok:
                    raise StorageError(
                        f"writing to {self.path} fails ({health.error}); "
                        f"{health.held_rows} rows held in memory"
                    )

    def close(self, timeout_s: float = 5.0) -> None:
        """Write everything, stop the writer and close the file. Idempotent.

        While the file cannot be written, close retries for ``timeout_s`` and then gives up:
        the held rows are lost and a :class:`StorageError` says how many.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._hand_off_locked()
            done = threading.Event()
            self._queue.put(("stop", done))
        atexit.unregister(self.close)
        lost = 0
        try:
            if self._thread.is_alive():
                if not done.wait(timeout_s):
                    lost = self.health().held_rows
                    self._abandon.set()
                self._wait(done)
                self._thread.join()
        finally:
            self._release()
        error, self._error = self._error, None
        if lost or self._failure is not None:
            raise StorageError(
                f"writing to {self.path} failed ({self._failure}); "
                f"{lost} sample rows could not be written"
            )
        if error is not None:
            raise StorageError(f"writing to {self.path} failed: {error}") from error

    # -- the writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        """The writer thread's top: what ends it otherwise (a failure outside the statements it
        runs) is reported as the file failing, through :meth:`health` and ``on_health`` (the
        console's fault state: the arm stops and the fault is shown), and the calls waiting
        for it fail at once instead of waiting for ever."""
        try:
            self._write_loop()
        except BaseException as exc:
            self._writer_stopped(exc)
            if not isinstance(exc, Exception):
                raise

    def _writer_stopped(self, exc: BaseException) -> None:
        with self._lock:
            self._failure = f"the writer thread stopped: {type(exc).__name__}: {exc}"
            if self._failing_since is None:
                self._failing_since = time.time()
            health = self._health_locked()
        say_failure(f"{self.path}: {self._failure}", exc)
        while True:  # nothing more is taken from the queue: answer whoever waits on it
            try:
                kind, payload = self._queue.get_nowait()
            except queue.Empty:
                break
            if kind == "call":
                payload[1].set_exception(StorageError(f"writing to {self.path} failed: {exc}"))
            elif kind in ("mark", "stop"):
                payload.set()
        self._notify(health)

    def _notify(self, health: StorageHealth) -> None:
        """``on_health(health)``; a failing callback is said, and does not end the writer."""
        if self._on_health is None:
            return
        try:
            self._on_health(health)
        except Exception as exc:
            say_failure(f"{self.path}: reporting the database's health failed", exc)

    def _write_loop(self) -> None:
        held: list[_Op] = []  # operations not committed because the file cannot be written
        held_rows = 0
        next_try = 0.0
        while True:
            try:
                op: _Op | None = self._queue.get(
                    timeout=self._retry_interval_s if held else self._flush_interval_s
                )
            except queue.Empty:
                op = None
                if not held:
                    # Nothing queued: write samples that have waited in memory for too long.
                    # Under the lock an empty queue means every earlier operation is already
                    # done, so the order (a trial before its samples) holds.
                    with self._lock:
                        if not self._samples or not self._queue.empty():
                            continue
                        self._uncommitted += len(self._samples)
                        op = ("sql", (_INSERT_SAMPLE, self._samples))
                        self._samples = []
                        self._samples_since = time.monotonic()
            batch = [] if op is None else [op]
            # While failing, drain everything, so that the bound below holds for the queue too.
            while held or len(batch) < 512:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            if held:
                held_rows = self._hold(held, held_rows, batch)
                if self._abandon.is_set():
                    self._give_up(held)
                    return
                if time.monotonic() < next_try and not any(k == "stop" for k, _ in held):
                    continue
                batch, held, held_rows = held, [], 0
            held = self._write(batch)
            if held:
                held_rows = sum(_sample_rows(o) for o in held)
                next_try = time.monotonic() + self._retry_interval_s
                # close() waits: try again until it gives up.
                if any(k == "stop" for k, _ in held) and self._abandon.wait(self._retry_interval_s):
                    self._give_up(held)
                    return
                continue
            if any(kind == "stop" for kind, _ in batch):
                return

    def _hold(self, held: list[_Op], held_rows: int, new: list[_Op]) -> int:
        """Append ``new`` to ``held``, dropping sample rows past the bound; the new count."""
        for op in new:
            n = _sample_rows(op)
            if n == 0:
                if op[0] == "call":  # a caller waits: do not keep it waiting for the disk
                    op[1][1].set_exception(
                        StorageError(f"writing to {self.path} fails ({self._failure})")
                    )
                    continue
                held.append(op)
                continue
            room = self._max_held_rows - held_rows
            keep = max(0, min(n, room))
            if keep < n:
                with self._lock:
                    self._dropped += n - keep
                    self._uncommitted -= n - keep
            if keep:
                sql, rows = op[1]
                held.append(("sql", (sql, rows[:keep])))
                held_rows += keep
        return held_rows

    def _give_up(self, held: list[_Op]) -> None:
        with self._lock:
            self._uncommitted = 0
        for kind, payload in held:
            if kind in ("mark", "stop"):
                payload.set()

    def _committed(self, ops: list[_Op]) -> None:
        rows = sum(_sample_rows(o) for o in ops)
        with self._lock:
            self._uncommitted -= rows
            self._last_commit = time.time()
            recovered = self._failure is not None
            self._failure = None
            self._failing_since = None
            health = self._health_locked()
        if recovered:
            self._notify(health)

    def _failing(self, ops: list[_Op], exc: BaseException) -> list[_Op]:
        """The file cannot be written: keep ``ops`` (calls fail at once); returns them."""
        with self._lock:
            first = self._failure is None
            self._failure = str(exc)
            if first:
                self._failing_since = time.time()
            health = self._health_locked()
        if first:
            self._notify(health)
        kept: list[_Op] = []
        for op in ops:
            if op[0] == "call":
                op[1][1].set_exception(StorageError(f"writing to {self.path} fails ({exc})"))
            else:
                kept.append(op)
        return kept

    def _write(self, batch: list[_Op]) -> list[_Op]:
        """Run ``batch`` in order; returns what could not be written because the file cannot
        be written now (the first failing operation and everything after it)."""
        work = [op for op in batch if op[0] in ("sql", "call")]
        results: list[Any] = []
        if work:
            try:
                with _Transaction(self._conn) as conn:
                    results = [self._apply(conn, op) for op in work]
            except sqlite3.OperationalError as exc:
                return self._failing(batch, exc)
            except Exception:
                return self._write_one_by_one(batch)
        for op, result in zip(work, results, strict=True):
            if op[0] == "call":
                op[1][1].set_result(result)
        self._committed(work)
        self._set_marks(batch)
        return []

    def _write_one_by_one(self, batch: list[_Op]) -> list[_Op]:
        # Retry one by one, so only the failing operation is lost (and reported).
        for i, op in enumerate(batch):
            if op[0] not in ("sql", "call"):
                self._set_marks([op])
                continue
            try:
                with _Transaction(self._conn) as conn:
                    result = self._apply(conn, op)
            except sqlite3.OperationalError as exc:
                return self._failing(batch[i:], exc)
            except Exception as exc:
                if op[0] == "call":
                    op[1][1].set_exception(exc)
                else:
                    if self._error is None:
                        self._error = exc
                    with self._lock:  # a failed statement's rows will never be written
                        self._uncommitted -= _sample_rows(op)
            else:
                if op[0] == "call":
                    op[1][1].set_result(result)
                self._committed([op])
        return []

    @staticmethod
    def _set_marks(batch: list[_Op]) -> None:
        for kind, payload in batch:
            if kind in ("mark", "stop"):
                payload.set()

    @staticmethod
    def _apply(conn: sqlite3.Connection, op: _Op) -> Any:
        kind, payload = op
        if kind == "sql":
            sql, rows = payload
            conn.executemany(sql, rows)
            return None
        fn, _future = payload
        return fn(conn)
