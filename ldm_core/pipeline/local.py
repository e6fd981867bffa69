"""The local executor: run a CandidateSweep or a RefPolicyRun on this machine with a pool of processes.

Each work unit runs in its own (spawned) process, at most `parallelism` at once (default: one per core),
so a unit that crashes — even hard, e.g. a segfaulting env — fails alone: its reason is recorded and shown,
and the rest goes on. Every unit writes its result to storage itself; re-running skips what is there.

When several units run at once, each gets its own share of the CPUs (Linux affinity), which its env server
inherits: a trainer and its server then take turns on their own CPUs instead of waking each other across the
machine, and no unit's server polls on a CPU another unit needs (see ldm_core.envs.launch).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldm_core.autorl.curate import build_dataset, dataset_key, sweep_runs_key
from ldm_core.data.shards import manifest_key, run_prefix
from ldm_core.pipeline import plan
from ldm_core.specs import SpecError, load_documents, parse_document
from ldm_core.specs.common import StorageRef
from ldm_core.specs.refpolicy import RefPolicyRun
from ldm_core.specs.sweep import CandidateSweep
from ldm_core.storage import Store, open_store

console = Console(stderr=True)
R = TypeVar("R")


def store_of(ref: StorageRef) -> Store:
    """Open the store a spec's storage block names."""
    return open_store(ref.uri, endpoint=ref.endpoint, region=ref.region)


def env_spaces(library: str, env_ids: Sequence[str]) -> dict[str, tuple[Any, Any]]:
    """Observation and action space of each env (opened once through the Environments API)."""
    from ldm_core.envs.launch import make_env

    out = {}
    for env_id in env_ids:
        env = make_env(library, env_id)
        try:
            out[env_id] = (env.observation_space, env.action_space)
        finally:
            env.close()
    return out


class LibrarySpaces:
    """The envs of a library and their spaces: from its probe catalog in the store when there is one
    (`ldmctl apply -f library.yaml` writes it), else enumerated and opened through the Environments API."""

    def __init__(self, library: str, store: Store) -> None:
        from ldm_core.envs.probe import catalog_key

        self.library = library
        self.known: dict[str, tuple[Any, Any]] = {}
        if store.exists(catalog_key(library)):
            self.known = plan.catalog_spaces(store.get_json(catalog_key(library)))
            self.envs = list(self.known)
        else:
            from ldm_core.envs.libraries import enumerate_envs

            self.envs = enumerate_envs(library)

    def of(self, env_ids: Sequence[str]) -> dict[str, tuple[Any, Any]]:
        """Spaces of `env_ids`, in that order."""
        self.known.update(env_spaces(self.library, [e for e in env_ids if e not in self.known]))
        return {e: self.known[e] for e in env_ids}


# --- work units (run in child processes) ------------------------------------------------------------------
def trial_unit(unit: dict[str, Any], storage: dict[str, Any]) -> None:
    """Run one trial and store its result (the body of `jobs/trial.py` and of a local worker)."""
    from ldm_core.autorl.trial import run_trial

    store = store_of(StorageRef.model_validate(storage))
    u = plan.TrialUnit(**{k: unit[k] for k in ("sweep", "library", "env_id", "candidate", "seed", "budget",
                                                "num_envs")})
    result = run_trial(u.id, u.library, u.env_id, u.candidate, u.seed, u.budget, u.num_envs)
    store.put_json(u.key, result.to_json())
    store.delete(u.failure_key)


def ref_unit(resource: dict[str, Any]) -> None:
    """Run one reference-policy run (the body of `jobs/refpolicy.py` and of a local worker)."""
    from ldm_core.autorl.refrun import run_reference

    run = RefPolicyRun.model_validate(resource)
    run_reference(run.spec, store_of(run.spec.storage))


def load_resource(value: str, kind: type[R]) -> R:
    """The one resource of type `kind` in a YAML file path or an inline JSON document (for `jobs/`)."""
    docs = load_documents(value) if Path(value).is_file() else [parse_document(json.loads(value), "--resource")]
    found = [d for d in docs if isinstance(d, kind)]
    if len(found) != 1:
        raise SpecError(f"--resource: expected one {kind.__name__}, found {len(found)}")
    return found[0]


def record_failure(storage: dict[str, Any], key: str, exc: BaseException) -> None:
    """Write why a unit failed (error line and traceback) at `key`."""
    record = {"error": f"{type(exc).__name__}: {exc}",
              "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))}
    store_of(StorageRef.model_validate(storage)).put_json(key, record)


def _child(target: Callable[..., None], args: tuple, failure: tuple[dict[str, Any], str] | None,
           cpus: set[int] | None) -> None:
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    try:
        target(*args)
    except BaseException as exc:
        if failure is not None:
            record_failure(*failure, exc)
        raise SystemExit(1) from exc


@dataclass
class Job:
    """A work unit for the pool: a label, the function and its arguments, where a failure is recorded."""

    label: str
    target: Callable[..., None]
    args: tuple
    failure: tuple[dict[str, Any], str] | None = None


def cpu_shares(width: int) -> list[set[int]] | None:
    """`width` CPU sets that split this process's CPUs evenly (several per set when there are more CPUs than
    slots, one CPU shared by several slots when there are fewer); None where affinity is unavailable or there is
    only one slot."""
    if width < 2 or not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < width:
        return [{cpus[k % len(cpus)]} for k in range(width)]
    size = len(cpus) // width
    return [set(cpus[k * size:(k + 1) * size]) for k in range(width)]


def run_jobs(jobs: Sequence[Job], parallelism: int | None, title: str) -> dict[str, str]:
    """Run `jobs`, at most `parallelism` processes at once (each on its CPU share), with a progress bar →
    {label: error} of failures."""
    ctx = mp.get_context("spawn")
    width = min(parallelism or os.cpu_count() or 1, max(len(jobs), 1))
    shares = cpu_shares(width)
    queue, running, failed = list(jobs), {}, {}
    with Progress(TextColumn(f"[bold]{title}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), console=console, transient=False) as progress:
        task = progress.add_task("", total=len(jobs))
        while queue or running:
            while queue and len(running) < width:
                job = queue.pop(0)
                slot = min(set(range(width)) - {slot for _, slot in running.values()})
                proc = ctx.Process(target=_child, args=(job.target, job.args, job.failure,
                                                        shares[slot] if shares else None), daemon=False)
                proc.start()
                running[proc] = job, slot
            for proc in [p for p in running if not p.is_alive()]:
                proc.join()
                job, _ = running.pop(proc)
                if proc.exitcode != 0:
                    failed[job.label] = _failure_reason(job, proc.exitcode)
                    console.print(f"[red]failed[/] {job.label}: {failed[job.label]}", highlight=False)
                progress.update(task, advance=1, description=job.label)
            time.sleep(0.05)
    return failed


def _failure_reason(job: Job, exitcode: int | None) -> str:
    if job.failure is not None:
        storage, key = job.failure
        store = store_of(StorageRef.model_validate(storage))
        if store.exists(key):
            return store.get_json(key)["error"]
        store.put_json(key, {"error": f"worker process died (exit code {exitcode})"})
    return f"worker process died (exit code {exitcode})"


# --- resources ---------------------------------------------------------------------------------------------
def run_sweep(resource: CandidateSweep) -> dict[str, Any]:
    """`ldmctl apply -f sweep.yaml --local`: trials → ranking → reference runs → curated dataset."""
    s, name = resource.spec, resource.metadata.name
    store = store_of(s.storage)
    storage = s.storage.model_dump()
    library = LibrarySpaces(s.library, store)
    spaces = library.of(plan.pick_envs(s.envs, library.envs, s.maxEnvs, s.library))
    units = plan.plan_trials(resource, spaces)
    todo = plan.pending(units, store)
    console.print(f"sweep {name}: {len(spaces)} envs, {len(units)} trials, {len(todo)} to run")
    failed_trials = run_jobs([Job(u.id, trial_unit, (u.to_json(), storage), (storage, u.failure_key))
                              for u in todo], s.parallelism, "trials")
    result = plan.aggregate(resource, units, store, plan.incompatible_pairs(resource, spaces))
    store.put_json(plan.result_key(name), result)
    if not result["selection"]:
        raise RuntimeError(f"sweep {name}: no trial produced a score; failures: {result['failed']}")

    ref_envs = plan.pick_envs(s.refEnvs, library.envs, s.maxRefEnvs, s.library)
    runs = plan.plan_ref_runs(resource, result, library.of(ref_envs))
    store.put_json(sweep_runs_key(name), [r.metadata.name for r in runs])
    todo_runs = plan.pending_runs(runs, store)
    console.print(f"sweep {name}: selected {result['selection']}; {len(runs)} reference runs, "
                  f"{len(todo_runs)} to run")
    failed_runs = run_jobs([Job(r.metadata.name, ref_unit, (r.model_dump(mode="json"),),
                                (storage, f"{run_prefix(r.metadata.name)}failed.json")) for r in todo_runs],
                           s.parallelism, "reference runs")
    dataset = build_dataset(store, s.dataset or name, sweeps=[name])
    return {
        "sweep": name, "trials": len(units), "trials_failed": failed_trials, "selection": result["selection"],
        "points": result["ranking"]["points"], "reference_runs": len(runs), "runs_failed": failed_runs,
        "dataset": store.url(dataset_key(dataset.name)),
        "dataset_runs_included": len(dataset.included),
    }


def run_refpolicy(resource: RefPolicyRun) -> dict[str, Any]:
    """`ldmctl apply -f run.yaml --local` for one RefPolicyRun (runs in this process)."""
    from ldm_core.autorl.refrun import run_reference

    store = store_of(resource.spec.storage)
    manifest = run_reference(resource.spec, store)
    return {"run_id": manifest.run_id, "transitions": manifest.transitions,
            "first10_mean": manifest.stats.first10_mean, "last10_mean": manifest.stats.last10_mean,
            "improvement_p": manifest.stats.improvement_p, "manifest": store.url(manifest_key(manifest.run_id))}
