"""One pod of every kind the operator creates, rendered by the product's manifest builders (ldm_core.kube.manifests)
from the planner's units: the pods the Job and training-job controllers would create from those templates."""

from __future__ import annotations

from typing import Any

from ldm_core.envs.libraries import get_library
from ldm_core.kube import manifests
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline import units
from ldm_core.specs import CandidateSweep, PretrainJob, RefPolicyRun, StorageRef


def _owner(kind: str, name: str) -> dict[str, Any]:
    return {"apiVersion": "ldm.dev/v1alpha1", "kind": kind, "metadata": {"name": name, "uid": f"uid-{name}"}}


def _templates(child: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(role, pod template) of a Job, or of each replica type of a training job."""
    if child["kind"] == "Job":
        return [("", child["spec"]["template"])]
    if child["kind"] == "PyTorchJob":
        return [(f"-{r.lower()}", s["template"]) for r, s in child["spec"]["pytorchReplicaSpecs"].items()]
    raise AssertionError(f"a child of kind {child['kind']} has no known pod template")


def work_pods(settings: ClusterSettings) -> dict[str, dict[str, Any]]:
    """{name: Pod}: a probe, a trial, a rank, a reference run, a curate, a 1-node pretraining Job, a 2-node
    PyTorchJob's ranks, an evaluation, a progress evaluation and a progress report — every kind of work unit whose
    pod template we render. (A TrainJob's pods come from its ClusterTrainingRuntime's template, which the cluster
    tier installs: infra/cluster/controllers.)"""
    settings = settings.model_copy(update={"pretrain_backend": "pytorchjob"})
    lib = get_library("classic-control")
    store = StorageRef(uri="s3://ldm/store")
    sweep = CandidateSweep(
        metadata={"name": "cc"}, spec={"library": "classic-control", "envs": ["CartPole-v1"], "candidates": ["C1"]}
    )
    run = RefPolicyRun(
        metadata={"name": "r"}, spec={"library": "classic-control", "envId": "CartPole-v1", "candidate": "C1"}
    )
    job = PretrainJob(
        metadata={"name": "p"}, spec={"dataset": "s3://ldm/store/datasets/d", "nodes": 2, "gpusPerNode": 1}
    )
    one_node = PretrainJob(metadata={"name": "p1"}, spec={"dataset": "s3://ldm/store/datasets/d", "nodes": 1})
    libs = {"classic-control": lib}
    planned = [
        ("probe", "EnvLibrary", lib, units.probe_unit(lib, store)),
        ("trial", "CandidateSweep", sweep, units.trial_units(sweep, lib, [("CartPole-v1", "C1")])[0]),
        ("rank", "CandidateSweep", sweep, units.rank_unit(sweep)),
        ("refrun", "RefPolicyRun", run, units.refrun_unit(run.spec, lib)),
        ("curate", "CandidateSweep", sweep, units.curate_unit("d", ["cc"], store)),
        ("pretrain", "PretrainJob", job, units.pretrain_unit(job)),
        ("pretrain-1node", "PretrainJob", one_node, units.pretrain_unit(one_node)),
        ("evaluate", "PretrainJob", job, units.evaluate_unit(job, libs)),
        ("progress", "PretrainJob", job, units.progress_unit(job, 100, libs)),
        ("progress-report", "PretrainJob", job, units.progress_report_unit(job)),
    ]
    pods = {}
    for name, kind, resource, unit in planned:
        child = manifests.unit_manifest(_owner(kind, resource.metadata.name), resource, unit, 0, settings)
        for role, template in _templates(child):
            pods[name + role] = {
                "apiVersion": "v1",
                "kind": "Pod",
                "metadata": {"name": name + role, "labels": template["metadata"]["labels"]},
                "spec": template["spec"],
            }
    return pods
