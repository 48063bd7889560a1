"""The report compares the conditions of the design stored with the sessions, whatever they
are; the paper's figures stay for the paper's design."""

from __future__ import annotations

import contextlib
import io
import sqlite3
from pathlib import Path

import pandas as pd
import pytest

from app.cli import main

pytestmark = pytest.mark.timeout(600)

TWO_WANDS = """
[study]
name = "wand against direct, short"

[[conditions]]
label = "Wand 35 cm"
mapping = "wand"
params = { wand_length_m = 0.35 }

[[conditions]]
label = "Hand-locked"
mapping = "direct"

[trials]
per_condition = 2
without_feedback = [2]
counterbalancing = "none"
"""


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("design-report")
    design = tmp / "mine.toml"
    design.write_text(TWO_WANDS)
    db = tmp / "study.sqlite"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(
            ["simulate", "--design", str(design), "--db", str(db), "--participants", "2",
             "--targets", "2", "--no-progress"]
        )  # fmt: skip
    assert code == 0, out.getvalue()
    return design, db


def test_simulate_ran_the_design(study: tuple[Path, Path]) -> None:
    _, db = study
    with sqlite3.connect(db) as conn:
        trials = conn.execute(
            "SELECT p.label, tr.mode, tr.trial_number, tr.feedback FROM trials tr "
            "JOIN sessions s ON s.id = tr.session_id "
            "JOIN participants p ON p.id = s.participant_id "
            "ORDER BY tr.id"
        ).fetchall()
        texts = {r[0] for r in conn.execute("SELECT design_text FROM sessions")}
    # No counterbalancing: both participants in the listed order.
    expected = [("wand", 1, 1), ("wand", 2, 0), ("direct", 1, 1), ("direct", 2, 0)]
    assert [t[1:] for t in trials] == expected * 2
    assert texts == {TWO_WANDS}


def test_the_report_compares_the_designs_conditions(
    study: tuple[Path, Path], tmp_path: Path
) -> None:
    _, db = study
    out = tmp_path / "report"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["report", "--db", str(db), "--out", str(out), "--no-progress"]) == 0
    conditions = pd.read_csv(out / "conditions.csv")
    assert list(zip(conditions["condition"], conditions["feedback"], strict=True)) == [
        ("Wand 35 cm", "with"),
        ("Wand 35 cm", "without"),
        ("Hand-locked", "with"),
        ("Hand-locked", "without"),
    ]
    assert (conditions["participants"] == 2).all()
    assert conditions["median time per target (s)"].notna().all()
    page = (out / "index.html").read_text()
    assert "Wand 35 cm" in page and "not the paper's" in page
    # The paper's analysis, per condition of the design, in its order and with its labels.
    assert (out / "profiles_direct.png").is_file() and (out / "profiles_wand.png").is_file()
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["mode"])[:4] == ["wand", "wand", "direct", "direct"]
    comparisons = pd.read_csv(out / "comparisons.csv")
    between = comparisons[comparisons["comparison"] == "between conditions, with feedback"]
    assert set(zip(between["condition a"], between["condition b"], strict=True)) == {
        ("Wand 35 cm, feedback", "Hand-locked, feedback")
    }


def test_report_design_overrides_the_labels_and_a_bad_one_exits_2(
    study: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, db = study
    renamed = tmp_path / "renamed.toml"
    renamed.write_text(TWO_WANDS.replace("Hand-locked", "One to one"))
    out = tmp_path / "report"
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(
            ["report", "--db", str(db), "--out", str(out), "--design", str(renamed),
             "--no-progress"]
        )  # fmt: skip
    assert code == 0
    assert "One to one" in set(pd.read_csv(out / "conditions.csv")["condition"])
    # Another design than the sessions stored is said so (it was taken without a word).
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "The report uses the design given with --design" in page
    assert "No analysed trial ran" not in page  # its conditions are the ones that ran
    bad = tmp_path / "bad.toml"
    bad.write_text(TWO_WANDS.replace("[trials]", "[trial]"))
    code = main(["report", "--db", str(db), "--out", str(tmp_path / "r2"), "--design", str(bad)])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert f"{bad}: trial: unknown key" in err and len(err.splitlines()) == 1
