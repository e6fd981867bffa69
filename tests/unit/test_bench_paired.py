"""The paired-rounds helper every ratio bench uses: order alternates, one ratio per pair, median headline."""

from __future__ import annotations

import pytest

from ldm_core.bench.paired import PairedRatio, paired_rounds


def test_pairs_alternate_order_and_ratio_per_pair() -> None:
    calls: list[str] = []
    a_values, b_values = iter([2.0, 3.0, 4.0, 9.0, 5.0]), iter([1.0, 1.0, 2.0, 3.0, 10.0])

    def a() -> float:
        calls.append("a")
        return next(a_values)

    def b() -> float:
        calls.append("b")
        return next(b_values)

    res = paired_rounds(a, b, pairs=5)
    assert "".join(calls) == "abbaabbaab"  # A first in even rounds, B first in odd ones
    assert res.ratios == [2.0, 3.0, 2.0, 3.0, 0.5]
    assert res.median == 2.0
    s = res.summary(offset=1.0)
    assert (s["median"], s["min"], s["max"], s["pairs"]) == (1.0, -0.5, 2.0, 5)
    assert len(s["loadavg_before"]) == 3 and len(s["loadavg_after"]) == 3


def test_load_common_to_a_pair_cancels() -> None:
    """Other load slows both halves of a pair alike (by 1× – 3× here): each side spreads 3×, the ratios don't."""
    slow = iter([1.0, 1.0, 3.0, 3.0, 1.5, 1.5, 2.5, 2.5, 1.2, 1.2])
    res = paired_rounds(lambda: 2.0 * next(slow), lambda: 1.0 * next(slow), pairs=5)
    assert max(res.a) / min(res.a) == pytest.approx(3.0) and max(res.b) / min(res.b) == pytest.approx(3.0)
    assert res.ratios == pytest.approx([2.0] * 5)


def test_bad_pairs_rejected() -> None:
    with pytest.raises(ValueError, match="pairs"):
        paired_rounds(lambda: 1.0, lambda: 1.0, pairs=0)
    assert PairedRatio(a=[1.0], b=[2.0]).ratios == [0.5]
