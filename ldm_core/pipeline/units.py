"""Work units: the one typed contract between the planner and the workers (what one process — a local worker or a
container of a Job — runs).

A unit carries everything it needs as JSON — the resolved EnvLibrary document (never just a name to look up),
the storage it writes to, the key whose existence means it is done and the key where a failure is recorded —
so a user library works in every unit, locally (its own venv) and in a pod (its image's env server sidecar).
Its arguments have one pydantic model per kind (`ARGS`: `TrialArgs`, `RankArgs`, …); `Unit.parsed()` validates
them, a worker reads typed fields. What grows with the size of a sweep (the rank unit's trial plan) is in storage
(`ldm_core.layout.sweep_rank_plan_key`), never in a unit: a Job's argv stays small at any N.

Light on purpose (standard library, pydantic specs, layout, storage): the operator imports this module and no
other of the pipeline's workers; running a unit is `ldm_core.pipeline.worker.run_unit` (`ldmctl internal unit
KIND --unit JSON`, and the local executor's workers), which only workers import.
"""

from __future__ import annotations

import json
from collections.abc import Container, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, ConfigDict

from ldm_core import layout
from ldm_core.errors import PermanentError
from ldm_core.specs import CandidateSweep, EnvLibrary, PretrainJob, RefPolicyRunSpec, StorageRef
from ldm_core.specs.sweep import Curation
from ldm_core.storage import Store, open_store

UNIT_KINDS = ("probe", "trial", "rank", "refrun", "curate", "pretrain", "evaluate", "progress")
PROGRESS_REPORT_ID = "progress-report"


# --- the arguments of each kind ---------------------------------------------------------------------------
class UnitArgs(BaseModel):
    """What every unit carries: the store its records live in."""

    model_config = ConfigDict(extra="forbid")

    storage: StorageRef


class ProbeArgs(UnitArgs):
    """Probe `library` and write its catalog."""

    library: EnvLibrary


class TrialArgs(UnitArgs):
    """One trial of a sweep: `candidate` trained on `env_id` of `library` with one seed."""

    sweep: str
    library: EnvLibrary
    env_id: str
    candidate: str
    seed: int
    budget: int
    num_envs: int
    tensorboard: bool = False  # write SB3's TensorBoard logs beside the result (the sweep's `spec.tensorboard`)

    @property
    def id(self) -> str:
        """The trial's id (`ldm_core.layout.trial_id`)."""
        return layout.trial_id(self.env_id, self.candidate, self.seed, self.budget, self.num_envs)


class RankArgs(UnitArgs):
    """Rank a sweep's trials; what to rank is the sweep's rank plan in storage (`layout.sweep_rank_plan_key`)."""

    sweep: CandidateSweep


class RefRunArgs(UnitArgs):
    """One reference-policy run."""

    spec: RefPolicyRunSpec
    library: EnvLibrary


class CurateArgs(UnitArgs):
    """Curate the reference runs of `sweeps` into dataset `dataset`."""

    dataset: str
    sweeps: list[str]
    curation: Curation


class PretrainArgs(UnitArgs):
    """Pretrain the job's model."""

    job: PretrainJob


class EvaluateArgs(UnitArgs):
    """Evaluate the job's model on the dataset's envs (`libraries` resolved by the planner)."""

    job: PretrainJob
    libraries: dict[str, EnvLibrary]


class ProgressArgs(UnitArgs):
    """Evaluate the training snapshot of `step`, or (no step) write the job's progress report."""

    job: PretrainJob
    step: int | None = None
    libraries: dict[str, EnvLibrary] = {}


ARGS: dict[str, type[UnitArgs]] = {
    "probe": ProbeArgs,
    "trial": TrialArgs,
    "rank": RankArgs,
    "refrun": RefRunArgs,
    "curate": CurateArgs,
    "pretrain": PretrainArgs,
    "evaluate": EvaluateArgs,
    "progress": ProgressArgs,
}


@dataclass(frozen=True)
class Unit:
    """One unit of work and the storage records that say whether it is done or why it failed."""

    kind: str
    id: str  # DNS-label-safe, unique among its owner's units
    args: dict[str, Any] = field(default_factory=dict)  # JSON of ARGS[kind]; always holds "storage"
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

    def parsed(self) -> Any:
        """The arguments as the kind's model (`ARGS`); a document that does not validate is a permanent error."""
        return ARGS[self.kind].model_validate(self.args)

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


# which envs a library has, not how to make one
_ENUMERATION = frozenset({"envIds", "envPrefix", "envRegex", "exclude", "maxEnvs"})


def library_doc(library: EnvLibrary, env_id: str | None = None) -> dict[str, Any]:
    """An EnvLibrary as the JSON a unit carries (status dropped); with `env_id`, narrowed to it (`for_env`)."""
    doc = library.model_dump(mode="json", exclude={"status"}, exclude_none=True)
    doc["metadata"] = {k: v for k, v in doc["metadata"].items() if k in ("name", "labels", "annotations")}
    return doc if env_id is None else for_env(doc, env_id)


def for_env(doc: dict[str, Any], env_id: str) -> dict[str, Any]:
    """A library document (`library_doc`) for a trial's one env: its enumeration (ids, prefix, regex, exclusions)
    replaced by that env, so a trial's Job stays small whatever the library lists."""
    return {**doc, "spec": {**{k: v for k, v in doc["spec"].items() if k not in _ENUMERATION}, "envIds": [env_id]}}


def _storage_doc(ref: StorageRef) -> dict[str, Any]:
    return ref.model_dump(mode="json", exclude_none=True)


def _args(kind: str, **docs: Any) -> dict[str, Any]:
    """A unit's arguments as JSON (documents already dumped); the keys are the kind's fields, checked here."""
    unknown = set(docs) - set(ARGS[kind].model_fields)
    assert not unknown, f"{kind} unit: no such argument(s) {sorted(unknown)}"
    return docs


# --- unit builders (pure) ---------------------------------------------------------------------------------
def probe_unit(library: EnvLibrary, storage: StorageRef) -> Unit:
    """Probe `library` and write its catalog into `storage`."""
    name = library.metadata.name
    args = _args("probe", library=library_doc(library), storage=_storage_doc(storage))
    return Unit("probe", "probe", args, layout.catalog_key(name), layout.catalog_failure_key(name))


def trial_unit(trial: TrialArgs) -> Unit:
    """One trial of a sweep as a unit (a changed budget is a new trial)."""
    args = trial.model_dump(mode="json", exclude_none=True)
    args["library"] = library_doc(trial.library, trial.env_id)
    return Unit(
        "trial",
        trial.id,
        args,
        layout.trial_key(trial.sweep, trial.id),
        layout.trial_failure_key(trial.sweep, trial.id),
    )


def trial_units(sweep: CandidateSweep, library: EnvLibrary, pairs: Sequence[tuple[str, str]]) -> list[Unit]:
    """The trials of a sweep, every seed of each (env id, candidate) pair, as units (with the sweep's
    `tensorboard`, each writes SB3's TensorBoard logs). Their storage document, and the library's of each env, are
    built once and shared: a sweep of 10,000 trials is planned on every pass."""
    s, name = sweep.spec, sweep.metadata.name
    base = _args(
        "trial",
        sweep=name,
        budget=s.budget,
        num_envs=s.numEnvs,
        storage=_storage_doc(s.storage),
        **({"tensorboard": True} if s.tensorboard else {}),
    )
    out = []
    full = library_doc(library)
    docs = {env_id: for_env(full, env_id) for env_id in dict.fromkeys(env for env, _ in pairs)}
    for env_id, candidate in pairs:
        for seed in s.seeds:
            tid = layout.trial_id(env_id, candidate, seed, s.budget, s.numEnvs)
            args = {**base, "library": docs[env_id], "env_id": env_id, "candidate": candidate, "seed": seed}
            out.append(Unit("trial", tid, args, layout.trial_key(name, tid), layout.trial_failure_key(name, tid)))
    return out


def rank_unit(sweep: CandidateSweep) -> Unit:
    """Rank a sweep's trials (pairwise Welch tests, `ldm_core.autorl.ranking`) into its `result.json`, by the
    sweep's rank plan in storage (`rank_plan`)."""
    name = sweep.metadata.name
    doc = sweep.model_dump(mode="json", exclude={"status"}, exclude_none=True)
    doc["metadata"] = {"name": name}
    args = _args("rank", sweep=doc, storage=_storage_doc(sweep.spec.storage))
    return Unit("rank", "rank", args, layout.sweep_result_key(name), layout.sweep_rank_failure_key(name))


def rank_plan(
    trials: Sequence[Unit], incompatible: Sequence[Mapping[str, str]], errors: Mapping[str, str]
) -> dict[str, Any]:
    """What a sweep's rank unit ranks (written at `layout.sweep_rank_plan_key`): the planned trials (id, env,
    candidate, seed), the (env, candidate) pairs skipped and why, and trial id → why a trial whose retries ran
    out failed, for one that left no failure record."""
    return {
        "trials": [
            {"id": u.id, "env_id": u.args["env_id"], "candidate": u.args["candidate"], "seed": u.args["seed"]}
            for u in trials
        ],
        "incompatible": [dict(i) for i in incompatible],
        "errors": dict(errors),
    }


def refrun_unit(spec: RefPolicyRunSpec, library: EnvLibrary) -> Unit:
    """One reference-policy run."""
    args = _args(
        "refrun",
        spec=spec.model_dump(mode="json", exclude_none=True),
        library=library_doc(library),
        storage=_storage_doc(spec.storage),
    )
    return Unit("refrun", "refrun", args, layout.manifest_key(spec.run_id), layout.run_failure_key(spec.run_id))


def curate_unit(dataset: str, sweeps: list[str], storage: StorageRef, curation: dict[str, Any] | None = None) -> Unit:
    """Curate the reference runs of `sweeps` into dataset `dataset` (`curation`: a sweep's `spec.curation`)."""
    args = _args(
        "curate", dataset=dataset, sweeps=list(sweeps), storage=_storage_doc(storage), curation=dict(curation or {})
    )
    return Unit("curate", "curate", args, layout.dataset_key(dataset), layout.dataset_failure_key(dataset))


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
    args = _args("pretrain", job=_job_doc(job), storage=_storage_doc(output_ref(job)))
    return Unit("pretrain", "pretrain", args, layout.MODEL_CONFIG, layout.pretrain_failure_key("pretrain"))


def _libraries_doc(libraries: Mapping[str, EnvLibrary]) -> dict[str, Any]:
    return {k: library_doc(v) for k, v in sorted(libraries.items())}


def evaluate_unit(job: PretrainJob, libraries: Mapping[str, EnvLibrary]) -> Unit:
    """Evaluate the job's model by its `spec.evaluation` on the dataset's envs (`libraries` resolved)."""
    name = job.metadata.name
    args = _args(
        "evaluate", job=_job_doc(job), libraries=_libraries_doc(libraries), storage=_storage_doc(output_ref(job))
    )
    return Unit("evaluate", "evaluate", args, layout.evaluation_key(name), layout.evaluation_failure_key(name))


def progress_unit(job: PretrainJob, step: int, libraries: Mapping[str, EnvLibrary]) -> Unit:
    """Evaluate the snapshot of `step` (evaluation during training, `spec.evaluateEvery`) by `spec.evaluation`
    on the dataset's envs (`libraries` resolved), as `ldm_core.evaluate.progress` does locally."""
    args = _args(
        "progress",
        job=_job_doc(job),
        step=step,
        libraries=_libraries_doc(libraries),
        storage=_storage_doc(output_ref(job)),
    )
    return Unit(
        "progress",
        f"progress-{step:08d}",
        args,
        layout.progress_evaluation_key(step),
        layout.progress_evaluation_failure_key(step),
    )


def progress_report_unit(job: PretrainJob) -> Unit:
    """Write the training-progress figure of the job (`progress/report/`) from its evaluated snapshots."""
    args = _args("progress", job=_job_doc(job), storage=_storage_doc(output_ref(job)))
    return Unit(
        "progress",
        PROGRESS_REPORT_ID,
        args,
        layout.progress_report_key("json"),
        layout.pretrain_failure_key(PROGRESS_REPORT_ID),
    )


# --- whether a unit is done -------------------------------------------------------------------------------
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
