"""Welch test and candidate ranking against hand-computed scipy results on fixed return samples."""

import math

import numpy as np
import pytest
from scipy import stats

from ldm_core.autorl.ranking import first_fraction, fraction_count, last_fraction, rank, welch_one_tailed

A = [10.0, 12.0, 11.0, 13.0, 12.5]
B = [5.0, 6.0, 5.5, 7.0, 6.5]
C = [10.5, 11.5, 12.0, 11.0, 13.5]  # not significantly different from A


def scipy_p(a, b):
    return stats.ttest_ind(a, b, equal_var=False, alternative="greater").pvalue


def test_welch_matches_scipy():
    t, p = welch_one_tailed(A, B)
    ref = stats.ttest_ind(A, B, equal_var=False, alternative="greater")
    assert t == pytest.approx(ref.statistic) and p == pytest.approx(ref.pvalue)
    # hand computation of Welch's t for the same samples
    va, vb = np.var(A, ddof=1) / len(A), np.var(B, ddof=1) / len(B)
    assert t == pytest.approx((np.mean(A) - np.mean(B)) / math.sqrt(va + vb))
    assert welch_one_tailed(B, A)[1] == pytest.approx(1 - p)


@pytest.mark.parametrize(
    "a,b,expected",
    [
        ([1.0], [0.0, 1.0], (math.nan, 1.0)),
        ([], [], (math.nan, 1.0)),
        ([5.0, 5.0], [3.0, 3.0, 3.0], (math.inf, 0.0)),
        ([3.0, 3.0], [3.0, 3.0], (0.0, 0.5)),
        ([1.0, 1.0], [3.0, 3.0], (-math.inf, 1.0)),
    ],
)
def test_welch_degenerate(a, b, expected):
    t, p = welch_one_tailed(a, b)
    assert p == expected[1]
    assert (math.isnan(t) and math.isnan(expected[0])) or t == expected[0]


@pytest.mark.filterwarnings("ignore:Precision loss:RuntimeWarning")
def test_welch_identical_nonconstant_and_one_constant():
    assert welch_one_tailed(A, A) == pytest.approx((0.0, 0.5))
    t, p = welch_one_tailed(A, [1.0, 1.0, 1.0])
    assert p == pytest.approx(scipy_p(A, [1.0, 1.0, 1.0])) and p < 0.01


def test_welch_rejects_nan():
    with pytest.raises(ValueError):
        welch_one_tailed([1.0, math.nan], [1.0, 2.0])


def test_fractions():
    assert fraction_count(0) == 0 and fraction_count(5) == 1 and fraction_count(20) == 2 and fraction_count(21) == 3
    r = list(range(30))
    assert first_fraction(r) == [0, 1, 2] and last_fraction(r) == [27, 28, 29]


def test_rank_points_ties_and_nonsignificant():
    samples = {
        "env-a": {"C1": A, "C2": B, "C3": C},
        "env-b": {"C1": B, "C2": A, "C3": C},
    }
    alpha = 0.05
    r = rank(samples, alpha)
    # hand-computed point matrix from scipy p-values
    expected = {a: {b: 0 for b in ("C1", "C2", "C3") if b != a} for a in ("C1", "C2", "C3")}
    for per in samples.values():
        for a in per:
            for b in per:
                if a != b and scipy_p(per[a], per[b]) < alpha:
                    expected[a][b] += 1
    assert r.pairwise == expected
    # on env-a, A (C1) vs C (C3) is not significant either way: no point for anyone
    assert r.pvalues["env-a"]["C1"]["C3"] >= alpha and r.pvalues["env-a"]["C3"]["C1"] >= alpha
    assert r.pairwise["C1"]["C3"] == 0 and r.pairwise["C3"]["C1"] == 1
    assert r.points == {"C1": 1, "C2": 1, "C3": 2}
    assert r.order[0] == "C3"
    # C1 and C2 tie on points and on the normalised tie-break → candidate number decides
    assert r.tiebreak["C1"] == pytest.approx(r.tiebreak["C2"])
    assert r.order == ["C3", "C1", "C2"]
    assert r.pvalues["env-a"]["C1"]["C2"] == pytest.approx(scipy_p(A, B))
    assert r.top(2) == ["C3", "C1"]


def test_rank_tiebreak_by_normalised_score_and_missing_candidate():
    # no significant differences at all (n < 2 everywhere): ranked by normalised mean, C4 only on one env
    samples = {"e1": {"C8": [100.0], "C7": [50.0], "C4": [0.0]}, "e2": {"C8": [1.0], "C7": [3.0]}}
    r = rank(samples)
    assert all(v == 0 for v in r.points.values())
    assert r.tiebreak == pytest.approx({"C4": 0.0, "C7": (0.5 + 1.0) / 2, "C8": (1.0 + 0.0) / 2})
    assert r.order == ["C7", "C8", "C4"]


def test_rank_is_deterministic_under_input_order():
    s1 = {"x": {"C2": A, "C1": A}, "y": {"C1": B, "C2": B}}
    s2 = {"y": {"C2": B, "C1": B}, "x": {"C1": A, "C2": A}}
    assert rank(s1).to_json() == rank(s2).to_json()
    assert rank(s1).order == ["C1", "C2"]
