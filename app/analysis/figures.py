"""The report's figures, drawn with matplotlib's Agg backend and saved as PNG files.

Every figure carries its own title, axis labels with units and a legend, so it reads without
the report's text. Box plots are drawn with ``Axes.bxp`` from statistics computed here: the box
is the quartiles with the median line; the whiskers reach the furthest values within
``mean +- 1.96 sd`` (the paper's band where Tukey's rule has 1.5 IQR), so a whisker ends on a
measured value, never past the data (no negative time); values beyond are drawn as fliers.
Green boxes are trials with the desired-effector feedback, magenta boxes trials without.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
import pandas as pd
from matplotlib.patches import Patch

from app.analysis.metrics import BallisticProfile, CoordinationCurve, PhaseSplit, ProfileSummary

FloatArray = npt.NDArray[np.float64]

FEEDBACK_COLOUR = "#2ca02c"  # green: trials with feedback
NO_FEEDBACK_COLOUR = "#d62ad6"  # magenta: trials without
MODE_COLOURS = {
    "direct": "#d62728",
    "wand": "#1f77b4",
    "scaled": "#ff7f0e",
    "velocity": "#9467bd",
}
#: The paper's modes: what every figure draws when not told which conditions to draw.
MODES = ("direct", "wand")
DPI = 110


def mode_colour(mode: str) -> str:
    """The line colour of ``mode`` (grey for a mode without one)."""
    return MODE_COLOURS.get(mode, "#555555")


def _name(mode: str, labels: Mapping[str, str] | None) -> str:
    """What a figure calls a mode: its condition label, else the mode's name capitalised."""
    return (labels or {}).get(mode) or mode.capitalize()


def box_stats(values: FloatArray, label: str = "") -> dict[str, object] | None:
    """Statistics for ``Axes.bxp``: median, quartiles, whiskers, fliers.

    The whiskers end at the smallest and largest values within ``mean +- 1.96 sd`` (the
    paper's band), as Tukey's end at the furthest values within 1.5 IQR of the box: a whisker
    is a measured value, so it never reaches past the data (``mean - 1.96 sd`` is below zero
    for a skewed positive quantity such as a time). The values outside the band are fliers.
    None when there is no finite value.
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return None
    mean = float(x.mean())
    sd = float(x.std(ddof=1)) if len(x) > 1 else 0.0
    lo, hi = mean - 1.96 * sd, mean + 1.96 * sd
    q1, med, q3 = (float(v) for v in np.percentile(x, [25, 50, 75]))
    inside = x[(x >= lo) & (x <= hi)]
    # Never inside the box: a band narrower than the box (a few very skewed values) leaves the
    # whisker on the quartile.
    whislo = min(q1, float(inside.min())) if len(inside) else q1
    whishi = max(q3, float(inside.max())) if len(inside) else q3
    return {
        "label": label,
        "med": med,
        "q1": q1,
        "q3": q3,
        "whislo": whislo,
        "whishi": whishi,
        "mean": mean,
        "fliers": x[(x < lo) | (x > hi)],
    }


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _no_data(ax: plt.Axes, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="grey")


def trial_boxplots(
    targets: pd.DataFrame,
    column: str,
    ylabel: str,
    title: str,
    path: Path,
    modes: Sequence[str] = MODES,
    labels: Mapping[str, str] | None = None,
) -> Path:
    """Box plots of ``targets[column]`` per trial number, one panel per mode of ``modes`` (two
    a row), titled by ``labels`` (mode -> condition label).

    ``targets`` has columns mode, trial_number, feedback and ``column`` (one row per target).
    """
    n_rows = max(1, math.ceil(len(modes) / 2))
    n_cols = 1 if len(modes) == 1 else 2
    fig, grid = plt.subplots(
        n_rows, n_cols, figsize=(11, 0.6 + 3.6 * n_rows), sharey=True, squeeze=False
    )
    axes = list(grid.flat)
    for ax in axes[len(modes) :]:
        ax.set_visible(False)
    for ax, mode in zip(axes, modes, strict=False):
        rows = targets[targets["mode"] == mode] if len(targets) else targets
        stats_list: list[dict[str, object]] = []
        colours: list[str] = []
        positions: list[int] = []
        counts: list[int] = []
        for number in sorted(rows["trial_number"].unique()) if len(rows) else []:
            trial_rows = rows[rows["trial_number"] == number]
            values = trial_rows[column].to_numpy(dtype=np.float64)
            st = box_stats(values, str(number))
            if st is None:
                continue
            stats_list.append(st)
            counts.append(int(np.isfinite(values).sum()))
            feedback = bool(trial_rows["feedback"].iloc[0])
            colours.append(FEEDBACK_COLOUR if feedback else NO_FEEDBACK_COLOUR)
            positions.append(int(number))
        if stats_list:
            artists = ax.bxp(
                stats_list,
                positions=positions,
                patch_artist=True,
                showfliers=True,
                medianprops={"color": "black", "linewidth": 1.5},
                flierprops={"markersize": 3, "alpha": 0.5},
            )
            for patch, colour in zip(artists["boxes"], colours, strict=True):
                patch.set_facecolor(colour)
                patch.set_alpha(0.75)
            # Each box's number of targets under its trial number.
            ax.set_xticks(
                positions, [f"{p}\nn={n}" for p, n in zip(positions, counts, strict=True)]
            )
        else:
            _no_data(ax)
        ax.set_title(f"{_name(mode, labels)} mapping")
        ax.set_xlabel("trial number (n: targets in the box)")
        ax.grid(axis="y", alpha=0.3)
    for row in grid:
        row[0].set_ylabel(ylabel)
    fig.legend(
        handles=[
            Patch(facecolor=FEEDBACK_COLOUR, label="with feedback"),
            Patch(facecolor=NO_FEEDBACK_COLOUR, label="without feedback"),
        ],
        loc="upper right",
        fontsize=8,
    )
    fig.suptitle(
        f"{title}\n(box: quartiles and median; whiskers: furthest values within mean ± 1.96 sd)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 0.88, 1))
    return _save(fig, path)


def profile_figure(
    summaries: Mapping[str, ProfileSummary],
    splits: Mapping[str, PhaseSplit],
    mode: str,
    path: Path,
    label: str | None = None,
) -> Path:
    """Median normalised error and speed profiles with sd bands, phase split dotted.

    ``summaries`` and ``splits`` are keyed ``"position"`` and ``"angle"`` (desired effector).
    """
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for col, component in enumerate(("position", "angle")):
        summary = summaries[component]
        split = splits[component]
        for row, (median, sd, what) in enumerate(
            (
                (summary.error_median, summary.error_sd, "normalised error (1 → 0)"),
                (summary.speed_median, summary.speed_sd, "normalised speed"),
            )
        ):
            ax = axes[row, col]
            if summary.n_targets == 0:
                _no_data(ax)
            else:
                colour = mode_colour(mode)
                ax.plot(summary.grid, median, color=colour, linewidth=2, label="median")
                ax.fill_between(
                    summary.grid, median - sd, median + sd, color=colour, alpha=0.25, label="± sd"
                )
                if math.isfinite(split.time_fraction):
                    ax.axvline(
                        split.time_fraction,
                        color="black",
                        linestyle=":",
                        label=f"ballistic | adjustment ({split.time_fraction:.0%} time, "
                        f"{split.amplitude_fraction:.0%} amplitude)",
                    )
                # Once a column, where the error has fallen (the speed panel below has the same
                # lines and split; its legend covered the peak of its band).
                if row == 0:
                    ax.legend(fontsize=7, loc="upper right")
            ax.set_ylabel(what)
            ax.set_title(f"{component} ({summary.n_targets} targets)", fontsize=9)
            ax.grid(alpha=0.3)
        axes[1, col].set_xlabel("normalised time (target shown → reached)")
    fig.suptitle(
        f"{label or mode.capitalize()} mapping: desired effector, trials with feedback — median "
        "motion and speed profiles",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def ballistic_figure(
    profiles: Mapping[str, Mapping[str, BallisticProfile]],
    path: Path,
    modes: Sequence[str] = MODES,
    labels: Mapping[str, str] | None = None,
) -> Path:
    """The hand in the ballistic phase (trials with feedback), normalised in time and amplitude:
    median trajectories (left) and velocities (right), translation solid and rotation dashed,
    one colour per mode of ``modes``, interquartile bands."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharex=True)
    drawn = False
    for mode in modes:
        colour = mode_colour(mode)
        for component, style in (("position", "-"), ("angle", "--")):
            p = profiles.get(mode, {}).get(component)
            if p is None or p.n_targets == 0:
                continue
            drawn = True
            label = (
                f"{_name(mode, labels)} {'translation' if component == 'position' else 'rotation'}"
            )
            for ax, median, low, high in (
                (axes[0], p.error_median, p.error_q25, p.error_q75),
                (axes[1], p.speed_median, p.speed_q25, p.speed_q75),
            ):
                ax.plot(p.grid, median, color=colour, linestyle=style, linewidth=2, label=label)
                ax.fill_between(p.grid, low, high, color=colour, alpha=0.12)
    for ax in axes:
        if not drawn:
            _no_data(ax)
        ax.grid(alpha=0.3)
        ax.set_xlabel("normalised ballistic time (0 → 1)")
    axes[0].set_ylabel("normalised error (1 → 0)")
    axes[1].set_ylabel("normalised velocity")
    if drawn:
        axes[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(
        "Hand during the ballistic phase (trials with feedback): median trajectories (left) and "
        "velocities (right), bands: quartiles",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def coordination_figure(
    per_participant: Mapping[str, Mapping[str, CoordinationCurve]],
    medians: Mapping[str, CoordinationCurve],
    stream: str,
    path: Path,
    modes: Sequence[str] = MODES,
    labels: Mapping[str, str] | None = None,
) -> Path:
    """Ballistic-phase spatial coordination: rotation vs position normalised error.

    ``per_participant[mode][label]`` light curves, ``medians[mode]`` bold with black outline,
    and the ``y = x`` line, for each mode of ``modes``.
    """
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1, label="y = x")
    drawn = False
    for mode in modes:
        colour = mode_colour(mode)
        for curve in per_participant.get(mode, {}).values():
            if curve.n_targets:
                ax.plot(curve.position, curve.rotation, color=colour, alpha=0.25, linewidth=1)
                drawn = True
        median = medians.get(mode)
        if median is not None and median.n_targets:
            ax.plot(median.position, median.rotation, color="black", linewidth=4.5)
            ax.plot(
                median.position,
                median.rotation,
                color=colour,
                linewidth=2.5,
                label=f"{_name(mode, labels)}: median of participants",
            )
            drawn = True
    if not drawn:
        _no_data(ax)
    ax.set_xlim(-0.05, 1.05)
    ax.set_ylim(-0.05, 1.05)
    ax.set_aspect("equal")
    ax.set_xlabel("normalised position error (1 → 0)")
    ax.set_ylabel("normalised rotation error (1 → 0)")
    ax.set_title(
        f"{'Hand' if stream == 'hand' else 'Desired effector'} spatial coordination, ballistic "
        "phase\n(light: one participant; bold: median)",
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


def questionnaire_figure(
    answers: pd.DataFrame,
    conditions: Sequence[tuple[str, bool]],
    labels: Sequence[str],
    question_text: Mapping[str, str],
    path: Path,
) -> Path:
    """Answers (-3..3) per question and condition: box plots with the individual answers."""
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), sharey=True)
    rng = np.random.default_rng(0)  # jitter only, fixed so the figure is reproducible
    for ax, (question, text) in zip(axes.flat, question_text.items(), strict=True):
        stats_list, colours, positions = [], [], []
        for i, ((mode, feedback), label) in enumerate(zip(conditions, labels, strict=True)):
            if answers.empty:
                continue
            rows = answers[(answers["mode"] == mode) & (answers["feedback"] == feedback)]
            values = rows[question].to_numpy(dtype=np.float64)
            st = box_stats(values, label)
            if st is None:
                continue
            stats_list.append(st)
            colours.append(FEEDBACK_COLOUR if feedback else NO_FEEDBACK_COLOUR)
            positions.append(i + 1)
            ax.scatter(
                i + 1 + rng.uniform(-0.15, 0.15, len(values)),
                values,
                s=10,
                color="black",
                alpha=0.5,
                zorder=3,
            )
        if stats_list:
            artists = ax.bxp(
                stats_list,
                positions=positions,
                patch_artist=True,
                showfliers=False,
                medianprops={"color": "black"},
            )
            for patch, colour in zip(artists["boxes"], colours, strict=True):
                patch.set_facecolor(colour)
                patch.set_alpha(0.6)
        else:
            _no_data(ax, "no answers")
        ax.set_xticks(range(1, len(labels) + 1))
        ax.set_xticklabels([lbl.replace(", ", "\n") for lbl in labels], fontsize=8)
        ax.set_title(f"{question}: {text}", fontsize=9)
        ax.set_ylim(-3.5, 3.5)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("answer (-3 very little … 3 very much)")
    fig.suptitle(
        "Questionnaire answers per condition (box: quartiles and median; whiskers: furthest "
        "answers within mean ± 1.96 sd; dots: participants)",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def pvalue_figure(
    pvalues: Mapping[str, FloatArray],
    labels: Sequence[str],
    question_text: Mapping[str, str],
    test_name: str,
    path: Path,
) -> Path:
    """Heat maps of the pairwise p-value matrices (one row and column per condition of
    ``labels``), one per question, values written in."""
    crowded = len(labels) > 4  # a design's conditions: smaller numbers, labels turned
    fig, axes = plt.subplots(2, 3, figsize=(18, 13) if crowded else (15, 9.5))
    fig.subplots_adjust(left=0.07, right=0.85, wspace=0.5, hspace=0.35)
    short = [lbl.replace(", ", "\n") for lbl in labels]
    value_size = 5.5 if crowded else 8
    image = None
    for ax, (question, text) in zip(axes.flat, question_text.items(), strict=True):
        n = len(labels)
        matrix = np.asarray(pvalues.get(question, np.full((n, n), np.nan)))
        image = ax.imshow(
            np.where(np.isfinite(matrix), matrix, np.nan), vmin=0, vmax=1, cmap="viridis_r"
        )
        for i in range(matrix.shape[0]):
            for j in range(matrix.shape[1]):
                value = matrix[i, j]
                txt = "—" if i == j else ("n/a" if not np.isfinite(value) else f"{value:.3f}")
                bold = np.isfinite(value) and value < 0.05
                ax.text(
                    j,
                    i,
                    txt,
                    ha="center",
                    va="center",
                    fontsize=value_size,
                    fontweight="bold" if bold else "normal",
                    # viridis_r is light for small p and dark for large p.
                    color="white" if np.isfinite(value) and value > 0.5 else "black",
                )
        ax.set_xticks(range(len(short)))
        ax.set_xticklabels(short, fontsize=7, rotation=90 if crowded else 0)
        ax.set_yticks(range(len(short)))
        ax.set_yticklabels(short, fontsize=7)
        ax.set_title(f"{question}: {text}", fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.6, label="p-value (bold: p < 0.05)")
    fig.suptitle(f"Pairwise p-values: {test_name}", fontsize=10)
    return _save(fig, path)
