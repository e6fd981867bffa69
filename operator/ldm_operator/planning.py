"""The operator's seam to the planner (`ldm_core.pipeline.plan`): the *what next*; the operator only says *where*.

Planning a sweep needs each env's spaces. The operator never runs third-party env code itself: the spaces
come from the library's probe catalog in storage (written by `jobs/probe.py` inside the library's image).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from ldm_core.pipeline import plan
from ldm_core.specs import CandidateSweep, EnvLibrary, PretrainJob, RefPolicyRun, SpecError, parse_document
from ldm_core.storage import ObjectNotFound, Store, open_store
from ldm_core.train.checkpoint import LATEST


@dataclass(frozen=True)
class Unit:
    """One planned work unit: a stable key (names its children) and the arguments of its container."""

    key: str
    args: tuple[str, ...]


def store_of(resource: Any) -> Store:
    """The store named by a resource's storage block."""
    ref = resource.spec.storage
    return open_store(ref.uri, endpoint=ref.endpoint, region=ref.region)


def resolve_library(name: str, applied: dict[str, Any] | None) -> EnvLibrary:
    """The EnvLibrary applied in the namespace, else the built-in catalog's definition of `name`."""
    if applied is not None:
        return parse_document(applied, f"EnvLibrary/{name}")  # type: ignore[return-value]
    from ldm_core.envs.libraries import get_library

    try:
        return get_library(name)
    except (KeyError, ValueError) as exc:
        raise SpecError(f"spec.library: no EnvLibrary {name!r} in the namespace or the built-in catalog") from exc


def catalog_spaces(library: EnvLibrary, store: Store) -> dict[str, tuple[Any, Any]] | None:
    """env id → (observation space, action space) of the usable envs in the library's probe catalog.

    None while no catalog exists (the probe has not run yet).
    """
    from ldm_core.envs.probe import catalog_key
    from ldm_core.pipeline.plan import catalog_spaces as spaces_of

    try:
        catalog = store.get_json(catalog_key(library.metadata.name))
    except ObjectNotFound:
        return None
    return spaces_of(catalog)


def catalog_summary(library: EnvLibrary, store: Store) -> dict[str, Any]:
    """The probe catalog's short form for the EnvLibrary's status (`ldm_core.envs.probe.summarize`)."""
    from ldm_core.envs.probe import catalog_key, summarize

    try:
        return summarize(store.get_json(catalog_key(library.metadata.name)))
    except ObjectNotFound:
        return {"error": "the probe finished but wrote no catalog"}


def sweep_envs(sweep: CandidateSweep, spaces: dict[str, tuple[Any, Any]]) -> dict[str, tuple[Any, Any]]:
    """The spaces of the envs the sweep trains on (the spec's list, or a reproducible pick)."""
    s = sweep.spec
    return {e: spaces[e] for e in plan.pick_envs(s.envs, list(spaces), s.maxEnvs, s.library)}


def trial_units(sweep: CandidateSweep, spaces: dict[str, tuple[Any, Any]]) -> tuple[list[Unit], list[Any]]:
    """The sweep's trials as units (`jobs/trial.py --resource <sweep> --unit <json>`), and the planned trials."""
    trials = plan.plan_trials(sweep, sweep_envs(sweep, spaces))
    return [Unit(t.id, ("--unit", json.dumps(t.to_json(), sort_keys=True))) for t in trials], trials


def rank(sweep: CandidateSweep, trials: list[Any], spaces: dict[str, tuple[Any, Any]]) -> dict[str, Any]:
    """Aggregate the trial results in storage and rank them; the result is written to storage and returned."""
    store = store_of(sweep)
    result = plan.aggregate(sweep, trials, store, plan.incompatible_pairs(sweep, sweep_envs(sweep, spaces)))
    store.put_json(plan.result_key(sweep.metadata.name), result)
    return result


def ref_runs(sweep: CandidateSweep, result: dict[str, Any], spaces: dict[str, tuple[Any, Any]]) -> list[RefPolicyRun]:
    """The RefPolicyRun resources the ranked sweep plans (reference envs capped at maxRefEnvs)."""
    s = sweep.spec
    ref_envs = plan.pick_envs(s.refEnvs, list(spaces), s.maxRefEnvs, s.library)
    return plan.plan_ref_runs(sweep, result, {e: spaces[e] for e in ref_envs})


def training_progress(job: PretrainJob) -> dict[str, Any]:
    """`{"step", "lastCheckpoint"}` of a pretraining run from its checkpoint pointer in storage."""
    s = job.spec
    store = open_store(s.output, endpoint=s.storage.endpoint, region=s.storage.region)
    try:
        pointer = store.get_json(LATEST)
    except ObjectNotFound:
        return {}
    return {"step": pointer.get("step"), "lastCheckpoint": store.url(pointer.get("key", ""))}
