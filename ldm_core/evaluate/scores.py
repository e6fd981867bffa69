"""Normalised scores, the performance-threshold curve, headline counts and IQM with a bootstrap CI.

Pure arithmetic over numbers; no env, model or storage here.

* **Anchors** of an env come from its reference-policy run: ``poor`` = mean training return of the run's
  first 10% of episodes, ``reference`` = mean of its last 10% (``RunStats.first10_mean`` / ``last10_mean``).
  With several included runs on one env (the top-N candidates), the anchors are those of the run with the
  **highest reference (last-10%) return** (ties: lowest run id). Reason: the dataset mixes every included run,
  so the strongest one is the bar the model has to clear to claim "reference performance"; picking the mean
  or the weakest would inflate the score. Poor and reference always come from the *same* run, so the score is
  measured against one consistent learning curve.
* **Normalised score** = (LDM mean return − poor) / (reference − poor).
* **Degenerate env**: when ``|reference − poor| <= DEGENERATE_TOL * max(1, |reference|, |poor|)`` the run
  shows no learning curve and the ratio is undefined. Such an env gets ``score = None``; it is listed in the
  report's notes and left out of the curve, the counts and the IQM (the report states how many were left out).
  Curation normally drops these runs already (no significant improvement), so this is a rare case.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import bootstrap, trim_mean

DEGENERATE_TOL = 1e-6
THRESHOLDS_PCT = tuple(range(0, 151))  # x axis of the threshold curve, in % of reference
HEADLINE_PCT = (80, 100)  # the paper's headline counts


@dataclass(frozen=True)
class Anchors:
    """Normalisation anchors of one env and the run they come from."""

    poor: float
    reference: float
    run_id: str = ""
    candidate: str = ""

    @property
    def degenerate(self) -> bool:
        """True when reference and poor are too close to normalise against."""
        scale = max(1.0, abs(self.reference), abs(self.poor))
        return abs(self.reference - self.poor) <= DEGENERATE_TOL * scale


@dataclass(frozen=True)
class AnchorRun:
    """What anchor selection needs of a run (a `DatasetRun` satisfies it)."""

    run_id: str
    candidate: str
    first10_mean: float
    last10_mean: float


def choose_anchors(runs: Iterable[AnchorRun]) -> Anchors:
    """Anchors of one env from its included runs: the run with the highest last-10% mean (ties: lowest run id)."""
    runs = list(runs)
    if not runs:
        raise ValueError("no reference run to take normalisation anchors from")
    best = min(runs, key=lambda r: (-float(r.last10_mean), r.run_id))
    return Anchors(float(best.first10_mean), float(best.last10_mean), best.run_id, best.candidate)


def normalized_score(mean_return: float, anchors: Anchors) -> float | None:
    """(return − poor) / (reference − poor); None for a degenerate env (see module docstring)."""
    if anchors.degenerate:
        return None
    return (float(mean_return) - anchors.poor) / (anchors.reference - anchors.poor)


def defined(scores: Iterable[float | None]) -> np.ndarray:
    """The non-None scores as a float array."""
    return np.asarray([s for s in scores if s is not None], dtype=np.float64)


def threshold_curve(scores: Iterable[float | None], thresholds_pct: Sequence[int] = THRESHOLDS_PCT) -> list[int]:
    """For each threshold x (in %), how many envs have a normalised score >= x/100."""
    s = defined(scores) * 100.0
    # A tiny tolerance so that a score of exactly 0.8 computed as 0.7999999999 still counts at 80%.
    return [int(np.sum(s >= x - 1e-9)) for x in thresholds_pct]


def count_at_least(scores: Iterable[float | None], pct: float) -> int:
    """How many envs reach at least `pct` % of reference."""
    return int(np.sum(defined(scores) * 100.0 >= pct - 1e-9))


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean after trimming 25% of the values from each end.

    Same definition as rliable (``scipy.stats.trim_mean(x, 0.25)``: ``int(0.25 n)`` values cut per side, so
    with fewer than 4 envs it is the plain mean).
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("IQM of no values")
    return float(trim_mean(x, 0.25))


def iqm_along(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """`iqm` of every slice along `axis` at once (the bootstrap's vectorised statistic: one call for all
    resamples instead of one Python call per resample)."""
    return np.asarray(trim_mean(values, 0.25, axis=axis))


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    stat=iqm_along,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap CI of `stat` over envs (`scipy.stats.bootstrap`, resampling envs with replacement),
    seeded for reproducibility; `stat(x, axis)` is vectorised (scipy draws the same resamples either way). A
    single env gives the degenerate interval (x, x)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap of no values")
    if x.size == 1:
        return float(x[0]), float(x[0])
    res = bootstrap(
        (x,),
        stat,
        n_resamples=n_boot,
        confidence_level=level,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


@dataclass(frozen=True)
class Summary:
    """Headline figures of one evaluation."""

    envs: int
    scored: int
    degenerate: int
    counts: dict[int, int]
    iqm: float | None
    iqm_ci: tuple[float, float] | None
    curve: list[int]


def summarize(scores: Sequence[float | None], n_boot: int = 2000, seed: int = 0) -> Summary:
    """Curve, counts at 80%/100%, IQM and its bootstrap 95% CI of a set of per-env scores."""
    s = defined(scores)
    has = s.size > 0
    return Summary(
        envs=len(scores),
        scored=int(s.size),
        degenerate=len(scores) - int(s.size),
        counts={p: count_at_least(s, p) for p in HEADLINE_PCT},
        iqm=iqm(s) if has else None,
        iqm_ci=bootstrap_ci(s, n_boot=n_boot, seed=seed) if has else None,
        curve=threshold_curve(s),
    )
