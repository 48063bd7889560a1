"""The console panel's registration step (a folder of its own in viser's GUI).

It only sends commands to :class:`app.console.registration_step.RegistrationStep` and shows its
status: the registration in force (date, RMS and worst residual, flagged or not), and during a
procedure the pose the arm moves to, whether it is there, the points recorded and the fit with
each point's residual. A refused command is shown in the folder, never raised. The text is
refreshed after every command and by "Refresh status" (a refresh thread of its own made the
console's other controls stop answering Playwright's clicks in the browser tests; not
understood yet, so there is none).
"""

from __future__ import annotations

import time
from typing import Any

import viser

from app.console.registration_step import RECOMMENDED_POINTS, RegistrationStep
from app.data.text import markdown_literal
from app.errors import WandError


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value * 1000:.2f} mm"


def status_markdown(status: dict[str, Any]) -> str:
    """The folder's text for a :meth:`RegistrationStep.status`."""
    lines: list[str] = []
    threshold = status["threshold_m"]
    in_force = status["in_force"]
    if not in_force:
        lines.append("**In force:** none (the tracker frame is taken as W)")
    for frame, reg in in_force.items():
        date = time.strftime("%Y-%m-%d %H:%M", time.localtime(reg["accepted_wall"]))
        flag = ""
        if reg["flagged"]:
            flag = (
                " (accepted anyway)"
                if reg["acknowledged"]
                else " **OVER THRESHOLD: trials refused**"
            )
        lines.append(
            f"**{frame}:** {date}, {reg['n_points']} points, RMS {_mm(reg['rms_m'])}, worst "
            f"{_mm(reg['worst_m'])} (threshold {_mm(threshold)}){flag}; "
            f"{markdown_literal(reg['origin'])}"
        )
    proc = status["procedure"]
    if proc is not None:
        if proc["pose_index"] is not None:
            where = (
                "at the pose: hold the tip on the effector and record"
                if proc["arm_settled"]
                else f"moving ({_mm(proc['arm_error_m'])} to go)"
            )
            lines.append(
                f"**Pose {proc['pose_index'] + 1} of {proc['poses']}:** the arm is {where}"
            )
        lines.append(f"Points recorded: {proc['points']}")
        fit = proc["fit"]
        if fit is not None:
            verdict = "over the threshold" if fit["flagged"] else "within the threshold"
            lines.append(
                f"**Fit:** RMS {_mm(fit['rms_m'])}, worst {_mm(fit['worst_m'])} at point "
                f"{fit['worst_index'] + 1} ({verdict}); residuals: "
                + ", ".join(_mm(r) for r in fit["residuals_m"])
            )
    return "\n\n".join(lines)


class RegistrationPanel:
    """The "Registration" folder, refreshed after each of its commands and by its "Refresh
    status" button."""

    def __init__(self, server: viser.ViserServer, step: RegistrationStep) -> None:
        self.server = server
        self.step = step
        gui = server.gui
        with gui.add_folder("Registration", expand_by_default=False):
            self.text = gui.add_markdown(status_markdown(step.status()))
            self.points = gui.add_number(
                "Poses", initial_value=RECOMMENDED_POINTS, min=3, max=RECOMMENDED_POINTS, step=1
            )
            self.start_button = gui.add_button("Start registration (moves the arm)")
            self.record_button = gui.add_button("Record point (tip on the effector)")
            self.fit_button = gui.add_button("Fit now")
            self.accept_button = gui.add_button("Accept", color="green")
            self.redo_button = gui.add_button("Redo")
            self.cancel_button = gui.add_button("Cancel")
            self.ack_button = gui.add_button("Accept flagged registration anyway")
            self.refresh_button = gui.add_button("Refresh status")
            self.message = gui.add_markdown("")
        self.start_button.on_click(
            lambda _: self._command(self.step.start, "tracker", int(self.points.value))
        )
        self.record_button.on_click(lambda _: self._command(self.step.record))
        self.fit_button.on_click(lambda _: self._command(self.step.fit))
        self.accept_button.on_click(lambda _: self._command(self.step.accept))
        self.redo_button.on_click(lambda _: self._command(self.step.redo))
        self.cancel_button.on_click(lambda _: self._command(self.step.cancel))
        self.ack_button.on_click(lambda _: self._command(self.step.acknowledge))
        self.refresh_button.on_click(lambda _: self.refresh())
        self._shown = ""

    def _command(self, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
            self.message.content = ""
        except WandError as exc:
            self.message.content = f"**Refused:** {markdown_literal(str(exc))}"
        self.refresh()

    def refresh(self) -> None:
        text = status_markdown(self.step.status())
        if text != self._shown:
            self.text.content = text
            self._shown = text
