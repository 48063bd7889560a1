"""Study databases for the analysis tests, written through app.data.storage with known answers."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.analysis.synthetic import SyntheticStudy, write_synthetic_study
from app.data.storage import Store


@pytest.fixture(scope="session")
def small_study(tmp_path_factory: pytest.TempPathFactory) -> SyntheticStudy:
    """Three participants, trials 1, 2 and 4 (4 without feedback) of both modes, 8 targets each,
    logged at 100 Hz through the Recorder, with questionnaires."""
    path = tmp_path_factory.mktemp("study") / "study.sqlite"
    return write_synthetic_study(
        path, participants=3, trial_numbers=(1, 2, 4), targets_per_trial=8, seed=3
    )


@pytest.fixture
def empty_study(tmp_path: Path) -> Path:
    """A valid study database with two participants and nothing else."""
    path = tmp_path / "empty.sqlite"
    with Store(path) as store:
        store.ensure_participant("P01", 0)
        store.ensure_participant("P02", 1)
    return path


@pytest.fixture
def study_without_questionnaires(tmp_path: Path) -> SyntheticStudy:
    """One participant, one trial per mode, no questionnaire."""
    return write_synthetic_study(
        tmp_path / "noq.sqlite",
        participants=1,
        trial_numbers=(1,),
        targets_per_trial=4,
        questionnaires=False,
    )


@pytest.fixture(scope="session")
def simulated_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A study run by ``wand-teleop simulate``: 2 participants, the whole protocol (14 trials
    each), 2 targets per trial."""
    from app.cli import main

    path = tmp_path_factory.mktemp("simulated") / "study.sqlite"
    args = ["simulate", "--participants", "2", "--seed", "3", "--targets", "2"]
    assert main([*args, "--db", str(path), "--no-progress"]) == 0
    return path
