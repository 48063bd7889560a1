"""The report on a simulated study of the example hybrid design (designs/hybrid.toml): every
condition analysed, each pair compared."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import pandas as pd
import pytest

from app.cli import main

pytestmark = pytest.mark.timeout(900)

HYBRID = Path(__file__).parents[3] / "app" / "experiment" / "designs" / "hybrid.toml"
LABELS = ["Direct", "Wand", "Scaled", "Velocity"]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("hybrid-report")
    db, out = tmp / "study.sqlite", tmp / "report"
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        code = main(
            ["simulate", "--design", str(HYBRID), "--db", str(db), "--participants", "3",
             "--targets", "2", "--no-progress"]
        )  # fmt: skip
        assert code == 0, printed.getvalue()
        assert main(["report", "--db", str(db), "--out", str(out), "--no-progress"]) == 0
    return out


def test_every_condition_has_its_rows(report: Path) -> None:
    conditions = pd.read_csv(report / "conditions.csv")
    assert list(zip(conditions["condition"], conditions["feedback"], strict=True)) == [
        (label, feedback) for label in LABELS for feedback in ("with", "without")
    ]
    assert (conditions["participants"] == 3).all()
    # 3 participants x 2 targets x (2 trials with feedback, 1 without): every one reached.
    assert list(conditions["targets reached"]) == ["12/12", "6/6"] * 4
    learning = pd.read_csv(report / "learning.csv")
    assert list(zip(learning["condition"], learning["trial"], strict=True)) == [
        (label, n) for label in LABELS for n in (1, 2, 3)
    ]
    assert learning["median time per target (s)"].notna().all()
    sides = pd.read_csv(report / "coordination_sides.csv")
    assert list(sides["condition"]) == LABELS * 2  # hand, then the desired effector
    for mode in ("direct", "wand", "scaled", "velocity"):
        assert (report / f"profiles_{mode}.png").stat().st_size > 10_000


def test_each_pair_of_conditions_and_each_feedback_effect_is_tested(report: Path) -> None:
    comparisons = pd.read_csv(report / "comparisons.csv")
    times = comparisons[comparisons["metric"] == "time per target (s)"]
    between = times[times["comparison"] == "between conditions, with feedback"]
    pairs = set(zip(between["condition a"], between["condition b"], strict=True))
    assert len(pairs) == 6 and ("Wand, feedback", "Velocity, feedback") in pairs
    assert (between["participants (pairs)"] == 3).all()
    assert between["p"].between(0, 1).all()  # 3 pairs: the exact test, a p-value each
    feedback = times[times["comparison"] == "feedback effect"]
    assert list(feedback["condition b"]) == [f"{label}, no feedback" for label in LABELS]
    # The questionnaires (after each condition): one answer per condition, tested pairwise.
    pvalues = pd.read_csv(report / "questionnaire_pvalues.csv")
    assert list(pvalues[pvalues["question"] == "q1"]["condition"]) == [
        f"{label}, {fb}" for label in LABELS for fb in ("feedback", "no feedback")
    ]
    page = (report / "index.html").read_text(encoding="utf-8")
    assert "Comparisons between conditions" in page and "not analysed" not in page
    # Rate control has no hand movement to a hand target: said, not drawn empty in silence.
    assert "Velocity: no hand ballistic phase" in page


def test_a_report_into_the_folder_of_another_removes_the_figures_it_does_not_draw(
    report: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A paper-design study reported into the folder of this hybrid one: the Scaled and
    Velocity profiles of the other study went on lying beside the new figures."""
    out = tmp_path / "report"
    shutil.copytree(report, out)
    assert (out / "profiles_scaled.png").is_file()
    mine = out / "my-notes.txt"  # not the report's: left alone
    mine.write_text("keep me")
    db = tmp_path / "paper.sqlite"
    argv = ["simulate", "--db", str(db), "--participants", "2", "--targets", "2", "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(["report", "--db", str(db), "--out", str(out), "--no-progress"]) == 0
    said = capsys.readouterr().out
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "--design" not in page  # the sessions' own design
    # The hybrid design on this paper-design study: said to differ, its two conditions that
    # never ran said to be empty (they were empty "no data" panels without a word).
    hybrid_out = tmp_path / "hybrid-labels"
    argv = ["report", "--db", str(db), "--out", str(hybrid_out), "--design", str(HYBRID)]
    assert main([*argv, "--no-progress"]) == 0
    hybrid_page = (hybrid_out / "index.html").read_text(encoding="utf-8")
    assert "The report uses the design given with --design (hybrid)" in hybrid_page
    assert "No analysed trial ran Scaled, Velocity, those conditions" in hybrid_page
    assert "removed 2 file(s) of the earlier report" in said, said
    assert "profiles_scaled.png, profiles_velocity.png" in said
    assert not (out / "profiles_scaled.png").exists()
    assert not (out / "profiles_velocity.png").exists()
    assert (out / "profiles_wand.png").is_file() and mine.read_text() == "keep me"
    listed = (out / "report-files.txt").read_text().split()
    assert "profiles_wand.png" in listed and "index.html" in listed
    assert sorted(p.name for p in out.iterdir()) == sorted([*listed, mine.name])
