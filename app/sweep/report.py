"""The sweep report: time per target, overshoot and coordination against each varied parameter,
with 95 % confidence intervals, as one self-contained HTML page (figures embedded as PNG).

Each combination's participants are analysed as a study of their own
(:func:`app.analysis.report.analyse` on their trials only). Per participant and condition
(mode): the median time per target over every target reached, the median overshoot in
translation and rotation (% of the initial distance and angle), and the side of the desired
effector's coordination curve (mean of rotation - position error along it: > 0, the rotation
lags the translation). The page shows, per combination and condition, the mean over
participants with a 95 % t interval (participants are the unit: every combination has the same
simulated people, from the same seeds).

Against one varied key, the curves are one per condition and value of the other keys when those
make at most :data:`MAX_LINES_PER_CONDITION` combinations; otherwise each participant's values
are first averaged over the other keys (a marginal mean, still one value per participant).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import sqlite3
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from app.analysis.data import load_trials, open_study
from app.analysis.metrics import coordination_side
from app.analysis.report import analyse, exclusion_note, select_trials

#: More combinations of the other keys than this and a curve is their marginal mean.
MAX_LINES_PER_CONDITION = 4
METRICS = {
    "time_s": "time per target (s)",
    "overshoot_position_pct": "overshoot, translation (% of distance)",
    "overshoot_angle_pct": "overshoot, rotation (% of angle)",
    "coordination_side": "coordination: mean(rotation - position)",
}
SWEEP_KEY = "sweep"
#: A session parameter's unit, from its name's ending.
_UNITS = (("_m", "m"), ("_s", "s"), ("_deg", "deg"), ("_hz", "Hz"), ("_m_s", "m/s"))


#: Units the name does not end with (serve's flags give the same).
_NAMED_UNITS = {"velocity_gain": "1/s", "velocity_rotation_gain": "1/s"}


def axis_label(key: str) -> str:
    """A varied key as people read it: ``wand_length`` -> ``wand length (m)``, ``dwell`` ->
    ``dwell (s)`` (the session parameter it names, as the design resolves it)."""
    from app.experiment.design import DesignError, resolve_parameter

    try:
        name = resolve_parameter(key)
    except DesignError:  # targets: a name, no unit
        name = key
    if name in _NAMED_UNITS:
        return f"{name.replace('_', ' ')} ({_NAMED_UNITS[name]})"
    for suffix, unit in sorted(_UNITS, key=lambda u: -len(u[0])):
        if name.endswith(suffix):
            return f"{name[: -len(suffix)].replace('_', ' ')} ({unit})"
    return name.replace("_", " ")


def report_path(db: Path) -> Path:
    """Where the sweep report of ``db`` goes: beside it, ``<stem>-report.html``."""
    return db.with_name(f"{db.stem}-report.html")


def combinations_of(conn: sqlite3.Connection) -> dict[int, dict[str, Any]]:
    """combination number -> {"values": {key: value}, "varied": [...], "labels": [...]}."""
    out: dict[int, dict[str, Any]] = {}
    rows = conn.execute(
        "SELECT p.label, s.config_json FROM sessions s JOIN participants p "
        "ON p.id = s.participant_id ORDER BY s.id"
    ).fetchall()
    for label, text in rows:
        sweep = (json.loads(text) if text else {}).get(SWEEP_KEY)
        if not isinstance(sweep, dict):
            continue
        entry = out.setdefault(
            int(sweep["combination"]),
            {"values": sweep["values"], "varied": list(sweep["varied"]), "labels": []},
        )
        if label not in entry["labels"]:
            entry["labels"].append(label)
    return dict(sorted(out.items()))


def participant_metrics(db: Path, progress: bool = False) -> pd.DataFrame:
    """One row per (combination, participant, mode): the varied values and the four metrics."""
    conn = open_study(db)
    try:
        combos = combinations_of(conn)
        if not combos:
            raise ValueError(f"{db} holds no sweep (no session has a 'sweep' entry)")
        rows: list[dict[str, Any]] = []
        for number, combo in combos.items():
            analysis = analyse(conn, db, progress=progress, participants_only=combo["labels"])
            t = analysis.targets
            for (label, mode), sel in t.groupby(["participant", "mode"]) if len(t) else []:
                row: dict[str, Any] = {
                    "combination": number,
                    **combo["values"],
                    "participant": label.split("-", 1)[-1],
                    "mode": mode,
                    "condition": analysis.condition_labels.get(mode, mode),
                }
                reached = sel[sel["reached"]]
                for column in ("time_s", "overshoot_position_pct", "overshoot_angle_pct"):
                    values = reached[column].to_numpy(dtype=np.float64)
                    values = values[np.isfinite(values)]
                    row[column] = float(np.median(values)) if len(values) else math.nan
                curve = analysis.coordination["des"].get(mode, {}).get(label)
                row["coordination_side"] = (
                    coordination_side(curve) if curve is not None else math.nan
                )
                rows.append(row)
    finally:
        conn.close()
    frame = pd.DataFrame(rows)
    frame.attrs["varied"] = next(iter(combos.values()))["varied"]
    return frame


def mean_ci(values: np.ndarray) -> tuple[int, float, float, float]:
    """(n, mean, lower, upper) of the 95 % t interval of the mean; NaN bounds below n = 2."""
    from scipy import stats

    values = values[np.isfinite(values)]
    n = len(values)
    if n == 0:
        return 0, math.nan, math.nan, math.nan
    mean = float(np.mean(values))
    if n < 2:
        return n, mean, math.nan, math.nan
    half = float(stats.t.ppf(0.975, n - 1) * np.std(values, ddof=1) / math.sqrt(n))
    return n, mean, mean - half, mean + half


def summary(frame: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Mean and 95 % interval of every metric over participants, per ``by`` group."""
    rows = []
    for keys, sel in frame.groupby(by, sort=False):
        keys = keys if isinstance(keys, tuple) else (keys,)
        for metric in METRICS:
            n, mean, lo, hi = mean_ci(sel[metric].to_numpy(dtype=np.float64))
            rows.append(
                {**dict(zip(by, keys, strict=True)), "metric": metric, "n": n, "mean": mean,
                 "ci95_low": lo, "ci95_high": hi}
            )  # fmt: skip
    return pd.DataFrame(rows)


def against(frame: pd.DataFrame, key: str) -> tuple[pd.DataFrame, list[str]]:
    """The summary against ``key``: its groups and the columns naming a curve."""
    varied: list[str] = list(frame.attrs.get("varied", []))
    others = [k for k in varied if k != key]
    n_other = frame[others].drop_duplicates().shape[0] if others else 1
    if n_other <= MAX_LINES_PER_CONDITION:
        curve = ["condition", *others]
        return summary(frame, [key, *curve]), curve
    marginal = frame.groupby([key, "condition", "participant"], sort=False, as_index=False)[
        list(METRICS)
    ].mean()
    return summary(marginal, [key, "condition"]), ["condition"]


def _figure(table: pd.DataFrame, key: str, curve: list[str]) -> str:
    """The four metrics against ``key`` as a base64 PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = list(dict.fromkeys(table[key]))
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.6))
    for ax, (metric, title) in zip(axes, METRICS.items(), strict=True):
        rows = table[table["metric"] == metric]
        for name, sel in rows.groupby(curve, sort=False):
            name = name if isinstance(name, tuple) else (name,)
            xs = (
                sel[key].to_numpy(dtype=np.float64)
                if numeric
                else np.array([values.index(v) for v in sel[key]], dtype=np.float64)
            )
            mean = sel["mean"].to_numpy(dtype=np.float64)
            err = np.vstack([mean - sel["ci95_low"].to_numpy(np.float64), sel["ci95_high"] - mean])
            label = ", ".join(str(v) for v in name)
            ax.errorbar(xs, mean, yerr=np.nan_to_num(err), marker="o", capsize=3, label=label)
        if not numeric:
            ax.set_xticks(range(len(values)), [str(v) for v in values])
        ax.set_xlabel(axis_label(key))
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _table_html(frame: pd.DataFrame) -> str:
    def cell(value: Any) -> str:
        if isinstance(value, float):
            return "" if math.isnan(value) else f"{value:.4g}"
        return html.escape(str(value))

    if "metric" in frame.columns:  # the metrics' names as the figures' titles give them
        frame = frame.assign(metric=[METRICS.get(m, m) for m in frame["metric"]])
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in frame.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>"
        for row in frame.itertuples(index=False)
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def write_sweep_report(
    db: Path,
    out: Path | None = None,
    progress: bool = False,
    failures: Sequence[str] = (),
) -> Path:
    """Write the sweep report of ``db`` (default: :func:`report_path`); its path.

    ``failures``: the simulated participants that failed and are not in ``db`` (their messages),
    listed at the top."""
    frame = participant_metrics(db, progress=progress)
    out = report_path(db) if out is None else out
    varied: list[str] = list(frame.attrs["varied"])
    conn = open_study(db)
    try:
        combos = combinations_of(conn)
        combo_of = {label: n for n, combo in combos.items() for label in combo["labels"]}
        # The report's rule (analyse): protocol trials that ran to completion; the rest listed.
        selection = select_trials(conn, load_trials(conn))
        analysed = {t.trial_id for t in selection.analysed}
        excluded = selection.excluded
        per_combo: dict[int, list[int]] = defaultdict(lambda: [0, 0])
        for trial_id, label, hit in conn.execute(
            "SELECT tr.id, p.label, tg.t_reached IS NOT NULL FROM targets tg "
            "JOIN trials tr ON tr.id = tg.trial_id JOIN sessions s ON s.id = tr.session_id "
            "JOIN participants p ON p.id = s.participant_id"
        ):
            if int(trial_id) not in analysed:
                continue
            number = combo_of.get(str(label), 0)
            per_combo[number][0] += int(hit)
            per_combo[number][1] += 1
        design = conn.execute(
            "SELECT design_sha256 FROM sessions WHERE design_sha256 IS NOT NULL LIMIT 1"
        ).fetchone()
    finally:
        conn.close()
    combo_rows = pd.DataFrame(
        [
            {
                "combination": number,
                **{k: combo["values"][k] for k in varied},
                "participants": len(combo["labels"]),
                "targets reached": f"{per_combo[number][0]}/{per_combo[number][1]}",
            }
            for number, combo in combos.items()
        ]
    )
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>wand-teleop sweep</title>",
        f"<style>{_CSS}</style></head><body><h1>wand-teleop sweep report</h1>",
        "<p class='note'><b>Simulated data.</b> Every participant of a sweep is simulated "
        "(app.experiment.participant); differences show what the model predicts, not people.</p>",
        *(
            [
                f"<div class='failed'><b>{len(failures)} simulated participant(s) failed and "
                "are left out</b> (their combinations have fewer participants):<ul>"
                + "".join(f"<li>{html.escape(m)}</li>" for m in failures)
                + "</ul></div>"
            ]
            if failures
            else []
        ),
        f"<p>Database <code>{html.escape(str(db))}</code>; design SHA-256 "
        f"<code>{html.escape(design[0] if design else 'none stored')}</code>; varied: "
        f"{html.escape(', '.join(varied))}; {len(combos)} combinations.</p>",
        *(
            [
                f"<p class='note'>{html.escape(note)}</p>",
                "<h2>Trials left out</h2>",
                _table_html(excluded),
            ]
            if (note := exclusion_note(excluded)) is not None
            else []
        ),
        "<h2>Combinations</h2>",
        _table_html(combo_rows),
        "<p>Per participant and condition: the median over targets reached; shown: the mean "
        "over participants and its 95 % t interval (bars).</p>",
    ]
    for key in varied:
        table, curve = against(frame, key)
        parts += [
            f"<h2>Against {html.escape(axis_label(key))}</h2>",
            f"<img alt='metrics against {html.escape(key)}' "
            f"src='data:image/png;base64,{_figure(table, key, curve)}'>",
            "<details><summary>table</summary>",
            _table_html(table),
            "</details>",
        ]
    parts += [
        "<h2>Every combination</h2>",
        _table_html(summary(frame, ["combination", *varied, "condition"])),
        "</body></html>",
    ]
    out.write_text("\n".join(parts), encoding="utf-8")
    return out


_CSS = (
    "body{font-family:sans-serif;margin:2em;max-width:1400px}"
    "table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}"
    "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
    ".note{background:#fff4d6;padding:0.5em}img{max-width:100%}"
    ".failed{background:#fde2e2;border:1px solid #c00;padding:0.5em}"
)
