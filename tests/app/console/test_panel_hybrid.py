"""The panel's hybrid controls on a real viser server and a real Runtime (SQLite file): the four
modes in the mode control, the wand length slider (following the session, locked during a
protocol trial) and the gamepad page's link."""

from __future__ import annotations

import pytest

from app.console.panel import GAMEPAD_PATH, MODES
from app.console.viewer import ConsoleViewer
from app.experiment.mapping import Mode
from tests.app.console.conftest import drawn


def test_the_mode_control_has_every_mode_and_shows_the_current_one(
    viewer: ConsoleViewer,
) -> None:
    rt, panel = viewer.runtime, viewer.panel
    assert [m.lower() for m in MODES] == [m.value for m in Mode]
    assert tuple(panel.mode_control.options) == MODES
    for mode in ("velocity", "scaled", "wand", "direct"):
        rt.set_mode(mode)
        drawn(viewer)
        assert panel.mode_control.value == mode.capitalize()
        assert panel.practice_button.label == f"Practice: {mode}, feedback shown"


def test_the_wand_length_slider_follows_the_session_and_locks_in_a_protocol_trial(
    viewer: ConsoleViewer,
) -> None:
    rt, panel = viewer.runtime, viewer.panel
    drawn(viewer)
    assert panel.wand_length_slider.value == pytest.approx(0.45)
    rt.set_wand_length(0.62)  # as the API and the gamepad page do
    drawn(viewer)
    assert panel.wand_length_slider.value == pytest.approx(0.62)
    panel._condition(rt.set_wand_length, 0.3)  # what a move of the slider calls
    assert rt.snapshot().wand_length_target_m == pytest.approx(0.3)
    rt.start_trial()  # the protocol's step: the wand is the layout's
    drawn(viewer)
    assert panel.wand_length_slider.disabled
    panel._condition(rt.set_wand_length, 0.5)
    assert "wand length is fixed by the protocol" in panel.condition_note.content
    assert rt.snapshot().wand_length_target_m == pytest.approx(0.3)
    rt.stop_trial()
    drawn(viewer)
    assert not panel.wand_length_slider.disabled


def test_the_gamepad_page_is_linked_in_a_new_tab(viewer: ConsoleViewer) -> None:
    content = viewer.panel.gamepad_link.content
    assert f'href="{GAMEPAD_PATH}"' in content and 'target="_blank"' in content
