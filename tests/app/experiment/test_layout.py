"""The layout's workspace: a box above a table that holds every target, and the clamp."""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.errors import InvalidPose
from app.experiment.layout import Workspace, default_layout, layout_for_effector_start
from app.experiment.mapping import PAPER_MODES
from app.experiment.targets import reachable_targets

coordinate = st.floats(-1e308, 1e308, allow_nan=False)


@given(st.tuples(coordinate, coordinate, coordinate))
def test_the_clamp_always_lands_inside_and_keeps_inside_poses(p: tuple[float, ...]) -> None:
    box = default_layout().box
    T = pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.array(p))
    clamped = box.clamp(T)
    assert box.contains(clamped.translation)
    assert np.array_equal(clamped.rotation, T.rotation)
    if box.contains(p):
        assert clamped is T


def test_every_target_of_both_modes_lies_in_the_workspace_above_the_table(
    robot: Any, layout: Any
) -> None:
    box = layout.box
    for seed in (0, 1, 2):
        targets = reachable_targets(robot, layout, seed, n_outer=15).targets
        for mode in PAPER_MODES:
            for target in targets[mode]:
                p = target.T_world_effector.translation
                assert box.contains(p), (seed, mode, target.index, p)
                assert p[2] > box.table_z_m + box.clearance_m


def test_a_target_outside_the_workspace_is_reported_failing(robot: Any, layout: Any) -> None:
    # A box that cuts the Wand targets' upper half off: those targets fail the check.
    low_box = Workspace((0.2, -0.35, -0.25), (0.9, 0.7, 0.15), table_z_m=-0.30)
    cut = layout_for_effector_start(
        layout.T_world_effector_start, layout.wand_length_m, workspace=low_box
    )
    report = reachable_targets(robot, cut, 0, n_outer=15, max_redraws=0, shrink_steps=0).report
    failing = [r for r in report.results if not r.ok]
    assert failing and all(any("outside the workspace" in p for p in r.problems) for r in failing)


def test_a_workspace_must_be_a_box_holding_the_start() -> None:
    with pytest.raises(InvalidPose):
        Workspace((0.0, 0.0, 0.0), (-1.0, 1.0, 1.0), table_z_m=-1.0)
    with pytest.raises(InvalidPose):
        Workspace((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), table_z_m=2.0)  # the table above the box
    far_box = Workspace((2.0, 2.0, 2.0), (3.0, 3.0, 3.0), table_z_m=0.0)
    with pytest.raises(InvalidPose, match="outside the layout's workspace"):
        layout_for_effector_start(default_layout().T_world_effector_start, workspace=far_box)
