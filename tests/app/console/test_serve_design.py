"""``serve --design``: the runtime runs the design's protocol and targets and stores the design
with every session; a bad file stops serve before anything starts (one line, exit 2)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main
from app.console.runtime import Runtime, RuntimeConfig
from app.data.storage import Store
from app.experiment.design import load_design, parse_design
from app.experiment.mapping import Mode

pytestmark = pytest.mark.timeout(120)

WAND_ONLY = """
[study]
name = "wand only"

[[conditions]]
label = "Short wand"
mapping = "wand"
params = { wand_length_m = 0.35 }

[trials]
per_condition = 3
without_feedback = [3]

[tolerances]
dwell_s = 0.5

[targets]
use = "rotation"
"""


def test_the_runtime_runs_the_design_and_stores_it(tmp_path: Path) -> None:
    design = parse_design(WAND_ONLY, "wand.toml")
    runtime = Runtime(
        RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="P01", design=design)
    )
    try:
        steps = runtime.session.steps
        assert [(s.mode, s.number, s.feedback) for s in steps] == [
            (Mode.WAND, 1, True),
            (Mode.WAND, 2, True),
            (Mode.WAND, 3, False),
        ]
        assert runtime.session_config.wand_length_m == 0.35
        assert runtime.session_config.dwell_s == 0.5
        assert runtime.layout.wand_length_m == 0.35
        assert len(runtime.targets.targets[Mode.WAND]) == 30
        progress = runtime.participant_progress("P01")
        assert progress.trials_total == 3
        assert runtime.state()["trials_per_mode"] == 3
        assert progress.describe().endswith("next: wand trial 1 of 3, feedback shown")
    finally:
        runtime.close()
    with Store(tmp_path / "s.sqlite") as store:
        (session,) = store.sessions()
    assert session.design_text == WAND_ONLY and session.design_sha256 == design.sha256
    assert session.wand_length_m == 0.35
    assert session.config is not None and session.config["design"]["name"] == "wand only"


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
    bad.write_text(WAND_ONLY.replace('use = "rotation"', 'use = "rotation"\nshuffle = true'))
    db = tmp_path / "s.sqlite"
    code = main(["serve", "--design", str(bad), "--db", str(db), "--port", "0"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"wand-teleop serve: {bad}: targets.shuffle: unknown key (known here: sets, use)"
    )
    assert not db.exists()
