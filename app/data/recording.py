"""What the control tick records, row by row: the ``samples`` row and the trial-deferred recorder.

A sample is built on every logged tick (100 Hz of session time, every tick of ``simulate``'s
10 ms period). :mod:`app.data.storage` writes these rows; this module is below it and needs nothing
of it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import InvalidAnswer, InvalidPose

#: The mapping modes as stored (``app.experiment.mapping.Mode`` values).
MODES = ("direct", "wand", "scaled", "velocity")


def row7(row: Any, what: str) -> list[float]:
    """A pose as 7 floats (px, py, pz, qw, qx, qy, qz), from an array or any 7-sequence.

    Raises:
        InvalidPose: not 7 values.
    """
    values = row.tolist() if isinstance(row, np.ndarray) else [float(v) for v in row]
    if len(values) != 7:
        raise InvalidPose(
            f"{what} must be 7 values (px, py, pz, qw, qx, qy, qz), got {len(values)}"
        )
    return values


def sample_row(
    trial_id: int,
    t: float,
    target_index: int,
    feedback: bool,
    mode: Any,
    hand_row7: Any,
    des_row7: Any,
    rob_row7: Any,
    q: npt.ArrayLike,
) -> tuple[Any, ...]:
    """One ``samples`` row (columns ``app.data.storage.SAMPLE_COLUMNS``), checked: poses in W as px,
    py, pz, qw, qx, qy, qz (lists of 7 floats, as :func:`app.experiment.frames.pose_values` gives
    them, take the fast path; any other 7-sequence is converted), q in rad.

    Raises:
        InvalidAnswer: an unknown mode.
        InvalidPose: a pose that is not 7 values.
    """
    if mode.__class__ is not str:  # a Mode member (a str subclass sqlite3 would not bind)
        mode = getattr(mode, "value", mode)
    if mode not in MODES:
        raise InvalidAnswer(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if list is hand_row7.__class__ is des_row7.__class__ is rob_row7.__class__:
        if len(hand_row7) != 7 or len(des_row7) != 7 or len(rob_row7) != 7:
            raise InvalidPose("sample poses must be 7 values (px, py, pz, qw, qx, qy, qz)")
        poses = hand_row7 + des_row7 + rob_row7
    else:
        poses = row7(hand_row7, "hand pose") + row7(des_row7, "desired pose")
        poses += row7(rob_row7, "robot pose")
    return (
        trial_id,
        float(t),
        int(target_index),  # numpy integers cannot be bound by sqlite3
        1 if feedback else 0,
        mode,
        *poses,
        np.ascontiguousarray(q, dtype="<f8").tobytes(),
    )


class TrialDeferredRecorder:
    """The session's recorder under ``simulate``: a trial's records held in memory and handed
    to the real :class:`app.data.storage.Recorder` between trials (:meth:`write`).

    The Recorder's writer thread inserts while the control loop runs: right for ``serve``
    (never block a tick), but headless on a small machine its inserts run against the loop (on
    two cores, 100 Hz of samples cost about as much as the servo: benchmarks/study.py, table 1).
    ``simulate`` has no clock to keep, so it lets the loop run alone and writes each trial
    after it, waiting for the commit. The calls and their order are the Recorder's, and sample
    rows are built (and checked) by the same :func:`sample_row` as the Recorder's: the file
    content is the same. Calls that return a value (``start_trial``) write what is held first.
    """

    def __init__(self, recorder: Any) -> None:
        self._recorder = recorder
        self._held: list[tuple[Callable[..., Any], tuple[Any, ...]]] = []
        self._rows: list[tuple[Any, ...]] = []  # samples since the last held call

    def write(self) -> None:
        """Hand everything held to the Recorder and wait until it is committed."""
        self._hold_rows()
        held, self._held = self._held, []
        for call, args in held:
            call(*args)
        self._recorder.flush()

    def _hold_rows(self) -> None:
        if self._rows:
            self._held.append((self._recorder.add_sample_rows, (self._rows,)))
            self._rows = []

    def _hold(self, call: Callable[..., Any], args: tuple[Any, ...]) -> None:
        self._hold_rows()  # the samples before this call are written before it
        self._held.append((call, args))

    def start_trial(self, *args: Any, **kwargs: Any) -> int:
        self.write()
        trial_id: int = self._recorder.start_trial(*args, **kwargs)
        return trial_id

    def sample(
        self,
        trial_id: int,
        t: float,
        target_index: int,
        feedback: bool,
        mode: Any,
        hand_row7: Any,
        des_row7: Any,
        rob_row7: Any,
        q: npt.ArrayLike,
    ) -> None:
        """Hold one sample (the Recorder's ``sample``, same arguments)."""
        self._rows.append(
            sample_row(trial_id, t, target_index, feedback, mode, hand_row7, des_row7, rob_row7, q)
        )

    # The session's other per-trial calls: held (the arguments are new objects each call).
    def event(self, *args: Any) -> None:
        self._hold(self._recorder.event, args)

    def add_targets(self, *args: Any) -> None:
        self._hold(self._recorder.add_targets, args)

    def target_shown(self, *args: Any) -> None:
        self._hold(self._recorder.target_shown, args)

    def target_reached(self, *args: Any) -> None:
        self._hold(self._recorder.target_reached, args)

    def end_trial(self, *args: Any) -> None:
        self._hold(self._recorder.end_trial, args)
