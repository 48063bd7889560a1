"""Fixtures shared by the experiment-core tests: the Gen3 model and its default layout."""

from __future__ import annotations

import pytest

from app.experiment.layout import Layout, default_layout
from robot.model import RobotModel, load_robot


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return load_robot("gen3")


@pytest.fixture(scope="session")
def layout() -> Layout:
    return default_layout("gen3")
