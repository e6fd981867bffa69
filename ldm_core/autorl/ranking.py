"""Pairwise one-tailed Welch t-tests: the project's one Welch implementation and the candidate ranking.

Ranking rule (paper, "Automated Reference-Policy Supervision"): on each env, candidate A earns one point
over candidate B when A's last-10%-of-episodes returns are significantly higher than B's (one-tailed Welch
t-test at level `alpha`). Points summed over the envs rank the candidates; the top N are selected. The
returns of several seeds of one (env, candidate) are pooled. A candidate without returns on an env (trial
failed or not compatible) takes part in no test on that env.

Ties in points are broken deterministically by, in order: the mean over envs of the candidate's min-max
normalised score on each env (0 = worst candidate there, 1 = best; envs it has no score on count 0), then the
candidate's number (C1 before C2).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import stats

from ldm_core import layout

if TYPE_CHECKING:
    from ldm_core.specs.sweep import CandidateSweep
    from ldm_core.storage import Store

LAST_FRACTION = 0.1


def welch_one_tailed(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """One-tailed Welch t-test of "mean(a) > mean(b)" → (t, p).

    Degenerate samples, where scipy would return NaN, are defined as:
    * either sample has fewer than 2 values: no evidence → (nan, 1.0);
    * identical samples (same values, any order): no difference → (0.0, 0.5);
    * both samples have zero variance (e.g. constant returns): the difference is certain →
      (inf, 0.0) when mean(a) > mean(b), (0.0, 0.5) when the means are equal, (-inf, 1.0) otherwise.
    Otherwise (including one zero-variance sample) it is `scipy.stats.ttest_ind(equal_var=False,
    alternative="greater")`. NaN or infinite inputs raise ValueError.
    """
    x = np.asarray(a, dtype=np.float64).ravel()
    y = np.asarray(b, dtype=np.float64).ravel()
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("welch_one_tailed: samples must be finite numbers")
    if x.size < 2 or y.size < 2:
        return math.nan, 1.0
    if x.size == y.size and np.array_equal(np.sort(x), np.sort(y)):
        return 0.0, 0.5
    if np.ptp(x) == 0 and np.ptp(y) == 0:
        if x[0] > y[0]:
            return math.inf, 0.0
        if x[0] == y[0]:
            return 0.0, 0.5
        return -math.inf, 1.0
    with warnings.catch_warnings():  # scipy warns on the variance of a constant sample; the result is exact
        warnings.simplefilter("ignore", RuntimeWarning)
        res = stats.ttest_ind(x, y, equal_var=False, alternative="greater")
    return float(res.statistic), float(res.pvalue)


def fraction_count(n: int, fraction: float = LAST_FRACTION) -> int:
    """How many of `n` episodes make up "the first/last 10%": ceil(fraction·n), at least 1 (0 if n == 0)."""
    return 0 if n <= 0 else max(1, math.ceil(fraction * n))


def first_fraction(returns: Sequence[float], fraction: float = LAST_FRACTION) -> list[float]:
    """The returns of the first 10% of episodes (in training order)."""
    return list(returns[: fraction_count(len(returns), fraction)])


def last_fraction(returns: Sequence[float], fraction: float = LAST_FRACTION) -> list[float]:
    """The returns of the last 10% of episodes (in training order)."""
    k = fraction_count(len(returns), fraction)
    return list(returns[len(returns) - k :]) if k else []


def candidate_number(cid: str) -> int:
    """'C12' → 12 (for deterministic ordering)."""
    return int(cid.lstrip("C"))


@dataclass
class Ranking:
    """Result of ranking candidates over a set of envs."""

    order: list[str]
    points: dict[str, int]
    pairwise: dict[str, dict[str, int]] = field(default_factory=dict)
    tiebreak: dict[str, float] = field(default_factory=dict)
    pvalues: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)

    def top(self, n: int) -> list[str]:
        """The n best candidates."""
        return self.order[:n]

    def to_json(self) -> dict:
        """JSON-able form (written into the sweep result)."""
        return {
            "order": self.order,
            "points": self.points,
            "pairwise": self.pairwise,
            "tiebreak": self.tiebreak,
            "pvalues": self.pvalues,
        }


def rank(samples: Mapping[str, Mapping[str, Sequence[float]]], alpha: float = 0.05) -> Ranking:
    """Rank candidates from `samples[env][candidate]` = that candidate's last-10% returns on env.

    `pairwise[A][B]` counts the envs on which A is significantly better than B; `points[A]` is its row sum.
    `pvalues[env][A][B]` is the one-tailed p-value of "A > B" on env.
    """
    candidates = sorted({c for per_env in samples.values() for c in per_env}, key=candidate_number)
    pairwise = {a: {b: 0 for b in candidates if b != a} for a in candidates}
    pvalues: dict[str, dict[str, dict[str, float]]] = {}
    norm_sum = {c: 0.0 for c in candidates}
    for env in sorted(samples):
        per_env = {c: list(v) for c, v in samples[env].items() if len(v) > 0}
        pvalues[env] = {a: {} for a in per_env}
        for a in per_env:
            for b in per_env:
                if a == b:
                    continue
                _, p = welch_one_tailed(per_env[a], per_env[b])
                pvalues[env][a][b] = p
                if p < alpha:
                    pairwise[a][b] += 1
        means = {c: float(np.mean(v)) for c, v in per_env.items()}
        if means:
            lo, hi = min(means.values()), max(means.values())
            for c, m in means.items():
                norm_sum[c] += (m - lo) / (hi - lo) if hi > lo else 1.0
    n_envs = max(len(samples), 1)
    tiebreak = {c: norm_sum[c] / n_envs for c in candidates}
    points = {a: sum(pairwise[a].values()) for a in candidates}
    order = sorted(candidates, key=lambda c: (-points[c], -tiebreak[c], candidate_number(c)))
    return Ranking(order=order, points=points, pairwise=pairwise, tiebreak=tiebreak, pvalues=pvalues)


def sweep_result(
    sweep: CandidateSweep,
    planned: Sequence[Mapping[str, Any]],
    store: Store,
    incompatible: Sequence[Mapping[str, str]] = (),
    errors: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Collect a sweep's finished trials from storage and rank them → the sweep result (what `result.json`
    holds; the rank unit writes it). `planned`: the trials of the sweep's rank plan (`id`, `env_id`,
    `candidate`; `ldm_core.pipeline.units.rank_plan`). A failed trial is listed by its failure record
    (`errors[id]` gives the reason where the record has none, e.g. retries ran out without one)."""
    name = sweep.metadata.name
    trials, failed = [], []
    samples: dict[str, dict[str, list[float]]] = {}
    for u in planned:
        key, failure_key = layout.trial_key(name, u["id"]), layout.trial_failure_key(name, u["id"])
        if store.exists(key):
            r = store.get_json(key)
            trials.append(
                {k: r[k] for k in ("id", "env_id", "candidate", "seed", "score", "transitions", "wall_s")}
                | {"episodes": len(r["returns"])}
            )
            samples.setdefault(u["env_id"], {}).setdefault(u["candidate"], []).extend(r["last10"])
        elif store.exists(failure_key):
            failed.append(store.get_json(failure_key))
        else:
            failed.append({"id": u["id"], "env_id": u["env_id"], "candidate": u["candidate"], "error": "not run"})
    for record in failed:
        record.setdefault("error", (errors or {}).get(record.get("id", ""), "failed"))
    ranking = rank(samples, sweep.spec.alpha)
    return {
        "sweep": sweep.metadata.name,
        "library": sweep.spec.library,
        "envs": sorted({u["env_id"] for u in planned}),
        "alpha": sweep.spec.alpha,
        "topN": sweep.spec.topN,
        "trials": trials,
        "failed": failed,
        "incompatible": [dict(i) for i in incompatible],
        "ranking": ranking.to_json(),
        "selection": ranking.top(sweep.spec.topN),
        "complete": not failed,
    }
