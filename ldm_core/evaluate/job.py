"""Evaluate a pretrained LDM against its dataset's reference runs, store the record and write the report.

`evaluate_model` is the work: load the checkpoint, take each env's anchors from the dataset manifest
(`scores.choose_anchors` over the env's *included* runs), run the protocol (`rollout.run_rollouts`, every env
and rollout in one batch) with the anchor run's saved teacher beside the model (`diagnosis`: the teacher's own
return under the same protocol and the model's agreement with it; the teacher's steps are replayed from its run's
final-policy evaluation where that ran this protocol, `diagnosis.load_traces`, else re-run) and a random
policy's rollouts in a thread beside them (`random_baseline`: the threshold score's anchor), and write
`eval/<name>/evaluation.json` then the report beside it, in the store of the PretrainJob's output. A finished
evaluation (its record exists) is reused, not re-run, unless `force`.
"""

from __future__ import annotations

import posixpath
import time
from collections import defaultdict
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldm_core import layout
from ldm_core.data.schema import DatasetManifest, DatasetRun
from ldm_core.data.windows import open_manifest
from ldm_core.errors import PermanentError
from ldm_core.evaluate.diagnosis import evaluate_with_teachers, load_teachers, load_traces
from ldm_core.evaluate.report import write_report
from ldm_core.evaluate.result import Diagnosis, EnvResult, EvaluationResult, evaluation_key
from ldm_core.evaluate.scores import AnchorRun, choose_anchors
from ldm_core.specs.pretrain import EvaluationSpec, PretrainJob
from ldm_core.storage import ObjectNotFound, Store, open_store

MODEL_DIR = layout.MODEL  # where the trainer saves the final model inside a PretrainJob's output


class EvaluationError(PermanentError, ValueError):
    """The evaluation cannot start (no model, env without a reference run, …); the message names it."""


def included_runs_by_env(dataset: DatasetManifest) -> dict[str, list[DatasetRun]]:
    """'library/env_id' → the dataset's included runs on that env."""
    out: dict[str, list[DatasetRun]] = defaultdict(list)
    for run in dataset.included:
        out[f"{run.library}/{run.env_id}"].append(run)
    return dict(out)


def select_envs(dataset: DatasetManifest, requested: list[str]) -> list[tuple[str, str]]:
    """The ('library', 'env_id') pairs to evaluate: `requested` ('library/env_id'), or every env of the dataset."""
    runs = included_runs_by_env(dataset)
    keys = requested or sorted(runs)
    missing = [k for k in keys if k not in runs]
    if missing:
        raise EvaluationError(
            f"evaluation.envs: {missing} have no included reference run in dataset "
            f"{dataset.name!r} (it has: {', '.join(sorted(runs)) or 'none'})"
        )
    return [tuple(k.split("/", 1)) for k in keys]  # type: ignore[misc]


def evaluate_model(
    model_uri: str,
    dataset_uri: str,
    spec: EvaluationSpec,
    store: Store,
    name: str,
    device: str = "cpu",
    force: bool = False,
    progress: bool = True,
    make_env: Any = None,
) -> EvaluationResult:
    """Evaluate the model at `model_uri` by `spec`; record and report go to `store` under `eval/<name>/`.

    `make_env(library, env_id, seed)` opens an env (default: the library by name, `ldm_core.envs.launch`)."""
    key = evaluation_key(name)
    if store.exists(key) and not force:
        result = EvaluationResult.model_validate(store.get_json(key))
        write_report(store, result)
        return result
    from ldm_core.evaluate.policy import Policy
    from ldm_core.model.checkpoint import load_model

    dataset = open_manifest(dataset_uri)
    envs = select_envs(dataset, spec.envs)
    runs = included_runs_by_env(dataset)
    anchors_of = {
        f"{lib}/{env}": choose_anchors(
            AnchorRun(x.run_id, x.candidate, x.first10_mean, x.last10_mean) for x in runs[f"{lib}/{env}"]
        )
        for lib, env in envs
    }
    runs_store = open_store(dataset.store)
    teachers, no_teacher = load_teachers(runs_store, {k: a.run_id for k, a in anchors_of.items()})
    traces = load_traces(runs_store, teachers, spec.rollouts, spec.episodes, spec.seed, spec.maxStepsPerEpisode)
    policy = Policy(load_model(model_uri, device=device), device=device)
    t0 = time.perf_counter()
    with (
        one_cpu_thread(device),
        Progress(
            TextColumn("[bold]evaluation"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.description}"),
            disable=not progress,
        ) as bar,
    ):
        task = bar.add_task("", total=(len(envs) + len(teachers)) * spec.rollouts * spec.episodes)

        def on_episode(env_key: str, rollout: int, episode: int, ret: float) -> None:
            bar.update(task, advance=1, description=f"{env_key} r{rollout} ep{episode}: {ret:.4g}")

        extra = {"make_env": make_env} if make_env is not None else {}
        # the random policy's rollouts (the threshold score's anchor) in a thread beside the model's: they wait
        # on their env servers almost all the time, and the step the model's rollouts wait for is the last
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="random-baseline") as background:
            baseline = background.submit(random_baseline, envs, spec, make_env)
            # the LDM's rollouts with the teacher queried on its states, then the teacher's own (diagnosis)
            returns, diagnoses = evaluate_with_teachers(
                policy,
                envs,
                teachers,
                spec.rollouts,
                spec.episodes,
                spec.seed,
                spec.maxStepsPerEpisode,
                traces=traces,
                on_episode=on_episode,
                **extra,
            )
            thresholds, random_returns = baseline.result()
    env_results = []
    for r in returns:
        env_key = f"{r.library}/{r.env_id}"  # not `key`: that is the record's key, written below
        anchors = anchors_of[env_key]
        diagnosis = diagnoses.get(env_key) or (
            Diagnosis(teacher_source=no_teacher[env_key]) if env_key in no_teacher else None
        )
        env_results.append(
            EnvResult(
                library=r.library,
                env_id=r.env_id,
                episode_returns=r.returns,
                episode_lengths=r.lengths,
                poor=anchors.poor,
                reference=anchors.reference,
                anchor_run=anchors.run_id,
                anchor_candidate=anchors.candidate,
                runs_on_env=len(runs[env_key]),
                error=r.error,
                diagnosis=diagnosis,
                reward_threshold=thresholds.get(env_key),
                random_return=random_returns.get(env_key),
            )
        )
    result = EvaluationResult(
        name=name,
        model=model_uri,
        dataset=dataset_uri,
        rollouts=spec.rollouts,
        episodes=spec.episodes,
        seed=spec.seed,
        max_steps_per_episode=spec.maxStepsPerEpisode,
        envs=env_results,
        wall_s=time.perf_counter() - t0,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
    )
    store.put_json(key, result.model_dump(mode="json"))
    write_report(store, result)
    if store.exists(layout.MODEL_CONFIG):  # a PretrainJob output: its model card gets the evaluation table
        from ldm_core.model.hub import refresh_model_card

        refresh_model_card(store, dataset_uri)
    return result


def random_baseline(
    envs: list[tuple[str, str]], spec: EvaluationSpec, make_env: Any = None
) -> tuple[dict[str, float | None], dict[str, float]]:
    """({'library/env': its registered reward_threshold}, {'library/env': a random policy's mean return}) under the
    evaluation's protocol (rollouts, episodes, seeds, step cap): the threshold score's anchors."""
    from ldm_core.evaluate.rollout import RandomActor, api_env, run_rollouts

    thresholds: dict[str, float | None] = {}
    opener = make_env or api_env

    def open_env(library: str, env_id: str, seed: int) -> Any:
        env = opener(library, env_id, seed)
        threshold = getattr(env.spec, "reward_threshold", None)
        thresholds[f"{library}/{env_id}"] = None if threshold is None else float(threshold)
        return env

    returns = run_rollouts(
        RandomActor(spec.seed), envs, spec.rollouts, spec.episodes, spec.seed, spec.maxStepsPerEpisode, open_env
    )
    means = {}
    for r in returns:
        flat = [x for ro in r.returns for x in ro]
        if r.error is None and flat:
            means[f"{r.library}/{r.env_id}"] = sum(flat) / len(flat)
    return thresholds, means


@contextmanager
def one_cpu_thread(device: str) -> Iterator[None]:
    """On CPU, torch runs the protocol on one thread: its forwards (one token per slot and step) are too small to
    split, the env servers want the other CPUs, and the numbers do not depend on how many CPUs the process may
    use (torch's default thread count follows the CPU affinity)."""
    if device != "cpu":
        yield
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def resolve_model(model: str) -> tuple[str, Store]:
    """A model argument → (checkpoint URI, the store of its PretrainJob output where evaluations live).

    Accepts a PretrainJob output (holding ``model/config.json``), the checkpoint folder itself, or a bare name
    looked up as ``./ldm-store/models/<name>`` (the PretrainJob default output).
    """
    candidates = [model] if ("/" in model or model.startswith(".")) else [model, f"./ldm-store/models/{model}"]
    for uri in candidates:
        out = open_store(uri)
        if out.exists(layout.MODEL_CONFIG) or out.list(layout.EVALUATIONS + "/"):
            return out.url(MODEL_DIR), out
        if out.exists("config.json"):
            parent = posixpath.dirname(uri.rstrip("/")) or "."
            return uri, open_store(parent)
    raise EvaluationError(
        f"no model at {' or '.join(candidates)}: expected a PretrainJob output (with "
        f"{MODEL_DIR}/config.json) or a checkpoint folder (with config.json)"
    )


def trained_on(store: Store) -> str:
    """The dataset a PretrainJob output was trained on (its `summary.json`), for its normalisation anchors."""

    try:
        return store.get_json(layout.SUMMARY)["dataset"]
    except (ObjectNotFound, KeyError):
        raise EvaluationError(
            f"{store.url(layout.SUMMARY)} does not name the training dataset: pass --dataset"
        ) from None


def run_evaluation(
    resource: PretrainJob, device: str = "cpu", force: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Evaluate a trained PretrainJob by its `spec.evaluation` (defaults when absent); returns the summary."""
    spec = resource.spec
    model_uri, store = resolve_model(spec.output)
    result = evaluate_model(
        model_uri,
        spec.dataset_uri,
        spec.evaluation or EvaluationSpec(),
        store,
        resource.metadata.name,
        device=device,
        force=force,
        progress=progress,
    )
    return report_summary(store, result)


def report_summary(store: Store, result: EvaluationResult) -> dict[str, Any]:
    """The report's summary.json content plus where the report files are."""
    from ldm_core.evaluate.result import report_prefix

    prefix = report_prefix(result.name)
    return {
        **store.get_json(prefix + "summary.json"),
        "report": store.url(prefix + "report.md"),
        "html": store.url(prefix + "report.html"),
        "png": store.url(prefix + "threshold.png"),
    }
