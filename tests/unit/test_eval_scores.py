"""Normalisation, threshold curve, counts and IQM arithmetic on fixed numbers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import bootstrap

from ldm_core.evaluate import scores as sc


@pytest.mark.parametrize(
    "ret, poor, ref, expected",
    [
        (50.0, 10.0, 90.0, 0.5),
        (90.0, 10.0, 90.0, 1.0),
        (10.0, 10.0, 90.0, 0.0),
        (130.0, 10.0, 90.0, 1.5),
        (-10.0, 10.0, 90.0, -0.25),
        # negative returns (e.g. Pendulum): poor -1200, reference -200
        (-300.0, -1200.0, -200.0, 0.9),
        (-150.0, -1200.0, -200.0, 1.05),
    ],
)
def test_normalized_score(ret, poor, ref, expected):
    assert sc.normalized_score(ret, sc.Anchors(poor, ref)) == pytest.approx(expected)


def test_degenerate_anchors_give_none_not_a_division():
    a = sc.Anchors(-100.0, -100.0)
    assert a.degenerate
    assert sc.normalized_score(-50.0, a) is None
    assert sc.Anchors(500.0, 500.0 + 1e-5).degenerate  # relative tolerance
    assert not sc.Anchors(0.0, 0.01).degenerate


def test_choose_anchors_takes_best_reference_run():
    runs = [
        sc.AnchorRun("r-b", "C2", first10_mean=20.0, last10_mean=400.0),
        sc.AnchorRun("r-a", "C1", first10_mean=15.0, last10_mean=480.0),
        sc.AnchorRun("r-c", "C3", first10_mean=30.0, last10_mean=480.0),
    ]
    a = sc.choose_anchors(runs)
    assert (a.run_id, a.candidate, a.poor, a.reference) == ("r-a", "C1", 15.0, 480.0)  # tie → lowest id
    with pytest.raises(ValueError):
        sc.choose_anchors([])


def test_threshold_curve_and_counts():
    scores = [0.0, 0.5, 0.8, 0.8 - 1e-12, 1.0, 1.2, -0.3, None]
    curve = sc.threshold_curve(scores)
    assert len(curve) == 151
    assert curve[0] == 6  # 0.0 .. 1.2; the negative score and None are below / out
    assert curve[50] == 6 - 1  # 0.0 drops out
    assert curve[80] == 4  # 0.8, 0.8-eps (tolerance), 1.0, 1.2
    assert curve[100] == 2
    assert curve[120] == 1
    assert curve[121] == 0 and curve[150] == 0
    assert all(a >= b for a, b in zip(curve, curve[1:]))  # non-increasing
    assert sc.count_at_least(scores, 80) == 4
    assert sc.count_at_least(scores, 100) == 2


def test_iqm_matches_hand_computation():
    # 8 values: trim 2 each side → mean of the middle 4
    x = [10, 1, 2, 3, 4, 5, 6, -7]
    assert sc.iqm(x) == pytest.approx((2 + 3 + 4 + 5) / 4)
    # fewer than 4 values → plain mean
    assert sc.iqm([1.0, 2.0, 6.0]) == pytest.approx(3.0)
    with pytest.raises(ValueError):
        sc.iqm([])


def test_bootstrap_ci_is_seeded_and_brackets_the_iqm():
    rng = np.random.default_rng(3)
    x = rng.normal(0.9, 0.2, size=30)
    lo, hi = sc.bootstrap_ci(x, seed=7)
    assert (lo, hi) == sc.bootstrap_ci(x, seed=7)
    assert lo < sc.iqm(x) < hi
    assert hi - lo < 0.4
    assert sc.bootstrap_ci([0.5] * 5) == (0.5, 0.5)


def test_the_vectorised_bootstrap_gives_the_per_resample_ci():
    """One call over all resamples draws the same resamples as one call per resample: the same interval."""
    x = np.random.default_rng(3).normal(1.0, 0.5, 13)

    def per_resample(v):
        return sc.iqm(v)

    res = bootstrap(
        (x,), per_resample, n_resamples=500, method="percentile", vectorized=False, rng=np.random.default_rng(7)
    )
    assert sc.bootstrap_ci(x, n_boot=500, seed=7) == (res.confidence_interval.low, res.confidence_interval.high)


def test_summarize():
    s = sc.summarize([0.2, 0.85, 1.0, 1.1, None, 0.95], n_boot=200)
    assert (s.envs, s.scored, s.degenerate) == (6, 5, 1)
    assert s.counts == {80: 4, 100: 2}
    assert s.iqm == pytest.approx(np.mean([0.85, 0.95, 1.0]))
    assert s.iqm_ci[0] <= s.iqm <= s.iqm_ci[1]
    assert s.curve[80] == 4
    empty = sc.summarize([None])
    assert empty.iqm is None and empty.iqm_ci is None and empty.counts == {80: 0, 100: 0}
