"""Evaluation during training as planned units (`spec.evaluateEvery` on a cluster): the PretrainJob's state machine
sees the trainer's snapshots in storage and asks for one `progress` unit per snapshot without its evaluation, at
most `spec.evaluateParallelism` in flight, then — training done, every snapshot evaluated — the unit that writes
the progress report. Where the trainer evaluates its own snapshots (the local executor) it asks for none."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from ldm_core import layout
from ldm_core.envs.libraries import builtin_libraries
from ldm_core.evaluate.progress import SNAPSHOTS_ONLY_ENV
from ldm_core.kube.manifests import pytorchjob, trainjob, unit_manifest
from ldm_core.kube.settings import ClusterSettings
from ldm_core.kube.validate import manifest_errors
from ldm_core.pipeline import machine, units
from ldm_core.specs import PretrainJob, parse_document
from ldm_core.storage import LocalStore, open_store

S = ClusterSettings(storage_uri="s3://ldm/store", s3_endpoint="http://minio:9000", s3_secret="ldm-s3")


def job(tmp_path: Path, **spec: Any) -> PretrainJob:
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": "pj"},
        "spec": {
            "dataset": f"{tmp_path}/datasets/d/manifest.json",
            "output": f"{tmp_path}/models/pj",
            "preset": "tiny",
            "steps": 8,
            "evaluateEvery": 2,
            "storage": {"uri": str(tmp_path)},
            **spec,
        },
    }
    out = parse_document(doc)
    assert isinstance(out, PretrainJob)
    LocalStore(tmp_path).put_json(
        layout.dataset_key("d"),
        {"runs": [{"library": "classic-control", "included": True}, {"library": "not-used", "included": False}]},
    )
    return out


def observed(units_state: dict[str, machine.UnitState] | None = None, snapshots: bool = True) -> machine.Observed:
    libs = builtin_libraries()
    return machine.Observed(
        lambda ref: open_store(ref.uri), lambda name: libs[name], units_state or {}, evaluate_snapshots=snapshots
    )


def out_store(tmp_path: Path) -> LocalStore:
    return LocalStore(tmp_path / "models" / "pj")


def snapshot(tmp_path: Path, *steps: int, evaluated: bool = False) -> None:
    store = out_store(tmp_path)
    for step in steps:
        store.put_bytes(layout.progress_prefix(step) + "model/model.safetensors", b"w")
        store.put_json(layout.progress_model_config_key(step), {"format": "ldm"})
        if evaluated:
            store.put_json(layout.progress_evaluation_key(step), {"name": f"step-{step}"})


TRAINING = {"pretrain": machine.UnitState("running")}


def progress_units(step: machine.Step) -> list[units.Unit]:
    return [a.unit for a in step.actions if isinstance(a, machine.RunUnit) and a.unit.kind == "progress"]


def test_each_snapshot_without_its_evaluation_becomes_a_unit_capped_while_training(tmp_path: Path) -> None:
    pj = job(tmp_path, evaluateParallelism=2)
    first = machine.step(pj, observed(TRAINING))
    assert first.phase == "Running" and not first.actions  # training in flight, no snapshot yet
    snapshot(tmp_path, 2, evaluated=True)
    snapshot(tmp_path, 4, 6, 8)
    out_store(tmp_path).put_json(layout.progress_prefix(10) + "model/model.safetensors.part", {})  # no config yet
    step = machine.step(pj, observed(TRAINING))
    assert step.phase == "Running" and step.status["snapshots"] == {"saved": 4, "evaluated": 1}
    got = progress_units(step)
    assert [u.id for u in got] == ["progress-00000004", "progress-00000006"]  # capped at 2; step 2 is done
    u = got[0]
    assert u.args["step"] == 4 and u.done_key == layout.progress_evaluation_key(4)
    assert u.failure_key == layout.progress_evaluation_failure_key(4)
    assert set(u.args["libraries"]) == {"classic-control"}  # the dataset's included runs' libraries, resolved
    assert (
        u.args["libraries"]["classic-control"]["spec"]
        == builtin_libraries()["classic-control"].model_dump(mode="json", exclude_none=True)["spec"]
    )
    assert u.storage.uri == f"{tmp_path}/models/pj" and u.args["job"]["metadata"]["name"] == "pj"
    assert units.Unit.from_json(u.arg()) == u  # what `--unit` carries round-trips
    # in flight counts against the cap: one running → one more
    busy = machine.step(pj, observed({**TRAINING, "progress-00000004": machine.UnitState("running")}))
    assert [u.id for u in progress_units(busy)] == ["progress-00000006"]
    assert "1 snapshot evaluation(s) running" in busy.message
    # an evaluated step is never asked for again
    out_store(tmp_path).put_json(layout.progress_evaluation_key(4), {"name": "step-4"})
    again = machine.step(pj, observed(TRAINING))
    assert [u.id for u in progress_units(again)] == ["progress-00000006", "progress-00000008"]
    assert again.status["snapshots"] == {"saved": 4, "evaluated": 2}


def test_where_the_trainer_evaluates_its_own_snapshots_none_is_planned(tmp_path: Path) -> None:
    pj = job(tmp_path)
    snapshot(tmp_path, 2, 4)
    step = machine.step(pj, observed(TRAINING, snapshots=False))
    assert step.phase == "Running" and not progress_units(step) and "snapshots" not in step.status
    out_store(tmp_path).put_json(layout.MODEL_CONFIG, {})
    assert machine.step(pj, observed(snapshots=False)).phase == "Succeeded"
    # without evaluateEvery nothing is planned either
    assert machine.step(job(tmp_path, evaluateEvery=None), observed()).phase == "Succeeded"


def test_after_training_every_snapshot_evaluated_then_the_report_then_succeeded(tmp_path: Path) -> None:
    pj = job(tmp_path, evaluateParallelism=1)
    snapshot(tmp_path, 2, 4, 6)
    snapshot(tmp_path, 8, evaluated=True)
    store = out_store(tmp_path)
    store.put_json(layout.MODEL_CONFIG, {})  # training done
    step = machine.step(pj, observed())
    assert step.phase == "Running" and step.reason == "EvaluatingSnapshots"
    assert [u.id for u in progress_units(step)] == ["progress-00000002"]
    assert step.status["model"].endswith("models/pj/model")  # the trained model is in the status meanwhile
    for s in (2, 4, 6):
        store.put_json(layout.progress_evaluation_key(s), {"name": f"step-{s}"})
    step = machine.step(pj, observed())
    (report,) = progress_units(step)
    assert step.phase == "Running" and report.id == units.PROGRESS_REPORT_ID
    assert report.done_key == layout.progress_report_key("json") and "step" not in report.args
    assert step.progress.endswith("snapshots 4/4, report 0/1")
    store.put_json(layout.progress_report_key("json"), {"model": "pj", "points": []})
    done = machine.step(pj, observed())
    assert done.phase == "Succeeded" and not done.actions
    assert done.status["progressReport"].endswith("progress/report/progress.json")
    assert done.status["snapshots"] == {"saved": 4, "evaluated": 4}


def test_snapshot_and_final_evaluations_run_side_by_side(tmp_path: Path) -> None:
    pj = job(tmp_path, evaluation={"rollouts": 1, "episodes": 1})
    snapshot(tmp_path, 2, 4)
    store = out_store(tmp_path)
    store.put_json(layout.MODEL_CONFIG, {})
    step = machine.step(pj, observed())
    kinds = sorted(a.unit.kind for a in step.actions if isinstance(a, machine.RunUnit))
    assert step.phase == "Running" and kinds == ["evaluate", "progress", "progress"]
    store.put_json(layout.evaluation_key("pj"), {})  # the final evaluation finished first
    step = machine.step(pj, observed())
    assert step.phase == "Running" and [u.kind for u in progress_units(step)] == ["progress", "progress"]
    assert step.status["evaluation"].endswith("eval/pj/evaluation.json")


def test_a_failed_snapshot_evaluation_fails_the_job_once_training_is_done(tmp_path: Path) -> None:
    pj = job(tmp_path)
    snapshot(tmp_path, 2, 4)
    store = out_store(tmp_path)
    store.put_json(
        layout.progress_evaluation_failure_key(2), {"error": "EvaluationError: no env", "deterministic": True}
    )
    store.put_json(layout.progress_evaluation_key(4), {})
    training = machine.step(pj, observed(TRAINING))
    assert training.phase == "Running" and not progress_units(training)  # not retried, training goes on
    store.put_json(layout.MODEL_CONFIG, {})
    done = machine.step(pj, observed())
    assert done.phase == "Failed" and done.reason == "ProgressEvaluationFailed"
    assert "progress-00000002" in done.message and "no env" in done.message
    store.delete(layout.progress_evaluation_failure_key(2))  # a transient failure whose retries ran out
    exhausted = machine.step(pj, observed({"progress-00000002": machine.UnitState("exhausted", "boom")}))
    assert exhausted.phase == "Failed" and "boom" in exhausted.message


def test_a_report_that_cannot_be_written_fails_the_job(tmp_path: Path) -> None:
    pj = job(tmp_path)
    snapshot(tmp_path, 2, evaluated=True)
    out_store(tmp_path).put_json(layout.MODEL_CONFIG, {})
    step = machine.step(pj, observed({units.PROGRESS_REPORT_ID: machine.UnitState("exhausted", "disk full")}))
    assert (step.phase, step.reason) == ("Failed", "ReportFailed") and "disk full" in step.message


def test_failed_training_is_failed_whatever_the_snapshots(tmp_path: Path) -> None:
    pj = job(tmp_path)
    snapshot(tmp_path, 2)
    step = machine.step(pj, observed({"pretrain": machine.UnitState("exhausted", "OOM")}))
    assert step.phase == "Failed" and step.reason == "PretrainFailed" and not step.actions


# --- what the cluster runs ----------------------------------------------------------------------------------
def body(pj: PretrainJob) -> dict[str, Any]:
    return {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": pj.metadata.name, "namespace": "ml", "uid": "u-1"},
    }


def test_a_progress_unit_renders_as_the_final_evaluations_job(tmp_path: Path) -> None:
    pj = job(
        tmp_path,
        output="s3://ldm/models/pj",
        dataset="s3://ldm/datasets/d/manifest.json",
        scheduling={"nodeSelector": {"pool": "gpu"}},
        evaluation={"scheduling": {"nodeSelector": {"pool": "cpu"}}},
    )
    libs = {"classic-control": builtin_libraries()["classic-control"]}
    snap = units.progress_unit(pj, 4, libs)
    got = unit_manifest(body(pj), pj, snap, 0, S)
    final = unit_manifest(body(pj), pj, units.evaluate_unit(pj, libs), 0, S)
    # a batch/v1 Job the API server accepts (names ≤ 63, DNS-1035; containers valid)
    assert got["kind"] == "Job" and manifest_errors(got) == []
    pod, final_pod = got["spec"]["template"]["spec"], final["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    # the same unit entry point and image as the final evaluation; the env libraries reach it the same way
    # (carried in the unit, started by make_env inside the container): no sidecar for either
    assert container["command"][:-1] == final_pod["containers"][0]["command"][:-1]
    assert container["command"][-1] == "progress" and final_pod["containers"][0]["command"][-1] == "evaluate"
    assert container["image"] == final_pod["containers"][0]["image"] == S.trainer_image
    assert "initContainers" not in pod and "initContainers" not in final_pod
    assert "nvidia.com/gpu" not in json.dumps(container["resources"])  # CPU is enough for vector envs
    assert pod["nodeSelector"] == {"pool": "cpu"}  # the evaluation's placement, not the training job's
    carried = units.Unit.from_json(container["args"][container["args"].index("--unit") + 1])
    assert carried == snap and carried.args["step"] == 4
    assert (
        got["metadata"]["name"]
        != unit_manifest(body(pj), pj, units.progress_unit(pj, 6, libs), 0, S)["metadata"]["name"]
    )  # one Job per snapshot
    assert {e["name"]: e["value"] for e in container["env"]}.get(SNAPSHOTS_ONLY_ENV) is None
    # the trainer of the TrainJob / PyTorchJob only saves the snapshots: each is evaluated by a Job like the one above
    master = pytorchjob(body(pj), pj, 0, S)["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]
    assert {e["name"]: e.get("value") for e in master["containers"][0]["env"]}[SNAPSHOTS_ONLY_ENV] == "1"
    node = trainjob(body(pj), pj, 0, S)["spec"]["trainer"]
    assert {e["name"]: e.get("value") for e in node["env"]}[SNAPSHOTS_ONLY_ENV] == "1"


def test_dry_run_children_of_a_job_with_evaluate_every(tmp_path: Path) -> None:
    from ldm_core.cli import app

    pj = job(tmp_path, output="s3://ldm/models/pj", dataset="s3://ldm/datasets/d/manifest.json")
    path = tmp_path / "pj.yaml"
    path.write_text(yaml.safe_dump(pj.model_dump(mode="json", exclude={"status"}, exclude_none=True)))
    result = CliRunner().invoke(app, ["apply", "-f", str(path), "--dry-run", "-o", "yaml", "--children"])
    assert result.exit_code == 0, result.output
    docs = [d for d in yaml.safe_load_all(result.stdout) if d]
    (trainer,) = [d for d in docs if d["kind"] == "Job"]  # one node: a Job, no distributed-training controller
    assert trainer["spec"]["template"]["spec"]["containers"][0]["command"][:2] == ["torchrun", "--no-python"]


@pytest.mark.parametrize("step", [2, 12345678])
def test_progress_keys(step: int) -> None:
    assert layout.progress_step(layout.progress_model_config_key(step)) == step
    assert layout.progress_step(layout.progress_evaluation_key(step)) == step
    assert layout.progress_evaluation_key(step).startswith(layout.progress_prefix(step) + layout.EVALUATIONS)
