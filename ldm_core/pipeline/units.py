"""Work units: what one process (a local worker or a container of a Job) runs, and the one function that runs it.

A unit carries everything it needs as JSON — the resolved EnvLibrary document (never just a name to look up),
the storage it writes to, the key whose existence means it is done and the key where a failure is recorded —
so a user library works in every unit, locally (its own venv) and in a pod (its image's env server sidecar).

    run_unit(unit)   the single entry point: `ldmctl internal unit KIND --unit JSON` (a Job's container) and the
                     local executor's workers call it

Importing this module is light (standard library, pydantic specs, layout, storage): the operator builds units
without pyarrow, scipy, gymnasium or torch; each `_run_*` imports what its work needs.

A failure is recorded at the unit's `failure_key` with `deterministic` true when the error is permanent
(`ldm_core.errors`: an invalid spec, an incompatible candidate, an env the library lacks, a run that learns
nothing); the planner then fails the owner with that reason instead of retrying.
"""

from __future__ import annotations

import functools
import json
import traceback
from collections.abc import Callable, Container, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

from ldm_core import layout
from ldm_core.errors import PermanentError, is_permanent
from ldm_core.specs import CandidateSweep, EnvLibrary, PretrainJob, RefPolicyRunSpec, StorageRef
from ldm_core.specs.common import dns_slug, short_digest
from ldm_core.storage import Store, open_store

UNIT_KINDS = ("probe", "trial", "rank", "refrun", "curate", "pretrain", "evaluate", "progress")


@dataclass(frozen=True)
class Unit:
    """One unit of work and the storage records that say whether it is done or why it failed."""

    kind: str
    id: str  # DNS-label-safe, unique among its owner's units
    args: dict[str, Any] = field(default_factory=dict)  # JSON; always holds "storage" (a StorageRef document)
    done_key: str = ""
    failure_key: str = ""

    def to_json(self) -> dict[str, Any]:
        """The unit as a JSON document (what `--unit` receives)."""
        return {
            "kind": self.kind,
            "id": self.id,
            "args": self.args,
            "done_key": self.done_key,
            "failure_key": self.failure_key,
        }

    def arg(self) -> str:
        """Compact JSON for a command line."""
        return json.dumps(self.to_json(), separators=(",", ":"), sort_keys=True)

    @classmethod
    def from_json(cls, doc: Mapping[str, Any] | str) -> Unit:
        """Parse a unit document (a dict or its JSON text)."""
        d = json.loads(doc) if isinstance(doc, str) else doc
        if d.get("kind") not in UNIT_KINDS:
            raise PermanentError(f"--unit: kind must be one of {', '.join(UNIT_KINDS)}, got {d.get('kind')!r}")
        return cls(
            kind=d["kind"],
            id=d["id"],
            args=dict(d.get("args") or {}),
            done_key=d.get("done_key", ""),
            failure_key=d.get("failure_key", ""),
        )

    @property
    def storage(self) -> StorageRef:
        """The store the unit's records live in."""
        return StorageRef.model_validate(self.args["storage"])

    def store(self) -> Store:
        """Open that store."""
        return store_of(self.storage)


def store_of(ref: StorageRef) -> Store:
    """Open the store a storage block names."""
    return open_store(ref.uri, endpoint=ref.endpoint, region=ref.region)


def library_doc(library: EnvLibrary) -> dict[str, Any]:
    """An EnvLibrary as the JSON a unit carries (status dropped)."""
    doc = library.model_dump(mode="json", exclude={"status"}, exclude_none=True)
    doc["metadata"] = {k: v for k, v in doc["metadata"].items() if k in ("name", "labels", "annotations")}
    return doc


def _storage_doc(ref: StorageRef) -> dict[str, Any]:
    return ref.model_dump(mode="json", exclude_none=True)


# --- unit builders (pure) ---------------------------------------------------------------------------------
def probe_unit(library: EnvLibrary, storage: StorageRef) -> Unit:
    """Probe `library` and write its catalog into `storage`."""
    name = library.metadata.name
    return Unit(
        "probe",
        "probe",
        {"library": library_doc(library), "storage": _storage_doc(storage)},
        layout.catalog_key(name),
        layout.catalog_failure_key(name),
    )


@functools.lru_cache(maxsize=65536)  # a sweep's trials are planned again on every pass (10,000s of ids)
def trial_id(env_id: str, candidate: str, seed: int, budget: int, num_envs: int) -> str:
    """Deterministic, DNS-label-safe trial id, unique within its sweep (a changed budget is a new trial)."""
    ident = f"{env_id}|{candidate}|{seed}|{budget}|{num_envs}"
    return f"{dns_slug(env_id, 30)}-{candidate.lower()}-s{seed}-{short_digest(ident, 8)}"


def ref_run_id(library: str, env_id: str, candidate: str, seed: int, budget: int, num_envs: int) -> str:
    """Deterministic, DNS-label-safe run id from (library, env, candidate, seed, budget, sub-env count)."""
    key = f"{library}|{env_id}|{candidate}|{seed}|{budget}|{num_envs}"
    return f"{dns_slug(f'{library}-{env_id}', 30)}-{candidate.lower()}-s{seed}-{short_digest(key, 10)}"


def trial_unit(
    sweep: str,
    library: EnvLibrary,
    env_id: str,
    candidate: str,
    seed: int,
    budget: int,
    num_envs: int,
    storage: StorageRef,
) -> Unit:
    """One trial of a sweep: a candidate trained on an env with one seed (a changed budget is a new trial)."""
    return trial_units(sweep, library, [(env_id, candidate, seed, budget, num_envs)], storage)[0]


def trial_units(
    sweep: str,
    library: EnvLibrary,
    trials: Sequence[tuple[str, str, int, int, int]],
    storage: StorageRef,
    tensorboard: bool = False,
) -> list[Unit]:
    """The trials (env id, candidate, seed, budget, sub-envs) of a sweep as units (`tensorboard`: each writes
    SB3's TensorBoard logs). Their library and storage documents are built once and shared: a sweep of 10,000
    trials is planned on every pass."""
    lib, store = library_doc(library), _storage_doc(storage)
    out = []
    for env_id, candidate, seed, budget, num_envs in trials:
        tid = trial_id(env_id, candidate, seed, budget, num_envs)
        args = {
            "sweep": sweep,
            "library": lib,
            "env_id": env_id,
            "candidate": candidate,
            "seed": seed,
            "budget": budget,
            "num_envs": num_envs,
            "storage": store,
            **({"tensorboard": True} if tensorboard else {}),
        }
        out.append(Unit("trial", tid, args, layout.trial_key(sweep, tid), layout.trial_failure_key(sweep, tid)))
    return out


def rank_unit(
    sweep: CandidateSweep,
    trials: list[tuple[str, str, int]],
    incompatible: list[dict[str, str]],
    errors: Mapping[str, str],
) -> Unit:
    """Rank a sweep's trials (pairwise Welch tests, `ldm_core.autorl.ranking`) into its `result.json`.

    `trials`: the planned (env, candidate, seed) triples (budget, sub-envs and library are the sweep's);
    `incompatible`: the (env, candidate) pairs skipped and why; `errors`: trial id → why a trial whose
    retries ran out failed, for one that left no failure record."""
    name = sweep.metadata.name
    doc = sweep.model_dump(mode="json", exclude={"status"}, exclude_none=True)
    doc["metadata"] = {"name": name}
    args = {
        "sweep": doc,
        "trials": [list(t) for t in trials],
        "incompatible": list(incompatible),
        "errors": dict(errors),
        "storage": _storage_doc(sweep.spec.storage),
    }
    return Unit("rank", "rank", args, layout.sweep_result_key(name), layout.sweep_rank_failure_key(name))


def refrun_unit(spec: RefPolicyRunSpec, library: EnvLibrary) -> Unit:
    """One reference-policy run."""
    run_id = ref_run_id(spec.library, spec.envId, spec.candidate, spec.seed, spec.budget, spec.numEnvs)
    args = {
        "spec": spec.model_dump(mode="json", exclude_none=True),
        "library": library_doc(library),
        "storage": _storage_doc(spec.storage),
    }
    return Unit("refrun", "refrun", args, layout.manifest_key(run_id), layout.run_failure_key(run_id))


def curate_unit(dataset: str, sweeps: list[str], storage: StorageRef, curation: dict[str, Any] | None = None) -> Unit:
    """Curate the reference runs of `sweeps` into dataset `dataset` (`curation`: a sweep's `spec.curation`)."""
    return Unit(
        "curate",
        "curate",
        {
            "dataset": dataset,
            "sweeps": list(sweeps),
            "storage": _storage_doc(storage),
            "curation": dict(curation or {}),
        },
        layout.dataset_key(dataset),
        layout.dataset_failure_key(dataset),
    )


def _job_doc(job: PretrainJob) -> dict[str, Any]:
    doc = job.model_dump(mode="json", exclude={"status"}, exclude_none=True)
    doc["metadata"] = {k: v for k, v in doc["metadata"].items() if k in ("name", "namespace", "labels")}
    return doc


def output_ref(job: PretrainJob) -> StorageRef:
    """The output store of a PretrainJob (its checkpoints, model and evaluations)."""
    s = job.spec.storage
    return StorageRef(uri=job.spec.output, endpoint=s.endpoint, region=s.region, secretName=s.secretName)


def pretrain_unit(job: PretrainJob) -> Unit:
    """Pretrain the job's model (done once the final model's config is in the output store)."""
    return Unit(
        "pretrain",
        "pretrain",
        {"job": _job_doc(job), "storage": _storage_doc(output_ref(job))},
        layout.MODEL_CONFIG,
        layout.pretrain_failure_key("pretrain"),
    )


def evaluate_unit(job: PretrainJob, libraries: Mapping[str, EnvLibrary]) -> Unit:
    """Evaluate the job's model by its `spec.evaluation` on the dataset's envs (`libraries` resolved)."""
    name = job.metadata.name
    args = {
        "job": _job_doc(job),
        "libraries": {k: library_doc(v) for k, v in sorted(libraries.items())},
        "storage": _storage_doc(output_ref(job)),
    }
    return Unit("evaluate", "evaluate", args, layout.evaluation_key(name), layout.evaluation_failure_key(name))


PROGRESS_REPORT_ID = "progress-report"


def progress_unit(job: PretrainJob, step: int, libraries: Mapping[str, EnvLibrary]) -> Unit:
    """Evaluate the snapshot of `step` (evaluation during training, `spec.evaluateEvery`) by `spec.evaluation`
    on the dataset's envs (`libraries` resolved), as `ldm_core.evaluate.progress` does locally."""
    args = {
        "job": _job_doc(job),
        "step": step,
        "libraries": {k: library_doc(v) for k, v in sorted(libraries.items())},
        "storage": _storage_doc(output_ref(job)),
    }
    return Unit(
        "progress",
        f"progress-{step:08d}",
        args,
        layout.progress_evaluation_key(step),
        layout.progress_evaluation_failure_key(step),
    )


def progress_report_unit(job: PretrainJob) -> Unit:
    """Write the training-progress figure of the job (`progress/report/`) from its evaluated snapshots."""
    return Unit(
        "progress",
        PROGRESS_REPORT_ID,
        {"job": _job_doc(job), "storage": _storage_doc(output_ref(job))},
        layout.progress_report_key("json"),
        layout.pretrain_failure_key(PROGRESS_REPORT_ID),
    )


# --- running a unit ---------------------------------------------------------------------------------------
def _library(doc: Mapping[str, Any]) -> EnvLibrary:
    return EnvLibrary.model_validate(doc)


def _run_probe(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.envs.probe import probe_library, raise_for_error, summarize

    catalog = probe_library(_library(unit.args["library"]), progress=False, store=store)
    if catalog["error"]:  # retried when the library did not start (its venv failed to install), not when refused
        store.delete(unit.done_key)
        raise_for_error(catalog)
    return summarize(catalog)


def _run_trial(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.trial import run_trial

    a = unit.args
    result = run_trial(
        unit.id,
        _library(a["library"]),
        a["env_id"],
        a["candidate"],
        int(a["seed"]),
        int(a["budget"]),
        int(a["num_envs"]),
        tensorboard_to=store.sub(layout.trial_tensorboard_prefix(a["sweep"], unit.id))
        if a.get("tensorboard")
        else None,
    )
    store.put_json(unit.done_key, result.to_json())
    return {"trial": unit.id, "score": result.score, "result": store.url(unit.done_key)}


def _run_rank(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.ranking import sweep_result
    from ldm_core.pipeline.plan import TrialUnit

    a = unit.args
    sweep = CandidateSweep.model_validate(a["sweep"])
    s = sweep.spec
    trials = [
        TrialUnit(sweep.metadata.name, s.library, env, cid, int(seed), s.budget, s.numEnvs)
        for env, cid, seed in a["trials"]
    ]
    result = sweep_result(sweep, trials, store, a.get("incompatible", []), a.get("errors", {}))
    store.put_json(unit.done_key, result)
    return {"sweep": sweep.metadata.name, "selection": result["selection"], "result": store.url(unit.done_key)}


def _run_refrun(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.refrun import run_reference

    manifest = run_reference(
        RefPolicyRunSpec.model_validate(unit.args["spec"]), store, library=_library(unit.args["library"])
    )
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
    from ldm_core.specs.sweep import Curation

    curation = Curation.model_validate(unit.args.get("curation") or {})
    ds = build_dataset(
        store,
        unit.args["dataset"],
        sweeps=unit.args["sweeps"],
        final_policy_check=curation.finalPolicyCheck,
        final_tolerance=curation.finalPolicyTolerance,
    )
    return {
        "dataset": store.url(unit.done_key),
        "runs": len(ds.runs),
        "included": len(ds.included),
        "transitions": sum(r.transitions for r in ds.included),
    }


def _run_pretrain(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.train.job import run_pretrain_job

    return run_pretrain_job(PretrainJob.model_validate(unit.args["job"]))


def _env_opener(unit: Unit) -> Callable[[str, str, int], Any]:
    """`make_env(library, env_id, seed)` over the libraries an evaluation unit carries (resolved by the planner)."""
    from ldm_core.envs.launch import make_env

    libraries = {k: _library(v) for k, v in unit.args["libraries"].items()}

    def open_env(library: str, env_id: str, seed: int) -> Any:
        if library not in libraries:
            raise PermanentError(f"library {library!r} of the dataset was not resolved for the evaluation")
        return make_env(libraries[library], env_id, seed=seed)

    return open_env


def _run_evaluate(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.evaluate.job import evaluate_model, report_summary, resolve_model
    from ldm_core.specs import EvaluationSpec

    job = PretrainJob.model_validate(unit.args["job"])
    model_uri, out = resolve_model(job.spec.output)
    result = evaluate_model(
        model_uri,
        job.spec.dataset,
        job.spec.evaluation or EvaluationSpec(),
        out,
        job.metadata.name,
        progress=False,
        make_env=_env_opener(unit),
    )
    return report_summary(out, result)


def _run_progress(unit: Unit, store: Store) -> dict[str, Any]:
    from ldm_core.evaluate.progress import evaluate_snapshot, write_progress_report

    job = PretrainJob.model_validate(unit.args["job"])
    if unit.id == PROGRESS_REPORT_ID:
        return write_progress_report(store, job.metadata.name)
    return evaluate_snapshot(job.spec, int(unit.args["step"]), make_env=_env_opener(unit))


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


_SELECTION = ("envIds", "envPrefix", "envRegex", "exclude", "maxEnvs", "storage")


def is_done(unit: Unit, store: Store, present: Container[str] | None = None) -> bool:
    """Whether the unit's result is in storage: its done key exists (in `present`, the keys listed once for many
    units, when given). For a probe, the catalog must be of the same library definition (packages, API, kwargs,
    …) and cover the envs the unit asks for: its explicit `envIds`, or the same env selection — so a changed
    library or selection is probed again."""
    if not unit.done_key or not (unit.done_key in present if present is not None else store.exists(unit.done_key)):
        return False
    if unit.kind != "probe":
        return True
    from ldm_core.specs import EnvLibrarySpec

    catalog = store.get_json(unit.done_key)
    if catalog.get("spec") is None:
        return False
    probed = EnvLibrarySpec.model_validate(catalog["spec"])
    wanted = EnvLibrarySpec.model_validate(unit.args["library"]["spec"])
    if probed.model_dump(exclude=set(_SELECTION)) != wanted.model_dump(exclude=set(_SELECTION)):
        return False
    if wanted.envIds and not wanted.envPrefix and not wanted.envRegex:
        return set(wanted.envIds) <= {r.get("id") for r in catalog.get("envs", [])}
    return probed.model_dump(include=set(_SELECTION) - {"storage"}) == wanted.model_dump(
        include=set(_SELECTION) - {"storage"}
    )


def run_unit(unit: Unit | Mapping[str, Any] | str) -> dict[str, Any]:
    """Run one unit: skipped when its result exists; on success its failure record is removed; on an error the
    reason is recorded at its failure key (with `deterministic`) and the exception re-raised → a summary dict."""
    u = unit if isinstance(unit, Unit) else Unit.from_json(unit)
    store = u.store()
    if is_done(u, store):
        return {"unit": u.id, "skipped": "already done", "result": store.url(u.done_key)}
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
