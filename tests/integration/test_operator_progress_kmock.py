"""Evaluation during training on a cluster: the real operator (`python -m ldm_operator`) against kmock creates one
evaluation Job per snapshot the trainer saves, at most `spec.evaluateParallelism` at once, never one for an
evaluated step, and — training done, every snapshot evaluated — the Job that writes the progress report.

The test plays the trainer (it writes the snapshots into the output store, as a trainer with
`LDM_PROGRESS_SNAPSHOTS_ONLY=1` does) and the Job controller (it writes each evaluation's record and completes
its Job); the report Job's container runs for real (`ldmctl internal unit progress`), and draws the figure.
"""

from __future__ import annotations

import datetime as dt
import json
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("kmock")
pytest.importorskip("kopf")

from test_operator_kmock import assert_valid, children, finish, phase_of, resource, run_job

from ldm_core import layout
from ldm_core.evaluate.progress import SNAPSHOTS_ONLY_ENV
from ldm_core.evaluate.result import EnvResult, EvaluationResult
from ldm_core.pipeline.units import PROGRESS_REPORT_ID, Unit
from ldm_core.storage import LocalStore
from ldm_core.testing.emulator import Cluster, Operator, wait_for


def progress_jobs(cluster: Cluster, owner: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The owner's progress-unit Jobs by unit id (what their `--unit` argument carries)."""
    out = {}
    for job in children(cluster, "batch/v1", "Job", owner):
        job.setdefault("kind", "Job")
        job.setdefault("apiVersion", "batch/v1")
        args = job["spec"]["template"]["spec"]["containers"][0]["args"]
        unit = Unit.from_json(args[args.index("--unit") + 1])
        if unit.kind == "progress":
            out[unit.id] = job
    return out


def record(step: int, episode_return: float) -> dict[str, Any]:
    """What an evaluation Job writes for a snapshot: one env, reference 100, poor 0."""
    env = EnvResult(
        library="classic-control",
        env_id="CartPole-v1",
        episode_returns=[[episode_return]],
        episode_lengths=[[int(episode_return)]],
        poor=0.0,
        reference=100.0,
    )
    return EvaluationResult(
        name=layout.progress_evaluation_name(step),
        model=f"step-{step}",
        dataset="d",
        rollouts=1,
        episodes=1,
        seed=1000,
        envs=[env],
        created=dt.datetime.now(dt.UTC).isoformat(),
    ).model_dump(mode="json")


def test_snapshots_become_evaluation_jobs_then_the_progress_report(
    cluster: Cluster, operator: Operator, tmp_path: Path
) -> None:
    data, out = LocalStore(tmp_path / "data"), LocalStore(tmp_path / "model")
    data.put_json(layout.dataset_key("d"), {"runs": [{"library": "classic-control", "included": True}]})
    pj = cluster.create(
        resource(
            "PretrainJob",
            "pt-progress",
            {
                "dataset": str(tmp_path / "data" / layout.dataset_key("d")),
                "output": str(tmp_path / "model"),
                "preset": "tiny",
                "steps": 4,
                "evaluateEvery": 2,
                "evaluateParallelism": 1,
                "nodes": 2,  # a PyTorchJob (one node is a Job); its master alone is played here
            },
        )
    )
    ptjob = wait_for("the PyTorchJob", lambda: children(cluster, "kubeflow.org/v1", "PyTorchJob", pj))[0]
    master = ptjob["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]["containers"][0]
    assert {e["name"]: e.get("value") for e in master["env"]}[SNAPSHOTS_ONLY_ENV] == "1"
    wait_for("phase Running", lambda: phase_of(cluster, pj, "Running"))

    # the trainer saved two snapshots (weights, then the config) while it goes on training
    for step in (2, 4):
        out.put_bytes(layout.progress_prefix(step) + "model/model.safetensors", b"weights")
        out.put_json(layout.progress_model_config_key(step), {"format": "ldm"})
    first = wait_for("the first evaluation Job", lambda: progress_jobs(cluster, pj))
    assert list(first) == ["progress-00000002"]
    job = first["progress-00000002"]
    assert_valid(job)
    container = job["spec"]["template"]["spec"]["containers"][0]
    assert container["command"][-3:] == ["internal", "unit", "progress"]
    assert "initContainers" not in job["spec"]["template"]["spec"]  # the unit carries the env libraries
    time.sleep(1.5)  # several passes (every 0.3 s while training): the cap holds
    assert list(progress_jobs(cluster, pj)) == ["progress-00000002"]

    # play the Job: its record, then the Job completes → the next snapshot's Job
    out.put_json(layout.progress_evaluation_key(2), record(2, 50.0))
    finish(cluster, job, ok=True)
    jobs = wait_for("the second evaluation Job", lambda: (j := progress_jobs(cluster, pj)) and len(j) == 2 and j)
    assert sorted(jobs) == ["progress-00000002", "progress-00000004"]
    wait_for(
        "the snapshot count in status",
        lambda: (
            (b := phase_of(cluster, pj, "Running")) and b["status"].get("snapshots") == {"saved": 2, "evaluated": 1}
        ),
    )
    out.put_json(layout.progress_evaluation_key(4), record(4, 90.0))
    finish(cluster, jobs["progress-00000004"], ok=True)
    time.sleep(1.0)  # training is not done: no report yet
    assert PROGRESS_REPORT_ID not in progress_jobs(cluster, pj)

    # training ends: the metrics and the final model, the PyTorchJob completes → the report Job, run for real
    out.put_bytes(
        layout.METRICS, b"".join(json.dumps({"step": s, "transitions": 64}).encode() + b"\n" for s in range(1, 5))
    )
    out.put_json(layout.MODEL_CONFIG, {"format": "ldm"})
    finish(cluster, ptjob, ok=True)
    report = wait_for("the progress report Job", lambda: progress_jobs(cluster, pj).get(PROGRESS_REPORT_ID))
    assert_valid(report)
    proc = run_job(cluster, report)
    assert proc.returncode == 0, proc.stderr[-2000:]
    done = wait_for("phase Succeeded", lambda: phase_of(cluster, pj, "Succeeded"), timeout=60)
    status = done["status"]
    assert status["snapshots"] == {"saved": 2, "evaluated": 2}
    assert status["progressReport"] == out.url(layout.progress_report_key("json"))
    points = out.get_json(layout.progress_report_key("json"))["points"]
    assert [(p["step"], p["transitions"], p["at_least_80pct"]) for p in points] == [(2, 128, 0), (4, 256, 1)]
    assert out.get_bytes(layout.progress_report_key("png"))[:4] == b"\x89PNG"
    # one Job per snapshot and one report, none again for an evaluated step
    assert sorted(progress_jobs(cluster, pj)) == ["progress-00000002", "progress-00000004", PROGRESS_REPORT_ID]
