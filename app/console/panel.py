"""The experimenter's panel: the console's GUI beside the scene (app.console.viewer draws the
scene). Commands go to :class:`app.console.runtime.Runtime`; what the panel shows comes from the
viewer's :class:`app.console.runtime.ViewState`, redrawn at the display rate.

What it guarantees an experimenter:
- the mode and feedback controls show the session's condition (also after a change over the
  API) and are locked, with the reason beside them, while a protocol trial waits or runs;
- the protocol's next step and a practice trial have their own buttons, each naming the
  condition it runs;
- choosing a participant shows their progress from the database and asks before switching;
  stopping a running trial and re-arming after an emergency stop ask first;
- the state in words ("Reach the target", "Hold still 0.6 of 1.0 s"), the last trial's
  summary, and the error plot in seconds of the trial;
- every refusal's reason, shown as text.
"""

from __future__ import annotations

import html
import statistics
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Final
from urllib.parse import urlsplit

import numpy as np
import viser
import viser.uplot

from app.data.text import markdown_literal
from app.errors import WandError
from app.experiment.frames import angle_deg
from app.experiment.mapping import MAX_WAND_LENGTH_M, MIN_WAND_LENGTH_M

if TYPE_CHECKING:
    from app.console.runtime import Runtime, ViewState
    from app.experiment.session import TrialSummary

#: The emergency stop's key in the console (viser hotkey; also in the command palette).
ESTOP_HOTKEY: Final = "space"
ESTOP_LABEL: Final = "EMERGENCY STOP (space)"
ESTOPPED_LABEL: Final = "E-STOPPED, re-arm"
#: How many points the live error plot keeps (10 Hz: the last 30 s of the trial).
PLOT_POINTS = 300
#: The plot's height in pixels: with the controls above it (the wand length slider too), its
#: axis label inside the panel at 1280x800.
PLOT_HEIGHT_PX = 110
MODES: Final = ("Direct", "Wand", "Scaled", "Velocity")
#: The wand length slider's step, m.
WAND_LENGTH_STEP_M: Final = 0.01
#: The console's gamepad page (an axis sets the wand's length, buttons the mode).
GAMEPAD_PATH: Final = "/gamepad"
BEGIN_NOW: Final = "Begin now"
STOP_TRIAL: Final = "Stop trial"
TRIAL_BUTTONS: Final = (BEGIN_NOW, STOP_TRIAL)


def state_words(view: ViewState) -> str:
    """What the session is doing, in words an experimenter reads at a glance."""
    if view.fault is not None:
        return "FAULT: the arm is stopped (see the red banner)"
    prefix = "E-STOPPED · " if view.estopped else ""
    state = view.state
    if state == "waiting_for_start":
        if view.hand_at_start:
            words = "Hand at the start: waiting for the robot to return"
        else:
            words = "Bring the hand to the start (the yellow ball)"
    elif state == "target_active":
        words = "Reach the target"
    elif state == "in_tolerance":
        words = f"Hold still {view.dwell_s:.1f} of {view.dwell_required_s:.1f} s"
    elif state == "trial_done":
        words = "Trial done: start the next one"
    elif state == "questionnaire_due":
        words = f"Questionnaire due ({view.questionnaire_due}): open it on the tablet"
    elif state == "finished":
        words = "Protocol finished: practice trials only"
    else:
        words = "Ready: start a trial"
    if view.trial_running and view.input_lost:
        words = "Input lost: the arm rests until the hand source sends again"
    elif view.trial_running and view.awaiting_hand:
        words = "Waiting for a fresh hand pose (the mapping re-anchors on it)"
    return prefix + words


def trial_words(view: ViewState) -> str:
    """Which trial is on and what comes after it."""
    if view.current_step is not None:
        after = view.after_step or "the protocol ends"
        return f"Now: {view.current_step} · then: {after}"
    if view.state in ("waiting_for_start", "target_active", "in_tolerance") and view.practice:
        fb = "feedback shown" if view.feedback else "feedback removed"
        return f"Now: practice ({view.mode}, {fb}) · next protocol step: {view.next_step}"
    return f"Next step: {view.next_step}"


def summary_words(summary: TrialSummary | None) -> str:
    """The last trial's summary: targets reached and the time per target."""
    if summary is None:
        return ""
    name = (
        f"practice ({summary.mode.value})"
        if summary.practice
        else f"{summary.mode.value} trial {summary.number}"
    )
    how = (
        "done"
        if summary.completed
        else "stopped by a fault (not completed: it runs again)"
        if summary.ended_by == "fault"
        else "stopped (not completed: it runs again)"
    )
    if summary.practice and not summary.completed:
        how = "stopped by a fault" if summary.ended_by == "fault" else "stopped"
    line = (
        f"Last trial, {name}, {how}: {summary.targets_reached} of {summary.n_targets} targets "
        f"reached in {summary.duration_s:.0f} s"
    )
    times = summary.target_times_s
    if times:
        line += (
            f"; median {statistics.median(times):.1f} s per target "
            f"(fastest {min(times):.1f}, slowest {max(times):.1f})"
        )
    return line


#: The session states in which a trial is on (waiting for its start or running): nothing new
#: can start then.
TRIAL_ON_STATES: Final = frozenset({"waiting_for_start", "target_active", "in_tolerance"})


def start_label(view: ViewState) -> str:
    """The protocol button: it names the step it starts."""
    if view.state in TRIAL_ON_STATES:
        return "Start the next step (a trial is on)"
    if view.fault is not None:
        return "Start the next step (clear the fault first)"
    if view.estopped:
        return "Start the next step (re-arm first)"
    if view.next_condition is None or view.next_number is None:
        return "Protocol finished"
    mode, feedback = view.next_condition
    return f"Start {mode} trial {view.next_number} (feedback {'shown' if feedback else 'removed'})"


def practice_label(mode: str, feedback: bool) -> str:
    return f"Practice: {mode}, feedback {'shown' if feedback else 'removed'}"


def database_words(runtime: Runtime) -> str:
    """The study file this serve writes (the Participant tab): a mistyped ``--db`` starts a
    new, empty study, and only the terminal said so."""
    storage = runtime.storage_state()
    words = f"Database: {markdown_literal(storage['path'])}"
    if storage["new_file"]:
        words += (
            " **(a new file, made at this start: if you meant an existing study, stop serve "
            "and give its path with --db)**"
        )
    return words


def tablet_note(url: str) -> str:
    """Where the tablet's link points, and whether a tablet can reach it."""
    host = urlsplit(url).hostname or ""
    if host in ("127.0.0.1", "localhost", "::1") or host.startswith("127."):
        return (
            "serve listens on this computer only: a tablet cannot open this link. Start serve "
            "with `--host <this computer's lab address>` (the link then carries the tablet's "
            "token)."
        )
    return (
        f"For the tablet on the lab network ({markdown_literal(host)}): the link carries its token."
    )


class Panel:
    """The panel's widgets on ``server.gui`` and how they follow ``runtime``.

    Args:
        server: the viser server.
        runtime: the session host (commands, progress).
        questionnaire_url: the tablet's questionnaire link (None: none shown).
        hand_to_start: moves the viewer's gizmo hand to the start (the viewer owns the gizmo).
        gizmo_world_axes: switches the gizmo's handles between world and hand axes.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        runtime: Runtime,
        questionnaire_url: str | None = None,
        hand_to_start: Callable[[int], None] | None = None,
        gizmo_world_axes: Callable[[bool], None] | None = None,
    ) -> None:
        from app.console.viewer import stale_overlay_html

        self.server = server
        self.runtime = runtime
        self.questionnaire_url = questionnaire_url
        self._errors: deque[tuple[float, float, float]] = deque(maxlen=PLOT_POINTS)
        self._last_plot_t = -float("inf")
        self._plot_trial: tuple[int, float] | None = None
        self._plot_participant: str | None = None  # whose trial the plot shows
        gui = server.gui
        rt = runtime
        self.stale_overlay = gui.add_html(stale_overlay_html(0), order=-1000.0)
        # Red while the control loop is in its fault state (hidden otherwise).
        self.fault_banner = gui.add_html("", visible=False)
        # The stop first, above everything that can grow: always in sight at 1280x800.
        self.estop_button = gui.add_button(ESTOP_LABEL, color="red")
        self.rearm_button = gui.add_button("Re-arm", visible=False)
        self.clear_fault_button = gui.add_button("Clear fault", visible=False)
        self.state_line = gui.add_markdown("")
        self.dwell = gui.add_progress_bar(0.0, color="green")
        self.message = gui.add_markdown("")
        # The session's (participant, state, trial) when ``message`` last showed a refusal: a
        # refusal stands until that changes (a double-clicked Start's second click was refused,
        # and its "stop the current one first" stayed beside the whole trial it had started).
        self._refused_at: tuple[str, str, int | None] | None = None
        tabs = gui.add_tab_group()
        with tabs.add_tab("Trial"):
            self.trial_line = gui.add_markdown("")
            self.start_button = gui.add_button("Start the next protocol step", color="green")
            self.practice_button = gui.add_button(practice_label("direct", True))
            # One row: "Begin now" (the hand is not at the start) and "Stop trial".
            self.trial_buttons = gui.add_button_group("Trial", options=TRIAL_BUTTONS)
            self.mode_control = gui.add_dropdown("Mode", options=MODES, initial_value=MODES[0])
            self.wand_length_slider = gui.add_slider(
                "Wand length (m)",
                min=MIN_WAND_LENGTH_M,
                max=MAX_WAND_LENGTH_M,
                step=WAND_LENGTH_STEP_M,
                initial_value=0.45,
            )
            self.feedback_checkbox = gui.add_checkbox("Feedback shown", initial_value=True)
            self.condition_note = gui.add_markdown("")
            self.status = gui.add_markdown("")
            self.summary = gui.add_markdown("")
            x = np.zeros(2)
            self._empty_plot = (x, x, x)
            self.plot = gui.add_uplot(
                data=self._empty_plot,
                series=(
                    viser.uplot.Series(label="trial time (s)"),
                    viser.uplot.Series(label="position (cm)", stroke="blue", width=2),
                    viser.uplot.Series(label="angle (deg)", stroke="red", width=2),
                ),
                # Seconds of the trial, not Unix dates (uPlot's default x scale is time).
                scales={"x": {"time": False}},
                axes=(
                    {"label": "seconds of the trial", "size": 30, "labelSize": 16},
                    {"size": 42},  # room for "100" (34 px cut its first digit)
                ),
                legend={"show": False},
                title="Error to target: blue cm, red deg",
                height=PLOT_HEIGHT_PX,
                # Room above the plot for half its top tick's label (it sat under the title);
                # viser's default is (0, 24, 0, 0): the right keeps room for the last x label.
                padding=(12, 24, 0, 0),
            )
        with tabs.add_tab("Participant"):
            self.participant_text = gui.add_text("Label", initial_value=rt.participant_label)
            self.participant_button = gui.add_button("Use participant (new or existing)")
            self.progress_line = gui.add_markdown("")
            self.database_line = gui.add_markdown(database_words(rt))
        with tabs.add_tab("Hand"):
            self.hand_line = gui.add_markdown("")
            self.hand_to_start_button = gui.add_button("Hand to start (gizmo)")
            self.world_axes_checkbox = gui.add_checkbox(
                "Gizmo handles along the world axes", initial_value=True
            )
            self.reanchor_button = gui.add_button("Re-anchor")
            self.release_source_button = gui.add_button("Release hand source")
            # In this tab, not the trial's: there the line would push the error plot below
            # the fold at 1280x800.
            self.gamepad_link = gui.add_html(
                f'<a id="wand-gamepad-link" href="{GAMEPAD_PATH}" target="_blank" '
                'rel="noopener noreferrer">Gamepad page (axis: wand length, buttons: mode; '
                "opens a new tab)</a>"
            )
        if questionnaire_url:
            from app.console.security import qr_pixels

            # The tablet's own link (its token opens the questionnaire only), in a new tab, and
            # as a QR code for the tablet's camera.
            with tabs.add_tab("Tablet"):
                self.tablet_link = gui.add_html(
                    f'<a id="wand-questionnaire-link" href="{html.escape(questionnaire_url)}" '
                    'target="_blank" rel="noopener noreferrer">Questionnaire page (opens a new '
                    "tab)</a>"
                )
                self.tablet_note = gui.add_markdown(tablet_note(questionnaire_url))
                self.tablet_qr = gui.add_image(
                    qr_pixels(questionnaire_url), label="Tablet", format="png"
                )

        self.participant_button.on_click(self._ask_participant)

        @self.mode_control.on_update
        def _(event: Any) -> None:
            if event.client is not None:  # a choice, not the display thread mirroring the state
                self._condition(rt.set_mode, str(self.mode_control.value).lower())

        @self.wand_length_slider.on_update
        def _(event: Any) -> None:
            if event.client is not None:
                self._condition(rt.set_wand_length, float(self.wand_length_slider.value))

        @self.feedback_checkbox.on_update
        def _(event: Any) -> None:
            if event.client is not None:
                self._condition(rt.set_feedback, bool(self.feedback_checkbox.value))

        self.start_button.on_click(lambda _: self.command(rt.start_trial))
        self.practice_button.on_click(lambda _: self.command(self._start_practice))
        self.trial_buttons.on_click(self._trial_button)
        self.reanchor_button.on_click(lambda _: self.command(rt.reanchor))
        self.estop_button.on_click(self._estop_clicked)
        self.rearm_button.on_click(lambda _: self.command(rt.rearm))
        self.clear_fault_button.on_click(lambda _: self.command(rt.clear_fault))
        self.release_source_button.on_click(lambda _: self.command(rt.set_hand_source, None))
        if hand_to_start is not None:
            self.hand_to_start_button.on_click(
                lambda event: self.command(hand_to_start, event.client_id)
            )
        else:
            self.hand_to_start_button.visible = False
        if gizmo_world_axes is not None:

            @self.world_axes_checkbox.on_update
            def _(event: Any) -> None:
                if event.client is not None:
                    gizmo_world_axes(bool(self.world_axes_checkbox.value))
        else:
            self.world_axes_checkbox.visible = False
        # The keyboard e-stop: the space bar anywhere in the console (and the command palette).
        self.estop_command = gui.add_command(
            "Emergency stop",
            description="Stop the arm now (re-arm with the button)",
            hotkey=ESTOP_HOTKEY,
        )
        self.estop_command.on_trigger(lambda _: self.command(rt.emergency_stop))

    # --- commands -------------------------------------------------------------------------------
    def command(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run a session command; a refusal is shown to the experimenter, not raised."""
        try:
            fn(*args)
        except WandError as exc:
            # The message may quote what was typed (a label): shown as text, never as markup.
            self.message.content = f"**Refused:** {markdown_literal(str(exc))}"
            snap = self.runtime.snapshot()
            self._refused_at = (snap.participant_label, snap.state.value, snap.trial_number or None)
            return
        self.message.content = ""
        self._refused_at = None

    def _condition(self, fn: Callable[..., Any], value: Any) -> None:
        """A mode or feedback choice: a refusal's reason goes beside the controls."""
        try:
            fn(value)
        except WandError as exc:
            self.condition_note.content = f"**Refused:** {markdown_literal(str(exc))}"
            return
        self.condition_note.content = ""

    def _start_practice(self) -> None:
        snap = self.runtime.snapshot()
        self.runtime.start_trial(
            mode=snap.mode.value, feedback=snap.feedback_visible, practice=True
        )

    def _confirm(
        self,
        client: viser.ClientHandle | None,
        title: str,
        text: str,
        yes: str,
        no: str,
        action: Callable[[], None],
    ) -> None:
        """Ask ``client`` (a modal in its tab only) before ``action``; no client: refuse."""
        if client is None:
            return
        with client.gui.add_modal(title) as modal:
            client.gui.add_markdown(text)
            yes_button = client.gui.add_button(yes, color="red")
            no_button = client.gui.add_button(no)

        def _yes(_: Any) -> None:
            modal.close()
            action()

        yes_button.on_click(_yes)
        no_button.on_click(lambda _: modal.close())

    def _ask_participant(self, event: Any) -> None:
        label = str(self.participant_text.value).strip()
        try:
            progress = self.runtime.participant_progress(label)
        except WandError as exc:
            self.message.content = f"**Refused:** {markdown_literal(str(exc))}"
            return
        self.progress_line.content = markdown_literal(progress.describe())
        if label == self.runtime.participant_label:
            self.message.content = ""
            return
        current = self.runtime.participant_progress(self.runtime.participant_label)
        self._confirm(
            event.client,
            "Switch participant?",
            f"{markdown_literal(progress.describe())}  \n"
            f"Now: {markdown_literal(current.describe())}",
            f"Switch to {label}",
            f"Stay with {self.runtime.participant_label}",
            lambda: self.command(self.runtime.set_participant, label),
        )

    def _trial_button(self, event: Any) -> None:
        if event.target.value == BEGIN_NOW:
            self.command(self.runtime.force_start)
        else:
            self._ask_stop(event)

    def _ask_stop(self, event: Any) -> None:
        snap = self.runtime.snapshot()
        if not snap.trial_running:  # waiting for the start, or nothing to stop: nothing lost
            self.command(self.runtime.stop_trial)
            return
        if snap.practice:
            name = f"the practice trial ({snap.mode.value})"
        elif snap.trial is not None:
            name = f"{snap.trial.mode.value} trial {snap.trial.number}"
        else:
            name = "the trial"
        text = (
            f"Stop {name}? {snap.targets_reached} of {snap.n_targets} targets were reached "
            "when you asked (the trial runs on until you choose). "
            "The trial is kept as not completed"
            + ("." if snap.practice else " and the protocol runs it again.")
        )
        self._confirm(
            event.client,
            "Stop the trial?",
            text,
            "Stop the trial",
            "Keep it running",
            lambda: self.command(self.runtime.stop_trial),
        )

    def _estop_clicked(self, event: Any) -> None:
        """Stops the arm; once stopped, the same button asks before re-arming (a second click
        on a stop button never re-arms by itself)."""
        if not self.runtime.snapshot().estopped:
            self.command(self.runtime.emergency_stop)
            return
        self._confirm(
            event.client,
            "Re-arm the robot?",
            "The arm is emergency-stopped. Re-arming lets it follow the hand again (it "
            "re-anchors on the next hand pose, so it does not jump).",
            "Re-arm",
            "Stay stopped",
            lambda: self.command(self.runtime.rearm),
        )

    # --- drawing (the viewer's display thread) ----------------------------------------------------
    def draw(self, view: ViewState) -> None:
        """Update every widget from one view state; only what changed is sent."""
        if self._refused_at is not None and self._refused_at != (
            view.participant,
            view.state,
            view.trial_number or None,
        ):
            self._refused_at = None
            self._set(self.message, "")
        self._set(self.state_line, f"**{markdown_literal(state_words(view))}**")
        self._set(self.trial_line, markdown_literal(trial_words(view)))
        estop_label = ESTOPPED_LABEL if view.estopped else ESTOP_LABEL
        if self.estop_button.label != estop_label:
            self.estop_button.label = estop_label
        if self.rearm_button.visible != view.estopped:
            self.rearm_button.visible = view.estopped
        label = start_label(view)
        if self.start_button.label != label:
            self.start_button.label = label
        practice = practice_label(view.mode, view.feedback)
        if self.practice_button.label != practice:
            self.practice_button.label = practice
        # A button that can do nothing now looks it (its label says why).
        # A trial on, the arm stopped (a fault or the e-stop: the API refuses a start then),
        # or the protocol finished.
        trial_on = view.state in TRIAL_ON_STATES
        cannot = trial_on or view.fault is not None or view.estopped
        start_idle = cannot or view.next_number is None
        if self.start_button.disabled != start_idle:
            self.start_button.disabled = start_idle
        if self.practice_button.disabled != cannot:
            self.practice_button.disabled = cannot
        mode = view.mode.capitalize()
        if self.mode_control.value != mode:
            self.mode_control.value = mode  # type: ignore[misc]
        if view.feedback != self.feedback_checkbox.value:
            self.feedback_checkbox.value = view.feedback  # type: ignore[misc]
        # The slider follows the length set (by the API, the gamepad or another tab).
        length = round(view.wand_length_target_m / WAND_LENGTH_STEP_M) * WAND_LENGTH_STEP_M
        if abs(float(self.wand_length_slider.value) - length) > WAND_LENGTH_STEP_M / 2:
            self.wand_length_slider.value = length  # type: ignore[misc]
        locked = view.protocol_lock is not None
        if self.mode_control.disabled != locked:
            self.mode_control.disabled = locked
            self.feedback_checkbox.disabled = locked
            self.wand_length_slider.disabled = locked
        if locked:
            assert view.protocol_lock is not None
            self._set(
                self.condition_note,
                f"Mode, feedback and wand length: {markdown_literal(view.protocol_lock)}.",
            )
        elif self.condition_note.content.startswith("Mode, feedback and wand length:"):
            self._set(self.condition_note, "")
        self._set(self.status, self._status(view))
        # The last trial's summary while none runs: during the next trial the plot needs the
        # room (at 1280x800 it was pushed below the screen's edge).
        summary = "" if view.trial_running else summary_words(view.last_trial)
        if not view.trial_running and view.last_trial is None and view.interrupted_note:
            summary = view.interrupted_note  # until a trial of this run ends
        self._set(self.summary, markdown_literal(summary))
        self._set(self.hand_line, self._hand(view))
        dwell = round(float(np.clip(view.dwell_fraction * 100.0, 0.0, 100.0)), 0)
        if self.dwell.value != dwell:
            self.dwell.value = dwell  # type: ignore[misc]
        self._draw_plot(view)

    @staticmethod
    def _set(handle: Any, content: str) -> None:
        if handle.content != content:
            handle.content = content

    def _status(self, view: ViewState) -> str:
        pos_err = "-" if view.position_error_m is None else f"{view.position_error_m * 100:.1f} cm"
        ang_err = "-" if view.angle_error_rad is None else f"{angle_deg(view.angle_error_rad):.1f}°"
        recent = ", ".join(f"{x:.1f}" for x in view.recent_target_times_s) or "none yet"
        if view.practice and view.trial_running:
            trial = "**practice** trial"  # not one of the protocol's trials: no "of 7"
        else:
            trial = f"trial **{view.trial_number or '-'}** of {view.trials_per_mode}"
        target = "-" if view.target_index is None else view.target_index + 1
        where = f"{trial} · target **{target}** of {view.targets_per_trial}"
        if view.state not in TRIAL_ON_STATES:
            # Between trials the number is the next step's, which may be of the other mode
            # ("direct · trial 1" while the next step was wand trial 1): the trial line above
            # says what is next.
            where = "no trial on"
        lines = [
            *(
                [f"**STORAGE: {markdown_literal(view.storage_problem)}**"]
                if view.storage_problem
                else []
            ),
            # A label from an older database may hold markup: shown as text.
            f"**{markdown_literal(view.participant)}** · **{view.mode}** · feedback "
            f"**{'shown' if view.feedback else 'removed'}** · {where}",
        ]
        if view.trial_running:
            lines.append(
                f"Target shown {view.time_on_target_s:.1f} s ago · error {pos_err}, {ang_err}"
            )
        lines.append(f"Last target times (s): {recent}")
        return "  \n".join(lines)

    @staticmethod
    def _hand(view: ViewState) -> str:
        source = view.hand_source or "none yet (the first to send claims it)"
        line = f"Hand source: **{markdown_literal(source)}**"
        if view.external_stream:
            line += " (streaming)"
        return line

    def _draw_plot(self, view: ViewState) -> None:
        """The error to the target against the seconds of the running trial (10 Hz)."""
        if view.participant != self._plot_participant:
            if self._plot_participant is not None:  # not this participant's curves
                self._errors.clear()
                self._plot_trial = None
                self.plot.data = self._empty_plot
            self._plot_participant = view.participant
        if view.trial_elapsed_s is None or view.position_error_m is None:
            return
        if view.angle_error_rad is None:
            return
        key = (view.trial_number or 0, view.trial_elapsed_s)
        if self._plot_trial is None or view.trial_elapsed_s < self._plot_trial[1]:
            self._errors.clear()  # a new trial: its own time axis
        self._plot_trial = key
        self._errors.append(
            (view.trial_elapsed_s, view.position_error_m * 100.0, angle_deg(view.angle_error_rad))
        )
        now = time.monotonic()
        if now - self._last_plot_t > 0.1 and len(self._errors) >= 2:  # 10 Hz is enough
            arr = np.array(self._errors, dtype=np.float64)
            self.plot.data = (arr[:, 0], arr[:, 1], arr[:, 2])
            self._last_plot_t = now
