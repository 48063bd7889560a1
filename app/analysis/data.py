"""Reading a study database for the analysis, one trial at a time.

The schema is the one in ``docs/architecture.md`` ("Storage schema", version 1). The database is
opened read-only; samples are streamed per trial (``WHERE trial_id = ?``, served by the
``samples_trial_t`` index) so memory stays bounded by the longest trial whatever the study size
or logging rate. Poses come back as (N, 7) arrays: position (m) then wxyz quaternion, in W.

A trial's samples are read with connectorx (:class:`SampleReader`), which decodes the rows in
native code straight into Arrow columns: Python's ``sqlite3`` makes a Python float for every
value (23 per sample), and that alone took most of a report's time. Only the columns the
analysis uses are read (not the joint positions ``q``, nor ``mode`` or ``feedback``).
"""

from __future__ import annotations

import math
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import connectorx
import numpy as np
import pandas as pd

from app.analysis.metrics import TrialSamples, TrialTargets
from app.errors import StorageError

_POSE = ("px", "py", "pz", "qw", "qx", "qy", "qz")
_REQUIRED_TABLES = ("participants", "sessions", "trials", "targets", "samples", "questionnaires")
QUESTIONS = ("q1", "q2", "q3", "q4", "q5", "q6")
#: Rows converted to numpy at a time when reading a trial's samples.
FETCH_ROWS = 20000

SAMPLE_COLUMNS = (
    "t",
    "target_index",
    *(f"{prefix}_{c}" for prefix in ("hand", "des", "rob") for c in _POSE),
)
_SAMPLES_SQL = f"SELECT {', '.join(SAMPLE_COLUMNS)} FROM samples WHERE trial_id = ? ORDER BY t"
_TARGETS_SQL = (
    "SELECT target_index, kind, "
    + ", ".join(f"{prefix}_{c}" for prefix in ("hand", "eff") for c in _POSE)
    + ", t_shown, t_reached FROM targets WHERE trial_id = ? ORDER BY target_index"
)


@dataclass(frozen=True)
class TrialInfo:
    """One row of ``trials`` with its participant and session's logging rate."""

    trial_id: int
    session_id: int
    participant_id: int
    participant: str
    mode: str
    trial_number: int
    feedback: bool
    completed: bool
    sample_rate_hz: float
    #: session clock (s) at the trial's end; None while it runs or when a process that stopped
    #: left it open (closed as interrupted at the next writable open of the file).
    t_end: float | None = None


def open_study(path: str | Path) -> sqlite3.Connection:
    """Open a study database read-only and check it has the analysis tables.

    Raises:
        StorageError: the file does not exist, is not SQLite, or lacks a table of the schema.
    """
    path = Path(path)
    if path.is_dir():
        raise StorageError(
            f"{path} is a folder: give the study database file in it (--db {path}/<name>.sqlite)"
        )
    if not path.is_file():
        raise StorageError(
            f"no study database at {path}: run `wand-teleop simulate --db {path}` or give the "
            "path of an existing study with --db"
        )
    try:
        conn = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
        names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as exc:
        raise StorageError(f"{path} is not a readable SQLite database: {exc}") from exc
    missing = [t for t in _REQUIRED_TABLES if t not in names]
    if missing:
        conn.close()
        raise StorageError(
            f"{path} is not a wand-teleop study database (missing tables: {', '.join(missing)})"
        )
    return conn


def load_trials(conn: sqlite3.Connection) -> list[TrialInfo]:
    """Every trial (practice, stopped and interrupted ones too: the report's
    ``select_trials`` chooses), ordered by participant, then by start time."""
    rows = conn.execute(
        "SELECT tr.id, tr.session_id, p.id, p.label, tr.mode, tr.trial_number, tr.feedback, "
        "tr.completed, s.sample_rate_hz, tr.t_end FROM trials tr "
        "JOIN sessions s ON s.id = tr.session_id "
        "JOIN participants p ON p.id = s.participant_id "
        "ORDER BY p.participant_index, p.id, tr.t_start, tr.id"
    ).fetchall()
    return [
        TrialInfo(
            trial_id=int(r[0]),
            session_id=int(r[1]),
            participant_id=int(r[2]),
            participant=str(r[3]),
            mode=str(r[4]),
            trial_number=int(r[5]),
            feedback=bool(r[6]),
            completed=bool(r[7]),
            sample_rate_hz=float(r[8]),
            t_end=None if r[9] is None else float(r[9]),
        )
        for r in rows
    ]


def participant_labels(conn: sqlite3.Connection) -> list[str]:
    """Labels of every participant, in protocol order."""
    rows = conn.execute("SELECT label FROM participants ORDER BY participant_index, id")
    return [str(r[0]) for r in rows]


def simulated_participants(conn: sqlite3.Connection) -> int:
    """How many participants are stored as simulated (``participants.simulated``)."""
    return int(conn.execute("SELECT count(*) FROM participants WHERE simulated").fetchone()[0])


def _floats(values: list[object]) -> np.ndarray:
    return np.array([math.nan if v is None else v for v in values], dtype=np.float64)


def load_targets(conn: sqlite3.Connection, trial_id: int) -> TrialTargets:
    """The targets of a trial; missing times (never shown / never reached) become NaN."""
    rows = conn.execute(_TARGETS_SQL, (trial_id,)).fetchall()
    if not rows:
        empty = np.zeros((0, 7))
        return TrialTargets(
            np.zeros(0, dtype=np.int64), (), empty, empty.copy(), np.zeros(0), np.zeros(0)
        )
    cols = list(zip(*rows, strict=True))
    numbers = np.array(
        [[math.nan if v is None else v for v in r[2:16]] for r in rows], dtype=np.float64
    )
    return TrialTargets(
        target_index=np.array(cols[0], dtype=np.int64),
        kind=tuple(str(k) for k in cols[1]),
        hand=numbers[:, :7],
        eff=numbers[:, 7:14],
        t_shown=_floats(list(cols[16])),
        t_reached=_floats(list(cols[17])),
    )


def read_trial_array(conn: sqlite3.Connection, trial_id: int) -> np.ndarray:
    """The raw (N, 23) float array of a trial's samples in ``SAMPLE_COLUMNS`` order (no ``q``),
    through Python's ``sqlite3`` (the reference :class:`SampleReader` is checked against)."""
    # In chunks: a 1 kHz trial as Python tuples would take several times its numpy size.
    cursor = conn.execute(_SAMPLES_SQL, (trial_id,))
    chunks = []
    while rows := cursor.fetchmany(FETCH_ROWS):
        chunks.append(np.array(rows, dtype=np.float64))
    if not chunks:
        return np.zeros((0, len(SAMPLE_COLUMNS)))
    return chunks[0] if len(chunks) == 1 else np.concatenate(chunks)


def _samples_of(a: np.ndarray) -> TrialSamples:
    return TrialSamples(
        t=np.ascontiguousarray(a[:, 0]),
        target_index=a[:, 1].astype(np.int64),
        hand=np.ascontiguousarray(a[:, 2:9]),
        des=np.ascontiguousarray(a[:, 9:16]),
        rob=np.ascontiguousarray(a[:, 16:23]),
    )


def load_trial_samples(conn: sqlite3.Connection, trial_id: int) -> TrialSamples:
    """The samples of one trial ordered by time, through ``sqlite3`` (no ``q``)."""
    return _samples_of(read_trial_array(conn, trial_id))


class SampleReader:
    """Reads one trial's samples at a time from the study file at ``path`` with connectorx.

    Each call is one query (``WHERE trial_id = ? ORDER BY t`` on the ``samples_trial_t`` index)
    whose rows land in Arrow columns without a Python object per value. The file is only read.
    """

    def __init__(self, path: str | Path) -> None:
        self.uri = "sqlite://" + quote(str(Path(path).resolve()))

    def _table(self, trial_id: int) -> Any:
        sql = _SAMPLES_SQL.replace("?", str(int(trial_id)))
        try:
            table = connectorx.read_sql(self.uri, sql, return_type="arrow")
        except Exception as exc:  # connectorx raises its own RuntimeError/PanicException types
            raise StorageError(f"cannot read the samples of trial {trial_id}: {exc}") from exc
        return table

    def array(self, trial_id: int) -> np.ndarray:
        """The (N, 23) float array of a trial in ``SAMPLE_COLUMNS`` order (as
        :func:`read_trial_array`)."""
        table = self._table(trial_id)
        return np.column_stack([c.to_numpy() for c in table.columns]).astype(np.float64)

    def samples(self, trial_id: int) -> TrialSamples:
        """The samples of one trial ordered by time (the joint positions ``q`` are not read)."""
        columns = [c.to_numpy() for c in self._table(trial_id).columns]
        if not columns[0].size:
            return _samples_of(np.zeros((0, len(SAMPLE_COLUMNS))))
        # Each (N, 7) pose block straight from its seven columns: one copy, row-major.
        return TrialSamples(
            t=np.asarray(columns[0], dtype=np.float64),
            target_index=np.asarray(columns[1]).astype(np.int64),
            hand=np.column_stack(columns[2:9]),
            des=np.column_stack(columns[9:16]),
            rob=np.column_stack(columns[16:23]),
        )


def load_questionnaires(conn: sqlite3.Connection) -> pd.DataFrame:
    """Questionnaire answers: columns participant, mode, feedback (bool), q1..q6 (-3..3)."""
    rows = conn.execute(
        "SELECT p.label, q.mode, q.feedback, "
        + ", ".join(f"q.{c}" for c in QUESTIONS)
        + " FROM questionnaires q JOIN participants p ON p.id = q.participant_id "
        "ORDER BY p.participant_index, p.id, q.mode, q.feedback DESC"
    ).fetchall()
    frame = pd.DataFrame(rows, columns=["participant", "mode", "feedback", *QUESTIONS])
    frame["feedback"] = frame["feedback"].astype(bool)
    return frame
