"""Questionnaire statistics: Shapiro-Wilk per group and paired Wilcoxon signed-rank tests.

The paper's four conditions (mode x feedback) per question, or a design's. Each participant
answers once per condition, so the comparisons are paired by participant: for every pair of
conditions, the participants who answered both enter a two-sided Wilcoxon signed-rank test
(``scipy.stats.wilcoxon``, ``zero_method="wilcox"``: zero differences are dropped). The exact
null distribution is used when there are no ties and no zero differences, the normal
approximation otherwise. Situations where a test cannot be computed give NaN and a note, never
an exception.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pandas as pd
from scipy import stats

from app.analysis.data import QUESTIONS

FloatArray = npt.NDArray[np.float64]

#: (mode, feedback) in the order of the p-value matrices' rows and columns.
CONDITIONS: tuple[tuple[str, bool], ...] = (
    ("direct", True),
    ("direct", False),
    ("wand", True),
    ("wand", False),
)
#: Fewest participants for a Shapiro-Wilk or a Wilcoxon test (scipy's Shapiro-Wilk minimum).
MIN_PARTICIPANTS = 3
#: Largest number of paired differences for which the exact Wilcoxon distribution is used.
EXACT_MAX_N = 50
TEST_NAME = (
    "two-sided paired Wilcoxon signed-rank test (scipy.stats.wilcoxon, zero_method='wilcox')"
)

QUESTION_TEXT = {
    "q1": "physical effort required",
    "q2": "cognitive effort required",
    "q3": "feeling of control of the arm",
    "q4": "intuitiveness",
    "q5": "robot felt as an extension of oneself",
    "q6": "global score",
}


def condition_label(mode: str, feedback: bool, name: str | None = None) -> str:
    """Human-readable condition name, e.g. ``"Wand, no feedback"`` (``name``: the design's
    label of the mode, instead of the mode's name capitalised)."""
    return f"{name or mode.capitalize()}, {'feedback' if feedback else 'no feedback'}"


class TestResult(NamedTuple):
    """A statistic, its p-value (NaN when not computable), the sample size and a note."""

    statistic: float
    p_value: float
    n: int
    note: str


def shapiro(values: FloatArray) -> TestResult:
    """Shapiro-Wilk normality test of one group (NaN with a note when undefined)."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < MIN_PARTICIPANTS:
        return TestResult(
            math.nan, math.nan, len(x), f"too few answers (n={len(x)}, need {MIN_PARTICIPANTS})"
        )
    if np.ptp(x) == 0:
        return TestResult(math.nan, math.nan, len(x), "all answers equal: normality undefined")
    result = stats.shapiro(x)
    # With 3 answers scipy's p is exact and falls to 0 for two equal answers and a third apart
    # (W = 0.75, its least): printed as is, it reads as a bug.
    least = len(x) == 3 and float(result.pvalue) < 1e-6
    note = "n = 3, two answers equal: W = 0.75 is the least W, whose exact p is 0" if least else ""
    return TestResult(float(result.statistic), float(result.pvalue), len(x), note)


def wilcoxon_paired(x: FloatArray, y: FloatArray) -> TestResult:
    """Two-sided paired Wilcoxon signed-rank test of ``x`` against ``y`` (pairs with NaN dropped).

    ``n`` is the number of complete pairs. Exact p-value without ties or zero differences (up to
    ``EXACT_MAX_N`` pairs), normal approximation otherwise (noted). NaN with a note when fewer
    than ``MIN_PARTICIPANTS`` pairs, or fewer non-zero differences (the ones the test ranks),
    or when every difference is zero.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    n = len(d)
    if n < MIN_PARTICIPANTS:
        return TestResult(
            math.nan, math.nan, n, f"too few paired participants (n={n}, need {MIN_PARTICIPANTS})"
        )
    nonzero = d[d != 0]
    if len(nonzero) == 0:
        return TestResult(math.nan, math.nan, n, "all paired differences are zero: no test")
    if len(nonzero) < MIN_PARTICIPANTS:
        # The test ranks the non-zero differences only: with one or two its p says nothing
        # (one gave p = 0.317 from the normal approximation).
        return TestResult(
            math.nan,
            math.nan,
            n,
            f"too few non-zero paired differences ({len(nonzero)} of {n} pairs, need "
            f"{MIN_PARTICIPANTS})",
        )
    ties = len(np.unique(np.abs(nonzero))) < len(nonzero)
    zeros = len(nonzero) < n
    notes = []
    if zeros:
        notes.append(f"{n - len(nonzero)} zero difference(s) dropped")
    if ties:
        notes.append("tied differences")
    method = "exact" if not (ties or zeros) and len(nonzero) <= EXACT_MAX_N else "approx"
    if method == "approx":
        notes.append("normal approximation")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = stats.wilcoxon(x[ok], y[ok], zero_method="wilcox", method=method)
    return TestResult(float(result.statistic), float(result.pvalue), n, "; ".join(notes))


class QuestionnaireStats(NamedTuple):
    """Statistics of every question.

    ``normality``: one row per (question, condition) with n, W, p, note. ``pvalues[q]``: square
    matrix in the conditions' order (:data:`CONDITIONS` by default; NaN on the diagonal and
    where no test was possible).
    ``pairs``: one row per (question, condition a, condition b) with n, statistic, p, note.
    ``notes``: report-level notes (e.g. no questionnaires at all).
    """

    normality: pd.DataFrame
    pvalues: dict[str, FloatArray]
    pairs: pd.DataFrame
    notes: list[str]


def _paired_table(
    answers: pd.DataFrame, question: str, conditions: Sequence[tuple[str, bool]]
) -> pd.DataFrame:
    """participant x condition table of one question's answers (NaN where not answered)."""
    table = answers.pivot_table(
        index="participant", columns=["mode", "feedback"], values=question, aggfunc="first"
    )
    return table.reindex(
        columns=pd.MultiIndex.from_tuples(list(conditions), names=["mode", "feedback"])
    )


def questionnaire_stats(
    answers: pd.DataFrame,
    conditions: Sequence[tuple[str, bool]] = CONDITIONS,
    names: Mapping[str, str] | None = None,
) -> QuestionnaireStats:
    """Shapiro-Wilk per group and pairwise Wilcoxon p-values per question.

    ``answers`` has columns participant, mode, feedback, q1..q6 (as
    :func:`app.analysis.data.load_questionnaires` returns); ``conditions`` the (mode, feedback)
    pairs compared, in the matrices' order (the paper's four by default); ``names`` the design's
    label of each mode.
    """
    conds = tuple(conditions)

    def label(mode: str, feedback: bool) -> str:
        return condition_label(mode, feedback, (names or {}).get(mode))

    notes: list[str] = []
    normality_rows: list[dict[str, object]] = []
    pair_rows: list[dict[str, object]] = []
    pvalues: dict[str, FloatArray] = {}
    if answers.empty:
        notes.append("no questionnaires in the database: no statistics")
    n_participants = answers["participant"].nunique() if not answers.empty else 0
    if 0 < n_participants < MIN_PARTICIPANTS:
        notes.append(
            f"only {n_participants} participant(s) answered: tests need at least "
            f"{MIN_PARTICIPANTS}, so their p-values are not computed"
        )
    for question in QUESTIONS:
        matrix = np.full((len(conds), len(conds)), math.nan)
        if not answers.empty:
            table = _paired_table(answers, question, conds)
            columns = [table[c].to_numpy(dtype=np.float64) for c in conds]
            for (mode, feedback), values in zip(conds, columns, strict=True):
                res = shapiro(values)
                normality_rows.append(
                    {
                        "question": question,
                        "condition": label(mode, feedback),
                        "n": res.n,
                        "W": res.statistic,
                        "p": res.p_value,
                        "note": res.note,
                    }
                )
            for i in range(len(conds)):
                for j in range(i + 1, len(conds)):
                    res = wilcoxon_paired(columns[i], columns[j])
                    matrix[i, j] = matrix[j, i] = res.p_value
                    pair_rows.append(
                        {
                            "question": question,
                            "condition_a": label(*conds[i]),
                            "condition_b": label(*conds[j]),
                            "n": res.n,
                            "statistic": res.statistic,
                            "p": res.p_value,
                            "note": res.note,
                        }
                    )
        pvalues[question] = matrix
    return QuestionnaireStats(
        pd.DataFrame(normality_rows, columns=["question", "condition", "n", "W", "p", "note"]),
        pvalues,
        pd.DataFrame(
            pair_rows,
            columns=["question", "condition_a", "condition_b", "n", "statistic", "p", "note"],
        ),
        notes,
    )
