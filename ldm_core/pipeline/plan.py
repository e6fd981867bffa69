"""Pure planning of a CandidateSweep: functions of (spec, env spaces, what is in storage) → work units.

Both executors (the local process pool and the Kubernetes operator) call these; storage is the record of
what is done, so planning again after a crash yields exactly the units still missing.

Storage keys of a sweep `<name>`:

    sweeps/<name>/trials/<trial_id>.json   TrialResult of a finished trial (its existence = done)
    sweeps/<name>/failed/<trial_id>.json   why the last attempt of a trial failed (retried on the next pass)
    sweeps/<name>/result.json              trial table, pairwise matrix, ranking, selection
"""

from __future__ import annotations

import hashlib
import random
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

from gymnasium import spaces

from ldm_core.autorl.candidates import CANDIDATES, get_candidate, incompatibility
from ldm_core.autorl.ranking import rank
from ldm_core.autorl.refrun import ref_run_id
from ldm_core.data.shards import manifest_key
from ldm_core.specs.common import Metadata, dns_slug, short_digest
from ldm_core.specs.refpolicy import RefPolicyRun, RefPolicyRunSpec
from ldm_core.specs.sweep import CandidateSweep
from ldm_core.storage import Store

EnvSpaces = Mapping[str, tuple[spaces.Space, spaces.Space]]


def sweep_prefix(name: str) -> str:
    """Key prefix of a sweep's objects."""
    return f"sweeps/{name}/"


def result_key(name: str) -> str:
    """Key of a sweep's result."""
    return f"sweeps/{name}/result.json"


@dataclass(frozen=True)
class TrialUnit:
    """One trial of a sweep: a candidate trained on an env with one seed."""

    sweep: str
    library: str
    env_id: str
    candidate: str
    seed: int
    budget: int
    num_envs: int

    @property
    def id(self) -> str:
        """Deterministic, DNS-label-safe id, unique within the sweep (a changed budget is a new trial)."""
        ident = f"{self.env_id}|{self.candidate}|{self.seed}|{self.budget}|{self.num_envs}"
        return f"{dns_slug(self.env_id, 30)}-{self.candidate.lower()}-s{self.seed}-{short_digest(ident, 8)}"

    @property
    def key(self) -> str:
        """Key of its result."""
        return f"{sweep_prefix(self.sweep)}trials/{self.id}.json"

    @property
    def failure_key(self) -> str:
        """Key of the record of its last failed attempt."""
        return f"{sweep_prefix(self.sweep)}failed/{self.id}.json"

    def to_json(self) -> dict[str, Any]:
        """Arguments of the unit (what a container entrypoint receives)."""
        return {**asdict(self), "id": self.id}


def catalog_spaces(catalog: Mapping[str, Any]) -> dict[str, tuple[spaces.Space, spaces.Space]]:
    """env id → (observation space, action space) of the usable envs of a probe catalog
    (`ldm_core.envs.probe`, `catalogs/<library>.json`)."""
    from ldm_core.envs.client import space_from_json

    return {r["id"]: (space_from_json(r["observation_space"]), space_from_json(r["action_space"]))
            for r in catalog["envs"] if r.get("ok") and r.get("usable", True)}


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


def plan_trials(sweep: CandidateSweep, env_spaces: EnvSpaces) -> list[TrialUnit]:
    """Every (env, compatible candidate, seed) trial of the sweep; `env_spaces` holds the sweep's envs."""
    s = sweep.spec
    units = []
    for env in env_spaces:
        obs, act = env_spaces[env]
        for cid in sweep_candidates(sweep):
            if incompatibility(get_candidate(cid), obs, act) is None:
                units += [TrialUnit(sweep.metadata.name, s.library, env, cid, seed, s.budget, s.numEnvs)
                          for seed in s.seeds]
    return units


def pending(units: Sequence[TrialUnit], store: Store) -> list[TrialUnit]:
    """The units whose result is not in storage yet."""
    return [u for u in units if not store.exists(u.key)]


def aggregate(sweep: CandidateSweep, units: Sequence[TrialUnit], store: Store,
              incompatible: Sequence[dict[str, str]] = ()) -> dict[str, Any]:
    """Collect the finished trials and rank them → the sweep result (what `result.json` holds)."""
    trials, failed = [], []
    samples: dict[str, dict[str, list[float]]] = {}
    for u in units:
        if store.exists(u.key):
            r = store.get_json(u.key)
            trials.append({k: r[k] for k in ("id", "env_id", "candidate", "seed", "score", "transitions",
                                             "wall_s")} | {"episodes": len(r["returns"])})
            samples.setdefault(u.env_id, {}).setdefault(u.candidate, []).extend(r["last10"])
        elif store.exists(u.failure_key):
            failed.append(store.get_json(u.failure_key))
        else:
            failed.append({"id": u.id, "env_id": u.env_id, "candidate": u.candidate, "error": "not run"})
    ranking = rank(samples, sweep.spec.alpha)
    return {
        "sweep": sweep.metadata.name, "library": sweep.spec.library, "envs": sorted({u.env_id for u in units}),
        "alpha": sweep.spec.alpha, "topN": sweep.spec.topN, "trials": trials, "failed": failed,
        "incompatible": list(incompatible), "ranking": ranking.to_json(), "selection": ranking.top(sweep.spec.topN),
        "complete": not failed,
    }


def plan_ref_runs(sweep: CandidateSweep, result: Mapping[str, Any], env_spaces: EnvSpaces) -> list[RefPolicyRun]:
    """One RefPolicyRun per (reference env, selected candidate compatible with it), named by its run id.

    `env_spaces` holds the reference envs (the spec's refEnvs or the library's envs, capped at maxRefEnvs).
    """
    s = sweep.spec
    budget = s.refBudget or s.budget
    seed = s.seeds[0]
    runs = []
    for env in env_spaces:
        obs, act = env_spaces[env]
        for cid in result["selection"]:
            if incompatibility(get_candidate(cid), obs, act) is not None:
                continue
            name = ref_run_id(s.library, env, cid, seed, budget, s.numEnvs)
            spec = RefPolicyRunSpec(library=s.library, envId=env, candidate=cid, budget=budget, numEnvs=s.numEnvs,
                                    seed=seed, sweep=sweep.metadata.name, storage=s.storage,
                                    scheduling=s.scheduling)
            labels = {"ldm.dev/sweep": sweep.metadata.name, "ldm.dev/candidate": cid}
            runs.append(RefPolicyRun(metadata=Metadata(name=name, namespace=sweep.metadata.namespace,
                                                       labels=labels), spec=spec))
    return runs


def ref_run_key(run: RefPolicyRun) -> str:
    """Key whose existence means the run is done (its manifest)."""
    s = run.spec
    return manifest_key(ref_run_id(s.library, s.envId, s.candidate, s.seed, s.budget, s.numEnvs))


def pending_runs(runs: Sequence[RefPolicyRun], store: Store) -> list[RefPolicyRun]:
    """The reference runs whose manifest is not in storage yet."""
    return [r for r in runs if not store.exists(ref_run_key(r))]
