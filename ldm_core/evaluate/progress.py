"""Evaluation during training (`PretrainJob.spec.evaluateEvery`) and the training-progress figure.

Every `evaluateEvery` optimiser steps, at a checkpoint, rank 0 saves a snapshot of the model under
`progress/step-<step>/model/` of the job's output store and starts `ldmctl internal progress-eval` in a
separate process (training goes on): the paper's protocol (`spec.evaluation`, defaults when absent) on the
dataset's envs, recorded as `progress/step-<step>/eval/step-<step>/evaluation.json` with its report beside it.
A finished step is not evaluated twice (its record exists). When training ends the trainer waits for them and
writes `progress/report/progress.{png,csv,json}`: envs ≥ 80% and ≥ 100% of reference against the transitions
processed (the valid transitions of `metrics.jsonl` up to the step). `compare_progress` overlays several jobs
(the paper's model-size figure); `ldmctl report --progress [--compare]` draws both.

On a cluster the trainer only saves the snapshots (`SNAPSHOTS_ONLY_ENV`, set in the PyTorchJob's container): the
planner (`ldm_core.pipeline.machine`) sees each snapshot without its evaluation in storage and plans a `progress`
unit for it — a Job on the cluster, `evaluate_snapshot` inside — and after training one that writes the report
(docs/pretraining.md).
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from ldm_core.layout import (
    MODEL,
    PROGRESS,
    compare_key,
    progress_evaluation_key,
    progress_evaluation_name,
    progress_prefix,
    progress_report_key,
    progress_step,
)
from ldm_core.storage import ObjectNotFound, Store, open_store

HEADLINES = (80, 100)
# Set to "1" in the trainer's environment when the executor evaluates the snapshots (a cluster: one Job each,
# planned by `ldm_core.pipeline.machine`) and writes the report: the trainer then only saves them.
SNAPSHOTS_ONLY_ENV = "LDM_PROGRESS_SNAPSHOTS_ONLY"


def snapshots_only() -> bool:
    """Whether this trainer leaves the evaluation of its snapshots and the report to the executor."""
    return os.environ.get(SNAPSHOTS_ONLY_ENV, "") == "1"


def is_due(every: int | None, step: int) -> bool:
    """Whether the checkpoint after `step` is evaluated."""
    return bool(every) and step > 0 and step % every == 0  # type: ignore[operator]


@dataclass
class RunningEvaluation:
    """A background evaluation of one snapshot."""

    step: int
    process: subprocess.Popen
    log: Path

    def wait(self) -> str | None:
        """Wait for it → None when it succeeded, else the tail of its log."""
        if self.process.wait() == 0:
            self.log.unlink(missing_ok=True)
            return None
        return f"{self.log.read_text(errors='replace')[-2000:]} (log: {self.log})"


def resource_json(spec: Any, name: str) -> str:
    """The PretrainJob document (JSON) of a spec, as the evaluation process reads it."""
    from ldm_core.specs.common import GROUP_VERSION

    return json.dumps(
        {
            "apiVersion": GROUP_VERSION,
            "kind": "PretrainJob",
            "metadata": {"name": name},
            "spec": spec.model_dump(mode="json", exclude_none=True),
        }
    )


def save_snapshot(model: Any, store: Store, step: int) -> None:
    """Save the model as the snapshot of `step` (its config last: `layout.progress_model_config_key`)."""
    from ldm_core.model.checkpoint import save_model

    save_model(model, store.sub(progress_prefix(step) + MODEL))


def launch(resource_json: str, model: Any, store: Store, step: int) -> RunningEvaluation:
    """Save the snapshot of `step` and start its evaluation in a separate process."""
    save_snapshot(model, store, step)
    log = Path(tempfile.mkstemp(prefix=f"ldm-progress-{step:08d}-", suffix=".log")[1])
    with log.open("wb") as fh:
        # `python -m ldm_core.cli` is `ldmctl` in this very interpreter (whose scripts may not be on PATH).
        proc = subprocess.Popen(
            [sys.executable, "-m", "ldm_core.cli", *eval_command(resource_json, step)],
            stdout=subprocess.DEVNULL,
            stderr=fh,
        )
    return RunningEvaluation(step, proc, log)


def eval_command(resource_json: str, step: int) -> list[str]:
    """The `ldmctl` arguments that evaluate the snapshot of `step` (ldm_core.cli.internal)."""
    return ["internal", "progress-eval", "--resource", resource_json, "--step", str(step)]


def evaluate_step(resource_json: str, step: int, device: str = "cpu") -> dict[str, Any]:
    """Evaluate the snapshot of `step` of the PretrainJob (a YAML/JSON file or JSON string); its headline counts."""
    from ldm_core.specs.load import load_pretrain_job

    return evaluate_snapshot(load_pretrain_job(resource_json).spec, step, device)


def evaluate_snapshot(spec: Any, step: int, device: str = "cpu", make_env: Any = None) -> dict[str, Any]:
    """Evaluate the snapshot of `step` of the job `spec` (a PretrainJobSpec) by its `evaluation` (defaults when
    absent) → its headline counts. `make_env(library, env_id, seed)` opens an env (default: the library by name)."""
    from ldm_core.evaluate.job import evaluate_model
    from ldm_core.specs.pretrain import EvaluationSpec

    store = open_store(spec.output, endpoint=spec.storage.endpoint, region=spec.storage.region)
    sub = store.sub(progress_prefix(step))
    result = evaluate_model(
        sub.url(MODEL),
        spec.dataset_uri,
        spec.evaluation or EvaluationSpec(),
        sub,
        progress_evaluation_name(step),
        device=device,
        progress=False,
        make_env=make_env,
    )
    return {"step": step, **headline_counts(result.scores)}


def headline_counts(scores: Sequence[float | None]) -> dict[str, int]:
    """envs, envs scored, and envs at ≥ 80% / ≥ 100% of reference."""
    from ldm_core.evaluate.scores import count_at_least

    return {
        "envs": len(scores),
        "scored": sum(x is not None for x in scores),
        **{f"at_least_{p}pct": count_at_least(scores, p) for p in HEADLINES},
    }


def _cumulative_transitions(store: Store) -> dict[int, int]:
    from ldm_core.train.metrics import read_metrics

    try:
        lines = read_metrics(store)
    except ObjectNotFound:
        return {}
    out, total = {}, 0
    for m in sorted(lines, key=lambda m: m["step"]):
        total += int(m.get("transitions", 0))
        out[int(m["step"])] = total
    return out


def training_progress(store: Store) -> list[dict[str, Any]]:
    """Per evaluated snapshot, in step order: step, transitions processed, envs scored, ≥ 80%, ≥ 100%."""
    from ldm_core.evaluate.result import EvaluationResult

    transitions = _cumulative_transitions(store)
    rows = []
    for key in store.list(PROGRESS):
        step = progress_step(key)
        if step is None or key != progress_evaluation_key(step):
            continue
        result = EvaluationResult.model_validate(store.get_json(key))
        rows.append({"step": step, "transitions": transitions.get(step), **headline_counts(result.scores)})
    return sorted(rows, key=lambda r: r["step"])


def plot_progress(curves: dict[str, list[dict[str, Any]]], title: str) -> bytes:
    """PNG: per curve, envs ≥ 80% (solid) and ≥ 100% (dashed) of reference against transitions processed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    top = 1
    for i, (label, rows) in enumerate(curves.items()):
        color = f"C{i}"
        x = [r["transitions"] if r["transitions"] is not None else r["step"] for r in rows]
        for pct, style in zip(HEADLINES, ("-", "--"), strict=True):
            y = [r[f"at_least_{pct}pct"] for r in rows]
            ax.plot(x, y, style, marker="o", color=color, label=f"{label} ≥ {pct}%")
        top = max([top] + [r["envs"] for r in rows])
    ax.set_ylim(0, top * 1.05)
    ax.set_xlabel("transitions processed")
    ax.set_ylabel("# environments with score ≥ x% of reference")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    # the default major locator is an AutoLocator, a MaxNLocator: keep its tick choice, integers only
    cast(MaxNLocator, ax.yaxis.get_major_locator()).set_params(integer=True)
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _csv(curves: dict[str, list[dict[str, Any]]]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["model", "step", "transitions", "envs", "scored"] + [f"at_least_{p}pct" for p in HEADLINES])
    for label, rows in curves.items():
        for r in rows:
            w.writerow(
                [label, r["step"], r["transitions"], r["envs"], r["scored"]]
                + [r[f"at_least_{p}pct"] for p in HEADLINES]
            )
    return buf.getvalue().encode()


def write_progress_report(store: Store, label: str) -> dict[str, str]:
    """Write `progress/report/progress.{png,csv,json}` of one job; returns {file: URI} ({} when none yet)."""
    rows = training_progress(store)
    if not rows:
        return {}
    curves = {label: rows}
    store.put_bytes(progress_report_key("png"), plot_progress(curves, f"{label}: evaluation during training"))
    store.put_bytes(progress_report_key("csv"), _csv(curves))
    store.put_json(progress_report_key("json"), {"model": label, "points": rows})
    return {ext: store.url(progress_report_key(ext)) for ext in ("png", "csv", "json")}


def compare_progress(out: Store, jobs: Sequence[tuple[str, Store]], name: str = "compare") -> dict[str, str]:
    """Overlay the progress curves of several jobs (label, output store) → compare/<name>-progress.{png,csv}."""
    curves = {label: training_progress(store) for label, store in jobs}
    empty = [label for label, rows in curves.items() if not rows]
    if empty:
        raise ValueError(f"no evaluation during training for {', '.join(empty)} (set spec.evaluateEvery)")
    files = {"png": plot_progress(curves, "Evaluation during training"), "csv": _csv(curves)}
    for ext, data in files.items():
        out.put_bytes(compare_key(f"{name}-progress", ext), data)
    return {ext: out.url(compare_key(f"{name}-progress", ext)) for ext in files}
