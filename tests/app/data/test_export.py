"""``wand-teleop export``: tidy CSV and Parquet files that read back equal to what was recorded."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from app.cli import main
from app.data.storage import Recorder, Store

POSE_COLUMNS = ("px", "py", "pz", "qw", "qx", "qy", "qz")
DESIGN = '[study]\nname = "mine"\n\n[[conditions]]\nlabel = "D"\nmapping = "direct"\n'
MAPPINGS = [
    {"mode": "direct", "params": {}},
    {"mode": "velocity", "params": {"velocity_gain": 1.5, "velocity_deadband_m": 0.01}},
]
TABLES = (
    "participants",
    "sessions",
    "designs",
    "registrations",
    "trials",
    "targets",
    "events",
    "tracker_frames",
    "questionnaires_wide",
    "questionnaires_long",
    "samples",
)


def _build(path: Path) -> dict[str, Any]:
    """Two participants, one trial each (plus an empty one), samples with distinct values."""
    rng = np.random.default_rng(3)
    written: dict[str, Any] = {"samples": [], "targets": []}
    with Recorder(path, batch_rows=16) as rec:
        for k, (label, mode) in enumerate((("P01", "direct"), ("P02", "wand"))):
            pid = rec.ensure_participant(label, k, simulated=True, params={"k": k})
            # The first participant's session ran a design; the second is as before designs.
            design = (DESIGN, "ab" * 32) if k == 0 else None
            sid = rec.create_session(pid, "gen3", 0.45, 0.002, 100.0, seed=k, design=design)
            matrix = np.eye(4)
            matrix[0, 3] = 0.1 * (k + 1)
            rec.add_registration(sid, "mocap", matrix, 0.001, 0.003, 5)
            trial = rec.start_trial(sid, mode, k + 4, k == 0, 1.0, mapping=MAPPINGS[k])
            targets = [
                (i, "centre" if i % 2 == 0 else "outer", rng.normal(size=7), rng.normal(size=7))
                for i in range(3)
            ]
            rec.add_targets(trial, targets)
            written["targets"] += [(label, mode, k + 4, k == 0, *t) for t in targets]
            rec.event(sid, None, 0.5, "mode_changed", detail={"mode": mode})
            rec.event(sid, trial, 1.0, "trial_started")
            rec.target_shown(trial, 0, 1.25)
            for i in range(37 + k):
                poses = rng.normal(size=(3, 7))
                q = rng.normal(size=7)
                t = 1.0 + i / 100
                rec.sample(trial, t, i % 3, i % 2 == 0, mode, poses[0], poses[1], poses[2], q)
                written["samples"].append(
                    (label, trial, k + 4, mode, t, i % 3, i % 2 == 0, poses, q)
                )
            rec.end_trial(trial, 2.0, completed=True)
            rec.start_trial(sid, mode, k + 5, True, 3.0)  # a trial without targets or samples
    with Store(path) as store:
        p1 = store.participant("P01").id
        store.add_questionnaire(p1, "direct", True, [-3, -2, -1, 0, 1, 2])
        store.add_questionnaire(p1, "direct", False, [3, 3, 3, 3, 3, 3])
    return written


def _read(path: Path) -> pd.DataFrame:
    if path.suffix == ".csv":
        if int(pd.__version__.split(".")[0]) < 3:  # pandas 3 parses floats exactly by default
            return pd.read_csv(path, float_precision="round_trip")
        return pd.read_csv(path)
    return pd.read_parquet(path)


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_reads_back_equal(tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture) -> None:
    db = tmp_path / "study.db"
    written = _build(db)
    out = tmp_path / "out"
    assert (
        main(["export", "--db", str(db), "--format", fmt, "--out", str(out), "--chunk-rows", "10"])
        == 0
    )
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{t}.{fmt}" for t in TABLES)
    assert "samples" in capsys.readouterr().err  # tqdm's bar and the summary go to stderr

    samples = _read(out / f"samples.{fmt}")
    assert len(samples) == len(written["samples"]) == 75
    assert list(samples.columns[:9]) == [
        "participant_id",
        "participant_label",
        "session_id",
        "trial_id",
        "trial_number",
        "mode",
        "t",
        "target_index",
        "feedback",
    ]
    assert [f"q{j}" for j in range(1, 8)] == list(samples.columns[-7:])
    for row, (label, trial, number, mode, t, target, feedback, poses, q) in zip(
        samples.itertuples(index=False), written["samples"], strict=True
    ):
        assert (row.participant_label, row.trial_id, row.trial_number, row.mode) == (
            label,
            trial,
            number,
            mode,
        )
        assert (row.t, row.target_index, bool(row.feedback)) == (t, target, feedback)
        got = np.array(
            [[getattr(row, f"{p}_{c}") for c in POSE_COLUMNS] for p in ("hand", "des", "rob")]
        )
        np.testing.assert_array_equal(got, poses)
        np.testing.assert_array_equal([getattr(row, f"q{j}") for j in range(1, 8)], q)

    targets = _read(out / f"targets.{fmt}")
    assert len(targets) == 6
    for row, (label, mode, number, feedback, index, kind, hand, eff) in zip(
        targets.itertuples(index=False), written["targets"], strict=True
    ):
        assert (row.participant_label, row.mode, row.trial_number, bool(row.feedback)) == (
            label,
            mode,
            number,
            feedback,
        )
        assert (row.target_index, row.kind) == (index, kind)
        np.testing.assert_array_equal([getattr(row, f"hand_{c}") for c in POSE_COLUMNS], hand)
        np.testing.assert_array_equal([getattr(row, f"eff_{c}") for c in POSE_COLUMNS], eff)
    assert targets["t_shown"].notna().tolist() == [True, False, False, True, False, False]

    trials = _read(out / f"trials.{fmt}")
    assert trials[["participant_label", "mode", "trial_number", "completed"]].values.tolist() == [
        ["P01", "direct", 4, True],
        ["P01", "direct", 5, False],
        ["P02", "wand", 5, True],
        ["P02", "wand", 6, False],
    ]
    # Each trial's mapping and its parameters, as recorded (NULL: none recorded).
    mappings = [None if pd.isna(m) else json.loads(m) for m in trials["mapping_json"]]
    assert mappings == [MAPPINGS[0], None, MAPPINGS[1], None]

    sessions = _read(out / f"sessions.{fmt}")
    assert sessions["design_name"].isna().tolist() == [False, True]
    assert sessions["design_name"].iloc[0] == "mine"
    assert sessions["design_sha256"].iloc[0] == "ab" * 32
    assert "design_text" not in sessions  # once per design, in designs
    designs = _read(out / f"designs.{fmt}")
    assert designs[["design_sha256", "design_name", "sessions"]].values.tolist() == [
        ["ab" * 32, "mine", 1]
    ]
    assert designs["design_text"].iloc[0] == DESIGN

    participants = _read(out / f"participants.{fmt}")
    assert participants["participant_label"].tolist() == ["P01", "P02"]
    assert participants["simulated"].tolist() == [True, True]

    registrations = _read(out / f"registrations.{fmt}")
    assert registrations["m03"].tolist() == [0.1, 0.2]
    assert registrations["m33"].tolist() == [1.0, 1.0]
    assert "matrix_json" not in registrations

    events = _read(out / f"events.{fmt}")
    assert events["kind"].tolist() == ["mode_changed", "trial_started"] * 2
    assert events["trial_number"].isna().tolist() == [True, False, True, False]

    wide = _read(out / f"questionnaires_wide.{fmt}")
    assert wide[[f"q{i}" for i in range(1, 7)]].values.tolist() == [[-3, -2, -1, 0, 1, 2], [3] * 6]
    assert wide["feedback"].tolist() == [True, False]
    long = _read(out / f"questionnaires_long.{fmt}")
    assert len(long) == 12
    first = long[long["feedback"]]
    assert first["question"].tolist() == [1, 2, 3, 4, 5, 6]
    assert first["answer"].tolist() == [-3, -2, -1, 0, 1, 2]
    assert first["question_name"].iloc[0] == "physical_effort"
    assert set(long["participant_label"]) == {"P01"}


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_of_an_empty_study(tmp_path: Path, fmt: str) -> None:
    db = tmp_path / "empty.db"
    Store(db).close()
    assert main(["export", "--db", str(db), "--format", fmt, "--out", str(tmp_path / "o")]) == 0
    samples = _read(tmp_path / "o" / f"samples.{fmt}")
    assert len(samples) == 0
    assert {"participant_label", "trial_number", "hand_px", "rob_qz", "q7"} <= set(samples.columns)


def test_export_twice_replaces_the_files(tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    _build(db)
    out = tmp_path / "out"
    for _ in range(2):
        assert main(["export", "--db", str(db), "--format", "csv", "--out", str(out)]) == 0
    assert len(pd.read_csv(out / "samples.csv")) == 75  # appended chunks did not pile up


def test_missing_database_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    missing = tmp_path / "nope.db"
    code = main(["export", "--db", str(missing), "--format", "csv", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2
    assert "does not exist" in err and str(missing) in err
    assert "Traceback" not in err
    assert not missing.exists()  # export never creates a database
    assert not (tmp_path / "o").exists()
    code = main(["export", "--db", str(tmp_path), "--format", "csv", "--out", str(tmp_path / "o")])
    assert code == 2 and "is a folder; give the study database file" in capsys.readouterr().err


def test_foreign_database_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    other = tmp_path / "other.db"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE x(y)")
    conn.commit()
    conn.close()
    code = main(["export", "--db", str(other), "--format", "parquet", "--out", str(tmp_path / "o")])
    assert code == 2
    assert "not a wand-teleop study database" in capsys.readouterr().err


def test_export_never_changes_the_file_it_reads(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """An empty file (a typo, a file touched by hand) is refused and stays empty: export wrote
    the whole schema into it and reported success, after which report took it for a study."""
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    code = main(["export", "--db", str(empty), "--format", "csv", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "not a wand-teleop study database (it is empty)" in err, err
    assert empty.stat().st_size == 0
    assert not (tmp_path / "o").exists()
    # A study's file is read, not written: its bytes are the same after the export.
    db = tmp_path / "study.db"
    _build(db)
    before = db.read_bytes()
    assert main(["export", "--db", str(db), "--format", "csv", "--out", str(tmp_path / "o")]) == 0
    assert db.read_bytes() == before


def test_an_output_that_cannot_be_a_folder_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    db = tmp_path / "study.db"
    _build(db)
    taken = tmp_path / "a-file"
    taken.write_text("not a folder")
    code = main(["export", "--db", str(db), "--format", "csv", "--out", str(taken)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert err.strip() == f"wand-teleop export: error: --out {taken} is a file; give a folder"
    assert taken.read_text() == "not a folder"


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_labels_that_are_spreadsheet_formulas_are_neutralised(tmp_path: Path, fmt: str) -> None:
    """A label stored by an older version (no label rule then) exports as text, not formula."""
    db = tmp_path / "old.db"
    labels = ['=HYPERLINK("http://x")', "+1", "-2+3", "@SUM(A1)", "P01"]
    with Recorder(db) as rec:
        for k, label in enumerate(labels):
            pid = rec.ensure_participant(label, k)
            sid = rec.create_session(pid, "gen3", 0.45, 0.002, 100.0)
            trial = rec.start_trial(sid, "direct", 1, True, 0.0)
            rec.sample(trial, 0.5, 0, True, "direct", *np.zeros((3, 7)), np.zeros(7))
            rec.end_trial(trial, 1.0, completed=False)
    out = tmp_path / "out"
    assert main(["export", "--db", str(db), "--format", fmt, "--out", str(out)]) == 0
    expected = ["'" + x for x in labels[:4]] + ["P01"]
    for table in ("participants", "sessions", "samples"):
        got = _read(out / f"{table}.{fmt}")
        assert sorted(set(got["participant_label"])) == sorted(expected), table
    # Numbers keep their sign: only text cells are touched.
    samples = _read(out / f"samples.{fmt}")
    assert samples["t"].tolist() == [0.5] * len(labels)
