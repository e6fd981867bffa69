"""Running a unit (`ldm_core.pipeline.units`): the one function workers call, its runners and failure records.

    run_unit(unit)   the single entry point: `ldmctl internal unit KIND --unit JSON` (a Job's container) and the
                     local executor's workers call it

Worker-only: each runner imports what its work needs (gymnasium, SB3, scipy, pyarrow, torch); the operator never
imports this module (tests/unit/test_walls.py).

A failure is recorded at the unit's `failure_key` with `deterministic` true when the error is permanent
(`ldm_core.errors`: an invalid spec, an incompatible candidate, an env the library lacks, a run that learns
nothing); the planner then fails the owner with that reason instead of retrying.

A distributed pretrain unit runs in every rank of its DDP group (torchrun starts `ldmctl internal unit pretrain` once
per process): rank 0 holds the unit's lease and writes its records; the other ranks (`RANK` > 0) run under it.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Mapping
from typing import Any, cast

from ldm_core import layout
from ldm_core.errors import PermanentError, is_permanent
from ldm_core.pipeline.units import (
    PROGRESS_REPORT_ID,
    CurateArgs,
    EvaluateArgs,
    PretrainArgs,
    ProbeArgs,
    ProgressArgs,
    RankArgs,
    RefRunArgs,
    TrialArgs,
    Unit,
    is_done,
)
from ldm_core.specs import EnvLibrary
from ldm_core.storage import Store


def _run_probe(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.envs.probe import probe_library, raise_for_error, summarize

    a: ProbeArgs = unit.parsed()
    catalog = probe_library(a.library, progress=False, store=store)
    if catalog["error"]:  # retried when the library did not start (its venv failed to install), not when refused
        store.delete(unit.done_key)
        raise_for_error(catalog)
    return summarize(catalog)


def _run_trial(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.trial import run_trial

    a: TrialArgs = unit.parsed()
    tensorboard = store.sub(layout.trial_tensorboard_prefix(a.sweep, unit.id)) if a.tensorboard else None
    result = run_trial(
        a.library, a.env_id, a.candidate, a.seed, a.budget, a.num_envs, trial_id=unit.id, tensorboard_to=tensorboard
    )
    store.put_json(unit.done_key, result.to_json())
    return {"trial": unit.id, "score": result.score, "result": store.url(unit.done_key)}


def _run_rank(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.ranking import sweep_result

    a: RankArgs = unit.parsed()
    name = a.sweep.metadata.name
    plan = store.get_json(layout.sweep_rank_plan_key(name))
    result = sweep_result(a.sweep, plan["trials"], store, plan["incompatible"], plan["errors"])
    store.put_json(unit.done_key, result)
    return {"sweep": name, "selection": result["selection"], "result": store.url(unit.done_key)}


def _run_refrun(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.refrun import run_reference

    a: RefRunArgs = unit.parsed()
    manifest = run_reference(a.spec, store, library=a.library)
    return {
        "run_id": manifest.run_id,
        "transitions": manifest.transitions,
        "first10_mean": manifest.stats.first10_mean,
        "last10_mean": manifest.stats.last10_mean,
        "improvement_p": manifest.stats.improvement_p,
        "manifest": store.url(unit.done_key),
    }


def _run_curate(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.curate import build_dataset

    a: CurateArgs = unit.parsed()
    ds = build_dataset(
        store,
        a.dataset,
        sweeps=a.sweeps,
        final_policy_check=a.curation.finalPolicyCheck,
        final_tolerance=a.curation.finalPolicyTolerance,
    )
    return {
        "dataset": store.url(unit.done_key),
        "runs": len(ds.runs),
        "included": len(ds.included),
        "transitions": sum(r.transitions for r in ds.included),
    }


def _run_pretrain(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.train.job import run_pretrain_job

    a: PretrainArgs = unit.parsed()
    return run_pretrain_job(a.job)


def _env_opener(libraries: Mapping[str, EnvLibrary]) -> Callable[[str, str, int], Any]:
    """`make_env(library, env_id, seed)` over the libraries an evaluation unit carries (resolved by the planner)."""
    from ldm_core.envs.launch import make_env

    def open_env(library: str, env_id: str, seed: int) -> Any:
        if library not in libraries:
            raise PermanentError(f"library {library!r} of the dataset was not resolved for the evaluation")
        return make_env(libraries[library], env_id, seed=seed)

    return open_env


def _run_evaluate(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.evaluate.job import evaluate_model, report_summary, resolve_model
    from ldm_core.specs import EvaluationSpec

    a: EvaluateArgs = unit.parsed()
    model_uri, out = resolve_model(a.job.spec.output)
    result = evaluate_model(
        model_uri,
        a.job.spec.dataset_uri,
        a.job.spec.evaluation or EvaluationSpec(),
        out,
        a.job.metadata.name,
        progress=False,
        make_env=_env_opener(a.libraries),
    )
    return report_summary(out, result)


def _run_progress(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.evaluate.progress import evaluate_snapshot, write_progress_report

    a: ProgressArgs = unit.parsed()
    if unit.id == PROGRESS_REPORT_ID:
        return write_progress_report(store, a.job.metadata.name)
    if a.step is None:
        raise PermanentError(f"progress unit {unit.id}: no step to evaluate")
    return evaluate_snapshot(a.job.spec, a.step, make_env=_env_opener(a.libraries))


RUNNERS: dict[str, Callable[[Unit, Store], dict[str, Any]]] = {
    "probe": _run_probe,
    "trial": _run_trial,
    "rank": _run_rank,
    "refrun": _run_refrun,
    "curate": _run_curate,
    "pretrain": _run_pretrain,
    "evaluate": _run_evaluate,
    "progress": _run_progress,
}


def run_unit(unit: Unit | Mapping[str, Any] | str) -> dict[str, Any]:
    """Run one unit: skipped when its result exists; on success its failure record is removed; on an error the
    reason is recorded at its failure key (with `deterministic`) and the exception re-raised → a summary dict."""
    u = unit if isinstance(unit, Unit) else Unit.from_json(unit)
    store = u.store()
    if is_done(u, store):
        return {"unit": u.id, "skipped": "already done", "result": store.url(u.done_key)}
    if rank() > 0:  # a distributed unit's other ranks: rank 0 holds the lease and writes the records
        return RUNNERS[u.kind](u, store)
    from ldm_core.leases import run_claimed

    try:  # under the unit's lease: two runs of one spec never run a unit twice (ldm_core.leases)
        claimed = run_claimed(
            store, u.done_key or u.failure_key, lambda: RUNNERS[u.kind](u, store), done=lambda: is_done(u, store)
        )
    except BaseException as exc:
        if not isinstance(exc, (KeyboardInterrupt, SystemExit)):
            record_failure(store, u, exc)
        raise
    if not claimed.ran:
        return {
            "unit": u.id,
            "skipped": f"done by another run ({claimed.holder or 'meanwhile'})",
            "result": store.url(u.done_key),
        }
    summary = cast(dict[str, Any], claimed.value)  # what RUNNERS[u.kind] returned
    if u.failure_key:
        store.delete(u.failure_key)
    return summary


def rank() -> int:
    """This process's rank in a DDP group (torchrun's `RANK`); 0 alone."""
    return int(os.environ.get("RANK", "0"))


def failure_record(unit: Unit, exc: BaseException) -> dict[str, Any]:
    """What is stored about a failed attempt: the error line, whether it is deterministic, the traceback."""
    return {
        "unit": unit.id,
        "kind": unit.kind,
        "error": f"{type(exc).__name__}: {exc}",
        "deterministic": is_permanent(exc),
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }


def record_failure(store: Store, unit: Unit, exc: BaseException) -> None:
    """Write why `unit` failed at its failure key (best effort: a dead store must not hide the first error) —
    not for a lease that was taken over: the unit's records are the new holder's now."""
    from ldm_core.leases import LeaseLost

    if not unit.failure_key or isinstance(exc, LeaseLost):
        return
    try:
        store.put_json(unit.failure_key, failure_record(unit, exc))
    except Exception:
        pass
