"""``wand-teleop report --db study.sqlite --out report/``: the paper's analysis as HTML.

Writes ``index.html`` with its figures as PNG files beside it and every table as CSV. The
samples are streamed one trial at a time (``WHERE trial_id = ?``, read into Arrow columns by
:class:`app.analysis.data.SampleReader`), each trial is reduced to per-target metrics and
fixed-size resampled profiles in a few array operations over the whole trial
(:func:`app.analysis.metrics.reduce_trial`), and only those reductions are aggregated, so memory
does not grow with the logging rate.
"""

from __future__ import annotations

import argparse
import html
import math
import multiprocessing
import os
import sqlite3
import sys
from collections import defaultdict
from collections.abc import Callable, Collection, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
from tqdm import tqdm

from app.analysis import figures
from app.analysis.data import (
    QUESTIONS,
    SampleReader,
    TrialInfo,
    load_questionnaires,
    load_targets,
    load_trials,
    open_study,
    participant_labels,
    simulated_participants,
)
from app.analysis.metrics import (
    DWELL_S,
    MOTION_END_ERROR,
    PROFILE_KEYS,
    PROFILE_POINTS,
    RESPONSE_FRACTION,
    SPLIT_BUMP_SHARE,
    SPLIT_FALLBACK_SPEED_SHARE,
    SPLIT_MAX_SPEED_SHARE,
    SPLIT_PLATEAU_SHARE,
    SPLIT_SMOOTHING,
    TOLERANCE_ANGLE_DEG,
    TOLERANCE_POSITION_M,
    BallisticProfile,
    CoordinationCurve,
    FloatArray,
    PhaseSplit,
    ProfileSummary,
    ballistic_profile,
    coordination_curve,
    coordination_side,
    median_curve,
    phase_split,
    reduce_trial,
    summarise_profiles,
)
from app.analysis.stats import (
    CONDITIONS,
    QUESTION_TEXT,
    TEST_NAME,
    QuestionnaireStats,
    condition_label,
    questionnaire_stats,
    wilcoxon_paired,
)
from app.data.storage import being_written
from app.data.text import neutralise_cell, neutralise_frame
from app.errors import StorageError
from app.experiment.design import Design, DesignError, load_design, parse_design

MODES = ("direct", "wand")
COMPONENTS = ("position", "angle")
STREAMS = ("hand", "des")
STREAM_TEXT = {"hand": "hand", "des": "desired effector"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``wand-teleop report``."""
    parser.add_argument("--db", required=True, type=Path, help="study database (SQLite) to read")
    parser.add_argument(
        "--out", required=True, type=Path, help="directory to write index.html, PNG and CSV into"
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="do not show the progress bar on stderr"
    )
    parser.add_argument(
        "--design",
        type=Path,
        default=None,
        help="study design whose condition labels to use (default: the designs stored with "
        "the sessions, else the paper's)",
    )


#: Why a trial is left out of the paper's analysis: the ``reason`` of ``excluded_trials.csv``
#: (several, joined by "; ", in this order) and what each means.
EXCLUSION_REASONS = {
    "practice": "a practice trial (number 0), outside the protocol",
    "stopped": "ended before its last target was reached (stopped from the console or the "
    "API, or by a fault)",
    "interrupted": "left open by a process that stopped (a crash or a kill) and closed as "
    "interrupted when the file was next opened",
    "not ended": "no end recorded: still running when the report read the file, or left open "
    "by a process that stopped and not yet closed as interrupted",
    "mode changed": "its mapping was switched while it ran: its samples mix mappings",
}
#: The columns that name a trial in the report's per-trial and per-target tables
#: (:func:`_trial_key`'s values).
TRIAL_KEY_COLUMNS = ("participant", "trial_id", "mode", "trial_number", "feedback")
EXCLUDED_COLUMNS = (
    *TRIAL_KEY_COLUMNS,
    "reason",
    "targets reached",
    "detail",
)


@dataclass
class StudyAnalysis:
    """Everything the report shows, computed from one database."""

    db_path: Path
    participants: list[str]
    trials: list[TrialInfo]
    targets: pd.DataFrame
    n_samples: int
    sample_rates_hz: list[float]
    profiles: dict[str, dict[str, ProfileSummary]]
    splits: dict[str, dict[str, PhaseSplit]]
    coordination: dict[str, dict[str, dict[str, CoordinationCurve]]]
    coordination_median: dict[str, dict[str, CoordinationCurve]]
    answers: pd.DataFrame
    questionnaire: QuestionnaireStats
    notes: list[str] = field(default_factory=list)
    #: mode -> component -> the hand's ballistic phase, renormalised (trials with feedback).
    hand_ballistic: dict[str, dict[str, BallisticProfile]] = field(default_factory=dict)
    #: mode -> the end of the ballistic phase used for the coordination curves (normalised time).
    ballistic_end: dict[str, float] = field(default_factory=dict)
    #: participants stored as simulated, out of ``participants``.
    n_simulated: int = 0
    #: mode -> the study design's condition label (``Direct``, ``Wand`` in the paper's).
    condition_labels: dict[str, str] = field(default_factory=dict)
    #: every session ran the paper's design (or stored none, as before designs were stored).
    paper_design: bool = True
    #: the modes compared, in the design's order (the paper's: direct, wand), then any other
    #: recorded; every figure has a panel or a curve for each.
    modes: tuple[str, ...] = MODES
    #: the (mode, feedback) conditions of the summary and the questionnaire statistics (the
    #: paper's four for the paper's design; else those the trials ran, in ``modes`` order).
    conditions: tuple[tuple[str, bool], ...] = CONDITIONS
    #: the analysed sessions ran with different settings (and are pooled): which, by whom.
    mixed_settings: str | None = None
    #: the success rules the analysed trials ran with (their metrics use them) -> the
    #: participants who ran each, in trial order; empty without trials.
    success_rules: dict[SuccessRule, list[str]] = field(default_factory=dict)
    #: the trials left out (practice, not completed, mode changed), ``EXCLUDED_COLUMNS``.
    excluded: pd.DataFrame = field(
        default_factory=lambda: pd.DataFrame(columns=list(EXCLUDED_COLUMNS))
    )

    def label(self, mode: str) -> str:
        """The design's label of ``mode`` (its name capitalised when the design has none)."""
        return self.condition_labels.get(mode) or mode.capitalize()

    def condition_name(self, mode: str, feedback: bool) -> str:
        """``"Wand, feedback"``: a (mode, feedback) condition as the tables and figures name it."""
        return condition_label(mode, feedback, self.condition_labels.get(mode))


TARGET_COLUMNS = (
    *TRIAL_KEY_COLUMNS,
    "target_index",
    "kind",
    "reached",
    "time_s",
    "overshoot_position_pct",
    "overshoot_angle_pct",
    "response80_des_position_s",
    "response80_des_angle_s",
    "response80_robot_position_s",
    "response80_robot_angle_s",
    "initial_distance_m",
    "initial_angle_rad",
)


def _trial_key(trial: TrialInfo) -> tuple[object, ...]:
    """A trial's :data:`TRIAL_KEY_COLUMNS` values."""
    return (trial.participant, trial.trial_id, trial.mode, trial.trial_number, trial.feedback)


def _json_field(column: str, path: str) -> str:
    """SQL for ``column``'s JSON value at ``path``, NULL where the text is no JSON (a row
    written by hand): json_extract alone fails the whole query on it."""
    return f"CASE WHEN json_valid({column}) THEN json_extract({column}, '{path}') END"


def _paused_by_target(
    conn: sqlite3.Connection, trial_ids: Collection[int]
) -> dict[tuple[int, int], float]:
    """(trial id, target index) -> seconds the target's time was paused (e-stop, lost
    input), from the ``target_reached`` events of ``trial_ids`` that say so."""
    rows = conn.execute(
        f"SELECT trial_id, target_index, {_json_field('detail_json', '$.paused_s')} AS paused "
        "FROM events WHERE kind = 'target_reached' AND target_index IS NOT NULL AND paused > 0"
    )
    return {
        (int(trial_id), int(k)): float(paused)
        for trial_id, k, paused in rows
        if trial_id is not None and int(trial_id) in trial_ids
    }


class TrialSelection(NamedTuple):
    """The trials the report analyses and those it leaves out (``EXCLUDED_COLUMNS``);
    ``ended_with_hand``: the analysed replayed trials the recorded hand ended before their
    last target (their reached targets are analysed)."""

    analysed: list[TrialInfo]
    excluded: pd.DataFrame
    ended_with_hand: list[TrialInfo]


def exclusion_reasons(
    trial: TrialInfo, events: Collection[str], replayed: bool = False
) -> tuple[str, ...]:
    """Why ``trial`` is not analysed (keys of :data:`EXCLUSION_REASONS`; empty: analysed).

    ``events``: the kinds of the events recorded with the trial's id. A ``replayed`` trial
    (``wand-teleop replay``) that ended with the recorded hand is analysed, what it reached:
    that is the replay's answer ("what would this hand have done"), not a trial cut short.
    """
    reasons: list[str] = []
    if trial.trial_number < 1:
        reasons.append("practice")
    if not trial.completed:
        if "trial_interrupted" in events:
            reasons.append("interrupted")
        elif trial.t_end is None:
            reasons.append("not ended")
        elif not replayed:
            reasons.append("stopped")
    if "mode_changed" in events:
        reasons.append("mode changed")
    return tuple(reasons)


def select_trials(conn: sqlite3.Connection, trials: list[TrialInfo]) -> TrialSelection:
    """The paper's analysis uses the protocol trials that ran to completion: ``trials`` less
    the practice trials (number 0), those not completed (stopped, interrupted, not ended) and
    those whose mapping changed while they ran; the others are listed with their reasons."""
    events: dict[int, set[str]] = defaultdict(set)
    for trial_id, kind in conn.execute(
        "SELECT DISTINCT trial_id, kind FROM events WHERE trial_id IS NOT NULL AND kind IN "
        "('mode_changed', 'trial_interrupted', 'fault')"
    ):
        events[int(trial_id)].add(str(kind))
    replayed = {
        int(r[0])
        for r in conn.execute(
            f"SELECT id FROM sessions WHERE {_json_field('config_json', '$.source')} = 'replay'"
        )
    }
    analysed: list[TrialInfo] = []
    left_out: list[tuple[TrialInfo, tuple[str, ...]]] = []
    for trial in trials:
        reasons = exclusion_reasons(
            trial, events.get(trial.trial_id, ()), trial.session_id in replayed
        )
        if reasons:
            left_out.append((trial, reasons))
        else:
            analysed.append(trial)
    reached: dict[int, tuple[int, int]] = {}
    if left_out:
        reached = {
            int(r[0]): (int(r[1]), int(r[2]))
            for r in conn.execute(
                "SELECT trial_id, count(t_reached), count(*) FROM targets GROUP BY trial_id"
            )
        }
    rows = []
    for trial, reasons in left_out:
        faulted = "stopped" in reasons and "fault" in events.get(trial.trial_id, ())
        done, total = reached.get(trial.trial_id, (0, 0))
        rows.append(
            (
                *_trial_key(trial),
                "; ".join(reasons),
                f"{done}/{total}",
                "a fault stopped it" if faulted else "",
            )
        )
    ended_with_hand = [t for t in analysed if not t.completed]
    return TrialSelection(
        analysed, pd.DataFrame(rows, columns=list(EXCLUDED_COLUMNS)), ended_with_hand
    )


def exclusion_note(excluded: pd.DataFrame) -> str | None:
    """One line saying how many trials were left out and why (None: none was)."""
    if excluded.empty:
        return None
    counts: dict[str, int] = dict.fromkeys(EXCLUSION_REASONS, 0)
    for reason in excluded["reason"]:
        for part in str(reason).split("; "):
            counts[part] = counts.get(part, 0) + 1
    why = ", ".join(f"{name}: {n}" for name, n in counts.items() if n)
    return (
        f"{len(excluded)} trial(s) are left out of every metric, statistic, table and figure "
        f"({why}); the analysis uses the protocol trials that ran to completion. They are "
        "listed under Trials left out (excluded_trials.csv)."
    )


def analyse(
    conn: sqlite3.Connection,
    db_path: Path,
    progress: bool = True,
    participants_only: Collection[str] | None = None,
    design: Design | None = None,
) -> StudyAnalysis:
    """Stream every trial, reduce it, and aggregate the study (see the module docstring).

    ``participants_only``: analyse these participants' trials only (a sweep's combination).
    ``design``: the study design whose condition labels the report uses (None: the sessions'
    stored designs, else the paper's).
    """
    notes: list[str] = []
    trials, excluded, ended_with_hand = select_trials(conn, load_trials(conn))
    participants = participant_labels(conn)
    if participants_only is not None:
        keep = set(participants_only)
        trials = [t for t in trials if t.participant in keep]
        excluded = excluded[excluded["participant"].isin(keep)].reset_index(drop=True)
        ended_with_hand = [t for t in ended_with_hand if t.participant in keep]
        participants = [p for p in participants if p in keep]
    if (note := exclusion_note(excluded)) is not None:
        notes.append(note)
    if any("not ended" in str(reason) for reason in excluded["reason"]):
        notes.append(
            "A wand-teleop serve or simulate writes the file now: the trials with no end may "
            "still be running."
            if being_written(db_path)
            else "No wand-teleop process writes the file now: the trials with no end were left "
            "open by a process that stopped; the next serve or simulate on the file closes "
            "them as interrupted."
        )
    if ended_with_hand:
        notes.append(
            f"{len(ended_with_hand)} replayed trial(s) ended with the recorded hand before "
            "their last target: the targets they reached are analysed, the others are not "
            "(what that hand would have done)."
        )
    labels, paper, design_notes = condition_labels(conn, design)
    notes.extend(design_notes)
    mixed = mixed_settings(conn, trials)
    # Each trial's metrics use the tolerances its session ran with (a design's, a sweep's
    # varied dwell), not the paper's: the overshoot is measured past them.
    rules, unstored = session_rules(conn, {t.session_id for t in trials})
    success_rules: dict[SuccessRule, list[str]] = {}
    for trial in trials:
        who = success_rules.setdefault(rules[trial.session_id], [])
        if trial.participant not in who:
            who.append(trial.participant)
    if unstored:
        who = sorted({t.participant for t in trials if t.session_id in unstored})
        notes.append(
            f"{len(unstored)} session(s) ({', '.join(who)}) stored no success rule of their "
            "own (position tolerance, angle tolerance, dwell; a file from before sessions "
            "stored it, or a row made by hand): their metrics and the definitions use the "
            f"paper's, {PAPER_RULE.text()}."
        )
    # The design's conditions in its order (the paper's: direct, wand; each figure has a panel
    # or a curve for each, data or not), then any other mode recorded.
    modes = (*labels, *sorted({t.mode for t in trials} - set(labels)))
    if trials and (unrun := [labels[m] for m in labels if m not in {t.mode for t in trials}]):
        these = (
            "that condition of the design: its panels are"
            if len(unrun) == 1
            else ("those conditions of the design: their panels are")
        )
        notes.append(f"No analysed trial ran {', '.join(unrun)}, {these} empty.")
    # The paper's four conditions always for its design (its tables and matrices have them),
    # else those the trials ran; then any other the trials ran.
    ran = {(t.mode, t.feedback) for t in trials}
    conditions = CONDITIONS if paper else ()
    conditions += tuple(
        (m, fb)
        for m in modes
        for fb in (True, False)
        if (m, fb) in ran and (m, fb) not in conditions
    )
    rows: list[tuple[object, ...]] = []
    # (participant, mode) -> key -> list of (K, n) arrays; trials with feedback only.
    profile_parts: dict[tuple[str, str], dict[str, list[FloatArray]]] = defaultdict(
        lambda: defaultdict(list)
    )
    speed_parts: dict[tuple[str, str], dict[str, list[FloatArray]]] = defaultdict(
        lambda: defaultdict(list)
    )
    n_samples = 0
    reader = SampleReader(db_path)
    # The next trial is read while this one is reduced: connectorx releases the GIL, so the
    # reading and the arithmetic share the two cores; at most two trials are in memory.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="samples") as prefetch:
        pending = prefetch.submit(reader.samples, trials[0].trial_id) if trials else None
        for i, trial in enumerate(
            tqdm(trials, desc="trials", unit="trial", disable=not progress, file=sys.stderr)
        ):
            assert pending is not None
            samples = pending.result()
            pending = (
                prefetch.submit(reader.samples, trials[i + 1].trial_id)
                if i + 1 < len(trials)
                else None
            )
            targets = load_targets(conn, trial.trial_id)
            n_samples += len(samples.t)
            rule = rules[trial.session_id]
            reduction = reduce_trial(
                samples,
                targets,
                tolerance_m=rule.position_m,
                tolerance_rad=math.radians(rule.angle_deg),
            )
            named = _trial_key(trial)
            rows.extend((*named, *m) for m in reduction.metrics)
            if trial.feedback:
                key = (trial.participant, trial.mode)
                for name in PROFILE_KEYS:
                    profile_parts[key][name].append(reduction.profiles[name])
                    speed_parts[key][name].append(reduction.speeds[name])
    targets_frame = pd.DataFrame(rows, columns=list(TARGET_COLUMNS))
    # The part of each target's time the arm was stopped or the input lost (the session's
    # target_reached event says it; 0 for older files and unreached targets).
    paused = _paused_by_target(conn, {t.trial_id for t in trials})
    targets_frame["paused_s"] = [
        paused.get((int(tid), int(k)), 0.0)
        for tid, k in zip(targets_frame["trial_id"], targets_frame["target_index"], strict=True)
    ]
    if (n_paused := int((targets_frame["paused_s"] > 0).sum())) > 0:
        notes.append(
            f"{n_paused} target(s) were reached after the arm was e-stopped or the hand's input "
            "lost while they were shown: their time per target counts that pause (paused_s in "
            "targets.csv says how long it was)."
        )
    if not trials:
        notes.append(
            "The database holds no trials to analyse (protocol trials that ran to completion): "
            "there are no motion metrics or figures."
            if not excluded.empty
            else "The database holds no trials: there are no motion metrics or figures."
        )
    elif targets_frame.empty:
        notes.append("The trials hold no targets: there are no motion metrics or figures.")
    elif n_samples == 0:
        notes.append("The trials hold no samples: only the times per target are available.")

    def stacked(
        parts: dict[tuple[str, str], dict[str, list[FloatArray]]], key: tuple[str, str], name: str
    ) -> FloatArray:
        arrays = parts.get(key, {}).get(name, [])
        return np.vstack(arrays) if arrays else np.zeros((0, PROFILE_POINTS))

    def all_of(
        parts: dict[tuple[str, str], dict[str, list[FloatArray]]], mode: str, name: str
    ) -> FloatArray:
        arrays = [stacked(parts, key, name) for key in parts if key[1] == mode]
        return np.vstack(arrays) if arrays else np.zeros((0, PROFILE_POINTS))

    profiles: dict[str, dict[str, ProfileSummary]] = {}
    splits: dict[str, dict[str, PhaseSplit]] = {}
    for mode in modes:
        profiles[mode] = {}
        splits[mode] = {}
        for component in COMPONENTS:
            name = f"des_{component}"
            summary = summarise_profiles(
                all_of(profile_parts, mode, name), all_of(speed_parts, mode, name)
            )
            profiles[mode][component] = summary
            splits[mode][component] = phase_split(summary)

    # The ballistic phase ends at the position split; when that is refused (the median motion
    # has no adjustment phase), the whole median motion is taken as ballistic, and said so.
    ballistic_end: dict[str, float] = {}
    for mode in modes:
        split = splits[mode]["position"]
        ballistic_end[mode] = split.time_fraction
        if not np.isfinite(split.time_fraction) and np.isfinite(split.motion_end_fraction):
            ballistic_end[mode] = split.motion_end_fraction
            notes.append(
                f"{mode.capitalize()}: no ballistic/adjustment split ({split.method}); the "
                f"coordination curves and the hand ballistic figure use the whole median motion "
                f"(to {split.motion_end_fraction:.0%} of the time)."
            )
    hand_ballistic = {
        mode: {
            component: ballistic_profile(
                all_of(profile_parts, mode, f"hand_{component}"), ballistic_end[mode]
            )
            for component in COMPONENTS
        }
        for mode in modes
    }
    for mode in modes:
        if profiles[mode]["position"].n_targets and not hand_ballistic[mode]["position"].n_targets:
            why = (
                "in rate control the hand pushes away from its anchor and comes back, it does "
                "not travel to a hand target"
                if mode == "velocity"
                else "the hand never travelled to its hand targets"
            )
            notes.append(
                f"{labels.get(mode, mode.capitalize())}: no hand ballistic phase and no hand "
                f"coordination curve ({why}); the desired effector's are shown."
            )
    coordination: dict[str, dict[str, dict[str, CoordinationCurve]]] = {}
    coordination_median: dict[str, dict[str, CoordinationCurve]] = {}
    for stream in STREAMS:
        coordination[stream] = {}
        coordination_median[stream] = {}
        for mode in modes:
            split_time = ballistic_end[mode]
            curves = {
                label: coordination_curve(
                    stacked(profile_parts, (label, mode), f"{stream}_position"),
                    stacked(profile_parts, (label, mode), f"{stream}_angle"),
                    split_time,
                )
                for label in participants
                if (label, mode) in profile_parts
            }
            coordination[stream][mode] = curves
            coordination_median[stream][mode] = median_curve(list(curves.values()))

    answers = load_questionnaires(conn)
    if participants_only is not None:
        answers = answers[answers["participant"].isin(set(participants))].reset_index(drop=True)
    qstats = questionnaire_stats(answers, conditions, labels)
    notes.extend(qstats.notes)
    rates = sorted({t.sample_rate_hz for t in trials})
    return StudyAnalysis(
        db_path=db_path,
        participants=participants,
        trials=trials,
        targets=targets_frame,
        n_samples=n_samples,
        sample_rates_hz=rates,
        profiles=profiles,
        splits=splits,
        coordination=coordination,
        coordination_median=coordination_median,
        answers=answers,
        questionnaire=qstats,
        notes=notes,
        hand_ballistic=hand_ballistic,
        ballistic_end=ballistic_end,
        n_simulated=simulated_participants(conn),
        condition_labels=labels,
        paper_design=paper,
        modes=modes,
        conditions=conditions,
        mixed_settings=mixed,
        success_rules=success_rules,
        excluded=excluded,
    )


#: The session settings that make trials comparable: (name in the note, the sessions' column,
#: or the JSON path of a key of their config_json). Participants who ran with different
#: values are a different study.
SESSION_SETTINGS = (
    ("robot", "robot"),
    ("wand length (m)", "wand_length_m"),
    ("control period (s)", "control_period_s"),
    ("sample rate (Hz)", "sample_rate_hz"),
    ("targets' seed", "seed"),
    ("targets per trial", "$.n_targets"),
    ("position tolerance (m)", "$.position_tolerance_m"),
    ("angle tolerance (deg)", "$.angle_tolerance_deg"),
    ("dwell (s)", "$.dwell_s"),
)


def mixed_settings(conn: sqlite3.Connection, trials: Sequence[TrialInfo]) -> str | None:
    """The settings in which the analysed trials' sessions differ, with the participants who
    ran each value (None: all the same). ``simulate`` adds participants to an existing file
    and ``serve`` takes flags: a second pilot with other targets or tolerances in the same
    database would otherwise be pooled with the first without a word."""
    wanted = {t.session_id for t in trials}
    if len(wanted) < 2:
        return None
    columns = ", ".join(
        _json_field("s.config_json", key) if key.startswith("$.") else f"s.{key}"
        for _, key in SESSION_SETTINGS
    )
    rows = conn.execute(
        f"SELECT s.id, p.label, {columns} FROM sessions s "
        "JOIN participants p ON p.id = s.participant_id ORDER BY p.participant_index, p.id, s.id"
    ).fetchall()
    values: dict[str, dict[object, list[str]]] = {name: {} for name, _ in SESSION_SETTINGS}
    for session_id, label, *settings in rows:
        if session_id not in wanted:
            continue
        for (name, _), value in zip(SESSION_SETTINGS, settings, strict=True):
            who = values[name].setdefault(value, [])
            if label not in who:
                who.append(label)
    differ = [
        f"{name} "
        + "; ".join(
            f"{'not stored' if v is None else v} ({', '.join(who)})" for v, who in by_value.items()
        )
        for name, by_value in values.items()
        if len(by_value) > 1
    ]
    if not differ:
        return None
    return (
        "The analysed sessions did not all run with the same settings, and the report pools "
        "them: " + "; and ".join(differ) + ". Unless that was meant, put each study in a "
        "database of its own."
    )


class SuccessRule(NamedTuple):
    """A session's success rule: a target is reached when the robot effector stays within
    ``position_m`` (m) and ``angle_deg`` (deg, geodesic) of it for ``dwell_s`` (s)."""

    position_m: float
    angle_deg: float
    dwell_s: float

    def text(self) -> str:
        """``within 2 cm and 10° of the target for 1 s``."""
        held = f"for {self.dwell_s:g} s" if self.dwell_s > 0 else "(no dwell: on entering)"
        return f"within {self.position_m * 100:g} cm and {self.angle_deg:g}° of the target {held}"


#: The paper's rule (SessionConfig's defaults): what a session that stored none is measured with.
PAPER_RULE = SuccessRule(TOLERANCE_POSITION_M, TOLERANCE_ANGLE_DEG, DWELL_S)
#: The rule's keys in a session's config_json (SessionConfig's names), in SuccessRule's order.
RULE_KEYS = ("position_tolerance_m", "angle_tolerance_deg", "dwell_s")


def session_rules(
    conn: sqlite3.Connection, session_ids: Collection[int]
) -> tuple[dict[int, SuccessRule], set[int]]:
    """(session id -> the success rule it ran with, the sessions that stored none) for
    ``session_ids``. A value missing from the session's config_json, or not a number the session
    could have run with (a row written by hand), is the paper's; its session is in the set."""
    columns = ", ".join(_json_field("config_json", f"$.{key}") for key in RULE_KEYS)
    rules: dict[int, SuccessRule] = {}
    unstored: set[int] = set()
    for session_id, *stored in conn.execute(f"SELECT id, {columns} FROM sessions"):
        if session_id not in session_ids:
            continue
        values = []
        for key, value, paper in zip(RULE_KEYS, stored, PAPER_RULE, strict=True):
            usable = (
                isinstance(value, int | float)
                and math.isfinite(value)
                and (value >= 0 if key == "dwell_s" else value > 0)
            )
            values.append(float(value) if usable else paper)
            if not usable:
                unstored.add(int(session_id))
        rules[int(session_id)] = SuccessRule(*values)
    return rules, unstored


def condition_labels(
    conn: sqlite3.Connection, design: Design | None = None
) -> tuple[dict[str, str], bool, list[str]]:
    """(mode -> condition label, whether the study is the paper's, notes) from ``design`` or
    else the designs stored with the sessions (schema version 3; none stored: the paper's)."""
    paper = load_design()
    notes: list[str] = []
    designs: list[Design] = []
    columns = {r[1] for r in conn.execute("PRAGMA table_info(sessions)")}
    if design is not None:
        designs = [design]
        stored = []
        if "design_text" in columns:
            stored = conn.execute(
                "SELECT DISTINCT design_sha256 FROM sessions WHERE design_sha256 IS NOT NULL"
            ).fetchall()
        ran = {str(r[0]) for r in stored} or {paper.sha256}  # none stored: the paper's
        if ran != {design.sha256}:
            notes.append(
                f"The report uses the design given with --design ({design.name}), which is not "
                "the one the sessions stored: its condition labels and panels may not match "
                "what ran."
            )
    else:
        if "design_text" in columns:
            rows = conn.execute(
                "SELECT design_text, min(id) FROM sessions WHERE design_text IS NOT NULL "
                "GROUP BY design_sha256 ORDER BY min(id)"
            ).fetchall()
            for text, session_id in rows:
                try:
                    designs.append(parse_design(str(text), f"session {session_id}'s design"))
                except DesignError as exc:
                    notes.append(f"A stored design cannot be read ({exc}); its labels are unused.")
    if not designs:
        designs = [paper]
    labels: dict[str, str] = {}
    for d in designs:
        for condition in d.conditions:
            labels.setdefault(condition.mode.value, condition.label)
    names = sorted({d.name for d in designs})
    if len(names) > 1:
        notes.append(f"The sessions ran {len(names)} study designs: {', '.join(names)}.")
    is_paper = all(d.sha256 == paper.sha256 or d.text == paper.text for d in designs)
    return labels, is_paper, notes


# --------------------------------------------------------------------------------------------
# Tables


def summary_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Participants, targets reached and median time per target, per mode and feedback."""
    rows = []
    t = analysis.targets
    for mode, feedback in analysis.conditions:
        sel = t[(t["mode"] == mode) & (t["feedback"] == feedback)] if len(t) else t
        times = sel["time_s"].to_numpy(dtype=np.float64) if len(sel) else np.zeros(0)
        finite = times[np.isfinite(times)]
        rows.append(
            {
                "mode": mode,
                "feedback": "with" if feedback else "without",
                "participants": int(sel["participant"].nunique()) if len(sel) else 0,
                "trials": int(sel["trial_id"].nunique()) if len(sel) else 0,
                "targets": len(sel),
                "targets reached": int(sel["reached"].sum()) if len(sel) else 0,
                "median time per target (s)": float(np.median(finite)) if len(finite) else math.nan,
            }
        )
    rows.append(
        {
            "mode": "all",
            "feedback": "all",
            "participants": len({tr.participant for tr in analysis.trials}),
            "trials": len(analysis.trials),
            "targets": len(t),
            "targets reached": int(t["reached"].sum()) if len(t) else 0,
            "median time per target (s)": (
                float(np.nanmedian(t["time_s"]))
                if len(t) and t["time_s"].notna().any()
                else math.nan
            ),
        }
    )
    return pd.DataFrame(rows)


def condition_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Per condition of the design (its label) and feedback: participants, targets reached,
    median time per target, overshoot and desired effector's 80 % response time."""
    t = analysis.targets
    rows: list[dict[str, object]] = []
    if t.empty:
        return pd.DataFrame(rows)
    named = analysis.condition_labels
    order = [*named, *sorted(set(t["mode"]) - set(named))]
    for mode in order:
        for feedback in (True, False):
            sel = t[(t["mode"] == mode) & (t["feedback"] == feedback)]
            if sel.empty:
                continue

            def median(column: str, sel: pd.DataFrame = sel) -> float:
                values = sel[column].to_numpy(dtype=np.float64)
                values = values[np.isfinite(values)]
                return float(np.median(values)) if len(values) else math.nan

            rows.append(
                {
                    "condition": analysis.condition_labels.get(mode, mode),
                    "mode": mode,
                    "feedback": "with" if feedback else "without",
                    "participants": int(sel["participant"].nunique()),
                    "trials": int(sel["trial_id"].nunique()),
                    "targets reached": f"{int(sel['reached'].sum())}/{len(sel)}",
                    "median time per target (s)": median("time_s"),
                    "median overshoot, translation (%)": median("overshoot_position_pct"),
                    "median overshoot, rotation (%)": median("overshoot_angle_pct"),
                    "median 80 % response, position (s)": median("response80_des_position_s"),
                }
            )
    return pd.DataFrame(rows)


def split_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """The ballistic/adjustment split per mode and component."""
    return pd.DataFrame(
        [
            {
                "condition": analysis.label(mode),
                "mode": mode,
                "component": component,
                "targets": analysis.profiles[mode][component].n_targets,
                "ballistic time share": split.time_fraction,
                "ballistic amplitude share": split.amplitude_fraction,
                "median motion ends at": split.motion_end_fraction,
                "method": split.method,
            }
            for mode in analysis.modes
            for component, split in analysis.splits[mode].items()
        ]
    )


def profile_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Median and sd profiles in long form (mode, component, t, error/speed median/sd)."""
    frames = []
    for mode in analysis.modes:
        for component, s in analysis.profiles[mode].items():
            frames.append(
                pd.DataFrame(
                    {
                        "mode": mode,
                        "component": component,
                        "t_normalised": s.grid,
                        "error_median": s.error_median,
                        "error_sd": s.error_sd,
                        "speed_median": s.speed_median,
                        "speed_sd": s.speed_sd,
                    }
                )
            )
    return pd.concat(frames, ignore_index=True)


def coordination_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Every coordination curve in long form (stream, mode, participant or 'median', point)."""
    frames = []
    for stream in STREAMS:
        for mode in analysis.modes:
            curves = dict(analysis.coordination[stream][mode])
            curves["median"] = analysis.coordination_median[stream][mode]
            for label, c in curves.items():
                if c.n_targets == 0:
                    continue
                frames.append(
                    pd.DataFrame(
                        {
                            "stream": stream,
                            "mode": mode,
                            "participant": label,
                            "point": np.arange(len(c.position)),
                            "position_error": c.position,
                            "rotation_error": c.rotation,
                        }
                    )
                )
    columns = ["stream", "mode", "participant", "point", "position_error", "rotation_error"]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)


def coordination_side_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Per stream and mode: the median curve's side of ``y = x`` and the participants above and
    below it (the side is the mean of rotation - position error along the curve)."""
    rows = []
    for stream in STREAMS:
        for mode in analysis.modes:
            sides = [coordination_side(c) for c in analysis.coordination[stream][mode].values()]
            sides = [v for v in sides if np.isfinite(v)]
            rows.append(
                {
                    "stream": STREAM_TEXT[stream],
                    "condition": analysis.label(mode),
                    "mode": mode,
                    "median curve: mean(rotation - position)": coordination_side(
                        analysis.coordination_median[stream][mode]
                    ),
                    "participants above y = x": sum(v > 0 for v in sides),
                    "participants below y = x": sum(v < 0 for v in sides),
                    "participants": len(sides),
                }
            )
    return pd.DataFrame(rows)


#: The per-target metrics compared between conditions (participants' medians): column -> text.
COMPARED_METRICS = {
    "time_s": "time per target (s)",
    "overshoot_position_pct": "overshoot, translation (%)",
    "overshoot_angle_pct": "overshoot, rotation (%)",
}
#: The desired effector's coordination side per participant (trials with feedback).
COORDINATION_METRIC = "coordination side, desired (rotation - position)"


def participant_medians(analysis: StudyAnalysis) -> pd.DataFrame:
    """One row per (participant, mode, feedback): the median of each compared metric over the
    participant's targets in that condition (the time over the targets reached), and, for the
    trials with feedback, the side of its desired-effector coordination curve."""
    t = analysis.targets
    columns = ["participant", "mode", "feedback", *COMPARED_METRICS, COORDINATION_METRIC]
    if t.empty:
        return pd.DataFrame(columns=columns)
    frame = (
        t.groupby(["participant", "mode", "feedback"])[list(COMPARED_METRICS)]
        .median()
        .reset_index()
    )
    sides = []
    for row in frame.itertuples(index=False):
        curve = analysis.coordination["des"].get(str(row.mode), {}).get(str(row.participant))
        side = coordination_side(curve) if row.feedback and curve is not None else math.nan
        sides.append(side if curve is not None and curve.n_targets else math.nan)
    frame[COORDINATION_METRIC] = sides
    return frame[columns]


def comparison_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Paired comparisons over participants of their medians (:func:`participant_medians`):
    every pair of conditions in the trials with feedback, and each condition with against
    without feedback; the questionnaires' test (:func:`app.analysis.stats.wilcoxon_paired`)."""
    medians = participant_medians(analysis)
    rows: list[dict[str, object]] = []
    modes = [m for m in analysis.modes if (medians["mode"] == m).any()]

    def column(mode: str, feedback: bool, metric: str) -> pd.Series:
        sel = medians[(medians["mode"] == mode) & (medians["feedback"] == feedback)]
        return sel.set_index("participant")[metric].astype(np.float64)

    def add(comparison: str, metric: str, a: tuple[str, bool], b: tuple[str, bool]) -> None:
        x, y = column(*a, metric), column(*b, metric)
        if x.dropna().empty or y.dropna().empty:
            return
        both = pd.concat([x.rename("a"), y.rename("b")], axis=1)
        res = wilcoxon_paired(both["a"].to_numpy(), both["b"].to_numpy())
        rows.append(
            {
                "comparison": comparison,
                "metric": COMPARED_METRICS.get(metric, metric),
                "condition a": analysis.condition_name(*a),
                "condition b": analysis.condition_name(*b),
                "participants (pairs)": res.n,
                "median a": float(x.median()),
                "median b": float(y.median()),
                "statistic": res.statistic,
                "p": res.p_value,
                "note": res.note,
            }
        )

    for metric in (*COMPARED_METRICS, COORDINATION_METRIC):
        for i, first in enumerate(modes):
            for second in modes[i + 1 :]:
                add("between conditions, with feedback", metric, (first, True), (second, True))
    for metric in COMPARED_METRICS:
        for mode in modes:
            add("feedback effect", metric, (mode, True), (mode, False))
    columns = ["comparison", "metric", "condition a", "condition b", "participants (pairs)",
               "median a", "median b", "statistic", "p", "note"]  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def learning_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """Per condition and trial number (the order a participant ran them in that condition): the
    medians over every target of the time (reached ones) and the overshoots."""
    t = analysis.targets
    rows: list[dict[str, object]] = []
    for mode in analysis.modes:
        sel = t[t["mode"] == mode] if len(t) else t
        for number in sorted(sel["trial_number"].unique()) if len(sel) else []:
            trial = sel[sel["trial_number"] == number]
            row: dict[str, object] = {
                "condition": analysis.label(mode),
                "mode": mode,
                "trial": int(number),
                "feedback": "with" if bool(trial["feedback"].iloc[0]) else "without",
                "participants": int(trial["participant"].nunique()),
            }
            for metric, text in COMPARED_METRICS.items():
                row[f"median {text}"] = float(trial[metric].median())
            rows.append(row)
    return pd.DataFrame(rows)


def pvalue_table(analysis: StudyAnalysis) -> pd.DataFrame:
    """The p-value matrices stacked: one row per (question, condition)."""
    labels = [analysis.condition_name(*c) for c in analysis.conditions]
    frames = []
    for question, matrix in analysis.questionnaire.pvalues.items():
        frame = pd.DataFrame(matrix, columns=labels)
        frame.insert(0, "condition", labels)
        frame.insert(0, "question", question)
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


# --------------------------------------------------------------------------------------------
# Writing


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return "n/a" if not math.isfinite(value) else f"{value:.3g}"
    return html.escape(str(value))


def _html_table(frame: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(str(neutralise_cell(c)))}</th>" for c in frame.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{_fmt(neutralise_cell(v))}</td>" for v in row) + "</tr>"
        for row in frame.itertuples(index=False)
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(name: str, alt: str) -> str:
    return f'<figure><img src="{html.escape(name)}" alt="{html.escape(alt)}"></figure>'


_CSS = """
body { font-family: sans-serif; max-width: 1150px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; }
img { max-width: 100%; }
.note { background: #fff4d6; border-left: 4px solid #e0a800; padding: 0.5em 1em; }
code { background: #f2f2f2; padding: 0 0.2em; }
"""


def participants_words(analysis: StudyAnalysis) -> str:
    """How many participants the report is about: those with analysed trials, and the file's
    others that have none (a serve started without ``--participant`` makes the next label's
    row and session, which the headline counted as a participant of the study)."""
    with_trials = {t.participant for t in analysis.trials}
    others = [p for p in analysis.participants if p not in with_trials]
    words = f"{len(analysis.participants) - len(others)} participant(s) with analysed trials"
    if others:
        words += f" (also in the file, with none: {', '.join(others)})"
    return words


def definitions(rules: dict[SuccessRule, list[str]]) -> str:
    """The report's definitions, with the success rule and tolerances the analysed trials ran
    with (``rules``: :attr:`StudyAnalysis.success_rules`; empty: the paper's). Sessions of
    different rules get each rule with who ran it: one rule stated for all would be false."""
    if len(rules) <= 1:
        rule = next(iter(rules), PAPER_RULE)
        success = html.escape(rule.text())
        position_tolerance = f"{rule.position_m * 100:g} cm"
        angle_tolerance = f"{rule.angle_deg:g}°"
    else:
        each = "; ".join(f"{rule.text()} ({', '.join(who)})" for rule, who in rules.items())
        success = html.escape(
            "within its session's tolerances for its dwell; the sessions' rules differ (Mixed "
            f"settings, above): {each}"
        )
        position_tolerance = "the session's position tolerance"
        angle_tolerance = "the session's angle tolerance"
    return f"""
<ul>
<li><b>Time per target</b>: from the target's appearance (<code>t_shown</code>) to success
(<code>t_reached</code>, as the session recorded it: the robot effector held {success}).</li>
<li><b>Overshoot</b> of the desired effector, translation: with <i>p</i><sub>0</sub> the desired
position when the target appears, <i>p</i>* the target and <i>d</i><sub>0</sub> =
|<i>p</i>* − <i>p</i><sub>0</sub>|, the progress along the approach direction <i>u</i> is
<i>s</i>(t) = (<i>p</i>(t) − <i>p</i><sub>0</sub>)·<i>u</i>; the overshoot is
max(0, max<sub>t</sub> <i>s</i>(t) − <i>d</i><sub>0</sub> − tolerance) / <i>d</i><sub>0</sub> ×
100 %, over [t_shown, t_reached], tolerance {position_tolerance}. Rotation: the same with the
rotation vector log(R<sub>0</sub><sup>T</sup>R(t)) projected on the axis of
log(R<sub>0</sub><sup>T</sup>R*), tolerance {angle_tolerance}. Targets whose initial distance is
within the tolerance have no overshoot (n/a).</li>
<li><b>{RESPONSE_FRACTION:.0%} response time</b> of the desired effector (the paper's timing of
the ballistic motion) and, beside it, of the robot effector (bounded by the servo): the first
time after <code>t_shown</code> at which its position error (resp. angle error) to the target is
at most {1 - RESPONSE_FRACTION:.0%} of its initial value (linear interpolation between
samples); n/a when the initial error is within the tolerance.</li>
<li><b>Normalised profiles</b> (desired effector, trials with feedback): each target's error is
mapped to time 0 (shown) … 1 (reached) and amplitude 1 … 0, resampled on {PROFILE_POINTS} points;
the speed is −d(error)/d(time) in these units. Median and standard deviation across targets.</li>
<li><b>Ballistic / adjustment split</b>: read from the across-target standard deviation of the
normalised speed (moving average over {SPLIT_SMOOTHING} points), which dips where the primary
sub-movement has ended for every target and the corrective ones have not yet spread the speeds.
As the paper takes it ("the lowest value of the standard deviation curve ... at the end of the
ballistic motion"): once the median speed has fallen to {SPLIT_MAX_SPEED_SHARE:.0%} of its peak,
the sd's lowest value before the top of the adjustment phase's bump (its maximum from there to
95 % of the time, when it rises at least {SPLIT_BUMP_SHARE:.0%} of the sd's range above that
low). Without such a bump: from the peak of the median speed, past the next maximum of the sd,
to its first minimum (or to
where it first flattens out within {SPLIT_PLATEAU_SHARE:.0%} of its range above its lowest
value), once the median speed is below {SPLIT_MAX_SPEED_SHARE:.0%} of its peak, searched up to
95 % of the time; failing that, the first time after the peak at which the
median speed falls below {SPLIT_FALLBACK_SPEED_SHARE:.0%} of its peak. The amplitude share is
1 − median error at the split. A split at or after the end of the median motion (its error
within {MOTION_END_ERROR:.0%} of the target) is refused and the table says so: the effector is
then at rest while the robot catches up, and there is no adjustment phase to split off.</li>
<li><b>Spatial coordination</b> (ballistic phase): each target's position and rotation error
profiles are cut at the mode's position split, renormalised 1 … 0 on that phase, and the median
across a participant's targets of the rotation error is drawn against that of the position error
(light lines); the bold line is the pointwise median of the participants' curves. The same for
the hand (against the hand target) and the desired effector (against the effector target).</li>
<li><b>Box plots</b>: box = quartiles with the median; whiskers = the smallest and largest
values within mean ± 1.96 sd (the paper's band; as Tukey's whiskers end on the furthest values
within 1.5 IQR, a whisker ends on a measured value and never past the data); values outside the
band are drawn as points (drawn with matplotlib's <code>bxp</code> from these computed
statistics); green = trials with feedback, magenta = without.</li>
<li><b>Questionnaires</b>: Shapiro-Wilk per condition; {html.escape(TEST_NAME)} for every pair of
conditions over the participants who answered both. Exact distribution without ties or zero
differences, normal approximation otherwise; fewer than 3 paired participants, or fewer than 3
non-zero differences (the ones the test ranks), give n/a with a note.</li>
</ul>
"""


SIMULATED_MODEL = """The simulated participant (app/experiment/participant.py) models: a
reaction time; a visual delay; a ballistic primary movement (minimum jerk, a Fitts duration
paced to the slow robot, the rotation finishing a little before the translation) with end-point
variability that sometimes over-reaches; corrective sub-movements after a delay, from the blue
desired effector, or without it from the lagging robot extrapolated ahead; per-participant
parameters; learning across trials (over-reaching with a less precise primary movement at trial
2 when told the targets repeat, more careful from trial 3, better lag prediction and ballistic
precision on the second trial without feedback). It does not model: fatigue, attention lapses,
tremor, the headset's own latency and tracking noise, depth misperception, real learning curves
(the trial effects are scheduled), or questionnaire answers from experience (they follow a fixed
rule that reads no measured time, see the questionnaire section). Its results show what the
analysis gives on such data; how close they are to the paper's is benchmarks/fidelity.py's
table, not a reproduction of the paper's results."""


def simulated_notice(analysis: StudyAnalysis) -> list[str]:
    """The first-screen warning when some or all participants are simulated (else nothing)."""
    if analysis.n_simulated == 0:
        return []
    who = (
        "All participants"
        if analysis.n_simulated == len(analysis.participants)
        else f"{analysis.n_simulated} of {len(analysis.participants)} participants"
    )
    return [
        f"<p class='note'><b>Simulated data.</b> {who} in this database are simulated, not "
        f"people. {html.escape(SIMULATED_MODEL)}</p>"
    ]


def excluded_section(excluded: pd.DataFrame) -> list[str]:
    """The report's list of the trials it leaves out, with what each reason means."""
    parts = ["<h2 id='excluded'>Trials left out</h2>"]
    if excluded.empty:
        parts.append(
            "<p>None: every trial in the database is a protocol trial that ran to completion, "
            "and every one is analysed.</p>"
        )
        return parts
    reasons = "".join(
        f"<li><b>{html.escape(name)}</b>: {html.escape(text)}</li>"
        for name, text in EXCLUSION_REASONS.items()
    )
    parts += [
        f"<p>The analysis uses the protocol trials that ran to completion; these "
        f"{len(excluded)} trial(s) are in no metric, statistic, table or figure of this "
        "report (their rows stay in the database and in <code>wand-teleop export</code>):</p>",
        _html_table(excluded),
        f"<ul>{reasons}</ul>",
    ]
    return parts


FigureJob = tuple[Callable[..., Path], tuple[object, ...]]


def draw_figures(jobs: list[FigureJob]) -> list[Path]:
    """Draw every figure: in two worker processes when the machine has two cores (matplotlib
    holds the GIL while it renders, so threads would not help), else one after the other.
    Returns the files drawn."""
    workers = min(2, len(jobs), os.cpu_count() or 1)
    if workers < 2:
        return [function(*args) for function, args in jobs]
    # fork: the workers start without importing anything again (matplotlib takes ~1 s).
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        return [f.result() for f in [pool.submit(function, *args) for function, args in jobs]]


#: How the report's CSV tables write a float.
CSV_FLOAT_FORMAT = "%.10g"
#: The files a report wrote into its folder, listed there: the next report into the same
#: folder removes those it does not write again (another study's figures would stay beside
#: the new ones, unlinked from its page but there for anyone collecting the figures).
MANIFEST = "report-files.txt"


def replace_manifest(out: Path, written: Collection[str]) -> list[str]:
    """Remove the files the last report listed in ``out`` and this one did not write; list
    this one's. Returns the names removed."""
    manifest = out / MANIFEST
    before: set[str] = set()
    if manifest.is_file():
        before = {n for n in manifest.read_text(encoding="utf-8").splitlines() if n}
    keep = {*written, MANIFEST}
    stale = sorted(n for n in before - keep if Path(n).name == n and (out / n).is_file())
    for name in stale:
        (out / name).unlink()
    manifest.write_text("".join(f"{n}\n" for n in sorted(keep)), encoding="utf-8")
    return stale


def write_report(analysis: StudyAnalysis, out: Path) -> Path:
    """Write index.html, the PNG figures and the CSV tables into ``out``; the HTML's path."""
    out.mkdir(parents=True, exist_ok=True)
    jobs: list[FigureJob] = []
    t = analysis.targets
    summary = summary_table(analysis)
    conditions = condition_table(analysis)
    comparisons = comparison_table(analysis)
    learning = learning_table(analysis)
    tables: dict[str, pd.DataFrame] = {
        "conditions.csv": conditions,
        "summary.csv": summary,
        "comparisons.csv": comparisons,
        "learning.csv": learning,
        "participant_medians.csv": participant_medians(analysis),
        "targets.csv": t,
        "excluded_trials.csv": analysis.excluded,
        "phase_split.csv": split_table(analysis),
        "profiles.csv": profile_table(analysis),
        "coordination.csv": coordination_table(analysis),
        "coordination_sides.csv": coordination_side_table(analysis),
        "questionnaire_answers.csv": analysis.answers,
        "questionnaire_normality.csv": analysis.questionnaire.normality,
        "questionnaire_wilcoxon.csv": analysis.questionnaire.pairs,
        "questionnaire_pvalues.csv": pvalue_table(analysis),
    }
    for name, frame in tables.items():
        # A label a spreadsheet would run as a formula is prefixed (app.data.text).
        # 10 significant digits: 8.31, not the float sum's 8.31000000000006 (the raw data,
        # with every digit, is export's).
        neutralise_frame(frame).to_csv(out / name, index=False, float_format=CSV_FLOAT_FORMAT)

    parts: list[str] = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        "<title>wand-teleop report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>wand-teleop study report</h1>",
        *simulated_notice(analysis),
        *(
            [f"<p class='note'><b>Mixed settings.</b> {html.escape(analysis.mixed_settings)}</p>"]
            if analysis.mixed_settings
            else []
        ),
        f"<p>Database: <code>{html.escape(str(analysis.db_path))}</code>; "
        f"{html.escape(participants_words(analysis))}; {len(analysis.trials)} trial(s) "
        "analysed (the protocol trials that ran to completion), "
        f"{len(analysis.excluded)} left out (Trials left out, below); "
        f"{analysis.n_samples} samples logged at "
        f"{', '.join(f'{r:g}' for r in analysis.sample_rates_hz) or 'n/a'} Hz.</p>",
        "<h2>Conditions of the study design</h2>",
        _html_table(conditions) if not conditions.empty else "<p class='note'>No targets.</p>",
    ]
    if not analysis.paper_design:
        names = ", ".join(analysis.label(m) for m in analysis.modes)
        parts.append(
            "<p class='note'>The study design is not the paper's: the report compares its "
            f"{len(analysis.modes)} conditions ({html.escape(names)}), each with the paper's "
            "analysis, and every pair of them (Comparisons below).</p>"
        )
    parts += ["<h2>Summary</h2>", _html_table(summary)]
    for note in analysis.notes:
        parts.append(f"<p class='note'>{html.escape(note)}</p>")
    parts += excluded_section(analysis.excluded)
    parts += ["<h2>Definitions</h2>", definitions(analysis.success_rules)]
    modes = analysis.modes
    labels = {mode: analysis.label(mode) for mode in modes}

    have_targets = not t.empty and analysis.n_samples > 0
    parts.append("<h2>Time per target, overshoot and response time</h2>")
    if t.empty:
        parts.append("<p class='note'>No targets in the database: no box plots.</p>")
    else:
        boxes = [
            ("time_per_target.png", "time_s", "time per target (s)", "Time per target"),
            (
                "overshoot_translation.png",
                "overshoot_position_pct",
                "overshoot (% of initial distance)",
                "Desired-effector overshoot beyond the tolerance, translation",
            ),
            (
                "overshoot_rotation.png",
                "overshoot_angle_pct",
                "overshoot (% of initial angle)",
                "Desired-effector overshoot beyond the tolerance, rotation",
            ),
            (
                "response80_des_position.png",
                "response80_des_position_s",
                "80 % response time (s)",
                "Desired effector 80 % response time, position (times the ballistic motion)",
            ),
            (
                "response80_des_angle.png",
                "response80_des_angle_s",
                "80 % response time (s)",
                "Desired effector 80 % response time, angle (times the ballistic motion)",
            ),
            (
                "response80_position.png",
                "response80_robot_position_s",
                "80 % response time (s)",
                "Robot effector 80 % response time, position (bounded by the servo)",
            ),
            (
                "response80_angle.png",
                "response80_robot_angle_s",
                "80 % response time (s)",
                "Robot effector 80 % response time, angle (bounded by the servo)",
            ),
        ]
        for name, column, ylabel, title in boxes:
            if column != "time_s" and not have_targets:
                continue
            jobs.append(
                (figures.trial_boxplots, (t, column, ylabel, title, out / name, modes, labels))
            )
            parts += [f"<h3>{html.escape(title)}</h3>", _img(name, title)]
        if not have_targets:
            parts.append("<p class='note'>No samples: overshoot and response times need them.</p>")
        parts += [
            "<h3>Learning: medians per trial of each condition</h3>",
            _html_table(learning),
            "<h2>Comparisons between conditions</h2>",
            "<p>Each participant's median per condition (time per target over the targets "
            "reached, overshoot over all targets, the side of the desired effector's "
            "coordination curve), compared over the participants who ran both conditions with "
            f"the {html.escape(TEST_NAME)}: every pair of conditions in the trials with "
            "feedback, and each condition with against without feedback.</p>",
            _html_table(comparisons)
            if not comparisons.empty
            else "<p class='note'>No condition has data to compare.</p>",
        ]

    parts.append("<h2>Normalised motion and speed profiles (desired effector)</h2>")
    if have_targets:
        parts.append(_html_table(split_table(analysis)))
        for mode in modes:
            name = f"profiles_{mode}.png"
            jobs.append(
                (
                    figures.profile_figure,
                    (
                        analysis.profiles[mode],
                        analysis.splits[mode],
                        mode,
                        out / name,
                        labels[mode],
                    ),
                )
            )
            parts.append(_img(name, f"{labels[mode]} profiles"))
        parts.append("<h2>Spatial coordination in the ballistic phase</h2>")
        for stream in STREAMS:
            name = f"coordination_{stream}.png"
            jobs.append(
                (
                    figures.coordination_figure,
                    (
                        analysis.coordination[stream],
                        analysis.coordination_median[stream],
                        stream,
                        out / name,
                        modes,
                        labels,
                    ),
                )
            )
            parts += [f"<h3>{STREAM_TEXT[stream].capitalize()}</h3>", _img(name, name)]
        parts.append(_html_table(coordination_side_table(analysis)))
        parts.append("<h2>Hand motion in the ballistic phase</h2>")
        jobs.append(
            (
                figures.ballistic_figure,
                (analysis.hand_ballistic, out / "hand_ballistic.png", modes, labels),
            )
        )
        parts.append(_img("hand_ballistic.png", "hand ballistic trajectories and velocities"))
    else:
        parts.append("<p class='note'>No samples: no profiles and no coordination curves.</p>")

    parts.append("<h2>Questionnaires</h2>")
    condition_names = [analysis.condition_name(*c) for c in analysis.conditions]
    if analysis.answers.empty:
        parts.append("<p class='note'>No questionnaires in the database: no statistics.</p>")
    else:
        jobs.append(
            (
                figures.questionnaire_figure,
                (
                    analysis.answers,
                    analysis.conditions,
                    condition_names,
                    QUESTION_TEXT,
                    out / "questionnaire.png",
                ),
            )
        )
        jobs.append(
            (
                figures.pvalue_figure,
                (
                    analysis.questionnaire.pvalues,
                    condition_names,
                    QUESTION_TEXT,
                    TEST_NAME,
                    out / "pvalues.png",
                ),
            )
        )
        parts += [
            _img("questionnaire.png", "questionnaire answers"),
            f"<p>Test: {html.escape(TEST_NAME)}.</p>",
            _img("pvalues.png", "p-value matrices"),
            "<h3>Shapiro-Wilk normality per condition</h3>",
            _html_table(analysis.questionnaire.normality),
            "<h3>Pairwise Wilcoxon signed-rank tests</h3>",
            _html_table(analysis.questionnaire.pairs),
        ]
        questions = ", ".join(f"{q}: {QUESTION_TEXT[q]}" for q in QUESTIONS)
        parts.append(f"<p>Questions: {html.escape(questions)}.</p>")

    return _finish(parts, tables, jobs, out)


def _finish(
    parts: list[str], tables: dict[str, pd.DataFrame], jobs: list[FigureJob], out: Path
) -> Path:
    """The list of tables, the figures drawn, index.html written; its path."""
    parts.append("<h2>Tables (CSV)</h2><ul>")
    parts += [f"<li><a href='{name}'>{name}</a></li>" for name in tables]
    parts.append("</ul></body></html>")
    drawn = draw_figures(jobs)
    index = out / "index.html"
    index.write_text("\n".join(parts), encoding="utf-8")
    stale = replace_manifest(out, [*tables, *(p.name for p in drawn), index.name])
    if stale:
        print(
            f"removed {len(stale)} file(s) of the earlier report in {out} that this one does "
            f"not write: {', '.join(stale)}"
        )
    return index


def run(args: argparse.Namespace) -> int:
    """Exit code 0 on success, 2 when the database cannot be read or the report not written."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"wand-teleop report: --out {out} is a file; give a directory", file=sys.stderr)
        return 2
    try:
        design = None if args.design is None else load_design(args.design)
    except DesignError as exc:
        print(f"wand-teleop report: error: {exc}", file=sys.stderr)
        return 2
    try:
        conn = open_study(args.db)
    except StorageError as exc:
        print(f"wand-teleop report: {exc}", file=sys.stderr)
        return 2
    try:
        analysis = analyse(conn, Path(args.db), progress=not args.no_progress, design=design)
    except sqlite3.DatabaseError as exc:
        print(f"wand-teleop report: cannot read {args.db}: {exc}", file=sys.stderr)
        return 2
    finally:
        conn.close()
    try:
        index = write_report(analysis, out)
    except OSError as exc:
        print(f"wand-teleop report: cannot write the report into {out}: {exc}", file=sys.stderr)
        return 2
    if analysis.mixed_settings:
        print(f"wand-teleop report: warning: {analysis.mixed_settings}", file=sys.stderr)
    print(f"report written to {index}")
    return 0
