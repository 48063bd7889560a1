"""Questionnaire statistics against scipy and hand-computed answers."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from app.analysis.stats import (
    CONDITIONS,
    questionnaire_stats,
    shapiro,
    wilcoxon_paired,
)


def test_wilcoxon_exact_p_of_five_positive_differences_is_two_over_thirty_two():
    # Every one of the 2^5 sign patterns is equally likely under H0; only "all +" and "all -"
    # are as extreme as the observed one: p = 2 / 32.
    x = np.array([3.0, 1.0, 2.0, 3.0, 2.0])
    y = np.array([2.0, -1.0, -1.0, -1.0, -3.0])  # differences 1, 2, 3, 4, 5
    result = wilcoxon_paired(x, y)
    assert result.p_value == pytest.approx(0.0625)
    assert result.n == 5 and result.note == ""
    assert result.p_value == pytest.approx(sps.wilcoxon(x, y, method="exact").pvalue)


def test_wilcoxon_with_ties_and_zeros_uses_the_normal_approximation_and_says_so():
    x = np.array([1, 2, 2, 3, 0, 1, 3, -1], dtype=float)
    y = np.array([0, 0, 0, 0, 0, -1, 0, 0], dtype=float)  # diffs 1,2,2,3,0,2,3,-1
    result = wilcoxon_paired(x, y)
    expected = sps.wilcoxon(x, y, zero_method="wilcox", method="approx")
    assert result.p_value == pytest.approx(expected.pvalue)
    assert result.statistic == pytest.approx(expected.statistic)
    assert "tied" in result.note and "zero difference" in result.note
    assert "normal approximation" in result.note


def test_wilcoxon_gives_a_note_instead_of_a_crash():
    same = np.array([1.0, 2.0, -3.0, 0.0])
    all_zero = wilcoxon_paired(same, same)
    assert math.isnan(all_zero.p_value) and "zero" in all_zero.note
    few = wilcoxon_paired(np.array([1.0, 2.0]), np.array([0.0, 0.0]))
    assert math.isnan(few.p_value) and "too few" in few.note
    # Pairs with a missing answer are dropped before counting.
    missing = wilcoxon_paired(np.array([1.0, np.nan, 2.0, 3.0]), np.array([0.0, 0.0, np.nan, 1.0]))
    assert missing.n == 2 and "too few" in missing.note
    # Three pairs, two of them equal: one non-zero difference is no test (it gave p = 0.317
    # from the normal approximation, shown beside "n = 3").
    one = wilcoxon_paired(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 4.0]))
    assert math.isnan(one.p_value) and one.n == 3
    assert one.note == "too few non-zero paired differences (1 of 3 pairs, need 3)"


def test_shapiro_matches_scipy_and_notes_undefined_cases():
    values = np.array([-3, -1, 0, 0, 1, 2, 3, 3, 2, -2], dtype=float)
    result = shapiro(values)
    expected = sps.shapiro(values)
    assert result.statistic == pytest.approx(expected.statistic)
    assert result.p_value == pytest.approx(expected.pvalue)
    assert "equal" in shapiro(np.full(6, 2.0)).note
    assert "too few" in shapiro(np.array([1.0, 2.0])).note
    # Three answers, two equal: p is (numerically) 0, said why beside it; otherwise no note.
    least = shapiro(np.array([1.0, 1.0, 2.0]))
    assert least.p_value < 1e-6 and least.note.startswith("n = 3, two answers equal")
    assert shapiro(np.array([0.0, 1.0, 3.0])).note == ""


def _answers(rng: np.random.Generator, n: int) -> pd.DataFrame:
    rows = []
    for p in range(n):
        for mode, feedback in CONDITIONS:
            shift = 2 if mode == "wand" else 0
            rows.append(
                {
                    "participant": f"P{p}",
                    "mode": mode,
                    "feedback": feedback,
                    **{
                        f"q{i}": int(np.clip(rng.integers(-3, 2) + shift, -3, 3))
                        for i in range(1, 7)
                    },
                }
            )
    return pd.DataFrame(rows)


def test_questionnaire_matrix_is_symmetric_and_each_entry_is_the_paired_test():
    answers = _answers(np.random.default_rng(0), 12)
    result = questionnaire_stats(answers)
    assert set(result.pvalues) == {f"q{i}" for i in range(1, 7)}
    for question, matrix in result.pvalues.items():
        assert matrix.shape == (4, 4)
        assert np.all(np.isnan(np.diag(matrix)))
        assert np.allclose(matrix, matrix.T, equal_nan=True)
        a, b = CONDITIONS[0], CONDITIONS[2]  # direct with feedback vs wand with feedback
        x = answers[(answers["mode"] == a[0]) & (answers["feedback"] == a[1])][question]
        y = answers[(answers["mode"] == b[0]) & (answers["feedback"] == b[1])][question]
        expected = wilcoxon_paired(x.to_numpy(float), y.to_numpy(float))
        assert matrix[0, 2] == pytest.approx(expected.p_value, nan_ok=True)
    assert len(result.normality) == 6 * 4
    assert len(result.pairs) == 6 * 6


def test_questionnaire_pairs_only_participants_who_answered_both_conditions():
    answers = _answers(np.random.default_rng(1), 6)
    # P0 never answered "wand, no feedback".
    answers = answers[
        ~((answers["participant"] == "P0") & (answers["mode"] == "wand") & ~answers["feedback"])
    ]
    result = questionnaire_stats(answers)
    pairs = result.pairs
    with_missing = pairs[pairs["condition_b"] == "Wand, no feedback"]
    assert set(with_missing["n"]) == {5}
    others = pairs[(pairs["condition_b"] != "Wand, no feedback")]
    assert set(others["n"]) == {6}


def test_questionnaire_stats_without_answers_or_with_too_few_participants_note_it():
    empty = pd.DataFrame(
        columns=["participant", "mode", "feedback", *[f"q{i}" for i in range(1, 7)]]
    )
    result = questionnaire_stats(empty)
    assert any("no questionnaires" in n for n in result.notes)
    assert all(np.all(np.isnan(m)) for m in result.pvalues.values())
    two = questionnaire_stats(_answers(np.random.default_rng(2), 2))
    assert any("only 2 participant" in n for n in two.notes)
    assert all(np.all(np.isnan(m)) for m in two.pvalues.values())
