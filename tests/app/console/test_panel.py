"""The experimenter's panel (app.console.panel) on a real viser server and a real Runtime
(SQLite file), drawn by the viewer's code: the words it shows and how its controls follow
the session, including changes made over the API."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import viser

from app.console.panel import (
    ESTOP_LABEL,
    ESTOPPED_LABEL,
    state_words,
    summary_words,
    tablet_note,
    trial_words,
)
from app.console.runtime import Runtime, RuntimeConfig
from app.console.viewer import ConsoleViewer
from app.data.storage import Recorder
from app.data.text import markdown_literal
from app.experiment.mapping import Mode
from app.experiment.session import TrialSummary
from tests.app.console.conftest import drawn
from tests.conftest import free_port


def test_the_state_is_told_in_words(viewer: ConsoleViewer) -> None:
    view = drawn(viewer)
    assert state_words(view) == "Ready: start a trial"
    words = {
        "waiting_for_start": "Bring the hand to the start (the yellow ball)",
        "target_active": "Reach the target",
        "trial_done": "Trial done: start the next one",
        "finished": "Protocol finished: practice trials only",
    }
    for state, expected in words.items():
        assert state_words(dataclasses.replace(view, state=state)) == expected
    holding = dataclasses.replace(view, state="in_tolerance", dwell_s=0.6, dwell_required_s=1.0)
    assert state_words(holding) == "Hold still 0.6 of 1.0 s"
    assert state_words(dataclasses.replace(holding, estopped=True)).startswith("E-STOPPED")
    assert "yellow ball" not in state_words(
        dataclasses.replace(view, state="waiting_for_start", hand_at_start=True)
    )


def test_the_next_step_is_not_the_trial_that_runs(viewer: ConsoleViewer) -> None:
    rt = viewer.runtime
    assert trial_words(drawn(viewer)) == "Next step: direct trial 1 of 7, feedback shown"
    rt.start_trial(force=True)
    rt.loop.step_n(3)
    view = drawn(viewer)
    assert view.trial_running
    assert trial_words(view) == (
        "Now: direct trial 1 of 7, feedback shown · then: direct trial 2 of 7, feedback shown"
    )
    assert viewer.panel.start_button.label == "Start the next step (a trial is on)"
    assert viewer.panel.start_button.disabled and viewer.panel.practice_button.disabled
    rt.stop_trial()
    rt.loop.step_n(3)
    viewer._panel_t = -float("inf")  # the panel's 10 Hz throttle, for the test
    drawn(viewer)
    assert not viewer.panel.start_button.disabled and not viewer.panel.practice_button.disabled
    # The arm stopped: nothing can start (the API refuses it), and the button says why; it
    # looked ready, green and clickable, during a fault.
    for stop, words, resume in (
        (rt.emergency_stop, "re-arm first", rt.rearm),
        (rt.fault_drill, "clear the fault first", rt.clear_fault),
    ):
        stop()
        rt.loop.step_n(3)
        viewer._panel_t = -float("inf")
        drawn(viewer)
        assert viewer.panel.start_button.label == f"Start the next step ({words})"
        assert viewer.panel.start_button.disabled and viewer.panel.practice_button.disabled
        resume()
        rt.loop.step_n(3)
        viewer._panel_t = -float("inf")
        drawn(viewer)
        assert not viewer.panel.start_button.disabled


def test_the_status_line_names_a_practice_trial_apart_from_the_protocols(
    viewer: ConsoleViewer,
) -> None:
    rt, panel = viewer.runtime, viewer.panel
    rt.start_trial(force=True)
    rt.loop.step_n(3)
    drawn(viewer)
    assert "· trial **1** of 7 ·" in panel.status.content
    rt.stop_trial()
    rt.start_trial(force=True, practice=True)
    rt.loop.step_n(3)
    viewer._panel_t = -float("inf")  # the panel's 10 Hz throttle, for the test
    view = drawn(viewer)
    assert view.practice and view.trial_running
    assert "· **practice** trial ·" in panel.status.content
    assert "of 7" not in panel.status.content.splitlines()[0]


def test_the_condition_controls_show_the_session_and_lock_during_a_protocol_trial(
    viewer: ConsoleViewer,
) -> None:
    rt, panel = viewer.runtime, viewer.panel
    drawn(viewer)
    assert panel.mode_control.value == "Direct" and panel.feedback_checkbox.value is True
    assert panel.start_button.label == "Start direct trial 1 (feedback shown)"
    # Changes made elsewhere (the API calls the same runtime) are shown.
    rt.set_mode("wand")
    rt.set_feedback(False)
    drawn(viewer)
    assert panel.mode_control.value == "Wand" and panel.feedback_checkbox.value is False
    assert panel.practice_button.label == "Practice: wand, feedback removed"
    assert not panel.mode_control.disabled
    # The protocol's step sets its own condition and locks the controls, saying why.
    rt.start_trial()
    drawn(viewer)
    assert panel.mode_control.value == "Direct" and panel.feedback_checkbox.value is True
    assert panel.mode_control.disabled and panel.feedback_checkbox.disabled
    assert "fixed by the protocol during direct trial 1 of 7" in panel.condition_note.content
    # The wand's length is locked too, and said (its number box took a typed value that
    # silently reverted, under a note naming mode and feedback only).
    assert panel.wand_length_slider.disabled
    assert panel.condition_note.content.startswith("Mode, feedback and wand length:")
    rt.stop_trial()
    drawn(viewer)
    assert not panel.mode_control.disabled and panel.condition_note.content == ""


def test_a_refused_choice_shows_its_reason_beside_the_controls(viewer: ConsoleViewer) -> None:
    rt, panel = viewer.runtime, viewer.panel
    rt.start_trial()
    panel._condition(rt.set_mode, "wand")  # what a choice in the dropdown calls
    assert "fixed by the protocol" in panel.condition_note.content
    assert rt.snapshot().mode is Mode.DIRECT


def test_a_double_clicked_start_s_refusal_goes_when_the_trial_moves_on(
    viewer: ConsoleViewer,
) -> None:
    """The second click of a double-clicked Start is refused ("stop the current one first"):
    the refusal stands while the session is as it was refused, and goes when the trial begins
    (it stayed beside the whole trial the first click started)."""
    rt, panel = viewer.runtime, viewer.panel
    panel.command(rt.start_trial, None, None, True)  # force: it begins at the next tick
    panel.command(rt.start_trial, None, None, True)
    assert "Refused" in panel.message.content
    viewer._panel_t = -float("inf")
    drawn(viewer)
    assert "Refused" in panel.message.content  # nothing moved yet
    rt.loop.step_n(3)
    viewer._panel_t = -float("inf")
    drawn(viewer)
    assert panel.message.content == ""


def test_the_estop_button_says_it_is_engaged(viewer: ConsoleViewer) -> None:
    rt, panel = viewer.runtime, viewer.panel
    drawn(viewer)
    assert panel.estop_button.label == ESTOP_LABEL and not panel.rearm_button.visible
    rt.emergency_stop()
    drawn(viewer)
    assert panel.estop_button.label == ESTOPPED_LABEL == "E-STOPPED, re-arm"
    assert panel.rearm_button.visible
    rt.rearm()
    drawn(viewer)
    assert panel.estop_button.label == ESTOP_LABEL


def test_the_plot_is_in_seconds_of_the_trial(viewer: ConsoleViewer) -> None:
    rt, panel = viewer.runtime, viewer.panel
    assert panel.plot.scales == {"x": {"time": False}}  # not Unix dates
    rt.start_trial(force=True)
    for _ in range(5):
        rt.loop.step_n(20)
        panel._last_plot_t = -float("inf")  # the plot's 10 Hz throttle, for the test
        viewer._panel_t = -float("inf")  # and the panel's (its running values at 10 Hz)
        view = drawn(viewer)
    t = panel.plot.data[0]
    assert view.trial_elapsed_s is not None
    assert 0.0 <= t[0] < t[-1] <= view.trial_elapsed_s + 1e-9
    assert t[-1] == pytest.approx(view.trial_elapsed_s)


def test_a_trial_summary_reads_at_a_glance() -> None:
    summary = TrialSummary(Mode.WAND, 3, True, False, True, 30, 30, (2.0, 3.0, 9.0), 95.0)
    assert summary_words(summary) == (
        "Last trial, wand trial 3, done: 30 of 30 targets reached in 95 s; median 3.0 s per "
        "target (fastest 2.0, slowest 9.0)"
    )
    stopped = dataclasses.replace(summary, completed=False, targets_reached=0, target_times_s=())
    assert summary_words(stopped) == (
        "Last trial, wand trial 3, stopped (not completed: it runs again): 0 of 30 targets "
        "reached in 95 s"
    )
    faulted = dataclasses.replace(stopped, ended_by="fault")
    assert summary_words(faulted).startswith(
        "Last trial, wand trial 3, stopped by a fault (not completed: it runs again)"
    )


def test_the_tablet_link_says_whether_a_tablet_can_reach_it(viewer: ConsoleViewer) -> None:
    assert "cannot open this link" in tablet_note("http://127.0.0.1:8000/questionnaire")
    assert "lab network" in tablet_note("http://10.1.2.3:8000/questionnaire?token=x")
    link = viewer.panel.tablet_link.content
    assert 'href="http://10.1.2.3:8000/questionnaire"' in link and 'target="_blank"' in link


def test_a_restart_says_which_trial_the_last_run_left_open(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A killed serve leaves its trial open; the next start closes it as interrupted and the
    panel says so (it was only in serve's log and /api/state)."""
    db = tmp_path / "s.sqlite"
    with Recorder(db) as rec:  # the trial and session left open, as a kill leaves them
        pid = rec.ensure_participant("P02", 1)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        rec.start_trial(sid, Mode.WAND, 1, True, 0.0)
    runtime = Runtime(RuntimeConfig(db_path=db, participant="P02"))
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    monkeypatch.setattr(server, "get_clients", lambda: {0: object()})
    viewer = ConsoleViewer(server, runtime)
    try:
        runtime.loop.step_n(3)
        note = (
            "The last run stopped during a trial (a crash or a kill): P02 wand trial 1 closed "
            "as interrupted, kept as not completed (a protocol trial runs again)."
        )
        assert drawn(viewer).interrupted_note == note
        assert viewer.panel.summary.content == markdown_literal(note)
        runtime.start_trial(force=True, practice=True)  # a trial of this run: it is its news
        runtime.loop.step_n(3)
        runtime.stop_trial()
        runtime.loop.step_n(3)
        viewer._panel_t = -float("inf")  # the panel's 10 Hz throttle, for the test
        drawn(viewer)
        assert viewer.panel.summary.content.startswith("Last trial, practice")
    finally:
        viewer.stop()
        runtime.close()
        server.stop()
    fresh = Runtime(RuntimeConfig(db_path=db, participant="P02"))
    try:
        fresh.loop.step_n(3)
        view = fresh.view_state()
        assert view is not None and view.interrupted_note == ""  # closed once, said once
    finally:
        fresh.close()


def test_the_participant_tab_names_the_study_file_and_a_new_one(tmp_path: Path) -> None:
    """A mistyped --db starts a new, empty study: the terminal said so, the console did not
    (a walkthrough re-ran P01 into a stray file). The tab names the file, and a new one as
    such; /api/state's storage has both."""
    from app.console.panel import database_words

    db = tmp_path / "study.sqlite"
    first = Runtime(RuntimeConfig(db_path=db, participant="P01"))
    try:
        words = database_words(first)
        assert markdown_literal(str(db.resolve())) in words and "a new file" in words
        assert first.state()["storage"]["new_file"] is True
    finally:
        first.close()
    again = Runtime(RuntimeConfig(db_path=db, participant="P01"))
    try:
        assert "a new file" not in database_words(again)
        assert again.state()["storage"]["path"] == str(db.resolve())
        assert again.state()["storage"]["new_file"] is False
    finally:
        again.close()


def test_after_a_participant_change_the_panel_shows_nothing_of_the_last_ones_trial(
    viewer: ConsoleViewer,
) -> None:
    """The error plot kept the previous participant's last trial, and between trials the status
    line paired the current mode with the next step's number ("P02 · direct · trial 1" while
    the next step was wand trial 1)."""
    rt, panel = viewer.runtime, viewer.panel
    rt.start_trial(force=True)
    for _ in range(5):
        rt.loop.step_n(200)
        viewer._panel_t = -float("inf")
        panel._last_plot_t = -float("inf")
        drawn(viewer)
    assert len(panel.plot.data[0]) > 2  # P01's trial is plotted
    rt.stop_trial()
    rt.set_participant("P02")
    rt.loop.step_n(3)
    viewer._panel_t = -float("inf")
    drawn(viewer)
    assert len(panel.plot.data[0]) == 2 and not panel.plot.data[1].any()
    first = panel.status.content.splitlines()[0]
    assert "no trial on" in first and "trial **" not in first
