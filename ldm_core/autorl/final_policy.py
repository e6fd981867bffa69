"""Curation rule 3, the final-policy check (`ldm_core.autorl.curate`'s docstring states the rules): a run is
dropped when its final deterministic policy returns less than its own last-10% training return by more than
`tolerance` of the run's poor→reference span.

Light by design (pydantic manifests only, no pyarrow): the sweep planner asks it about finished reference runs
(`ldm_core.autorl.selection`) in the operator as well as in curation.
"""

from __future__ import annotations

from ldm_core.data.manifests import RunManifest

DEFAULT_FINAL_TOLERANCE = 0.25


def final_policy_threshold(first10: float, last10: float, tolerance: float = DEFAULT_FINAL_TOLERANCE) -> float:
    """The lowest final-policy return a run may have and still pass rule 3 (see the module docstring)."""
    span = abs(last10 - first10) or abs(last10)
    return last10 - tolerance * span


def final_policy_failure(m: RunManifest, tolerance: float = DEFAULT_FINAL_TOLERANCE) -> str | None:
    """Why run `m` fails rule 3 (both numbers in the sentence), None when it passes or has no evaluation."""
    if m.final_policy is None:
        return None
    threshold = final_policy_threshold(m.stats.first10_mean, m.stats.last10_mean, tolerance)
    if m.final_policy.mean >= threshold:
        return None
    return (
        f"final policy below its training (final-policy return {m.final_policy.mean:.4g} < {threshold:.4g} = "
        f"last-10% training return {m.stats.last10_mean:.4g} - {tolerance:g} x span to first-10% "
        f"{m.stats.first10_mean:.4g})"
    )
