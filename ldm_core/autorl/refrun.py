"""One reference-policy run: train, record every transition, relabel with the final policy, write shards.

Writes, in this order (the manifest last, so a run is complete iff its manifest exists):
`runs/<id>/stream-<k>/shard-<i>.parquet`, `runs/<id>/episode_returns.json`, `runs/<id>/manifest.json`.
"""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np

from ldm_core.autorl.ranking import first_fraction, last_fraction, welch_one_tailed
from ldm_core.data.schema import RunManifest, RunStats
from ldm_core.data.shards import StreamWriter, load_manifest, manifest_key, run_prefix
from ldm_core.envs.spaces import action_layout, obs_layout
from ldm_core.specs.common import dns_slug, short_digest
from ldm_core.specs.refpolicy import RefPolicyRunSpec
from ldm_core.storage import Store


class RunFailed(RuntimeError):
    """A reference run could not produce a usable result (the message says why)."""


def ref_run_id(library: str, env_id: str, candidate: str, seed: int, budget: int, num_envs: int) -> str:
    """Deterministic, DNS-label-safe run id from (library, env, candidate, seed, budget, sub-env count)."""
    key = f"{library}|{env_id}|{candidate}|{seed}|{budget}|{num_envs}"
    return f"{dns_slug(f'{library}-{env_id}', 30)}-{candidate.lower()}-s{seed}-{short_digest(key, 10)}"


def run_stats(returns: list[float]) -> RunStats:
    """First/last-10% means and the one-tailed Welch test "last > first" of a run's episode returns."""
    if not returns:
        raise RunFailed("no episode completed within the budget: the run has no return statistics")
    first, last = first_fraction(returns), last_fraction(returns)
    t, p = welch_one_tailed(last, first)
    return RunStats(episodes=len(returns), first10_mean=float(np.mean(first)), last10_mean=float(np.mean(last)),
                    improvement_t=None if np.isnan(t) else float(t), improvement_p=float(p))


def run_reference(spec: RefPolicyRunSpec, store: Store, *, rows_per_shard: int | None = None) -> RunManifest:
    """Execute a RefPolicyRun into `store` (skipped when its manifest already exists) → its manifest."""
    from ldm_core.autorl.relabel import reference_of  # SB3 / torch: only where a run really trains
    from ldm_core.autorl.trial import train
    from ldm_core.envs.protocol import space_to_json

    run_id = ref_run_id(spec.library, spec.envId, spec.candidate, spec.seed, spec.budget, spec.numEnvs)
    if store.exists(manifest_key(run_id)):
        return load_manifest(store, run_id)
    for key in store.list(run_prefix(run_id)):  # leftovers of an attempt that was killed before its manifest
        store.delete(key)
    model, recorder = train(spec.candidate, spec.library, spec.envId, spec.budget, spec.numEnvs, spec.seed,
                            keep=True)
    try:
        stats = run_stats(recorder.episode_returns)
        obs_space, act_space = recorder.observation_space, recorder.action_space
        olay, alay = obs_layout(obs_space), action_layout(act_space)
        extra = {} if rows_per_shard is None else {"rows_per_shard": rows_per_shard}
        writers = [StreamWriter(store, run_id, i, olay.dims, alay.dims, **extra) for i in range(recorder.num_envs)]
        for i, arrays in recorder.streams(reference_of(model)):
            writers[i].append(arrays)
        streams = [w.close() for w in writers]
    finally:
        recorder.close()
    returns_key = f"{run_prefix(run_id)}episode_returns.json"
    store.put_json(returns_key, {"returns": recorder.episode_returns, "envs": recorder.episode_envs})
    manifest = RunManifest(
        run_id=run_id, library=spec.library, env_id=spec.envId, candidate=spec.candidate, seed=spec.seed,
        budget=spec.budget, num_envs=spec.numEnvs, observation_space=space_to_json(obs_space),
        action_space=space_to_json(act_space), obs_layout=olay.to_json(), action_layout=alay.to_json(),
        transitions=sum(s.transitions for s in streams), streams=streams, stats=stats,
        episode_returns_key=returns_key, created=datetime.now(timezone.utc).isoformat(),
    )
    # python-mode dump: layouts may hold infinite Box bounds, which JSON mode would turn into null
    store.put_json(manifest_key(run_id), manifest.model_dump())
    return manifest
