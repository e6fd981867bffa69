"""Work pods off the GPU pool and within bounded node resources (issue 26 items 4 and 5), on what we render.

Evaluation and progress Jobs of a PretrainJob use no GPU: without `spec.evaluation.scheduling` they get the chart's
CPU trainer resources and default queue and none of the training job's GPU node selector, tolerations, priority or
training-size resources. Every work-unit pod's /tmp is an emptyDir with a sizeLimit; a training pod's shard cache
has a volume of its own (an emptyDir sized by `spec.cacheGB`, or the chart's PVC / local-SSD volume), /dev/shm is
bounded, and the pod requests the ephemeral storage its emptyDirs may fill, so the scheduler places it where the
disk is free and the kubelet evicts only a pod past its own limits.
"""

from __future__ import annotations

from ldm_core.envs.libraries import get_library
from ldm_core.kube import manifests
from ldm_core.kube.manifests import CACHE_ENV
from ldm_core.kube.settings import ClusterSettings
from ldm_core.kube.validate import manifest_errors
from ldm_core.pipeline import units
from ldm_core.settings import RuntimeSettings
from ldm_core.specs import PretrainJob

S = ClusterSettings(storage_uri="s3://ldm/store", queue_name="cpu-queue")
OWNER = {"apiVersion": "ldm.dev/v1alpha1", "kind": "PretrainJob", "metadata": {"name": "p", "uid": "u"}}
GPU_SCHEDULING = {
    "queueName": "gpu-queue",
    "nodeSelector": {"nvidia.com/gpu.product": "H100"},
    "tolerations": [{"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"}],
    "priorityClassName": "training",
    "imagePullSecrets": ["regcred"],
    "resources": {"requests": {"cpu": "90", "memory": "1000Gi"}},
}


def _job(**spec: object) -> PretrainJob:
    base = {"dataset": "s3://ldm/store/datasets/d", "nodes": 2, "gpusPerNode": 8, "scheduling": GPU_SCHEDULING}
    return PretrainJob(metadata={"name": "p"}, spec={**base, "evaluation": {}, "evaluateEvery": 100, **spec})


def _evaluation_jobs(job: PretrainJob) -> list[dict]:
    libs = {"classic-control": get_library("classic-control")}
    planned = [units.evaluate_unit(job, libs), units.progress_unit(job, 100, libs), units.progress_report_unit(job)]
    return [manifests.unit_manifest(OWNER, job, u, 0, S) for u in planned]


def _pod(child: dict) -> dict:
    return child["spec"]["template"]["spec"]


def test_evaluation_and_progress_jobs_run_off_the_gpu_pool_by_default() -> None:
    for child in _evaluation_jobs(_job()):
        assert manifest_errors(child) == []
        pod = _pod(child)
        assert "nodeSelector" not in pod and "tolerations" not in pod and "priorityClassName" not in pod
        (trainer,) = pod["containers"]
        assert trainer["resources"] == S.trainer_resources  # the chart's CPU trainer, no nvidia.com/gpu
        assert child["metadata"]["labels"][manifests.QUEUE_LABEL] == "cpu-queue"  # the chart's queue, not the GPU one
        assert pod["imagePullSecrets"] == [{"name": "regcred"}]  # the images still need pulling
    # the training job itself keeps all of it
    ranks = manifests.pytorchjob(OWNER, _job(), 0, S)
    master = ranks["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]
    assert master["nodeSelector"] == GPU_SCHEDULING["nodeSelector"] and master["priorityClassName"] == "training"
    assert master["containers"][0]["resources"]["requests"]["nvidia.com/gpu"] == "8"
    assert ranks["metadata"]["labels"][manifests.QUEUE_LABEL] == "gpu-queue"


def test_evaluation_scheduling_places_them_where_it_says() -> None:
    own = {
        "queueName": "eval-queue",
        "nodeSelector": {"pool": "cpu"},
        "resources": {"requests": {"cpu": "4", "memory": "8Gi"}, "limits": {"memory": "8Gi"}},
    }
    for child in _evaluation_jobs(_job(evaluation={"scheduling": own})):
        pod = _pod(child)
        assert pod["nodeSelector"] == {"pool": "cpu"} and "tolerations" not in pod
        assert pod["containers"][0]["resources"] == own["resources"]
        assert child["metadata"]["labels"][manifests.QUEUE_LABEL] == "eval-queue"


def test_every_work_pod_has_a_bounded_tmp() -> None:
    lib = get_library("classic-control")
    owner = {**OWNER, "kind": "EnvLibrary", "metadata": {"name": "cc", "uid": "u"}}
    children = [manifests.probe_job(owner, lib, 0, S), *_evaluation_jobs(_job())]
    replicas = manifests.pytorchjob(OWNER, _job(), 0, S)["spec"]["pytorchReplicaSpecs"]
    pods = [_pod(c) for c in children] + [r["template"]["spec"] for r in replicas.values()]
    for pod in pods:
        volumes = {v["name"]: v for v in pod["volumes"]}
        assert volumes["tmp"]["emptyDir"] == {"sizeLimit": "10Gi"}
        for volume in pod["volumes"]:
            if "emptyDir" in volume:
                assert "sizeLimit" in volume["emptyDir"], volume


def test_training_pods_bound_their_cache_and_shm_and_request_the_disk(monkeypatch) -> None:
    monkeypatch.setenv(CACHE_ENV, manifests.CACHE_DIR)
    assert str(RuntimeSettings().cache_dir) == manifests.CACHE_DIR  # the variable the trainer's cache reads
    job = _job(cacheGB=100)
    child = manifests.pytorchjob(OWNER, job, 0, S)
    assert manifest_errors(child) == []
    for replica in child["spec"]["pytorchReplicaSpecs"].values():
        pod = replica["template"]["spec"]
        volumes = {v["name"]: v for v in pod["volumes"]}
        assert volumes["dshm"]["emptyDir"] == {"medium": "Memory", "sizeLimit": "16Gi"}
        assert volumes["shard-cache"]["emptyDir"] == {"sizeLimit": "102400Mi"}
        (container,) = pod["containers"]
        mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
        assert mounts["shard-cache"] == manifests.CACHE_DIR and mounts["dshm"] == "/dev/shm"
        assert {"name": CACHE_ENV, "value": manifests.CACHE_DIR} in container["env"]  # the trainer's cache dir
        # the disk its emptyDirs may fill: the cache and /tmp (the memory-backed /dev/shm is memory)
        assert container["resources"]["requests"]["ephemeral-storage"] == f"{102400 + 10240}Mi"


def test_the_cache_on_a_chart_volume_or_at_the_specs_dir() -> None:
    local_ssd = {
        "ephemeral": {
            "volumeClaimTemplate": {
                "spec": {
                    "accessModes": ["ReadWriteOnce"],
                    "storageClassName": "local-ssd",
                    "resources": {"requests": {"storage": "200Gi"}},
                }
            }
        }
    }
    settings = S.model_copy(update={"pretrain_cache_volume": local_ssd})
    child = manifests.pytorchjob(OWNER, _job(cacheDir="/mnt/cache"), 0, settings)
    assert manifest_errors(child) == []
    pod = child["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]
    (cache,) = [v for v in pod["volumes"] if v["name"] == "shard-cache"]
    assert cache == {"name": "shard-cache", **local_ssd}
    (container,) = pod["containers"]
    assert {"name": "shard-cache", "mountPath": "/mnt/cache"} in container["volumeMounts"]
    assert not [e for e in container["env"] if e["name"] == CACHE_ENV]  # spec.cacheDir is the trainer's own
    assert container["resources"]["requests"]["ephemeral-storage"] == "10240Mi"  # the cache is not node disk
