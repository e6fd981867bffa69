"""One reference-policy run: train, record every transition, relabel with the final policy, write shards.

Writes, in this order (the manifest last, so a run is complete iff its manifest exists):
`runs/<id>/stream-<k>/shard-<i>.parquet`, `runs/<id>/episode_returns.json`, `runs/<id>/final_policy_trace.npz`
(the steps of the final-policy evaluation, `ldm_core.evaluate.trace`), `runs/<id>/policy.zip` (the final SB3
policy), `runs/<id>/manifest.json`. Before the manifest, the final policy is evaluated exactly as it relabels
(deterministic `predict` on the raw observation, the library's wrappers) by the evaluation protocol's episodes
(`ldm_core.autorl.teacher`); that return goes into the manifest (`final_policy`) with the package versions, and
the same protocol with sampled actions (`final_policy_stochastic`: the policy the run ended with, not its mode).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import numpy as np

from ldm_core.autorl.ranking import first_fraction, last_fraction, welch_one_tailed
from ldm_core.autorl.versions import run_versions
from ldm_core.data.schema import RunManifest, RunStats
from ldm_core.data.shards import StreamWriter, load_manifest, manifest_key, run_prefix
from ldm_core.envs.spaces import action_layout, obs_layout
from ldm_core.errors import PermanentError
from ldm_core.layout import run_final_trace_key, run_returns_key, run_tensorboard_prefix
from ldm_core.specs.refpolicy import RefPolicyRunSpec
from ldm_core.storage import Store


class RunFailed(PermanentError, RuntimeError):
    """A reference run could not produce a usable result (the message says why)."""


def no_episode_message(library: str, env_id: str, budget: int, num_envs: int) -> str:
    """The one line a run that finished no episode ends with: which env, and the fix."""
    return (
        f"env {env_id} (library {library}): no episode finished within the budget of {budget:,} transitions "
        f"over {num_envs} sub-envs, so the run has no returns to rank or curate — the env likely has no "
        f"TimeLimit: set spec.maxEpisodeSteps on EnvLibrary {library} (or raise the budget)"
    )


def run_stats(returns: list[float], no_episode: str = "no episode finished within the budget") -> RunStats:
    """First/last-10% means and the one-tailed Welch test "last > first" of a run's episode returns
    (`no_episode`: the RunFailed message when there is none)."""
    if not returns:
        raise RunFailed(no_episode)
    first, last = first_fraction(returns), last_fraction(returns)
    t, p = welch_one_tailed(last, first)
    return RunStats(
        episodes=len(returns),
        first10_mean=float(np.mean(first)),
        last10_mean=float(np.mean(last)),
        improvement_t=None if np.isnan(t) else float(t),
        improvement_p=float(p),
    )


def run_reference(
    spec: RefPolicyRunSpec, store: Store, *, rows_per_shard: int | None = None, library: Any = None
) -> RunManifest:
    """Execute a RefPolicyRun into `store` (skipped when its manifest already exists) → its manifest.

    `library`: the resolved `EnvLibrary` of `spec.library` (default: looked up by name in the built-in catalog)."""
    from ldm_core.autorl.relabel import reference_of  # SB3 / torch: only where a run really trains
    from ldm_core.autorl.teacher import evaluate_and_trace, save_policy
    from ldm_core.autorl.trial import train
    from ldm_core.envs.libraries import get_library
    from ldm_core.envs.wire import space_to_json
    from ldm_core.evaluate.trace import to_bytes as trace_bytes

    run_id = spec.run_id
    if store.exists(manifest_key(run_id)):
        return load_manifest(store, run_id)
    # leftovers of an attempt killed before its manifest; safe: only the holder of the run's lease gets here
    # (`worker.run_unit` runs every unit under one, ldm_core.leases), so nobody else is writing this prefix
    store.clear(run_prefix(run_id))  # a killed writer's temporary files too
    tb = store.sub(run_tensorboard_prefix(run_id)) if spec.tensorboard else None
    model, recorder = train(
        library or spec.library,
        spec.envId,
        spec.candidate,
        spec.seed,
        spec.budget,
        spec.numEnvs,
        keep=True,
        tensorboard_to=tb,
    )
    try:
        stats = run_stats(
            recorder.episode_returns, no_episode_message(spec.library, spec.envId, spec.budget, spec.numEnvs)
        )
        obs_space, act_space = recorder.observation_space, recorder.action_space
        olay, alay = obs_layout(obs_space), action_layout(act_space)
        extra = {} if rows_per_shard is None else {"rows_per_shard": rows_per_shard}
        writers = [StreamWriter(store, run_id, i, olay.dims, alay.dims, **extra) for i in range(recorder.num_envs)]
        for i, arrays in recorder.streams(reference_of(model)):
            writers[i].append(arrays)
        streams = [w.close() for w in writers]
    finally:
        recorder.close()
    returns_key = run_returns_key(run_id)
    store.put_json(returns_key, {"returns": recorder.episode_returns, "envs": recorder.episode_envs})
    final, traces = evaluate_and_trace(model, library or spec.library, spec.envId)
    trace_key = run_final_trace_key(run_id)
    store.put_bytes(trace_key, trace_bytes(traces))
    final = final.model_copy(update={"trace_key": trace_key})
    sampled, _ = evaluate_and_trace(model, library or spec.library, spec.envId, deterministic=False)
    policy_key = save_policy(model, store, run_id)
    manifest = RunManifest(
        run_id=run_id,
        library=spec.library,
        env_id=spec.envId,
        candidate=spec.candidate,
        seed=spec.seed,
        budget=spec.budget,
        num_envs=spec.numEnvs,
        observation_space=space_to_json(obs_space),
        action_space=space_to_json(act_space),
        obs_layout=olay.to_json(),
        action_layout=alay.to_json(),
        transitions=sum(s.transitions for s in streams),
        streams=streams,
        stats=stats,
        episode_returns_key=returns_key,
        created=datetime.now(UTC).isoformat(),
        final_policy=final,
        final_policy_stochastic=sampled,
        policy_key=policy_key,
        versions=run_versions(library or spec.library),
        learner_wrappers=[w.model_dump() for w in get_library(library or spec.library).spec.learnerWrappers],
    )
    # python-mode dump: layouts may hold infinite Box bounds, which JSON mode would turn into null
    store.put_json(manifest_key(run_id), manifest.model_dump())
    return manifest
