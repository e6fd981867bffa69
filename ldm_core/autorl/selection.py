"""Which candidates train the reference runs of each env: the paper's top-N per environment, backfilled.

Paper l.302: the top-N candidates of a library's ranking train the reference policies of each of its envs. When
one of the library's top N cannot run on an env (its action space, say), the env would get fewer than N runs;
here the env takes the next compatible candidates of the ranking instead, so every env gets N compatible ones
(or all compatible candidates the ranking has, when fewer).

A candidate whose reference run on an env was dropped by the final-policy check (`ldm_core.autorl.curate`,
rule 3) is *rejected* there: its run stays planned (the dataset lists it, dropped, with the reason) and the env
takes the next compatible candidate in its place. `final_policy_rejection` reads those verdicts from the run
manifests in storage, so planning again after runs finish yields the replacement runs (both executors re-plan).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from ldm_core.autorl.final_policy import final_policy_failure
from ldm_core.data.manifests import RunManifest
from ldm_core.layout import manifest_key
from ldm_core.storage import Store


def per_env_candidates(
    order: Sequence[str],
    top_n: int,
    compatible: Callable[[str], bool],
    rejected: Callable[[str], bool] = lambda cid: False,
) -> list[str]:
    """The candidates to plan on one env, in ranking order: the first `top_n` compatible, non-rejected ones of
    `order`, plus the rejected compatible ones ranked above the last of those (their runs exist already).
    `rejected(cid)` is only asked about compatible candidates it reaches."""
    chosen: list[str] = []
    kept = 0
    for cid in order:
        if kept == top_n:
            break
        if compatible(cid):
            chosen.append(cid)
            kept += not rejected(cid)
    return chosen


def final_policy_rejection(store: Store, tolerance: float) -> Callable[[str], bool]:
    """run id → True when the run is finished and fails the final-policy check (its manifest says so)."""

    def rejected(run_id: str) -> bool:
        key = manifest_key(run_id)
        return (
            store.exists(key)
            and final_policy_failure(RunManifest.model_validate(store.get_json(key)), tolerance) is not None
        )

    return rejected
