"""`ldmctl quickstart`: the whole LDM pipeline on one machine — libraries in, a pretrained model's report out.

The quickstart builds specs and hands them to the planner (`ldm_core.pipeline.machine`) through the local
executor (`ldm_core.pipeline.local.LocalExecutor`), the same path as `ldmctl apply -f FILE --local`; it decides
nothing about what runs next. Its stages are what the planner does in order, named and timed here (storage is
the record, so a second run passes every finished stage in ~0 s and resumes the interrupted one):

1. onboard   one EnvLibrary per sweep, as the sweep would probe it (only its envs when it names them)
2. sweeps    the CandidateSweeps: trials → ranking → RefPolicyRuns → each sweep's dataset
3. dataset   the PretrainJob's curation over its `spec.sweeps` → one curated dataset
4. pretrain  the PretrainJob's training unit
5. evaluate  its evaluation unit (the paper's protocol, then report.md / report.html / threshold.png / CSVs)

The suite is data (`SUITE`): one CandidateSweep per library plus one PretrainJob, built by `build_resources`
and shipped as YAML in `examples/quickstart/` (`quickstart.yaml` = the default small budgets,
`full.yaml` = the paper's settings: 3M transitions, every compatible candidate, top-3, the 308M preset).
Any such multi-document file (EnvLibraries allowed: a user library travels with every unit) runs through the
same stages with `ldmctl quickstart -f FILE`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import yaml
from rich.console import Console

from ldm_core import layout
from ldm_core.pipeline import machine
from ldm_core.pipeline.units import output_ref, store_of
from ldm_core.pipeline.usage import Meter, UnitTime, by_kind, load_average, own_cpu_s
from ldm_core.specs import CandidateSweep, EnvLibrary, EvaluationSpec, PretrainJob, Resource, SpecError, load_documents
from ldm_core.specs.common import Metadata, StorageRef
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.specs.sweep import CandidateSweepSpec
from ldm_core.storage import Store, open_store

console = Console(stderr=True)

NAME = "quickstart"
DEFAULT_STORE = "./ldm-store"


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
    SuiteLibrary(
        "classic-control",
        ("CartPole-v1", "Acrobot-v1"),
        ("CartPole-v1", "Acrobot-v1"),
        ("C8", "C10"),
        budget=4000,
        ref_budget=50000,
        num_envs=4,
        top_n=1,
    ),
    SuiteLibrary(
        "mujoco",
        ("InvertedPendulum-v5",),
        ("InvertedPendulum-v5",),
        ("C8", "C10"),
        budget=4000,
        ref_budget=24000,
        num_envs=4,
        top_n=1,
    ),
    SuiteLibrary(
        "toy-text", ("Taxi-v4",), ("Taxi-v4",), ("C7", "C8"), budget=4000, ref_budget=40000, num_envs=4, top_n=1
    ),
    SuiteLibrary(
        "minigrid",
        ("MiniGrid-Empty-5x5-v0",),
        ("MiniGrid-Empty-5x5-v0", "MiniGrid-Empty-Random-5x5-v0"),
        ("C8", "C10"),
        budget=4000,
        ref_budget=20000,
        num_envs=2,
        top_n=1,
    ),
)

# The small model and schedule of the quickstart (CPU, minutes) and the paper's (GPU nodes, days).
QUICK_PRETRAIN: dict[str, Any] = dict(
    preset="tiny", context=64, steps=600, batchSize=32, lr=1e-3, checkpointEvery=200, sampling="runs", seed=0
)
FULL_PRETRAIN: dict[str, Any] = dict(
    preset="308M", steps=100_000, batchSize=1024, lr=2.5e-4, checkpointEvery=1000, sampling="runs", seed=0
)
QUICK_EVAL = EvaluationSpec(rollouts=2, episodes=10, maxStepsPerEpisode=500)
FULL_EVAL = EvaluationSpec(rollouts=2, episodes=10)


def build_resources(
    store_uri: str = DEFAULT_STORE, full: bool = False, name: str = NAME, suite: Sequence[SuiteLibrary] = SUITE
) -> list[Resource]:
    """The quickstart's resources: one CandidateSweep per suite library, then the PretrainJob (with evaluation)
    that curates their reference runs into its dataset — what `ldmctl apply -f FILE --local` runs too.

    `full` switches to the paper's settings on the suite's libraries: 5 sweep envs picked per library, reference
    runs on every env of the library (cap 250), 3M transitions per trial and reference run, every compatible
    candidate, top-3, the 308M preset with batch 1024, SB3's TensorBoard logs of every trial and reference run.
    """
    storage = StorageRef(uri=store_uri)
    paper_logs: dict[str, Any] = {"tensorboard": True} if full else {}  # the paper preset keeps SB3's training logs
    out: list[Resource] = []
    for lib in suite:
        spec = CandidateSweepSpec(
            library=lib.library,
            envs=[] if full else list(lib.envs),
            maxEnvs=5,
            candidates=[] if full else list(lib.candidates),
            budget=3_000_000 if full else lib.budget,
            refBudget=3_000_000 if full else lib.ref_budget,
            numEnvs=lib.num_envs,
            topN=3 if full else lib.top_n,
            refEnvs=[] if full else list(lib.ref_envs),
            maxRefEnvs=250,
            storage=storage,
            **paper_logs,
        )
        out.append(CandidateSweep(metadata=Metadata(name=f"{name}-{lib.library}"), spec=spec))
    pretrain = FULL_PRETRAIN if full else QUICK_PRETRAIN
    out.append(
        PretrainJob(
            metadata=Metadata(name=name),
            spec=PretrainJobSpec(
                dataset=layout.dataset_uri(store_uri, name),
                sweeps=[s.metadata.name for s in out],
                output=layout.model_output_uri(store_uri, name),
                storage=storage,
                evaluation=FULL_EVAL if full else QUICK_EVAL,
                **pretrain,
            ),
        )
    )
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
    return yaml.safe_dump_all(
        [{k: d[k] for k in ("apiVersion", "kind", "metadata", "spec")} for d in docs], sort_keys=False
    )


def _split(resources: Sequence[Resource]) -> tuple[list[EnvLibrary], list[CandidateSweep], PretrainJob]:
    libraries = [r for r in resources if isinstance(r, EnvLibrary)]
    sweeps = [r for r in resources if isinstance(r, CandidateSweep)]
    jobs = [r for r in resources if isinstance(r, PretrainJob)]
    others = [
        f"{r.kind}/{r.metadata.name}" for r in resources if not isinstance(r, (EnvLibrary, CandidateSweep, PretrainJob))
    ]
    if len(jobs) != 1 or not sweeps or others:
        raise SpecError(
            f"a pipeline file needs CandidateSweeps and exactly one PretrainJob (and optionally the "
            f"EnvLibraries they use); got {len(sweeps)} sweeps, {len(jobs)} PretrainJobs"
            + (f", and unsupported {others}" if others else "")
        )
    return libraries, sweeps, jobs[0]


def split_resources(resources: Sequence[Resource]) -> tuple[list[CandidateSweep], PretrainJob]:
    """The sweeps and the one PretrainJob of a pipeline file (a clear error otherwise; EnvLibraries allowed)."""
    _, sweeps, job = _split(resources)
    return sweeps, job


def load_pipeline(path: str) -> list[Resource]:
    """Resources of a pipeline YAML file (validated; errors name the field)."""
    resources = load_documents(path)
    split_resources(resources)
    return resources


# ----------------------------------------------------------------------------------------------- stages
STAGES = ("onboard", "sweeps", "dataset", "pretrain", "evaluate")


def dataset_name(job: PretrainJob) -> str:
    """The dataset a pipeline's PretrainJob reads: the folder name of `spec.dataset` (…/datasets/<name>/…)."""
    parts = (job.spec.dataset or "").rstrip("/").split("/")
    if parts[-1].endswith(".json"):
        parts = parts[:-1]
    if len(parts) < 2 or parts[-2] != "datasets":
        raise SpecError(
            f"PretrainJob/{job.metadata.name}: spec.dataset must be <store>/datasets/<name>"
            f"[/manifest.json] in a pipeline file, got {job.spec.dataset!r}"
        )
    return parts[-1]


class _StageClock:
    """Names the stage the planner's steps are in, prints a header when one begins and times each stage: wall
    seconds, and this process's own CPU seconds (a unit's CPU counts in its own stage, `time_summary`: a worker
    is reaped after the planner has moved on, so the CPU reaped during a stage is partly the stage before's).

    The stage is read off the steps: a sweep not finished → sweeps; then the PretrainJob's progress (curation →
    dataset, pretrain, evaluation). A stage found done in storage is passed through in ~0 s."""

    def __init__(self, sweeps: Sequence[str], job: str) -> None:
        self.sweeps, self.job = [("CandidateSweep", n) for n in sweeps], ("PretrainJob", job)
        self.timings: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.current = -1
        self.meter = Meter(own_cpu_s)

    def enter(self, index: int) -> None:
        """Close every stage before `index` (now) and start stage `index` (a header)."""
        while self.current < index:
            wall, cpu = self.meter.lap()
            if self.current >= 0:
                name = STAGES[self.current]
                self.timings[name], self.cpu[name] = round(wall, 1), round(cpu, 1)
                console.print(f"[green]✓[/] {name} ({wall:.0f} s)", highlight=False)
            self.current += 1
            if self.current < len(STAGES):
                console.rule(f"[bold]{self.current + 1}/{len(STAGES)} {STAGES[self.current]}")

    def on_pass(self, steps: dict[tuple[str, str], machine.Step]) -> None:
        """Advance to the stage the steps show (the executor's per-pass hook)."""
        if any(k not in steps or steps[k].phase not in machine.TERMINAL for k in self.sweeps):
            return self.enter(STAGES.index("sweeps"))
        job = steps.get(self.job)
        if job is None or job.phase in machine.TERMINAL:
            return None
        for stage, marker in (("dataset", "curation"), ("pretrain", "pretrain 0"), ("evaluate", "evaluation")):
            if job.progress.startswith(marker):
                self.enter(STAGES.index(stage))
        return None


def _executor(
    resources: Sequence[Resource], libraries: Sequence[EnvLibrary], clock: _StageClock | None = None
) -> tuple[dict[tuple[str, str], machine.Step], list[UnitTime]]:
    """Run `resources` with the local executor (one worker per core; each sweep's `parallelism` is the
    planner's) → the final steps and the wall and CPU time of every unit it ran."""
    from ldm_core.pipeline.local import LocalExecutor

    executor = LocalExecutor(list(resources), libraries=libraries, on_pass=clock.on_pass if clock else None)
    return executor.run(), executor.unit_times()


def _onboard(
    sweeps: Sequence[CandidateSweep], libraries: Sequence[EnvLibrary], store: Store
) -> tuple[dict[str, Any], list[UnitTime]]:
    """Probe each sweep's library as the sweep will (only the sweep's envs when it names them), as EnvLibrary
    resources: the sweeps then find the catalogs done."""
    from ldm_core.pipeline.local import require, resolver

    resolve = resolver(libraries, lambda: [store])
    probes = {s.spec.library: machine.probe_for(s, resolve(s.spec.library)) for s in sweeps}
    steps, times = _executor(list(probes.values()), libraries)
    return {name: require(steps, ("EnvLibrary", name)).status["summary"] for name in probes}, times


def stage_of(unit: UnitTime) -> str:
    """The quickstart stage a unit belongs to: probes onboard, a sweep's and its runs' units sweeps, the
    PretrainJob's by kind (its curation is the dataset stage, snapshot evaluations are part of pretraining)."""
    if unit.owner.startswith("EnvLibrary/"):
        return "onboard"
    if not unit.owner.startswith("PretrainJob/"):
        return "sweeps"
    return {"curate": "dataset", "pretrain": "pretrain", "progress": "pretrain"}.get(unit.kind, "evaluate")


def time_summary(clock: _StageClock, units: Sequence[UnitTime], load: Sequence[float]) -> dict[str, Any]:
    """Per stage: wall and CPU seconds (`cpu_s`: the stage's units and their descendants plus the main process
    during the stage), the units' CPU by kind, every unit's record, and the load average at the start and the end
    (`timings.json`)."""
    of_stage: dict[str, list[UnitTime]] = {name: [] for name in STAGES}
    for u in units:
        of_stage[stage_of(u)].append(u)
    cpu = {name: round(clock.cpu.get(name, 0.0) + sum(u.cpu_s or 0.0 for u in of_stage[name]), 1) for name in STAGES}
    stages = {
        name: {"wall_s": clock.timings.get(name, 0.0), "cpu_s": cpu[name], "units": by_kind(of_stage[name])}
        for name in STAGES
    }
    return {
        "wall_s": {**clock.timings, "total": round(sum(clock.timings.values()), 1)},
        "cpu_s": {**cpu, "total": round(sum(cpu.values()), 1)},
        "stages": stages,
        "units": [u.to_json() for u in units],
        "load_average": {"start": list(load), "end": load_average()},
        "cpus": os.cpu_count(),
    }


def _dataset_summary(job: PretrainJob, store: Store) -> dict[str, Any]:
    from ldm_core.autorl.curate import load_dataset

    ds = load_dataset(store, dataset_name(job))
    if not ds.included:
        raise RuntimeError(
            f"dataset {dataset_name(job)}: curation kept no run: "
            + "; ".join(f"{r.run_id}: {r.reason}" for r in ds.runs)
        )
    return {
        "dataset": job.spec.dataset,
        "runs": len(ds.runs),
        "included": len(ds.included),
        "envs": len({f"{r.library}/{r.env_id}" for r in ds.included}),
        "transitions": sum(r.transitions for r in ds.included),
        "dropped": {r.run_id: r.reason for r in ds.runs if not r.included},
    }


def _evaluation_summary(job: PretrainJob) -> dict[str, Any]:
    from ldm_core.evaluate.job import report_summary, resolve_model
    from ldm_core.evaluate.result import EvaluationResult

    _, out = resolve_model(job.spec.output)
    result = EvaluationResult.model_validate(out.get_json(layout.evaluation_key(job.metadata.name)))
    return report_summary(out, result)


def run_pipeline(resources: Sequence[Resource]) -> dict[str, Any]:
    """Run a pipeline (EnvLibraries, CandidateSweeps, one PretrainJob with evaluation) through the planner and
    the local executor; returns per-stage summaries and timings.

    The stages are what the planner does in order: the libraries' probes, then one executor over the sweeps and
    the PretrainJob (its `spec.sweeps` default to the file's sweeps), which curates the dataset, pretrains and
    evaluates once the sweeps succeeded. The store is the resources' storage (all must share one)."""
    libraries, sweeps, job = _split(resources)
    uris = {s.spec.storage.uri for s in sweeps} | {job.spec.storage.uri}
    if len(uris) != 1:
        raise SpecError(f"every resource of a pipeline must use one storage.uri, got {sorted(uris)}")
    store = open_store(uris.pop(), endpoint=job.spec.storage.endpoint, region=job.spec.storage.region)
    dataset_name(job)
    if not job.spec.sweeps:
        job = job.model_copy(update={"spec": job.spec.model_copy(update={"sweeps": [s.metadata.name for s in sweeps]})})
    from ldm_core.pipeline.local import require, sweep_summary

    load = load_average()
    clock = _StageClock([s.metadata.name for s in sweeps], job.metadata.name)
    summary: dict[str, Any] = {"stages": {}, "timings_s": {}}
    clock.enter(STAGES.index("onboard"))
    summary["stages"]["onboard"], probe_times = _onboard(sweeps, libraries, store)
    steps, unit_times = _executor([*sweeps, job], libraries, clock)
    clock.enter(len(STAGES))
    summary["stages"]["sweeps"] = {s.metadata.name: sweep_summary(s, steps) for s in sweeps}
    require(steps, ("PretrainJob", job.metadata.name))
    summary["stages"]["dataset"] = _dataset_summary(job, store)
    summary["stages"]["pretrain"] = store_of(output_ref(job)).get_json(layout.SUMMARY)
    summary["stages"]["evaluate"] = _evaluation_summary(job)
    summary["time"] = time_summary(clock, [*probe_times, *unit_times], load)
    summary["timings_s"] = summary["time"]["wall_s"]
    store.put_json(layout.quickstart_timings_key(job.metadata.name), summary["time"])
    return summary
