"""``wand-teleop export``: the study database as tidy tables, one CSV or Parquet file each.

Tables (one row per observation, one column per variable, ids and participant labels repeated
so that each file can be used alone in pandas or R):

- ``participants``, ``sessions`` (with ``participant_label`` and the study design it ran:
  ``design_name``, the ``[study]`` name of its file, and ``design_sha256``; NULL before designs
  were stored, schema version 3), ``designs`` (one row per design the sessions ran:
  ``design_sha256``, ``design_name``, ``design_text``, the file's whole text, and ``sessions``,
  how many ran it), ``registrations`` (the 4x4 matrix as ``m00`` .. ``m33``, row-major,
  metres), ``trials`` (with ``mapping_json``: the mapping's mode and parameters at the trial's
  start, ``{"mode", "params"}``; NULL for older trials);
- ``targets``: with the trial's mode, number, feedback and the participant label; poses in the
  world frame W as position (m) and quaternion wxyz;
- ``events``: with the trial's mode and number where the event belongs to a trial;
- ``questionnaires_wide`` (one row per questionnaire, answers ``q1`` .. ``q6``) and
  ``questionnaires_long`` (one row per answer: ``question``, ``question_name``, ``answer``);
- ``samples``: with participant label, session, trial number; joint positions (rad) expanded
  into ``q1`` .. ``qN``. Written in chunks (Parquet row groups, CSV batches) so a study of any
  size exports in constant memory.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq
from tqdm import tqdm

from app.data.storage import EFF_COLUMNS, HAND_COLUMNS, SAMPLE_COLUMNS, Store
from app.data.text import neutralise_frame
from app.errors import StorageError

QUESTION_NAMES = (
    "physical_effort",
    "cognitive_effort",
    "feeling_of_control",
    "intuitiveness",
    "extension_of_self",
    "global_score",
)

_TRIAL_CONTEXT = """
    SELECT tr.id AS trial_id, tr.session_id, se.participant_id, p.label AS participant_label,
           tr.mode, tr.trial_number, tr.feedback
    FROM trials tr JOIN sessions se ON se.id = tr.session_id
                   JOIN participants p ON p.id = se.participant_id
"""

_QUERIES: dict[str, str] = {
    "participants": """
        SELECT id AS participant_id, label AS participant_label, participant_index, simulated,
               params_json, created_wall
        FROM participants ORDER BY id""",
    "sessions": """
        SELECT se.id AS session_id, se.participant_id, p.label AS participant_label, se.robot,
               se.wand_length_m, se.control_period_s, se.sample_rate_hz, se.seed, se.config_json,
               se.started_wall, se.ended_wall, se.design_text, se.design_sha256
        FROM sessions se JOIN participants p ON p.id = se.participant_id ORDER BY se.id""",
    "registrations": """
        SELECT r.id AS registration_id, r.session_id, p.label AS participant_label, r.frame,
               r.matrix_json, r.rms_m, r.worst_m, r.n_points
        FROM registrations r JOIN sessions se ON se.id = r.session_id
                             JOIN participants p ON p.id = se.participant_id ORDER BY r.id""",
    "trials": """
        SELECT tr.id AS trial_id, tr.session_id, se.participant_id, p.label AS participant_label,
               tr.mode, tr.trial_number, tr.feedback, tr.t_start, tr.t_end, tr.completed,
               tr.mapping_json
        FROM trials tr JOIN sessions se ON se.id = tr.session_id
                       JOIN participants p ON p.id = se.participant_id ORDER BY tr.id""",
    "targets": f"""
        SELECT c.participant_id, c.participant_label, c.session_id, ta.trial_id, c.mode,
               c.trial_number, c.feedback, ta.target_index, ta.kind,
               {", ".join(f"ta.{c}" for c in (*HAND_COLUMNS, *EFF_COLUMNS))},
               ta.t_shown, ta.t_reached
        FROM targets ta JOIN ({_TRIAL_CONTEXT}) c ON c.trial_id = ta.trial_id
        ORDER BY ta.trial_id, ta.target_index""",
    "events": f"""
        SELECT e.id AS event_id, e.session_id, p.label AS participant_label, e.trial_id,
               c.mode, c.trial_number, e.t, e.kind, e.target_index, e.detail_json
        FROM events e LEFT JOIN sessions se ON se.id = e.session_id
                      LEFT JOIN participants p ON p.id = se.participant_id
                      LEFT JOIN ({_TRIAL_CONTEXT}) c ON c.trial_id = e.trial_id
        ORDER BY e.id""",
    "tracker_frames": """
        SELECT tf.session_id, p.label AS participant_label, tf.t, tf.source, tf.frame_number,
               tf.tracked, tf.stamp_mid_exposure, tf.stamp_data_received, tf.stamp_transmit,
               tf.clock_hz,
               CASE WHEN tf.clock_hz > 0
                    THEN (tf.stamp_transmit - tf.stamp_mid_exposure) * 1.0 / tf.clock_hz
               END AS tracker_latency_s
        FROM tracker_frames tf JOIN sessions se ON se.id = tf.session_id
                               JOIN participants p ON p.id = se.participant_id
        ORDER BY tf.session_id, tf.t, tf.rowid""",
    "questionnaires_wide": """
        SELECT q.id AS questionnaire_id, q.participant_id, p.label AS participant_label, q.mode,
               q.feedback, q.q1, q.q2, q.q3, q.q4, q.q5, q.q6, q.submitted_wall
        FROM questionnaires q JOIN participants p ON p.id = q.participant_id ORDER BY q.id""",
}

#: Columns stored as 0/1 integers that are booleans.
_BOOL_COLUMNS = ("simulated", "feedback", "completed", "tracked")
#: Nullable integer columns (pandas would turn them into floats on the first NULL).
_NULLABLE_INT = ("seed", "n_points", "target_index", "trial_id", "trial_number")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", required=True, type=Path, help="the study database (SQLite file)")
    parser.add_argument(
        "--format", choices=("csv", "parquet"), default="csv", help="file format (default: csv)"
    )
    parser.add_argument("--out", required=True, type=Path, help="directory to write the tables to")
    parser.add_argument(
        "--chunk-rows",
        type=int,
        default=200_000,
        help="samples per chunk (memory use; one Parquet row group per chunk)",
    )


def run(args: argparse.Namespace) -> int:
    db: Path = args.db
    if db.is_dir():
        print(f"wand-teleop export: error: --db {db} is a folder; give the study database file",
              file=sys.stderr)  # fmt: skip
        return 2
    if not db.is_file():
        print(f"wand-teleop export: error: database file {db} does not exist", file=sys.stderr)
        return 2
    if args.chunk_rows < 1:
        print("wand-teleop export: error: --chunk-rows must be >= 1", file=sys.stderr)
        return 2
    try:
        store = Store(db, read_only=True)  # what it exports is never changed
    except StorageError as exc:
        print(f"wand-teleop export: error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.out.exists() and not args.out.is_dir():
            print(f"wand-teleop export: error: --out {args.out} is a file; give a folder",
                  file=sys.stderr)  # fmt: skip
            return 2
        written = export(store, args.out, args.format, chunk_rows=args.chunk_rows)
    except OSError as exc:  # a folder it cannot make or write, a full disk
        print(f"wand-teleop export: error: cannot write to --out {args.out}: {exc}",
              file=sys.stderr)  # fmt: skip
        return 2
    finally:
        store.close()
    for name, rows in written.items():
        print(f"{name}: {rows} rows", file=sys.stderr)
    print(f"wrote {len(written)} tables to {args.out}", file=sys.stderr)
    return 0


def export(store: Store, out: Path, fmt: str, chunk_rows: int = 200_000) -> dict[str, int]:
    """Write every table to ``out/<table>.<fmt>``; returns rows written per table."""
    if fmt not in ("csv", "parquet"):
        raise ValueError(f"format must be csv or parquet, got {fmt!r}")
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, int] = {}
    for name, df in tables(store).items():
        # Labels (and any text) that a spreadsheet would run as a formula are prefixed.
        _write(neutralise_frame(df), out / f"{name}.{fmt}", fmt)
        written[name] = len(df)
    written["samples"] = _write_samples(store, out / f"samples.{fmt}", fmt, chunk_rows)
    return written


def tables(store: Store) -> dict[str, pd.DataFrame]:
    """Every table but samples, as tidy data frames."""
    conn = store.connection
    present = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    # A version 1 file opened read-only has no tracker_frames table: its export has none.
    queries = {n: q for n, q in _QUERIES.items() if n != "tracker_frames" or n in present}
    # A version 1 or 2 file opened read-only has no designs and no mappings: exported as NULL.
    for table, alias, columns in (
        ("sessions", "se", _DESIGN_COLUMNS),
        ("trials", "tr", ("mapping_json",)),
    ):
        have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
        for column in columns:
            if column not in have:
                queries[table] = queries[table].replace(f"{alias}.{column}", f"NULL AS {column}", 1)
    frames = {name: _typed(pd.read_sql_query(sql, conn)) for name, sql in queries.items()}
    frames["registrations"] = _expand_matrix(frames["registrations"])
    frames["sessions"], frames["designs"] = _designs(frames["sessions"])
    wide = frames["questionnaires_wide"]
    long = wide.melt(
        id_vars=["questionnaire_id", "participant_id", "participant_label", "mode", "feedback"],
        value_vars=[f"q{i}" for i in range(1, 7)],
        var_name="question",
        value_name="answer",
    )
    long["question"] = long["question"].str[1:].astype("int64")
    long.insert(
        long.columns.get_loc("question") + 1,
        "question_name",
        long["question"].map(dict(enumerate(QUESTION_NAMES, start=1))).astype(object),
    )
    long = long.sort_values(["questionnaire_id", "question"], kind="stable").reset_index(drop=True)
    order = ["participants", "sessions", "designs", "registrations", "trials", "targets"]
    order += ["events"]
    order += ["tracker_frames"] if "tracker_frames" in frames else []
    result = {name: frames[name] for name in order}
    result["questionnaires_wide"] = wide
    result["questionnaires_long"] = long
    return result


_DESIGN_COLUMNS = ("design_text", "design_sha256")


def design_name(text: object) -> str | None:
    """The ``[study]`` name of a stored design's TOML text (None: no design, or no name)."""
    if not isinstance(text, str):
        return None
    try:
        name = tomllib.loads(text).get("study", {}).get("name")
    except (tomllib.TOMLDecodeError, AttributeError):
        return None
    return name if isinstance(name, str) else None


def _designs(sessions: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The sessions with ``design_name`` and ``design_sha256`` in place of the design's text,
    and one row per design (by SHA-256, in the order of the first session that ran it)."""
    names = [design_name(text) for text in sessions["design_text"]]
    designs = pd.DataFrame(
        {
            "design_sha256": sessions["design_sha256"].astype(object),
            "design_name": pd.Series(names, dtype=object),
            "design_text": sessions["design_text"].astype(object),
        }
    )
    designs = designs[designs["design_sha256"].notna()]
    counts = designs.groupby("design_sha256", sort=False).size()
    designs = designs.drop_duplicates("design_sha256").reset_index(drop=True)
    designs["sessions"] = designs["design_sha256"].map(counts).astype("int64")
    sessions = sessions.drop(columns="design_text")
    sessions.insert(sessions.columns.get_loc("design_sha256"), "design_name", names)
    sessions["design_name"] = sessions["design_name"].astype(object)
    sessions["design_sha256"] = sessions["design_sha256"].astype(object)
    return sessions, designs


def _typed(df: pd.DataFrame) -> pd.DataFrame:
    for column in df.columns:
        if column in _BOOL_COLUMNS:
            df[column] = df[column].astype("boolean" if df[column].isna().any() else bool)
        elif column in _NULLABLE_INT and df[column].isna().any():
            df[column] = df[column].astype("Int64")
    return df


def _expand_matrix(df: pd.DataFrame) -> pd.DataFrame:
    """``matrix_json`` -> ``m00`` .. ``m33`` (row, column), float64."""
    matrices = (
        np.array([json.loads(text) for text in df["matrix_json"]], dtype=np.float64)
        if len(df)
        else np.zeros((0, 4, 4))
    )
    position = df.columns.get_loc("matrix_json")
    df = df.drop(columns="matrix_json")
    for k, (i, j) in enumerate((i, j) for i in range(4) for j in range(4)):
        df.insert(position + k, f"m{i}{j}", matrices[:, i, j])
    return df


def _write(df: pd.DataFrame, path: Path, fmt: str) -> None:
    table = pa.Table.from_pandas(df, preserve_index=False)
    if fmt == "csv":
        # Arrow's writer is ~10x faster than pandas' and prints the shortest float that
        # parses back to the same double, so CSV round trips exactly too.
        pa_csv.write_csv(table, path)
    else:
        pq.write_table(table, path)


class _ChunkWriter:
    """One CSV or Parquet file written chunk by chunk with the first chunk's schema."""

    def __init__(self, path: Path, fmt: str) -> None:
        self.path, self.fmt = path, fmt
        self.schema: pa.Schema | None = None
        self.writer: pq.ParquetWriter | pa_csv.CSVWriter | None = None

    def write(self, df: pd.DataFrame) -> None:
        table = pa.Table.from_pandas(df, schema=self.schema, preserve_index=False)
        if self.writer is None:
            self.schema = table.schema
            if self.fmt == "csv":
                self.writer = pa_csv.CSVWriter(self.path, self.schema)
            else:
                self.writer = pq.ParquetWriter(self.path, self.schema)
        self.writer.write_table(table)  # a Parquet row group / CSV lines per chunk

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _write_samples(store: Store, path: Path, fmt: str, chunk_rows: int) -> int:
    """Stream samples into ``path`` chunk by chunk; returns the number of rows."""
    context = pd.read_sql_query(_TRIAL_CONTEXT, store.connection).set_index("trial_id")
    context = neutralise_frame(context)  # the samples' only free text: the participant label
    total = store.sample_count()
    nq: int | None = None
    rows = 0
    writer = _ChunkWriter(path, fmt)
    try:
        with tqdm(total=total, unit="rows", desc="samples", file=sys.stderr) as progress:
            for chunk in store.iter_samples(chunk_rows=chunk_rows):
                q = chunk.pop("q")
                if nq is None:
                    nq = q.shape[1]
                if q.shape[1] > nq:
                    raise StorageError(
                        f"samples mix {nq} and {q.shape[1]} joints; export them per robot"
                    )
                df = _samples_frame(chunk, q, nq, context)
                writer.write(df)
                rows += len(df)
                progress.update(len(df))
    finally:
        writer.close()
    if rows == 0:  # still write a file, with the columns, so scripts need no special case
        empty = _samples_frame(
            {k: np.array([]) for k in SAMPLE_COLUMNS if k != "q"},
            np.zeros((0, 7)),
            7,
            context,
        )
        _write(empty, path, fmt)
    return rows


def _samples_frame(
    chunk: dict[str, Any], q: np.ndarray, nq: int, context: pd.DataFrame
) -> pd.DataFrame:
    trial_id = pd.Series(chunk.pop("trial_id"), dtype="int64")
    meta = context.reindex(trial_id.to_numpy())
    df = pd.DataFrame(
        {
            # Int64 (nullable): a sample whose trial row is missing still exports, with NA.
            "participant_id": meta["participant_id"].astype("Int64").to_numpy(),
            "participant_label": meta["participant_label"].to_numpy(dtype=object),
            "session_id": meta["session_id"].astype("Int64").to_numpy(),
            "trial_id": trial_id.to_numpy(),
            "trial_number": meta["trial_number"].astype("Int64").to_numpy(),
            "mode": np.asarray(chunk.pop("mode"), dtype=object),
            "t": np.asarray(chunk.pop("t"), dtype=np.float64),
            "target_index": np.asarray(chunk.pop("target_index"), dtype=np.int64),
            "feedback": np.asarray(chunk.pop("feedback"), dtype=bool),
        }
    )
    for name, values in chunk.items():  # the pose columns, in table order
        df[name] = np.asarray(values, dtype=np.float64)
    padded = np.full((len(df), nq), np.nan)
    padded[:, : q.shape[1]] = q
    for j in range(nq):
        df[f"q{j + 1}"] = padded[:, j]
    return df
