"""``wand-teleop report`` end to end: files, figures, tables, notes and exit codes."""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

from app.analysis.data import load_trial_samples, open_study
from app.analysis.synthetic import SyntheticStudy
from app.cli import main
from app.errors import StorageError

EXPECTED_FIGURES = {
    "time_per_target.png",
    "overshoot_translation.png",
    "overshoot_rotation.png",
    "response80_des_position.png",
    "response80_des_angle.png",
    "response80_position.png",
    "response80_angle.png",
    "profiles_direct.png",
    "profiles_wand.png",
    "coordination_hand.png",
    "coordination_des.png",
    "hand_ballistic.png",
    "questionnaire.png",
    "pvalues.png",
}
EXPECTED_TABLES = {
    "summary.csv",
    "targets.csv",
    "phase_split.csv",
    "profiles.csv",
    "coordination.csv",
    "coordination_sides.csv",
    "questionnaire_answers.csv",
    "questionnaire_normality.csv",
    "questionnaire_wilcoxon.csv",
    "questionnaire_pvalues.csv",
}


def _report(db: Path, out: Path) -> int:
    return main(["report", "--db", str(db), "--out", str(out), "--no-progress"])


@pytest.fixture(scope="module")
def small_report(small_study: SyntheticStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    assert _report(small_study.path, out) == 0
    return out


def _referenced_images(index: Path) -> set[str]:
    return set(re.findall(r'<img src="([^"]+)"', index.read_text(encoding="utf-8")))


def test_report_writes_every_figure_decodable_and_referenced_by_the_html(small_report: Path):
    referenced = _referenced_images(small_report / "index.html")
    assert referenced == EXPECTED_FIGURES
    for name in EXPECTED_FIGURES:
        path = small_report / name
        assert path.stat().st_size > 1024, name
        image = mpimg.imread(path)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200
        assert float(np.std(image)) > 0.01, f"{name} is blank"


def test_report_tables_hold_the_known_metrics(small_report: Path, small_study: SyntheticStudy):
    assert {p.name for p in small_report.glob("*.csv")} >= EXPECTED_TABLES
    html = (small_report / "index.html").read_text(encoding="utf-8")
    for name in EXPECTED_TABLES:
        assert f"href='{name}'" in html
    targets = pd.read_csv(small_report / "targets.csv")
    known = small_study.known
    merged = targets.merge(
        known, on=["participant", "mode", "trial_number", "target_index"], suffixes=("", "_known")
    )
    assert len(merged) == len(known) == 3 * 2 * 3 * 8
    for column in ("time_s", "overshoot_position_pct", "response80_robot_position_s"):
        got, want = merged[column].to_numpy(), merged[f"{column}_known"].to_numpy()
        assert np.array_equal(np.isnan(got), np.isnan(want)), column
        ok = ~np.isnan(want)
        assert np.allclose(got[ok], want[ok], atol=0.05), column


def test_report_opens_with_the_summary_per_mode_and_feedback(
    small_report: Path, small_study: SyntheticStudy
):
    summary = pd.read_csv(small_report / "summary.csv")
    html = (small_report / "index.html").read_text(encoding="utf-8")
    assert html.index("<h2>Summary</h2>") < html.index("<img")
    known = small_study.known
    for mode in ("direct", "wand"):
        for feedback, label in ((True, "with"), (False, "without")):
            row = summary[(summary["mode"] == mode) & (summary["feedback"] == label)].iloc[0]
            sel = known[(known["mode"] == mode) & (known["feedback"] == feedback)]
            assert row["participants"] == 3
            assert row["targets reached"] == len(sel)
            assert row["median time per target (s)"] == pytest.approx(sel["time_s"].median())
    total = summary[summary["mode"] == "all"].iloc[0]
    assert total["participants"] == 3 and total["targets"] == len(known)


def test_report_states_the_test_and_the_definitions(small_report: Path):
    html = (small_report / "index.html").read_text(encoding="utf-8")
    assert "Wilcoxon signed-rank" in html and "Shapiro-Wilk" in html
    assert "approach direction" in html and "1.96 sd" in html
    pvalues = pd.read_csv(small_report / "questionnaire_pvalues.csv")
    assert len(pvalues) == 6 * 4


def test_a_database_without_trials_gives_a_report_with_a_note(empty_study: Path, tmp_path: Path):
    out = tmp_path / "out"
    assert _report(empty_study, out) == 0
    html = (out / "index.html").read_text(encoding="utf-8")
    assert "no trials" in html
    assert "No questionnaires in the database" in html
    assert _referenced_images(out / "index.html") == set()
    assert (out / "summary.csv").is_file()


def test_a_database_without_questionnaires_gives_a_note(
    study_without_questionnaires: SyntheticStudy, tmp_path: Path
):
    out = tmp_path / "out"
    assert _report(study_without_questionnaires.path, out) == 0
    html = (out / "index.html").read_text(encoding="utf-8")
    assert "No questionnaires in the database" in html
    assert "time_per_target.png" in _referenced_images(out / "index.html")


def test_a_missing_database_exits_2_with_a_message(tmp_path: Path, capsys: pytest.CaptureFixture):
    missing = tmp_path / "nope.sqlite"
    assert _report(missing, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no study database" in err
    assert not (tmp_path / "out").exists()
    # A folder: said so (it was told to run simulate there, which refuses a folder).
    folder = tmp_path / "data"
    folder.mkdir()
    assert _report(folder, tmp_path / "out") == 2
    assert f"{folder} is a folder: give the study database file in it" in capsys.readouterr().err


def test_an_output_path_that_is_a_file_exits_2(
    empty_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture
):
    taken = tmp_path / "report.html"
    taken.write_text("x")
    assert _report(empty_study, taken) == 2
    assert "is a file" in capsys.readouterr().err


def test_a_file_that_is_not_a_study_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture):
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE t(x)")
    assert _report(other, tmp_path / "out") == 2
    assert "missing tables" in capsys.readouterr().err
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"not a database at all" * 100)
    with pytest.raises(StorageError):
        open_study(garbage)


def test_samples_are_streamed_per_trial_through_the_index(small_study: SyntheticStudy):
    conn = open_study(small_study.path)
    plan = " ".join(
        str(r[-1])
        for r in conn.execute(
            "EXPLAIN QUERY PLAN SELECT t FROM samples WHERE trial_id = ? ORDER BY t", (1,)
        )
    )
    assert "samples_trial_t" in plan
    samples = load_trial_samples(conn, 1)
    assert len(samples.t) > 0 and np.all(np.diff(samples.t) >= 0)
    assert samples.hand.shape == samples.des.shape == samples.rob.shape == (len(samples.t), 7)
    conn.close()


def test_a_second_pilot_with_other_settings_in_the_same_file_is_named_not_pooled_silently(
    simulated_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``simulate`` adds participants to an existing file: a pilot of other targets there was
    pooled with the first without a word. The report says which settings differ, by whom, on
    its first screen and on stderr."""
    same = tmp_path / "same"
    assert _report(simulated_study, same) == 0
    assert "Mixed settings" not in (same / "index.html").read_text(encoding="utf-8")
    assert "warning" not in capsys.readouterr().err
    mixed_db = tmp_path / "mixed.sqlite"
    mixed_db.write_bytes(simulated_study.read_bytes())
    args = ["simulate", "--participants", "1", "--first-index", "2", "--seed", "4"]
    assert main([*args, "--targets", "4", "--db", str(mixed_db), "--no-progress"]) == 0
    # simulate says so as it adds them.
    assert (
        f"note: {mixed_db} holds participants run with other settings (seed 3, 2 targets per "
        "trial); this run: seed 4, 4 targets per trial"
    ) in capsys.readouterr().err
    out = tmp_path / "mixed"
    assert _report(mixed_db, out) == 0
    said = capsys.readouterr().err
    expected = "targets' seed 3 (S01, S02); 4 (S03); and targets per trial 2 (S01, S02); 4 (S03)"
    assert "wand-teleop report: warning: " in said and expected in said, said
    page = (out / "index.html").read_text(encoding="utf-8")
    assert page.index("Mixed settings.") < page.index("<table")
    assert expected.replace("'", "&#x27;") in page


def test_report_of_a_simulated_study_end_to_end(simulated_study: Path, tmp_path: Path):
    out = tmp_path / "report"
    assert _report(simulated_study, out) == 0
    assert _referenced_images(out / "index.html") == EXPECTED_FIGURES
    for name in EXPECTED_FIGURES:
        assert (out / name).stat().st_size > 1024
        assert mpimg.imread(out / name).ndim == 3
    with sqlite3.connect(simulated_study) as conn:
        stored = pd.read_sql_query(
            "SELECT tr.mode, tr.trial_number, tg.target_index, tg.t_reached - tg.t_shown AS dt "
            "FROM targets tg JOIN trials tr ON tr.id = tg.trial_id",
            conn,
        )
        n_answers = conn.execute("SELECT count(*) FROM questionnaires").fetchone()[0]
    targets = pd.read_csv(out / "targets.csv")
    assert len(targets) == len(stored) == 2 * 14 * 2
    # At most 10 significant digits in the tables (8.31, not 8.31000000000006).
    for number in re.findall(r"-?\d+\.\d+(?:e[-+]?\d+)?", (out / "targets.csv").read_text()):
        digits = number.split("e")[0].replace("-", "").replace(".", "").lstrip("0")
        assert len(digits) <= 10, number
    assert np.allclose(np.sort(targets["time_s"]), np.sort(stored["dt"]))
    # The simulated robot starts every target away from it: response times exist and precede
    # success, and the desired effector's ballistic phase covers most of the amplitude.
    reached = targets[targets["reached"]]
    assert (reached["response80_robot_position_s"] < reached["time_s"]).all()
    # The desired effector (the participant's ballistic motion) gets there before the robot.
    both = reached.dropna(subset=["response80_des_position_s", "response80_robot_position_s"])
    assert len(both) > 0
    assert (both["response80_des_position_s"] < both["response80_robot_position_s"]).all()
    page = (out / "index.html").read_text(encoding="utf-8")
    # Simulated data are said so before the first table.
    assert page.index("Simulated data.") < page.index("<table")
    assert "does\nnot model" in page or "does not model" in page.replace("\n", " ")
    sides = pd.read_csv(out / "coordination_sides.csv")
    counted = sides["participants above y = x"] + sides["participants below y = x"]
    assert (counted <= sides["participants"]).all() and (sides["participants"] == 2).all()
    split = pd.read_csv(out / "phase_split.csv")
    assert ((split["ballistic time share"] > 0) & (split["ballistic time share"] < 1)).all()
    assert (split["ballistic amplitude share"] > 0.5).all()
    answers = pd.read_csv(out / "questionnaire_answers.csv")
    assert len(answers) == n_answers == 2 * 4
    # Two participants are too few for the tests: the report says so instead of failing.
    assert "only 2 participant(s) answered" in (out / "index.html").read_text(encoding="utf-8")


def test_a_label_from_an_old_database_is_neither_markup_nor_formula_in_the_report(
    study_without_questionnaires: SyntheticStudy, tmp_path: Path
):
    """Older versions stored any label: the report's CSV tables prefix formulas, the HTML
    escapes markup."""
    hostile = '=HYPERLINK("http://x","<script>alert(1)</script>")'
    with sqlite3.connect(study_without_questionnaires.path) as conn:
        conn.execute("UPDATE participants SET label = ?", (hostile,))
    out = tmp_path / "out"
    assert _report(study_without_questionnaires.path, out) == 0
    coordination = pd.read_csv(out / "coordination.csv")
    labels = set(coordination["participant"]) - {"median"}
    assert labels == {"'" + hostile}
    for csv in out.glob("*.csv"):
        for line in csv.read_text(encoding="utf-8").splitlines():
            assert not any(cell.startswith("=") for cell in line.split(",")), (csv.name, line)
    assert "<script>" not in (out / "index.html").read_text(encoding="utf-8")


def test_a_participant_with_no_trials_is_not_counted_as_one_of_the_study(
    simulated_study: Path, tmp_path: Path
) -> None:
    """A serve started without --participant makes the next label's row and an empty session:
    the headline counted it ("3 participant(s)" beside two analysed); it counts those with
    analysed trials and names the others."""
    from app.data.storage import Recorder

    db = tmp_path / "with_empty.sqlite"
    db.write_bytes(simulated_study.read_bytes())
    with Recorder(db) as rec:
        pid = rec.ensure_participant("P09", 9)
        rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
    out = tmp_path / "out"
    assert _report(db, out) == 0
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "2 participant(s) with analysed trials (also in the file, with none: P09)" in page
