"""``serve --design``: the runtime runs the design's protocol and targets and stores the design
with every session; a bad file stops serve before anything starts (one line, exit 2)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from app.cli import main
from app.console.runtime import Runtime, RuntimeConfig
from app.console.server import _read_input_options, _study_design
from app.data.storage import Recorder, Store
from app.experiment.design import load_design, parse_design
from app.experiment.mapping import Mode
from tests.conftest import free_port
from tests.designs import MINIMAL

pytestmark = pytest.mark.timeout(120)


def test_the_runtime_runs_the_design_and_stores_it(tmp_path: Path) -> None:
    design = parse_design(MINIMAL, "mine.toml")
    runtime = Runtime(
        RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="P01", design=design)
    )
    try:
        steps = runtime.session.steps
        assert [(s.mode, s.number, s.feedback) for s in steps] == [
            (Mode.WAND, 1, True),
            (Mode.WAND, 2, False),
            (Mode.WAND, 3, True),
        ]
        assert runtime.session_config.wand_length_m == 0.6
        assert runtime.session_config.position_tolerance_m == 0.03
        assert runtime.layout.wand_length_m == 0.6
        assert len(runtime.targets.targets[Mode.WAND]) == 4
        progress = runtime.participant_progress("P01")
        assert progress.trials_total == 3
        assert runtime.state()["trials_per_mode"] == 3
        assert progress.describe().endswith("next: wand trial 1 of 3, feedback shown")
    finally:
        runtime.close()
    with Store(tmp_path / "s.sqlite") as store:
        (session,) = store.sessions()
    assert session.design_text == MINIMAL and session.design_sha256 == design.sha256
    assert session.wand_length_m == 0.6
    assert session.config is not None and session.config["design"]["name"] == "mine"


def test_without_a_design_the_runtime_runs_the_paper_and_stores_it(tmp_path: Path) -> None:
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", wand_length_m=0.5))
    try:
        assert len(runtime.session.steps) == 14
        assert runtime.session_config.wand_length_m == 0.5  # --wand-length over the design's
    finally:
        runtime.close()
    with Store(tmp_path / "s.sqlite") as store:
        (session,) = store.sessions()
    assert session.design_sha256 == load_design().sha256


def test_serve_refuses_a_bad_design_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(MINIMAL.replace('use = "few"', 'use = "few"\nshuffle = true'))
    db = tmp_path / "s.sqlite"
    code = main(["serve", "--design", str(bad), "--db", str(db), "--port", str(free_port())])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"wand-teleop serve: {bad}: targets.shuffle: unknown key (known here: sets, use)"
    )
    assert not db.exists()


def _recording(path: Path, design: str | None) -> None:
    """One session that ran ``design`` (None: stored none), one trial with two hand samples."""
    with Recorder(path) as rec:
        pid = rec.ensure_participant("P01", 0)
        stored = None if design is None else (design, parse_design(design).sha256)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0, design=stored)
        tid = rec.start_trial(sid, "wand", 1, True, 0.0)
        for t in (0.0, 0.01):
            hand = [0.3, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0]
            rec.sample(tid, t, 0, True, "wand", hand, hand, hand, [0.0] * 7)
        rec.end_trial(tid, 0.01, True)


def _replay_args(db: Path, design: Path | None = None) -> argparse.Namespace:
    """serve's options for replaying ``db``, read as serve reads them before its design."""
    args = argparse.Namespace(
        input="replay", design=design, replay=db, session=None, trial=None, speed=1.0,
        replay_participant=None,
    )  # fmt: skip
    _read_input_options(args)
    return args


def test_serve_replaying_a_session_runs_its_design_unless_told_another(tmp_path: Path) -> None:
    db = tmp_path / "recorded.sqlite"
    _recording(db, MINIMAL)
    args = _replay_args(db)
    design = _study_design(args)
    assert design.text == MINIMAL and design.name == "mine"
    assert args.replay_track.session_id == 1  # read once, for the replay itself
    # An explicit --design wins; a recording without a stored design replays the paper's.
    other = tmp_path / "other.toml"
    other.write_text(MINIMAL.replace('name = "mine"', 'name = "other"'))
    assert _study_design(_replay_args(db, other)).name == "other"
    older = tmp_path / "older.sqlite"
    _recording(older, None)
    assert _study_design(_replay_args(older)).sha256 == load_design().sha256
    # (The runtime stores the design it runs with its session:
    # test_the_runtime_runs_the_design_and_stores_it.)
