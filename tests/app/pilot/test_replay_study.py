"""``wand-teleop replay``: a simulated study's hand re-run through a mapping on the simulated
arm."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from app.cli import main
from app.data.storage import DES_COLUMNS, HAND_COLUMNS, ROB_COLUMNS, Store
from app.pilot.replay import ReplayError, replay_participant
from tests.conftest import REPO

COLUMNS = ("t", *HAND_COLUMNS, *DES_COLUMNS, *ROB_COLUMNS)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    db = tmp_path_factory.mktemp("study") / "study.sqlite"
    cmd = [
        sys.executable, "-m", "app.cli", "simulate", "--participants", "1", "--seed", "5",
        "--targets", "2", "--db", str(db), "--no-progress",
    ]  # fmt: skip
    subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, timeout=120)
    return db


def _trials(db: Path) -> dict[tuple[str, int], tuple[dict[str, np.ndarray], bool, float | None]]:
    with Store(db) as store:
        out = {}
        for tr in store.trials():
            chunks = list(store.iter_samples([tr.id]))
            columns = {k: np.concatenate([c[k] for c in chunks]) for k in COLUMNS}
            out[(tr.mode, tr.trial_number)] = (columns, tr.completed, tr.t_end)
    return out


def test_the_recorded_mapping_reproduces_the_study(study: Path, tmp_path: Path) -> None:
    out = tmp_path / "replay.sqlite"
    done = replay_participant(study, "S01", out)
    assert len(done) == 14
    # The replayed session ran the recorded session's study design, and stores it.
    with Store(study) as store:
        (source,) = store.sessions()
    with Store(out) as store:
        (session,) = store.sessions()
    assert source.design_text is not None and source.design_sha256 is not None
    assert (session.design_text, session.design_sha256) == (
        source.design_text,
        source.design_sha256,
    )
    assert session.config is not None and source.config is not None
    assert session.config["design"] == source.config["design"]
    recorded, replayed = _trials(study), _trials(out)
    assert recorded.keys() == replayed.keys()
    for key, (rec, completed, t_end) in recorded.items():
        rep, rep_completed, rep_t_end = replayed[key]
        assert rep_completed == completed and rep_t_end == pytest.approx(t_end, abs=1e-12)
        assert len(rep["t"]) == len(rec["t"]), key
        np.testing.assert_array_equal(rep["t"], rec["t"])
        for c in HAND_COLUMNS:  # through an SE3 and back: the last bit may differ
            np.testing.assert_allclose(rep[c], rec[c], rtol=0, atol=1e-12)
        for c in DES_COLUMNS:
            np.testing.assert_allclose(rep[c], rec[c], rtol=0, atol=1e-9, err_msg=f"{key} {c}")
        for c in ROB_COLUMNS:
            np.testing.assert_allclose(rep[c], rec[c], rtol=0, atol=1e-6, err_msg=f"{key} {c}")


def test_another_mode_and_wand_length_is_a_study_the_report_reads(
    study: Path, tmp_path: Path
) -> None:
    out = tmp_path / "wand30.sqlite"
    with pytest.raises(ReplayError, match="--from-mode"):
        replay_participant(study, "S01", out, mode="wand", trial_number=1)
    assert not out.exists()  # nothing half-written is left
    cmd = [
        sys.executable, "-m", "app.cli", "replay", "--db", str(study), "--participant", "S01",
        "--mode", "wand", "--from-mode", "direct", "--wand-length", "0.3", "--out", str(out),
    ]  # fmt: skip
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "replayed 7 trial(s) of S01" in run.stdout
    with Store(out) as store:
        (session,) = store.sessions()
        trials = store.trials()
    assert session.wand_length_m == 0.3 and session.config["source"] == "replay"
    assert sorted((t.mode, t.trial_number) for t in trials) == [("wand", n) for n in range(1, 8)]
    # The same hand as the direct trials, through another mapping: other desired poses.
    recorded, replayed = _trials(study), _trials(out)
    rec, rep = recorded[("direct", 2)][0], replayed[("wand", 2)][0]
    n = min(len(rec["t"]), len(rep["t"]))
    np.testing.assert_allclose(rep["hand_px"][:n], rec["hand_px"][:n], rtol=0, atol=1e-12)
    assert np.max(np.abs(rep["des_px"][:n] - rec["des_px"][:n])) > 0.005
    report = subprocess.run(
        [sys.executable, "-m", "app.cli", "report", "--db", str(out), "--out", str(tmp_path / "r")],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "r" / "index.html").is_file()
    # A replayed trial the recorded hand ended before its last target is the replay's answer:
    # analysed (what it reached), not left out as a stopped trial, and the page says so.
    unfinished = {t.id for t in trials if not t.completed}
    assert unfinished  # the direct hand through a 30 cm wand misses targets
    excluded = pd.read_csv(tmp_path / "r" / "excluded_trials.csv", keep_default_na=False)
    assert excluded.empty
    analysed = set(pd.read_csv(tmp_path / "r" / "targets.csv")["trial_id"])
    assert analysed == {t.id for t in trials}
    page = (tmp_path / "r" / "index.html").read_text(encoding="utf-8")
    assert f"{len(unfinished)} replayed trial(s) ended with the recorded hand" in page


def test_unknown_participants_and_existing_outputs_are_refused(study: Path, tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="no participant with label 'P99'"):
        replay_participant(study, "P99", tmp_path / "a.sqlite")
    with pytest.raises(ReplayError, match="exists"):
        replay_participant(study, "S01", study)
    with pytest.raises(ReplayError, match="no recorded protocol trial numbered 9"):
        replay_participant(study, "S01", tmp_path / "b.sqlite", trial_number=9)


@pytest.mark.parametrize(("mode", "gain"), [("scaled", 2.0), ("velocity", 2.0)])
def test_a_recorded_hand_replays_through_a_hybrid_mapping(
    study: Path, tmp_path: Path, mode: str, gain: float
) -> None:
    """``--mode`` takes every mapping: the direct trial's hand, replayed through Scaled, moves
    the desired effector ``scaled_gain`` times as far from its anchor; through Velocity, the
    desired effector keeps moving while the hand is off its anchor (the session's defaults: the
    simulated study stored no hybrid parameters)."""
    out = tmp_path / f"{mode}.sqlite"
    cmd = [
        sys.executable, "-m", "app.cli", "replay", "--db", str(study), "--participant", "S01",
        "--trial", "1", "--from-mode", "direct", "--mode", mode, "--out", str(out),
    ]  # fmt: skip
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    with Store(out) as store:
        (trial,) = store.trials()
    assert (trial.mode, trial.trial_number) == (mode, 1)
    assert trial.mapping is not None and trial.mapping["mode"] == mode
    rec = _trials(study)[("direct", 1)][0]
    rep = _trials(out)[(mode, 1)][0]
    n = min(len(rec["t"]), len(rep["t"]))
    hand = np.stack([rep[f"hand_p{a}"][:n] for a in "xyz"], axis=1)
    des = np.stack([rep[f"des_p{a}"][:n] for a in "xyz"], axis=1)
    np.testing.assert_allclose(hand[:, 0], rec["hand_px"][:n], rtol=0, atol=1e-12)
    hand_travel = np.linalg.norm(hand - hand[0], axis=1)
    des_travel = np.linalg.norm(des - des[0], axis=1)
    if mode == "scaled":
        # Before the workspace box can clamp it: the desired effector travels gain x the hand.
        k = int(np.argmax(hand_travel > 0.02))
        assert k > 0
        assert des_travel[k] == pytest.approx(gain * hand_travel[k], rel=1e-6)
    else:
        # Rate control: where the hand rests away from its anchor (past the 1 cm deadband) the
        # desired effector goes on moving (through Direct it would rest with the hand).
        hand_step = np.linalg.norm(np.diff(hand, axis=0), axis=1)
        des_step = np.linalg.norm(np.diff(des, axis=0), axis=1)
        still_away = (hand_step < 1e-7) & (hand_travel[1:] > 0.03)
        assert still_away.sum() > 10
        assert np.median(des_step[still_away]) > 1e-4  # > 1 cm/s at 100 Hz


def test_the_command_says_how_each_trial_ended_in_words_and_checks_the_wand_length(
    study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """It printed the session's state names ("feedback: idle", "trial_done"); a negative wand
    length was a traceback from deep inside."""
    out = tmp_path / "words.sqlite"
    argv = ["replay", "--db", str(study), "--participant", "S01", "--out", str(out)]
    assert main([*argv, "--trial", "1"]) == 0
    said = capsys.readouterr().out
    assert ": completed: every target reached" in said, said
    assert "idle" not in said and "trial_done" not in said
    assert "of 2 trial(s) completed by the replayed hand" in said
    with pytest.raises(SystemExit) as exit_:
        main([*argv[:-1], str(tmp_path / "w.sqlite"), "--wand-length", "-1"])
    assert exit_.value.code == 2
    assert "--wand-length: a length in metres above 0, got '-1'" in capsys.readouterr().err
    assert not (tmp_path / "w.sqlite").exists()
