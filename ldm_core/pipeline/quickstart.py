"""`ldmctl quickstart`: the whole LDM pipeline on one machine — libraries in, a pretrained model's report out.

Stages (each one the owning area's public function; storage is the record, so a second run reuses every stage
that is done and resumes the one that was interrupted):

1. onboard   `ldm_core.envs.probe.probe_library` on each suite library, restricted to the suite's envs
2. sweeps    `ldm_core.pipeline.local.run_sweep` per CandidateSweep: trials → ranking → reference runs
3. dataset   `ldm_core.autorl.curate.build_dataset` over every sweep → one curated dataset
4. pretrain  `ldm_core.train.job.run_pretrain_job` on that dataset
5. evaluate  `ldm_core.evaluate.job.evaluate_model` (the paper's protocol) against the reference runs
6. report    `ldm_core.evaluate.report.write_report` → report.md / report.html / threshold.png / CSVs

The suite is data (`SUITE`): one CandidateSweep per library plus one PretrainJob, built by `build_resources`
and shipped as YAML in `examples/quickstart/` (`quickstart.yaml` = the default small budgets,
`full.yaml` = the paper's settings: 3M transitions, every compatible candidate, top-3, the 308M preset).
Any such multi-document file runs through the same stages with `ldmctl quickstart -f FILE`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import yaml
from rich.console import Console

from ldm_core.specs import CandidateSweep, EvaluationSpec, PretrainJob, Resource, SpecError, load_documents
from ldm_core.specs.common import Metadata, StorageRef
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.specs.sweep import CandidateSweepSpec
from ldm_core.storage import Store, open_store

console = Console(stderr=True)

NAME = "quickstart"
DEFAULT_STORE = "./ldm-store"
TIMINGS_KEY = "quickstart/{name}/timings.json"


@dataclass(frozen=True)
class SuiteLibrary:
    """One library of the built-in suite and the sweep settings of its quickstart run."""

    library: str
    envs: tuple[str, ...]  # envs the candidate sweep trains on
    ref_envs: tuple[str, ...]  # envs that get reference runs (and end up in the dataset and the evaluation)
    candidates: tuple[str, ...]
    budget: int  # transitions per sweep trial
    ref_budget: int  # transitions per reference run
    num_envs: int
    top_n: int


# Chosen so that small SB3 budgets give each env a clear poor → reference learning curve on a CPU and the
# final deterministic policy is worth imitating (docs/quickstart.md, "Why these envs"). Candidates: the
# paper's ids; the sweep ranks them and the top-N compatible ones train the reference runs of every env.
SUITE: tuple[SuiteLibrary, ...] = (
    SuiteLibrary("classic-control", ("CartPole-v1", "Acrobot-v1"), ("CartPole-v1", "Acrobot-v1"), ("C8", "C10"),
                 budget=4000, ref_budget=50000, num_envs=4, top_n=1),
    SuiteLibrary("mujoco", ("InvertedPendulum-v5",), ("InvertedPendulum-v5",), ("C8", "C10"),
                 budget=4000, ref_budget=24000, num_envs=4, top_n=1),
    SuiteLibrary("toy-text", ("Taxi-v4",), ("Taxi-v4",), ("C7", "C8"),
                 budget=4000, ref_budget=40000, num_envs=4, top_n=1),
    SuiteLibrary("minigrid", ("MiniGrid-Empty-5x5-v0",), ("MiniGrid-Empty-5x5-v0", "MiniGrid-Empty-Random-5x5-v0"),
                 ("C8", "C10"), budget=4000, ref_budget=20000, num_envs=2, top_n=1),
)

# The small model and schedule of the quickstart (CPU, minutes) and the paper's (GPU nodes, days).
QUICK_PRETRAIN = dict(preset="tiny", context=64, steps=600, batchSize=32, lr=1e-3, checkpointEvery=200,
                      sampling="runs", seed=0)
FULL_PRETRAIN = dict(preset="308M", steps=100_000, batchSize=1024, lr=2.5e-4, checkpointEvery=1000,
                     sampling="runs", seed=0)
QUICK_EVAL = EvaluationSpec(rollouts=2, episodes=10, maxStepsPerEpisode=500)
FULL_EVAL = EvaluationSpec(rollouts=2, episodes=10)


def build_resources(store_uri: str = DEFAULT_STORE, full: bool = False, name: str = NAME,
                    suite: Sequence[SuiteLibrary] = SUITE) -> list[Resource]:
    """The quickstart's resources: one CandidateSweep per suite library, then the PretrainJob (with evaluation).

    `full` switches to the paper's settings on the suite's libraries: 5 sweep envs picked per library, reference
    runs on every env of the library (cap 250), 3M transitions per trial and reference run, every compatible
    candidate, top-3, the 308M preset with batch 1024.
    """
    storage = StorageRef(uri=store_uri)
    out: list[Resource] = []
    for lib in suite:
        spec = CandidateSweepSpec(
            library=lib.library, envs=[] if full else list(lib.envs), maxEnvs=5,
            candidates=[] if full else list(lib.candidates), budget=3_000_000 if full else lib.budget,
            refBudget=3_000_000 if full else lib.ref_budget, numEnvs=lib.num_envs, topN=3 if full else lib.top_n,
            refEnvs=[] if full else list(lib.ref_envs), maxRefEnvs=250, storage=storage)
        out.append(CandidateSweep(metadata=Metadata(name=f"{name}-{lib.library}"), spec=spec))
    pretrain = FULL_PRETRAIN if full else QUICK_PRETRAIN
    out.append(PretrainJob(
        metadata=Metadata(name=name),
        spec=PretrainJobSpec(dataset=f"{store_uri.rstrip('/')}/datasets/{name}/manifest.json",
                             output=f"{store_uri.rstrip('/')}/models/{name}", storage=storage,
                             evaluation=FULL_EVAL if full else QUICK_EVAL, **pretrain)))
    return out


def use_local_gpus(resources: Sequence[Resource]) -> None:
    """Give the PretrainJob every CUDA GPU of this machine (the `--full` run; the shipped YAML says 0 = CPU)."""
    import torch

    if torch.cuda.is_available():
        for r in resources:
            if isinstance(r, PretrainJob) and r.spec.gpusPerNode == 0:
                r.spec.gpusPerNode = torch.cuda.device_count()


def to_yaml(resources: Sequence[Resource]) -> str:
    """Multi-document YAML of `resources` (what `examples/quickstart/*.yaml` hold)."""
    docs = [r.model_dump(mode="json", exclude={"status"}, exclude_unset=True) for r in resources]
    for doc, r in zip(docs, resources):  # apiVersion/kind are defaults, never "set"
        doc["apiVersion"], doc["kind"] = r.apiVersion, r.kind
    return yaml.safe_dump_all([{k: d[k] for k in ("apiVersion", "kind", "metadata", "spec")} for d in docs],
                              sort_keys=False)


def split_resources(resources: Sequence[Resource]) -> tuple[list[CandidateSweep], PretrainJob]:
    """The sweeps and the one PretrainJob of a pipeline file (a clear error otherwise)."""
    sweeps = [r for r in resources if isinstance(r, CandidateSweep)]
    jobs = [r for r in resources if isinstance(r, PretrainJob)]
    others = [f"{r.kind}/{r.metadata.name}" for r in resources if not isinstance(r, (CandidateSweep, PretrainJob))]
    if len(jobs) != 1 or not sweeps or others:
        raise SpecError(f"a pipeline file needs CandidateSweeps and exactly one PretrainJob; got {len(sweeps)} "
                        f"sweeps, {len(jobs)} PretrainJobs" + (f", and unsupported {others}" if others else ""))
    return sweeps, jobs[0]


def load_pipeline(path: str) -> list[Resource]:
    """Resources of a pipeline YAML file (validated; errors name the field)."""
    resources = load_documents(path)
    split_resources(resources)
    return resources


# ----------------------------------------------------------------------------------------------- stages
def _onboard(sweeps: Sequence[CandidateSweep], store: Store) -> dict[str, Any]:
    from ldm_core.envs.libraries import get_library
    from ldm_core.envs.probe import catalog_key, probe_library, summarize

    out = {}
    for sweep in sweeps:
        lib = get_library(sweep.spec.library)
        envs = list(dict.fromkeys([*sweep.spec.envs, *sweep.spec.refEnvs]))
        name = lib.metadata.name
        if store.exists(catalog_key(name)):
            catalog = store.get_json(catalog_key(name))
            if {e["id"] for e in catalog["envs"] if e["ok"]} >= set(envs):
                out[name] = summarize(catalog)
                continue
        if envs:  # probe just the envs the pipeline uses (a library like minigrid has dozens)
            spec = lib.spec.model_copy(update={"envIds": envs, "envPrefix": None, "envRegex": None,
                                               "maxEnvs": max(len(envs), 1)})
            lib = lib.model_copy(update={"spec": spec})
        catalog = probe_library(lib, store_uri=store.uri)
        if catalog["error"] or catalog["failed"]:
            raise RuntimeError(f"library {name}: onboarding failed: {summarize(catalog)}")
        out[name] = summarize(catalog)
    return out


def _sweeps(sweeps: Sequence[CandidateSweep]) -> dict[str, Any]:
    from ldm_core.pipeline.local import run_sweep

    return {s.metadata.name: run_sweep(s) for s in sweeps}


def _dataset(sweeps: Sequence[CandidateSweep], job: PretrainJob, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.curate import build_dataset

    name = dataset_name(job)
    ds = build_dataset(store, name, sweeps=[s.metadata.name for s in sweeps])
    envs = {f"{r.library}/{r.env_id}" for r in ds.included}
    if not ds.included:
        raise RuntimeError(f"dataset {name}: curation kept no run: "
                           + "; ".join(f"{r.run_id}: {r.reason}" for r in ds.runs))
    return {"dataset": job.spec.dataset, "runs": len(ds.runs), "included": len(ds.included), "envs": len(envs),
            "transitions": sum(r.transitions for r in ds.included),
            "dropped": {r.run_id: r.reason for r in ds.runs if not r.included}}


def _pretrain(job: PretrainJob) -> dict[str, Any]:
    from ldm_core.train.job import run_pretrain_job

    return run_pretrain_job(job)


def _evaluate(job: PretrainJob) -> dict[str, Any]:
    from ldm_core.evaluate.job import run_evaluation

    return run_evaluation(job)


def dataset_name(job: PretrainJob) -> str:
    """The dataset a pipeline's PretrainJob reads: the folder name of `spec.dataset` (…/datasets/<name>/…)."""
    parts = job.spec.dataset.rstrip("/").split("/")
    if parts[-1].endswith(".json"):
        parts = parts[:-1]
    if len(parts) < 2 or parts[-2] != "datasets":
        raise SpecError(f"PretrainJob/{job.metadata.name}: spec.dataset must be <store>/datasets/<name>"
                        f"[/manifest.json] in a pipeline file, got {job.spec.dataset!r}")
    return parts[-1]


def run_pipeline(resources: Sequence[Resource], stop_after: str | None = None) -> dict[str, Any]:
    """Run every stage of a pipeline (sweeps + PretrainJob) in order; returns per-stage summaries and timings.

    The store is the sweeps' storage (all must share one). `stop_after` ends after the named stage.
    """
    sweeps, job = split_resources(resources)
    uris = {s.spec.storage.uri for s in sweeps} | {job.spec.storage.uri}
    if len(uris) != 1:
        raise SpecError(f"every resource of a pipeline must use one storage.uri, got {sorted(uris)}")
    store = open_store(uris.pop(), endpoint=job.spec.storage.endpoint, region=job.spec.storage.region)
    dataset_name(job)
    stages: list[tuple[str, Callable[[], dict[str, Any]]]] = [
        ("onboard", lambda: _onboard(sweeps, store)),
        ("sweeps", lambda: _sweeps(sweeps)),
        ("dataset", lambda: _dataset(sweeps, job, store)),
        ("pretrain", lambda: _pretrain(job)),
        ("evaluate", lambda: _evaluate(job)),
    ]
    summary: dict[str, Any] = {"stages": {}, "timings_s": {}}
    t_all = time.perf_counter()
    for i, (stage, fn) in enumerate(stages, 1):
        console.rule(f"[bold]{i}/{len(stages)} {stage}")
        t0 = time.perf_counter()
        summary["stages"][stage] = fn()
        summary["timings_s"][stage] = round(time.perf_counter() - t0, 1)
        console.print(f"[green]✓[/] {stage} ({summary['timings_s'][stage]:.0f} s)", highlight=False)
        if stage == stop_after:
            break
    summary["timings_s"]["total"] = round(time.perf_counter() - t_all, 1)
    store.put_json(TIMINGS_KEY.format(name=job.metadata.name), summary["timings_s"])
    return summary
