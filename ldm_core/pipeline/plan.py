"""Pure planning of a CandidateSweep: functions of (spec, env spaces, what is in storage) → the compatible
(env, candidate) pairs whose seeds are its trials, the pairs it skips, reference runs. The state machines
(`ldm_core.pipeline.machine`) call these for both executors; storage is the record of what is done (keys:
`ldm_core.layout`), so planning again after a crash yields exactly what is missing.

Light by design (the operator plans with it): env spaces are the probe catalog's JSON descriptions (compatibility:
`ldm_core.autorl.candidates`), and the ranking itself (scipy's Welch test) runs in the rank unit
(`ldm_core.autorl.ranking.sweep_result`), never here.
"""

from __future__ import annotations

import hashlib
import random
from collections.abc import Mapping, Sequence
from typing import Any

from ldm_core.autorl.candidates import CANDIDATES, get_candidate, incompatibility
from ldm_core.autorl.selection import final_policy_rejection, per_env_candidates
from ldm_core.specs.common import Metadata
from ldm_core.specs.refpolicy import RefPolicyRun, RefPolicyRunSpec
from ldm_core.specs.sweep import CandidateSweep
from ldm_core.storage import Store

SpaceDoc = dict[str, Any]  # a space's JSON description (ldm_core.envs.wire.spaces)
EnvSpaces = Mapping[str, tuple[SpaceDoc, SpaceDoc]]


def catalog_spaces(catalog: Mapping[str, Any]) -> dict[str, tuple[SpaceDoc, SpaceDoc]]:
    """env id → (observation space, action space) JSON descriptions of the usable envs of a probe catalog
    (`ldm_core.envs.probe`, `catalogs/<library>.json`; usable: both spaces fit the model's layout)."""
    return {
        r["id"]: (r["observation_space"], r["action_space"])
        for r in catalog["envs"]
        if r.get("ok") and r.get("usable", True)
    }


def pick_envs(requested: Sequence[str], available: Sequence[str], limit: int, salt: str) -> list[str]:
    """The envs to use: `requested` (each must be available) or `limit` of `available` picked reproducibly.

    The pick is a random sample seeded by `salt` (e.g. the library name) from the sorted env list, so it only
    depends on the library's env set; returned in sorted order.
    """
    pool = sorted(set(available))
    if requested:
        missing = [e for e in requested if e not in pool]
        if missing:
            raise ValueError(f"envs {missing} are not in the library (it has {len(pool)} envs)")
        return list(dict.fromkeys(requested))[:limit]
    if len(pool) <= limit:
        return pool
    seed = int.from_bytes(hashlib.sha256(salt.encode()).digest()[:8], "big")
    return sorted(random.Random(seed).sample(pool, limit))


def sweep_candidates(sweep: CandidateSweep) -> list[str]:
    """The candidate ids a sweep considers (validated)."""
    ids = sweep.spec.candidates or list(CANDIDATES)
    for cid in ids:
        get_candidate(cid)
    return list(dict.fromkeys(ids))


def incompatible_pairs(sweep: CandidateSweep, env_spaces: EnvSpaces) -> list[dict[str, str]]:
    """(env, candidate, reason) for every pair the sweep skips because the spaces do not fit."""
    out = []
    for env in env_spaces:
        obs, act = env_spaces[env]
        for cid in sweep_candidates(sweep):
            reason = incompatibility(get_candidate(cid), obs, act)
            if reason:
                out.append({"env": env, "candidate": cid, "reason": reason})
    return out


def compatible_pairs(sweep: CandidateSweep, env_spaces: EnvSpaces) -> list[tuple[str, str]]:
    """Every (env, compatible candidate) pair of the sweep, whose seeds are its trials
    (`ldm_core.pipeline.units.trial_units`); `env_spaces` holds the sweep's envs."""
    return [
        (env, cid)
        for env, (obs, act) in env_spaces.items()
        for cid in sweep_candidates(sweep)
        if incompatibility(get_candidate(cid), obs, act) is None
    ]


def plan_ref_runs(
    sweep: CandidateSweep, result: Mapping[str, Any], env_spaces: EnvSpaces, store: Store | None = None
) -> list[RefPolicyRun]:
    """One RefPolicyRun per (reference env, candidate of its top-N backfilled from the ranking), named by its run id
    (`ldm_core.autorl.selection`: each env gets topN compatible candidates; with `store` and the final-policy
    check on, a candidate whose finished run there fails the check is replaced by the next one).

    `env_spaces` holds the reference envs (the spec's refEnvs or the library's envs, capped at maxRefEnvs).
    """
    s = sweep.spec
    budget = s.refBudget or s.budget
    seed = s.seeds[0]
    order = result["ranking"]["order"]
    failed_check = None
    if store is not None and s.curation.finalPolicyCheck:
        failed_check = final_policy_rejection(store, s.curation.finalPolicyTolerance)
    runs = []
    for env in env_spaces:
        obs, act = env_spaces[env]

        def run_spec(cid: str, env: str = env) -> RefPolicyRunSpec:
            return RefPolicyRunSpec(
                library=s.library,
                envId=env,
                candidate=cid,
                budget=budget,
                numEnvs=s.numEnvs,
                seed=seed,
                sweep=sweep.metadata.name,
                tensorboard=s.tensorboard,
                storage=s.storage,
                scheduling=s.scheduling,
            )

        def compatible(cid: str, obs: SpaceDoc = obs, act: SpaceDoc = act) -> bool:
            return incompatibility(get_candidate(cid), obs, act) is None

        def rejected(cid: str, run_spec=run_spec) -> bool:
            return failed_check is not None and failed_check(run_spec(cid).run_id)

        for cid in per_env_candidates(order, s.topN, compatible, rejected):
            spec = run_spec(cid)
            labels = {"ldm.dev/sweep": sweep.metadata.name, "ldm.dev/candidate": cid}
            meta = Metadata(name=spec.run_id, namespace=sweep.metadata.namespace, labels=labels)
            runs.append(RefPolicyRun(metadata=meta, spec=spec))
    return runs
