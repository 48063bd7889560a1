"""Study design files: the packaged paper design is today's study exactly; bad files are
refused with the file and the key named."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from app.experiment.design import (
    DesignError,
    hand_targets,
    load_design,
    paper_design_text,
    parse_design,
)
from app.experiment.layout import default_layout
from app.experiment.mapping import PAPER_MODES, Mode
from app.experiment.protocol import Condition, Protocol, williams_row
from app.experiment.session import SessionConfig
from app.experiment.targets import check_reachability, reachable_targets, targets_from_hands
from robot.model import load_robot
from tests.designs import MINIMAL

pytestmark = pytest.mark.timeout(120)


def test_the_paper_design_gives_the_built_in_protocol_for_every_participant() -> None:
    design = load_design()
    assert design.name == "paper"
    assert [c.label for c in design.conditions] == ["Direct", "Wand"]
    for index in range(12):
        assert design.protocol(index) == Protocol.for_participant(index)
        assert design.protocol(index).questionnaires_due == (
            Protocol.for_participant(index).questionnaires_due
        )


def test_the_paper_design_gives_the_default_session_config_and_the_same_targets() -> None:
    design = load_design()
    for seed in (0, 1, 7):
        assert design.session_config(seed=seed) == SessionConfig(seed=seed)
    robot = load_robot("gen3")
    layout = default_layout("gen3")
    config = SessionConfig(seed=1)
    built_in = reachable_targets(
        robot,
        layout,
        config.seed,
        n_outer=config.n_targets // 2,
        distance_m=config.target_distance_m,
        max_rotation_deg=config.max_rotation_deg,
    )
    mine = design.make_targets(robot, layout, 1)
    assert set(mine.targets) == set(built_in.targets)
    for mode, targets in built_in.targets.items():
        assert len(mine.targets[mode]) == len(targets) == 30
        for a, b in zip(mine.targets[mode], targets, strict=True):
            assert (a.index, a.kind) == (b.index, b.kind)
            assert np.array_equal(a.T_world_hand.homogeneous, b.T_world_hand.homogeneous)
            assert np.array_equal(a.T_world_effector.homogeneous, b.T_world_effector.homogeneous)


def test_the_paper_design_file_is_the_default_and_has_a_stable_hash(tmp_path: Path) -> None:
    file = tmp_path / "paper.toml"
    file.write_text(paper_design_text())
    from_file = load_design(file)
    assert from_file.sha256 == load_design().sha256
    assert from_file.protocol(3) == load_design().protocol(3)


def test_a_design_of_its_own_sets_conditions_schedule_tolerances_and_poses() -> None:
    design = parse_design(MINIMAL, "mine.toml")
    assert design.label_of(Mode.WAND) == "Long wand"
    protocol = design.protocol(0)
    assert [(t.mode, t.number, t.feedback) for t in protocol.trials] == [
        (Mode.WAND, 1, True),
        (Mode.WAND, 2, False),
        (Mode.WAND, 3, True),
    ]
    assert [q.condition for q in protocol.questionnaires_due] == [
        Condition(Mode.WAND, True),
        Condition(Mode.WAND, False),
    ]
    config = design.session_config(seed=4)
    assert (config.wand_length_m, config.position_tolerance_m, config.n_targets) == (0.6, 0.03, 4)
    assert config.angle_tolerance_deg == SessionConfig().angle_tolerance_deg
    layout = default_layout("gen3", 0.6)
    hands = hand_targets(design.target_set, layout)
    start = layout.T_world_hand_start
    assert np.allclose(hands[0].translation - start.translation, [0.1, 0.0, 0.0])
    assert np.allclose(hands[0].rotation, start.rotation)
    turn = hands[1].rotation @ start.rotation.T  # a world-frame turn of 30 deg about z
    assert np.isclose(np.degrees(np.arccos((np.trace(turn) - 1) / 2)), 30.0)
    targets = design.make_targets(load_robot("gen3"), layout, 4)
    assert {len(t) for t in targets.targets.values()} == {4}


def test_builtin_translation_and_rotation_sets() -> None:
    design = load_design()
    layout = default_layout("gen3")
    start = layout.T_world_hand_start
    robot = load_robot("gen3")
    translation = design.with_overrides(targets="translation")
    assert translation.session_config().max_rotation_deg == 0.0
    for target in translation.make_targets(robot, layout, 1).targets[Mode.WAND]:
        assert np.allclose(target.T_world_hand.rotation, start.rotation)
    rotation = design.with_overrides(targets="rotation")
    hands = hand_targets(rotation.target_set, layout)
    assert len(hands) == 15
    for T in hands:
        assert np.allclose(T.translation, start.translation)
        turn = T.rotation @ start.rotation.T
        assert np.isclose(np.degrees(np.arccos((np.trace(turn) - 1) / 2)), 45.0)


def test_a_random_set_is_drawn_from_its_own_seed() -> None:
    text = MINIMAL.replace(
        'kind = "poses"', 'kind = "random"\nseed = 5\nn_outer = 4\nmin_distance_m = 0.1'
    )
    text = text[: text.index("poses = [")]
    design = parse_design(text, "random.toml")
    layout = default_layout("gen3")
    a = hand_targets(design.target_set, layout)
    b = hand_targets(design.target_set, layout)
    assert len(a) == 4
    assert all(np.array_equal(x.homogeneous, y.homogeneous) for x, y in zip(a, b, strict=True))
    distances = [np.linalg.norm(T.translation - layout.T_world_hand_start.translation) for T in a]
    assert all(0.1 - 1e-12 <= d <= 0.15 + 1e-12 for d in distances)
    other = dataclasses.replace(design.target_set, seed=6)
    assert not np.allclose(hand_targets(other, layout)[0].translation, a[0].translation)


FAR_RANDOM = """
[study]
name = "far"

[[conditions]]
label = "Direct"
mapping = "direct"

[[conditions]]
label = "Wand"
mapping = "wand"

[targets]
use = "far"

[targets.sets.far]
kind = "random"
seed = 2
n_outer = 8
distance_m = 0.25
min_distance_m = 0.25
max_rotation_deg = 60
"""


def test_a_random_set_redraws_the_targets_out_of_reach() -> None:
    """25 cm away with up to 60 deg of rotation: one of the first draws is out of the Gen3's
    reach (or margins); it is drawn again from its own stream, the others stay as drawn."""
    design = parse_design(FAR_RANDOM, "far.toml")
    robot, layout = load_robot("gen3"), default_layout("gen3")
    drawn = hand_targets(design.target_set, layout)
    by_mode = {mode: targets_from_hands(mode, layout, drawn) for mode in PAPER_MODES}
    as_drawn = check_reachability(robot, layout, by_mode)
    failing = {r.index for r in as_drawn.failures if r.kind == "outer"}
    assert failing  # the precondition: something to redraw
    built = design.make_targets(robot, layout, 1)
    assert built.report.ok, built.report.summary()
    redrawn = {a.index for a in built.report.redrawn}
    assert redrawn == failing
    for target in built.targets[Mode.WAND][::2]:  # the outer targets
        same = np.array_equal(target.T_world_hand.homogeneous, drawn[target.index // 2].homogeneous)
        assert same == (target.index not in redrawn)
        distance = np.linalg.norm(
            target.T_world_hand.translation - layout.T_world_hand_start.translation
        )
        assert distance == pytest.approx(0.25)  # a redraw is a draw of the same set
    again = design.make_targets(robot, layout, 7)  # the set's own seed, not the study's
    assert all(
        np.array_equal(x.T_world_hand.homogeneous, y.T_world_hand.homogeneous)
        for x, y in zip(built.targets[Mode.WAND], again.targets[Mode.WAND], strict=True)
    )
    assert "targets redrawn: " in built.report.summary()


def test_a_list_of_poses_with_one_out_of_reach_is_refused_naming_it() -> None:
    text = MINIMAL.replace(
        "{ offset_m = [0.0, 0.1, 0.0], rotation_deg = [0.0, 0.0, 30.0] },",
        "{ offset_m = [0.0, 0.1, 0.0], rotation_deg = [0.0, 0.0, 30.0] },\n"
        "    { offset_m = [0.6, 0.0, 0.0] },",
    )
    design = parse_design(text, "mine.toml")
    layout = default_layout("gen3", 0.6)
    with pytest.raises(DesignError) as refused:
        design.make_targets(load_robot("gen3"), layout, 4)
    message = str(refused.value)
    assert message.startswith("mine.toml: targets.sets.few: poses[2] (offset_m = [0.6, 0.0, 0.0]")
    assert "out of reach" in message and "poses[0]" not in message and "poses[1]" not in message
    assert "not redrawn" in message


def test_overrides_resolve_short_names_and_refuse_unknown_ones() -> None:
    design = load_design().with_overrides(wand_length=0.3)
    assert design.session_config().wand_length_m == 0.3
    with pytest.raises(DesignError, match="wand_girth: not a session parameter"):
        load_design().with_overrides(wand_girth=1.0)
    with pytest.raises(DesignError, match="no target set 'spiral'"):
        load_design().with_overrides(targets="spiral")
    with pytest.raises(DesignError, match="expected a number"):
        load_design().with_overrides(wand_length="long")
    with pytest.raises(DesignError, match="n_targets: set by the target set"):
        load_design().with_overrides(n_targets=4)
    tight = load_design().with_overrides(dwell=0.5, position_tolerance=0.01)
    assert (tight.session_config().dwell_s, tight.session_config().position_tolerance_m) == (
        0.5,
        0.01,
    )


def test_balanced_latin_square_orders() -> None:
    assert [williams_row(2, r) for r in range(2)] == [(0, 1), (1, 0)]
    rows = [williams_row(4, r) for r in range(4)]
    for c in range(4):  # every condition once in every position
        assert sorted(row[c] for row in rows) == [0, 1, 2, 3]
    pairs = {(row[i], row[i + 1]) for row in rows for i in range(3)}
    assert len(pairs) == 12  # every ordered pair exactly once
    rows3 = [williams_row(3, r) for r in range(6)]
    pairs3 = [(row[i], row[i + 1]) for row in rows3 for i in range(2)]
    assert len(pairs3) == 12 and set(Counter(pairs3).values()) == {2}  # each ordered pair twice


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("[study]", "[stduy]"), r"bad\.toml: stduy: unknown key"),
        (('name = "mine"', 'name = "mine"\ncolour = "red"'), r"bad\.toml: study\.colour: unknown"),
        (('mapping = "wand"', 'mapping = "joystick"'), r"conditions\[0\]\.mapping: unknown"),
        (("wand_length_m = 0.6", "wand_girth = 0.6"), r"conditions\[0\]\.params\.wand_girth"),
        (("wand_length_m = 0.6", "seed = 3"), r"params\.seed: set by the design's other"),
        (("wand_length_m = 0.6", 'wand_length_m = "long"'), r"wand_length_m: expected a number"),
        (("wand_length_m = 0.6", "wand_length_m = -1.0"), r"bad\.toml: .*wand_length_m"),
        (("per_condition = 3", "per_condition = 0"), r"trials\.per_condition: expected an int"),
        (("without_feedback = [2]", "without_feedback = [5]"), r"trials\.without_feedback"),
        (('use = "few"', 'use = "many"'), r"targets\.use: no target set 'many'"),
        (('kind = "poses"', 'kind = "spiral"'), r"targets\.sets\.few\.kind: expected one of"),
        (("offset_m = [0.1, 0.0, 0.0]", "offset_m = [0.1]"), r"poses\[0\]\.offset_m: expected"),
        (("position_m = 0.03", "position_m = 0"), r"tolerances\.position_m: must be > 0"),
        (("position_m = 0.03", "positon_m = 0.03"), r"tolerances\.positon_m: unknown key"),
        (("[trials]", "[trials]\ncounterbalancing = 'random'"), r"trials\.counterbalancing"),
        (("[study]", "[study"), r"bad\.toml: not valid TOML"),
    ],
)
def test_bad_files_name_the_file_and_the_key(change: tuple[str, str], message: str) -> None:
    assert change[0] in MINIMAL
    with pytest.raises(DesignError, match=message):
        parse_design(MINIMAL.replace(change[0], change[1], 1), "bad.toml")


def test_two_conditions_may_not_share_a_mode_a_label_or_disagree_on_a_parameter() -> None:
    second = '\n[[conditions]]\nlabel = "{label}"\nmapping = "{mode}"\n{params}\n'
    cases = [
        (second.format(label="Other", mode="wand", params=""), "used by another condition"),
        (second.format(label="Long wand", mode="direct", params=""), "'Long wand' is used"),
        (
            second.format(label="D", mode="direct", params="params = { wand_length_m = 0.5 }"),
            "conditions[0].params.wand_length_m sets it to 0.6",
        ),
    ]
    head, tail = MINIMAL.split("[trials]")
    for extra, message in cases:
        with pytest.raises(DesignError, match=message.replace("[", r"\[").replace("]", r"\]")):
            parse_design(head + extra + "[trials]" + tail, "two.toml")


def test_an_unreadable_file_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(DesignError, match=r"missing\.toml: cannot read the design"):
        load_design(tmp_path / "missing.toml")


def test_simulate_refuses_a_list_of_poses_out_of_reach_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    design = tmp_path / "far.toml"
    design.write_text(MINIMAL.replace("offset_m = [0.1, 0.0, 0.0]", "offset_m = [0.0, 0.0, -0.6]"))
    db = tmp_path / "s.sqlite"
    code = main(["simulate", "--design", str(design), "--db", str(db), "--participants", "1"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"wand-teleop simulate: error: {design}: targets.sets.few: poses[0]")
    assert not db.exists()


def test_the_example_hybrid_design_has_the_four_mappings_and_their_parameters() -> None:
    design = load_design(Path(__file__).parents[3] / "app/experiment/designs/hybrid.toml")
    assert [(c.label, c.mode) for c in design.conditions] == [
        ("Direct", Mode.DIRECT),
        ("Wand", Mode.WAND),
        ("Scaled", Mode.SCALED),
        ("Velocity", Mode.VELOCITY),
    ]
    config = design.session_config()
    assert (config.scaled_gain, config.velocity_gain) == (2.0, 1.0)
    # A balanced Latin square: each participant of four starts with another condition.
    assert {design.protocol(i).trials[0].mode for i in range(4)} == set(Mode)
    assert len(design.protocol(0).trials) == 12
