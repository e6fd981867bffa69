"""Every storage key of LDM, in one place (standard library only: the operator imports it without pyarrow,
scipy, gymnasium or torch).

Keys are relative to a store (`ldm_core.storage.Store`): a local directory or an S3 prefix. The pipeline's
own objects live in the pipeline store (`spec.storage.uri`); a PretrainJob's checkpoints, metrics, model and
evaluations live in its output store (`spec.output`, by default `<store>/models/<job>`).

    catalogs/<library>.json                         probe catalog of an EnvLibrary
    catalogs/<library>.failed.json                  why the last probe attempt failed
    sweeps/<sweep>/trials/<trial>.json              TrialResult of a finished trial (its existence = done)
    sweeps/<sweep>/failed/<trial>.json              why the last attempt of a trial failed
    sweeps/<sweep>/rank-plan.json                   what the rank unit ranks: the planned trials, the skipped pairs
    sweeps/<sweep>/result.json                      trial table, pairwise matrix, ranking, selection
    sweeps/<sweep>/refruns.json                     the reference-run ids the sweep planned
    sweeps/<sweep>/tensorboard/<trial>/…            SB3's TensorBoard logs of a trial (spec.tensorboard)
    runs/<run>/stream-<k>/shard-<i>.parquet         transitions of one (run, sub-env) stream (`.v<N>.parquet`:
                                                    rewritten in shard format N by `dataset build --convert`)
    runs/<run>/episode_returns.json                 the run's training episode returns
    runs/<run>/policy.zip                           the run's final SB3 policy (the teacher that relabels)
    runs/<run>/tensorboard/…                        SB3's TensorBoard logs of the run (spec.tensorboard)
    runs/<run>/manifest.json                        RunManifest (written last: the run is done iff it exists)
    runs/<run>/failed.json                          why the last attempt of a run failed
    datasets/<dataset>/manifest.json                DatasetManifest of a curated dataset
    datasets/<dataset>/failed.json                  why the last curation attempt failed
    models/<job>/                                   default output store of PretrainJob <job>
  in an output store:
    checkpoints/step-<step>.pt, checkpoints/latest.json   training checkpoints and the pointer to the newest
    metrics.jsonl                                   training metrics
    summary.json                                    the trainer's final summary
    model/                                          the final model (config.json, model.safetensors)
    eval/<name>/evaluation.json                     EvaluationResult (written last)
    eval/<name>/report/…                            report.md, report.html, threshold.png, CSVs, summary.json
    eval/<name>/failed.json                         why the last evaluation attempt failed
    compare/<name>.{png,csv,md}                     overlays of several evaluations
    progress/step-<step>/model/, …/eval/<name>/…     snapshot of an intermediate checkpoint and its evaluation
    progress/report/progress.{png,csv,json}         envs ≥ 80% / ≥ 100% of reference against transitions (json last)
    failed/<unit>.json                              why the last attempt of a pretraining unit failed
  in either store:
    leases/<done key>.lease.json                    lease of a unit being run (owner, expiry; see ldm_core.leases)
"""

from __future__ import annotations

import functools
import hashlib
import re

CATALOGS = "catalogs/"
SWEEPS = "sweeps/"
RUNS = "runs/"
DATASETS = "datasets/"
MODELS = "models/"
FAILED = "failed.json"
TENSORBOARD = "tensorboard/"  # TensorBoard event files (SB3's for trials and reference runs, the trainer's)

CHECKPOINTS = "checkpoints/"
CHECKPOINT_LATEST = CHECKPOINTS + "latest.json"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"  # the trainer's final summary (names the dataset it trained on)
MODEL = "model"
MODEL_CONFIG = MODEL + "/config.json"
EVALUATIONS = "eval"
COMPARE = "compare/"
QUICKSTART = "quickstart/"


_NOT_SLUG = re.compile(r"[^a-z0-9]+")


# --- names -----------------------------------------------------------------------------------------------
def dns_slug(text: str, limit: int) -> str:
    """`text` lower-cased, every run of other characters than [a-z0-9] as one '-', cut to at most `limit`
    characters with no '-' at either end ("x" when nothing is left): a piece of a DNS-1123 name."""
    slug = _NOT_SLUG.sub("-", text.lower()).strip("-")
    return slug[:limit].rstrip("-") or "x"


def short_digest(text: str, length: int) -> str:
    """The first `length` hex digits of the SHA-256 of `text`: the unique part of a deterministic name."""
    return hashlib.sha256(text.encode()).hexdigest()[:length]


@functools.lru_cache(maxsize=65536)  # a sweep's trials are planned again on every pass (10,000s of ids)
def trial_id(env_id: str, candidate: str, seed: int, budget: int, num_envs: int) -> str:
    """Deterministic, DNS-label-safe trial id, unique within its sweep (a changed budget is a new trial)."""
    ident = f"{env_id}|{candidate}|{seed}|{budget}|{num_envs}"
    return f"{dns_slug(env_id, 30)}-{candidate.lower()}-s{seed}-{short_digest(ident, 8)}"


def ref_run_id(library: str, env_id: str, candidate: str, seed: int, budget: int, num_envs: int) -> str:
    """Deterministic, DNS-label-safe run id from (library, env, candidate, seed, budget, sub-env count)."""
    key = f"{library}|{env_id}|{candidate}|{seed}|{budget}|{num_envs}"
    return f"{dns_slug(f'{library}-{env_id}', 30)}-{candidate.lower()}-s{seed}-{short_digest(key, 10)}"


# --- libraries -------------------------------------------------------------------------------------------
def catalog_key(library: str) -> str:
    """Probe catalog of a library."""
    return f"{CATALOGS}{library}.json"


def catalog_failure_key(library: str) -> str:
    """Record of a probe's last failed attempt."""
    return f"{CATALOGS}{library}.failed.json"


# --- sweeps ----------------------------------------------------------------------------------------------
def sweep_prefix(sweep: str) -> str:
    """Prefix of a sweep's objects."""
    return f"{SWEEPS}{sweep}/"


def trial_key(sweep: str, trial_id: str) -> str:
    """Result of a finished trial."""
    return f"{sweep_prefix(sweep)}trials/{trial_id}.json"


def trial_failure_key(sweep: str, trial_id: str) -> str:
    """Record of a trial's last failed attempt."""
    return f"{sweep_prefix(sweep)}failed/{trial_id}.json"


def sweep_rank_plan_key(sweep: str) -> str:
    """What a sweep's rank unit ranks (the planned trials, the skipped pairs, why trials without a record failed):
    in storage, so that no unit's arguments grow with the size of the sweep."""
    return f"{sweep_prefix(sweep)}rank-plan.json"


def sweep_result_key(sweep: str) -> str:
    """A sweep's ranking and selection."""
    return f"{sweep_prefix(sweep)}result.json"


def sweep_rank_failure_key(sweep: str) -> str:
    """Record of the last failed attempt of a sweep's rank unit (the ranking that writes its result)."""
    return f"{sweep_prefix(sweep)}rank-failed.json"


def trial_tensorboard_prefix(sweep: str, trial_id: str) -> str:
    """SB3's TensorBoard logs of a trial (with `spec.tensorboard`)."""
    return f"{sweep_prefix(sweep)}{TENSORBOARD}{trial_id}/"


def sweep_runs_key(sweep: str) -> str:
    """The list of reference-run ids a sweep planned."""
    return f"{sweep_prefix(sweep)}refruns.json"


# --- reference runs --------------------------------------------------------------------------------------
def run_prefix(run_id: str) -> str:
    """Prefix of everything a reference run writes."""
    return f"{RUNS}{run_id}/"


def manifest_key(run_id: str) -> str:
    """A run's manifest (written last: the run is complete iff it exists)."""
    return f"{run_prefix(run_id)}manifest.json"


def shard_key(run_id: str, stream: int, shard: int, converted_to: int | None = None) -> str:
    """Shard `shard` of stream `stream` of a run (`converted_to`: its rewrite in that shard format version,
    beside the original until the run manifest points at it)."""
    suffix = "" if converted_to is None else f".v{converted_to}"
    return f"{run_prefix(run_id)}stream-{stream}/shard-{shard}{suffix}.parquet"


def run_returns_key(run_id: str) -> str:
    """A run's training episode returns."""
    return f"{run_prefix(run_id)}episode_returns.json"


def run_policy_key(run_id: str) -> str:
    """The run's final SB3 policy (SB3's zip format; loaded without unpickling, `ldm_core.autorl.teacher`)."""
    return f"{run_prefix(run_id)}policy.zip"


def run_final_trace_key(run_id: str) -> str:
    """The steps of the run's final-policy evaluation (`ldm_core.evaluate.trace`: replayed to the LDM by the
    evaluation instead of re-running the teacher)."""
    return f"{run_prefix(run_id)}final_policy_trace.npz"


def run_tensorboard_prefix(run_id: str) -> str:
    """SB3's TensorBoard logs of a reference run (with `spec.tensorboard`)."""
    return f"{run_prefix(run_id)}{TENSORBOARD}"


def run_failure_key(run_id: str) -> str:
    """Record of a run's last failed attempt."""
    return f"{run_prefix(run_id)}{FAILED}"


def is_failure_record(key: str) -> bool:
    """Whether `key` is a record of a failed attempt (`…failed.json`, `failed/<unit>.json`, under any prefix): a
    note about one attempt that the next attempt replaces and a success deletes, never a result."""
    name = key.rpartition("/")[2]
    return name.endswith("failed.json") or (key.rpartition("/")[0].rpartition("/")[2] == "failed")


def run_id_of_manifest(key: str) -> str | None:
    """The run id of a `runs/<id>/manifest.json` key, None for any other key."""
    parts = key.split("/")
    return parts[1] if len(parts) == 3 and parts[0] + "/" == RUNS and parts[2] == "manifest.json" else None


# --- datasets --------------------------------------------------------------------------------------------
def dataset_prefix(name: str) -> str:
    """Prefix of a dataset's objects."""
    return f"{DATASETS}{name}/"


def dataset_key(name: str) -> str:
    """A curated dataset's manifest."""
    return f"{dataset_prefix(name)}manifest.json"


def dataset_failure_key(name: str) -> str:
    """Record of a curation's last failed attempt."""
    return f"{dataset_prefix(name)}{FAILED}"


def dataset_name_of_key(key: str) -> str | None:
    """The dataset name of a `datasets/<name>/manifest.json` key, None for any other key."""
    parts = key.split("/")
    return parts[1] if len(parts) == 3 and parts[0] + "/" == DATASETS and parts[2] == "manifest.json" else None


# --- models (a PretrainJob's output store) ---------------------------------------------------------------
def model_output_uri(store_uri: str, job: str) -> str:
    """Default output store of PretrainJob `job` inside the pipeline store `store_uri`."""
    return f"{store_uri.rstrip('/')}/{MODELS}{job}"


def dataset_uri(store_uri: str, name: str) -> str:
    """URI of dataset `name`'s manifest in the store `store_uri`."""
    return f"{store_uri.rstrip('/')}/{dataset_key(name)}"


def checkpoint_key(step: int) -> str:
    """The training checkpoint taken after `step` optimiser steps."""
    return f"{CHECKPOINTS}step-{step:08d}.pt"


def pretrain_failure_key(unit: str) -> str:
    """Record of a pretraining unit's last failed attempt (in the output store)."""
    return f"failed/{unit}.json"


# --- evaluations (in a PretrainJob's output store) -------------------------------------------------------
def evaluation_key(name: str) -> str:
    """The evaluation record `name` (written last)."""
    return f"{EVALUATIONS}/{name}/evaluation.json"


def report_prefix(name: str) -> str:
    """Prefix of the report of evaluation `name`."""
    return f"{EVALUATIONS}/{name}/report/"


def evaluation_failure_key(name: str) -> str:
    """Record of an evaluation's last failed attempt."""
    return f"{EVALUATIONS}/{name}/{FAILED}"


def compare_key(name: str, ext: str) -> str:
    """One file (`ext`: png, csv, md) of the comparison `name` of several evaluations."""
    return f"{COMPARE}{name}.{ext}"


# --- evaluation during training (in a PretrainJob's output store; ldm_core.evaluate.progress) -----------------
PROGRESS = "progress/"
PROGRESS_REPORT = PROGRESS + "report/"


def progress_prefix(step: int) -> str:
    """Everything of the intermediate checkpoint taken after `step`: `model/` (a snapshot), `eval/<name>/…`."""
    return f"{PROGRESS}step-{step:08d}/"


def progress_step(key: str) -> int | None:
    """The step of a `progress/step-<step>/…` key, None for any other key."""
    parts = key.split("/")
    if len(parts) > 2 and parts[0] + "/" == PROGRESS and parts[1].startswith("step-") and parts[1][5:].isdigit():
        return int(parts[1][5:])
    return None


def progress_evaluation_name(step: int) -> str:
    """Name of the evaluation of the snapshot of `step` (inside its `progress/step-…/` prefix)."""
    return f"step-{step:08d}"


def progress_model_config_key(step: int) -> str:
    """The config of the snapshot of `step` (written last of the snapshot: it exists once the weights do)."""
    return progress_prefix(step) + MODEL_CONFIG


def progress_evaluation_key(step: int) -> str:
    """The evaluation record of the snapshot of `step` (written last: the snapshot is evaluated iff it exists)."""
    return progress_prefix(step) + evaluation_key(progress_evaluation_name(step))


def progress_evaluation_failure_key(step: int) -> str:
    """Record of the last failed attempt of the evaluation of the snapshot of `step`."""
    return progress_prefix(step) + evaluation_failure_key(progress_evaluation_name(step))


def progress_report_key(ext: str) -> str:
    """The training-progress figure of a job (`ext`: png, csv, json)."""
    return f"{PROGRESS_REPORT}progress.{ext}"


def quickstart_timings_key(name: str) -> str:
    """Stage timings of a quickstart run."""
    return f"{QUICKSTART}{name}/timings.json"


# --- leases (ldm_core.leases) ----------------------------------------------------------------------------
LEASES = "leases/"


def lease_key(unit_key: str) -> str:
    """Lease of the unit whose result (done key) lives at `unit_key`: who runs it and until when."""
    return f"{LEASES}{unit_key.strip('/')}.lease.json"


def unit_key_of_lease(key: str) -> str | None:
    """The unit key a `leases/<unit key>.lease.json` key is the lease of, None for any other key."""
    suffix = ".lease.json"
    return key[len(LEASES) : -len(suffix)] if key.startswith(LEASES) and key.endswith(suffix) else None
