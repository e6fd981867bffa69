"""The pipeline as a state machine per kind: (resource, what is observed) → the next actions and the status.

Both executors call `step` on every pass and only translate its actions — the local one into processes and
in-memory resources (`ldm_core.pipeline.local`), the operator into Jobs, PyTorchJobs and child resources
(`operator/ldm_operator/reconcile.py`). Neither decides what happens next.

Observed state is (a) storage, the record of what is done on both executors (a unit whose result exists is
done even if its Job is gone), and (b) what the executor knows about units in flight (`UnitState`) and about
other resources' phases. Actions:

    RunUnit(unit)            start the unit unless an attempt is already in flight (retries are the executor's)
    WriteJSON(store, key, v) write a record the planner computed (the sweep result, the planned run ids)
    CreateResource(r)        a child resource (a sweep's RefPolicyRuns)

Failure semantics, the same on both: a deterministic error (invalid spec, unknown candidate or library, an env
the library lacks, a failure record marked deterministic — a `ldm_core.errors.PermanentError` —, a rejection by
the API server) → phase Failed with the reason, never retried; a transient one is retried by the executor with
backoff until its retries are exhausted (`UnitState("exhausted")`), then Failed.

`spec.parallelism` caps the units (trials; then reference runs) of a sweep in flight at once, on both executors;
without it the executor's default applies (local: one per core; cluster: the chart's `workUnits.parallelism`).
A PretrainJob's `evaluateEvery` snapshots are evaluated as units (`progress`, at most `spec.evaluateParallelism`
in flight) where the trainer only saves them (a cluster); where the trainer evaluates its own, the executor says so
(`Observed.evaluate_snapshots`, false for the local one) and the planner plans none.

Importing this module and stepping any resource is light (no gymnasium, scipy, pyarrow, torch): env spaces
are the probe catalog's JSON descriptions, and heavy work — the ranking's Welch tests included — is a unit.
"""

from __future__ import annotations

import functools
import posixpath
from collections.abc import Callable, Container, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from ldm_core import layout
from ldm_core.pipeline import plan
from ldm_core.pipeline import units as U
from ldm_core.pipeline.datasets import list_datasets
from ldm_core.specs import CandidateSweep, EnvLibrary, PretrainJob, RefPolicyRun, Resource, SpecError, StorageRef
from ldm_core.storage import ObjectNotFound, Store

Phase = Literal["Pending", "Running", "Succeeded", "Failed"]
TERMINAL = ("Succeeded", "Failed")


class LibraryNotFound(SpecError):
    """An `Observed.library` lookup found no EnvLibrary of that name where one may still appear (a cluster: it may
    be applied after the resource naming it): the step is Pending with reason LibraryNotFound, not Failed."""


# --- actions ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunUnit:
    """Start `unit` (an executor ignores it while an attempt of the unit is in flight)."""

    unit: U.Unit


@dataclass(frozen=True)
class WriteJSON:
    """Write `value` at `key` of the store `storage` names."""

    storage: StorageRef
    key: str
    value: Any


@dataclass(frozen=True)
class CreateResource:
    """Create a child resource (owned by the resource being stepped)."""

    resource: Resource


Action = RunUnit | WriteJSON | CreateResource


@dataclass
class Step:
    """The outcome of one step: actions to take and the status to show."""

    phase: Phase
    reason: str = ""
    message: str = ""
    progress: str = ""
    actions: list[Action] = field(default_factory=list)
    status: dict[str, Any] = field(default_factory=dict)  # extra status fields (selected, refRuns, dataset, …)


# --- what is observed ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class UnitState:
    """What an executor knows about a unit without a result: an attempt in flight (or waiting for its backoff),
    or every retry used up."""

    state: Literal["running", "exhausted"]
    reason: str = ""


@dataclass
class Observed:
    """Everything a step may look at besides the resource itself."""

    open_store: Callable[[StorageRef], Store]
    library: Callable[[str], EnvLibrary]  # name → resolved EnvLibrary; raises SpecError when unknown
    units: Mapping[str, UnitState] = field(default_factory=dict)  # unit id (of this resource) → state
    phases: Mapping[tuple[str, str], str] = field(default_factory=dict)  # (kind, name) → phase of other resources
    resources: Mapping[tuple[str, str], Any] = field(default_factory=dict)  # (kind, name) → those resources
    default_parallelism: int | None = None
    # Whether the snapshots of a PretrainJob's `evaluateEvery` are evaluated as units planned here (a cluster: the
    # trainer only saves them); False where the trainer evaluates its own in processes (the local executor).
    evaluate_snapshots: bool = True
    # At most this many units started by one step (None: all that `parallelism` allows). The operator bounds what
    # one pass renders and creates (a sweep of 10,000 trials) and steps again at once for the rest.
    launch_per_step: int | None = None
    # The resource's status as the executor last recorded it: what earlier steps chose and must keep (the dataset of
    # a PretrainJob without spec.dataset).
    status: Mapping[str, Any] = field(default_factory=dict)


# --- unit bookkeeping ---------------------------------------------------------------------------------------
@dataclass
class Tally:
    """The units of a stage sorted by what storage and the executor say about them."""

    done: list[U.Unit] = field(default_factory=list)
    running: list[U.Unit] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # unit id → reason (final: deterministic or exhausted)
    todo: list[U.Unit] = field(default_factory=list)
    launch_per_step: int | None = None  # Observed.launch_per_step

    @property
    def settled(self) -> bool:
        """Whether every unit is done or finally failed."""
        return not self.running and not self.todo

    def launch(self, limit: int | None) -> list[Action]:
        """RunUnit actions for the units to start now, keeping at most `limit` in flight."""
        room = len(self.todo) if limit is None else max(0, limit - len(self.running))
        if self.launch_per_step is not None:
            room = min(room, self.launch_per_step)
        return [RunUnit(u) for u in self.todo[:room]]

    def progress(self, what: str) -> str:
        """'<what> done/total'."""
        total = len(self.done) + len(self.running) + len(self.failed) + len(self.todo)
        return f"{what} {len(self.done)}/{total}"


def _failure(store: Store, unit: U.Unit, present: Container[str] | None = None) -> dict[str, Any] | None:
    if not unit.failure_key or (present is not None and unit.failure_key not in present):
        return None
    try:
        return store.get_json(unit.failure_key)
    except ObjectNotFound:
        return None


def listed_keys(unit_list: Sequence[U.Unit], store: Store) -> set[str] | None:
    """The keys under the common folder of many units' records, listed once (one LIST per 1,000 keys on S3 instead
    of a HEAD and a GET per unit on every pass: a sweep of 10,000 trials); None for a single unit or records
    without a common folder (never the whole store)."""
    keys = [k for u in unit_list for k in (u.done_key, u.failure_key) if k]
    if len(unit_list) < 2 or not keys:
        return None
    folder = posixpath.commonprefix(keys).rpartition("/")[0]
    return set(store.list(folder + "/")) if folder else None


def tally(unit_list: Sequence[U.Unit], store: Store, obs: Observed) -> Tally:
    """Sort `unit_list`: done (its result is in storage), finally failed, in flight, or still to run."""
    out = Tally(launch_per_step=obs.launch_per_step)
    present = listed_keys(unit_list, store)
    for u in unit_list:
        if U.is_done(u, store, present):
            out.done.append(u)
            continue
        record = _failure(store, u, present)
        state = obs.units.get(u.id)
        if record is not None and record.get("deterministic"):
            out.failed[u.id] = record.get("error", "failed")
        elif state is not None and state.state == "exhausted":
            out.failed[u.id] = state.reason or (record or {}).get("error", "failed")
        elif state is not None:
            out.running.append(u)
        else:
            out.todo.append(u)
    return out


def _unit_stage(t: Tally, what: str, limit: int | None = None, reason: str = "UnitsRunning") -> Step | None:
    """Running while units are in flight or to run, Failed when one failed finally; None once all are done."""
    if t.failed:
        uid, why = next(iter(t.failed.items()))
        return Step("Failed", f"{what.capitalize()}Failed", f"{what} {uid}: {why}", t.progress(what))
    if not t.settled:
        return Step("Running", reason, f"{len(t.running)} {what} unit(s) running", t.progress(what), t.launch(limit))
    return None


# --- EnvLibrary ---------------------------------------------------------------------------------------------
def catalog_summary(catalog: Mapping[str, Any]) -> dict[str, Any]:
    """The short form of a probe catalog for a status (env counts, failures)."""
    envs = catalog.get("envs", [])
    return {
        "library": catalog.get("library"),
        "envs": len(envs),
        "ok": sum(bool(r.get("ok")) for r in envs),
        "failed": sum(not r.get("ok") for r in envs),
        "error": catalog.get("error"),
        "failures": {r["id"]: r.get("error") for r in envs if not r.get("ok")},
    }


def library_step(lib: EnvLibrary, obs: Observed) -> Step:
    """EnvLibrary: probe it (a unit) → its catalog in storage → Succeeded with the catalog's summary."""
    store = obs.open_store(lib.spec.storage)
    probe = U.probe_unit(lib, lib.spec.storage)
    pending = _unit_stage(tally([probe], store, obs), "probe")
    if pending:
        return pending
    summary = catalog_summary(store.get_json(probe.done_key))
    return Step(
        "Succeeded",
        "Probed",
        f"{summary['ok']}/{summary['envs']} envs passed the checks",
        "probe 1/1",
        status={"summary": summary, "catalog": store.url(probe.done_key)},
    )


# --- CandidateSweep -----------------------------------------------------------------------------------------
def probe_for(sweep: CandidateSweep, library: EnvLibrary) -> EnvLibrary:
    """The library as a sweep probes it: only the sweep's envs when it names both its sweep and reference envs
    (the env pool then cannot change the pick), else the whole library."""
    s = sweep.spec
    if s.envs and s.refEnvs:
        envs = list(dict.fromkeys([*s.envs, *s.refEnvs]))
        spec = library.spec.model_copy(
            update={"envIds": envs, "envPrefix": None, "envRegex": None, "maxEnvs": len(envs), "storage": s.storage}
        )
    else:
        spec = library.spec.model_copy(update={"storage": s.storage})
    return library.model_copy(update={"spec": spec})


@dataclass(frozen=True)
class _Sweep:
    """What every stage of a sweep's step reads: the sweep, what is observed, its store and library, its cap."""

    sweep: CandidateSweep
    obs: Observed
    store: Store
    library: EnvLibrary
    limit: int | None

    @property
    def name(self) -> str:
        """The sweep's name."""
        return self.sweep.metadata.name


def sweep_step(sweep: CandidateSweep, obs: Observed) -> Step:
    """CandidateSweep: probe (if no catalog of the library fits) → trials → the rank unit (result.json) →
    refruns.json and the RefPolicyRuns → curated dataset `spec.dataset` (default: the sweep's name) → Succeeded.
    Each stage returns the Step that ends this pass, or what the next stage needs.

    The env pool is the probe catalog's usable envs, on both executors, so the seeded pick is the same."""
    s = sweep.spec
    store, library = obs.open_store(s.storage), obs.library(s.library)
    try:
        plan.sweep_candidates(sweep)
    except KeyError as exc:
        reason = exc.args[0] if exc.args else exc
        raise SpecError(f"CandidateSweep/{sweep.metadata.name}: spec.candidates: {reason}") from None
    sw = _Sweep(sweep, obs, store, library, s.parallelism or obs.default_parallelism)
    pool = _sweep_probe(sw)
    if isinstance(pool, Step):
        return pool
    try:
        envs = plan.pick_envs(s.envs, list(pool), s.maxEnvs, s.library)
        ref_envs = plan.pick_envs(s.refEnvs, list(pool), s.maxRefEnvs, s.library)
    except ValueError as exc:
        raise SpecError(f"CandidateSweep/{sw.name}: spec.envs/refEnvs: {exc}") from None
    spaces = {e: pool[e] for e in envs}
    trials = _sweep_trials(sw, spaces)
    if isinstance(trials, Step):
        return trials
    result = _sweep_rank(sw, spaces, *trials)
    if isinstance(result, Step):
        return result
    refruns = _sweep_refruns(sw, result, {e: pool[e] for e in ref_envs}, trials[1].progress("trials"))
    if isinstance(refruns, Step):
        return refruns
    return _sweep_curate(sw, refruns)


def _sweep_probe(sw: _Sweep) -> Step | dict[str, tuple[plan.SpaceDoc, plan.SpaceDoc]]:
    """The probe stage → the usable envs of the library's catalog (the pool the sweep picks from)."""
    s = sw.sweep.spec
    probe = U.probe_unit(probe_for(sw.sweep, sw.library), s.storage)
    pending = _unit_stage(tally([probe], sw.store, sw.obs), "probe")
    if pending:
        pending.message = f"probing library {s.library}: {pending.message}"
        return pending
    catalog = sw.store.get_json(probe.done_key)
    pool = plan.catalog_spaces(catalog)
    if not pool:
        return Step(
            "Failed",
            "NoEnvs",
            f"library {s.library} has no env that passed the probe: "
            f"{catalog_summary(catalog)['failures'] or catalog.get('error')}",
        )
    return pool


def _sweep_trials(sw: _Sweep, spaces: plan.EnvSpaces) -> Step | tuple[list[U.Unit], Tally]:
    """The trials stage → the trial units and their tally, once every one is done or failed for good."""
    unit_list = U.trial_units(sw.sweep, sw.library, plan.compatible_pairs(sw.sweep, spaces))
    t = tally(unit_list, sw.store, sw.obs)
    if not t.settled:
        return Step(
            "Running",
            "TrialsRunning",
            f"{len(t.running)} trials running, {len(t.failed)} failed",
            t.progress("trials"),
            t.launch(sw.limit),
        )
    # A trial lost to a passing fault (its retries ran out: storage outage, dead worker) is missing, not a verdict:
    # never rank on a subset of the trials because of it. Deterministic failures are ranked without, and listed.
    lost = [u.id for u in unit_list if u.id in t.failed and not (_failure(sw.store, u) or {}).get("deterministic")]
    if lost:
        return Step(
            "Failed",
            "TrialsMissing",
            f"{len(lost)} of {len(unit_list)} trials have no result after their "
            f"retries (first: {lost[0]}: {t.failed[lost[0]]}); not ranking on a subset — apply again to "
            f"resume, finished trials are kept",
            t.progress("trials"),
        )
    return unit_list, t


def _sweep_rank(sw: _Sweep, spaces: plan.EnvSpaces, unit_list: list[U.Unit], t: Tally) -> Step | dict[str, Any]:
    """The ranking stage (its plan written to storage before the rank unit starts) → the sweep's result."""
    rank = U.rank_unit(sw.sweep)
    pending = _unit_stage(tally([rank], sw.store, sw.obs), "ranking")
    if pending and pending.phase == "Running":
        rank_plan = U.rank_plan(unit_list, plan.incompatible_pairs(sw.sweep, spaces), t.failed)
        plan_key = layout.sweep_rank_plan_key(sw.name)
        if not sw.store.exists(plan_key) or sw.store.get_json(plan_key) != rank_plan:
            pending.actions.insert(0, WriteJSON(sw.sweep.spec.storage, plan_key, rank_plan))
    if pending:
        pending.progress = f"{t.progress('trials')}, {pending.progress}"
        return pending
    result = sw.store.get_json(rank.done_key)
    if not result["selection"]:
        return Step(
            "Failed", "NoSelection", f"no trial produced a score; failures: {result['failed']}", t.progress("trials")
        )
    return result


@dataclass
class _RefRuns:
    """What the reference-run stage hands the curation stage."""

    actions: list[Action]
    status: dict[str, Any]
    progress: str
    done: list[str]
    failed: list[str]


def _sweep_refruns(sw: _Sweep, result: dict[str, Any], ref_spaces: plan.EnvSpaces, progress: str) -> Step | _RefRuns:
    """The reference-run stage: refruns.json and the RefPolicyRuns (at most `limit` unfinished) → their outcome
    once none is left to run."""
    s = sw.sweep.spec
    actions: list[Action] = []
    runs = plan.plan_ref_runs(sw.sweep, result, ref_spaces, sw.store)
    run_ids = [r.metadata.name for r in runs]
    runs_key = layout.sweep_runs_key(sw.name)
    if not sw.store.exists(runs_key) or sw.store.get_json(runs_key) != run_ids:
        actions.append(WriteJSON(s.storage, runs_key, run_ids))
    done, failed, active, missing = [], [], [], []
    for r in runs:
        phase = sw.obs.phases.get(("RefPolicyRun", r.metadata.name))
        if sw.store.exists(layout.manifest_key(r.metadata.name)):
            done.append(r.metadata.name)
        elif phase == "Failed":
            failed.append(r.metadata.name)
        elif phase is not None:
            active.append(r)
        else:
            missing.append(r)
    room = len(missing) if sw.limit is None else max(0, sw.limit - len(active))
    actions += [CreateResource(r) for r in missing[:room]]
    status = {"selected": result["selection"], "refRuns": sorted(run_ids)}
    progress += f", refruns {len(done)}/{len(runs)}"
    if active or missing:
        return Step(
            "Running",
            "RefRunsRunning",
            f"{len(active) + len(missing)} reference runs not done, {len(failed)} failed",
            progress,
            actions,
            status,
        )
    if failed and not done:
        return Step(
            "Failed",
            "RefRunsFailed",
            f"every reference run failed: {', '.join(failed)}",
            progress,
            actions,
            {**status, "refRunsFailed": failed},
        )
    return _RefRuns(actions, status, progress, done, failed)


def _sweep_curate(sw: _Sweep, runs: _RefRuns) -> Step:
    """The curation stage: the sweep's dataset from its reference runs → Succeeded."""
    s = sw.sweep.spec
    dataset = s.dataset or sw.name
    curate = U.curate_unit(dataset, [sw.name], s.storage, s.curation.model_dump())
    pending = _unit_stage(tally([curate], sw.store, sw.obs), "curation")
    if pending:
        pending.actions = runs.actions + pending.actions
        pending.progress, pending.status = runs.progress + ", " + pending.progress, runs.status
        return pending
    failed = runs.failed
    return Step(
        "Succeeded",
        "Completed",
        f"dataset {dataset} curated from {len(runs.done)} reference runs"
        + (f" ({len(failed)} failed: {', '.join(failed)})" if failed else ""),
        runs.progress,
        runs.actions,
        {**runs.status, "dataset": sw.store.url(curate.done_key), **({"refRunsFailed": failed} if failed else {})},
    )


# --- RefPolicyRun -------------------------------------------------------------------------------------------
def refrun_step(run: RefPolicyRun, obs: Observed) -> Step:
    """RefPolicyRun: one unit (train, record, relabel, shards, manifest) → Succeeded once its manifest exists."""
    store = obs.open_store(run.spec.storage)
    unit = U.refrun_unit(run.spec, obs.library(run.spec.library))
    pending = _unit_stage(tally([unit], store, obs), "run")
    if pending:
        return pending
    manifest = store.get_json(unit.done_key)
    return Step(
        "Succeeded",
        "Completed",
        "shards written",
        "run 1/1",
        status={
            "runId": manifest.get("run_id"),
            "transitions": manifest.get("transitions"),
            "manifest": store.url(unit.done_key),
        },
    )


# --- PretrainJob --------------------------------------------------------------------------------------------
def dataset_location(job: PretrainJob) -> tuple[StorageRef, str]:
    """(the store holding the job's dataset, the key of its manifest) from `spec.dataset`."""
    uri = job.spec.dataset_uri.rstrip("/")
    if not uri.endswith(".json"):
        uri += "/manifest.json"
    marker = "/" + layout.DATASETS
    if marker in uri:
        root, key = uri.rsplit(marker, 1)
        key = layout.DATASETS + key
    else:
        root, key = posixpath.dirname(uri), posixpath.basename(uri)
    s = job.spec.storage
    return StorageRef(uri=root or ".", endpoint=s.endpoint, region=s.region, secretName=s.secretName), key


def _curation_of(sweeps: Sequence[str], obs: Observed) -> dict[str, Any]:
    """The curation settings for a dataset over several sweeps: the final-policy check only if every sweep asks
    for it, the first sweep's tolerance."""
    specs = [
        obs.resources[("CandidateSweep", n)].spec.curation for n in sweeps if ("CandidateSweep", n) in obs.resources
    ]
    if not specs:
        return {}
    return {
        "finalPolicyCheck": all(c.finalPolicyCheck for c in specs),
        "finalPolicyTolerance": specs[0].finalPolicyTolerance,
    }


def _dataset_libraries(ds_ref: StorageRef, ds_key: str, obs: Observed) -> dict[str, EnvLibrary]:
    """The libraries of the included runs of the job's dataset, resolved (what an evaluation unit carries)."""
    manifest = obs.open_store(ds_ref).get_json(ds_key)
    return {
        lib: obs.library(lib) for lib in sorted({r["library"] for r in manifest.get("runs", []) if r.get("included")})
    }


def snapshot_steps(out_store: Store) -> tuple[list[int], set[int]]:
    """(the steps of the snapshots in a job's output store, those of them evaluated), from one listing."""
    saved, evaluated = set(), set()
    for key in out_store.list(layout.PROGRESS):
        step = layout.progress_step(key)
        if step is None:
            continue
        if key == layout.progress_model_config_key(step):
            saved.add(step)
        elif key == layout.progress_evaluation_key(step):
            evaluated.add(step)
    return sorted(saved), evaluated & saved


def _snapshot_stage(
    job: PretrainJob,
    out_store: Store,
    libraries: Callable[[], dict[str, EnvLibrary]],
    obs: Observed,
    training_done: bool,
) -> Step | None:
    """Evaluation during training (`spec.evaluateEvery`) as units: one per snapshot without its evaluation, at
    most `spec.evaluateParallelism` in flight; once training is done and every snapshot is evaluated, the unit
    that writes the progress report. None where the trainer evaluates its own (`obs.evaluate_snapshots` false)
    or there is no `evaluateEvery`; Succeeded when nothing is left to do for now. A snapshot whose evaluation
    failed finally fails the job once training is done (as the local trainer does), not while it still trains."""
    if not (obs.evaluate_snapshots and job.spec.evaluateEvery):
        return None
    saved, evaluated = snapshot_steps(out_store)
    todo = [s for s in saved if s not in evaluated]
    t = tally([U.progress_unit(job, s, libraries()) for s in todo], out_store, obs) if todo else Tally()
    progress = f"snapshots {len(evaluated) + len(t.done)}/{len(saved)}"
    status: dict[str, Any] = {"snapshots": {"saved": len(saved), "evaluated": len(evaluated) + len(t.done)}}
    if t.failed and training_done:
        uid, why = next(iter(t.failed.items()))
        return Step(
            "Failed", "ProgressEvaluationFailed", f"evaluation during training {uid}: {why}", progress, status=status
        )
    if not t.settled:
        failed = f", {len(t.failed)} failed" if t.failed else ""
        return Step(
            "Running",
            "EvaluatingSnapshots",
            f"{len(t.running)} snapshot evaluation(s) running{failed}",
            progress,
            t.launch(job.spec.evaluateParallelism),
            status,
        )
    if not training_done or not saved:
        return Step("Succeeded", "NothingToDo", "", progress, status=status)
    report = U.progress_report_unit(job)
    pending = _unit_stage(tally([report], out_store, obs), "report")  # Failed: reason ReportFailed
    if pending:
        pending.progress, pending.status = f"{progress}, {pending.progress}", status
        return pending
    status["progressReport"] = out_store.url(report.done_key)
    return Step("Succeeded", "Completed", "", progress, status=status)


def _alongside(main: Step, snapshots: Step | None) -> Step:
    """The step of a PretrainJob: `main` (training, or what follows it) with the snapshot evaluations beside it —
    their actions added, their count in the progress and status; a failed one fails the job (unless `main`
    failed first), and one still running keeps a finished `main` Running."""
    if snapshots is None or main.phase == "Failed":
        return main
    status = {**main.status, **snapshots.status}
    progress = f"{main.progress}, {snapshots.progress}"
    if snapshots.phase == "Failed":
        return Step("Failed", snapshots.reason, snapshots.message, progress, status=status)
    if snapshots.phase == "Succeeded":
        return Step(main.phase, main.reason, main.message, progress, main.actions, status)
    if main.phase == "Succeeded":
        return Step(snapshots.phase, snapshots.reason, snapshots.message, progress, snapshots.actions, status)
    return Step(
        main.phase,
        main.reason,
        f"{main.message}; {snapshots.message}",
        progress,
        main.actions + snapshots.actions,
        status,
    )


def pretrain_step(job: PretrainJob, obs: Observed) -> Step:
    """PretrainJob: (no `spec.dataset`: the newest curated dataset of its store, `_chosen_dataset`) → the stages of
    `_pretrain_stages`."""
    if job.spec.dataset is not None:
        return _pretrain_stages(job, obs)
    chosen = obs.status.get("dataset")
    if not chosen:
        store = obs.open_store(job.spec.storage)
        found = list_datasets(store)
        if not found:
            return Step(
                "Pending",
                "NoDataset",
                f"no curated dataset in {store.url(layout.DATASETS)} yet (a CandidateSweep or `ldmctl dataset build` "
                "writes one); waiting for one, or give spec.dataset",
                "dataset",
            )
        chosen = found[-1].uri
    resolved = job.model_copy(update={"spec": job.spec.model_copy(update={"dataset": chosen})})
    step = _pretrain_stages(resolved, obs)
    step.status = {"dataset": chosen, **step.status}  # kept: every later step trains on the same one
    return step


def _pretrain_stages(job: PretrainJob, obs: Observed) -> Step:
    """PretrainJob: (its sweeps succeeded → curate its dataset) → pretrain (a PyTorchJob on a cluster) →
    evaluate by `spec.evaluation` (report included) → Succeeded.

    With `spec.evaluateEvery` and `obs.evaluate_snapshots` the snapshots the trainer saves are evaluated while it
    trains (`_snapshot_stage`), and go on beside the final evaluation after it; both finish before Succeeded."""
    name = job.metadata.name
    ds_ref, ds_key = dataset_location(job)
    if job.spec.sweeps:
        ds_store = obs.open_store(ds_ref)
        phases = {n: obs.phases.get(("CandidateSweep", n)) for n in job.spec.sweeps}
        failed = [n for n, p in phases.items() if p == "Failed"]
        if failed:
            return Step("Failed", "SweepFailed", f"CandidateSweep {', '.join(failed)} failed", "dataset")
        waiting = [n for n, p in phases.items() if p != "Succeeded"]
        if waiting:
            return Step(
                "Pending",
                "WaitingForSweeps",
                f"waiting for CandidateSweep {', '.join(waiting)}",
                f"sweeps {len(phases) - len(waiting)}/{len(phases)}",
            )
        dataset = layout.dataset_name_of_key(ds_key)
        if dataset is None:
            raise SpecError(
                f"PretrainJob/{name}: spec.dataset must be <store>/datasets/<name>[/manifest.json] "
                f"when spec.sweeps is set, got {job.spec.dataset!r}"
            )
        curate = U.curate_unit(dataset, list(job.spec.sweeps), ds_ref, _curation_of(job.spec.sweeps, obs))
        pending = _unit_stage(tally([curate], ds_store, obs), "curation")
        if pending:
            return pending
    # Without sweeps the dataset is the user's (`ldmctl dataset build`); the trainer names it if it is missing.

    out_store = obs.open_store(U.output_ref(job))
    # the dataset's manifest is read once, and only when a unit needs its libraries
    libraries = functools.cache(lambda: _dataset_libraries(ds_ref, ds_key, obs))
    train = U.pretrain_unit(job)
    pending = _unit_stage(tally([train], out_store, obs), "pretrain")
    snapshots = (
        None
        if pending is not None and pending.phase == "Failed"
        else _snapshot_stage(job, out_store, libraries, obs, training_done=pending is None)
    )
    if pending:
        return _alongside(pending, snapshots)
    status = {"model": out_store.url(layout.MODEL)}
    if job.spec.evaluation is None:
        return _alongside(
            Step("Succeeded", "Completed", "pretraining finished", "pretrain 1/1", status=status), snapshots
        )
    evaluation = U.evaluate_unit(job, libraries())
    pending = _unit_stage(tally([evaluation], out_store, obs), "evaluation")
    if pending:
        pending.status = status
        return _alongside(pending, snapshots)
    status.update(
        evaluation=out_store.url(evaluation.done_key), report=out_store.url(layout.report_prefix(name) + "report.md")
    )
    return _alongside(
        Step("Succeeded", "Completed", "pretrained and evaluated", "pretrain 1/1, evaluation 1/1", status=status),
        snapshots,
    )


STEPS: dict[str, Callable[[Any, Observed], Step]] = {
    "EnvLibrary": library_step,
    "CandidateSweep": sweep_step,
    "RefPolicyRun": refrun_step,
    "PretrainJob": pretrain_step,
}


def step(resource: Resource, obs: Observed) -> Step:
    """One step of `resource`'s state machine; an invalid spec (unknown library, candidate or env: a SpecError)
    becomes Failed with reason InvalidSpec and the message naming the field; a library that may yet be applied
    (`LibraryNotFound`) leaves it Pending."""
    try:
        return STEPS[resource.kind](resource, obs)
    except LibraryNotFound as exc:
        return Step("Pending", "LibraryNotFound", f"{exc}; waiting for it to be applied")
    except SpecError as exc:
        return Step("Failed", "InvalidSpec", str(exc))
