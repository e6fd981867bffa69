"""A trial's Job, exactly as the operator renders it (ldm_core/kube/manifests.py), run as a podman pod.

The env-library image is the native sidecar, the trainer image the main container, with the Job's own
command, args, env, envFrom Secret, user and read-only root filesystem; the sidecar's startup probe runs as
the kubelet runs it, from the node against the pod IP. The trial trains SB3 on CartPole through the sidecar and
its result lands in a real S3-protocol server (moto) the pod reaches over the bridge.
"""

from __future__ import annotations

import json

import pytest
from helpers.images import Images
from podrunner import PodRunner, PodSpecError

from ldm_core.envs.libraries import get_library
from ldm_core.kube import manifests
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline.units import TrialArgs, trial_unit
from ldm_core.specs import GROUP_VERSION, CandidateSweep, StorageRef
from ldm_core.storage import open_store

SECRET = "ldm-s3"
NS = "ml"


def cluster_settings(images: Images, s3: dict[str, str]) -> ClusterSettings:
    """The chart's settings for this rehearsal: the images just built (local only), the test's S3."""
    return ClusterSettings(
        trainer_image=images.trainer,
        pretrain_image=images.pretrain,
        envlib_registry=images.registry,
        image_pull_policy="Never",
        storage_uri="s3://ldm/store",
        s3_endpoint=s3["endpoint"],
        s3_secret=SECRET,
    )


def trial_job(images: Images, s3: dict[str, str]) -> tuple[dict, object]:
    settings = cluster_settings(images, s3)
    storage = StorageRef(uri="s3://ldm/store", endpoint=s3["endpoint"], secretName=SECRET)
    sweep = CandidateSweep.model_validate(
        {
            "apiVersion": GROUP_VERSION,
            "kind": "CandidateSweep",
            "metadata": {"name": "pod-trial", "namespace": NS},
            "spec": {
                "library": "classic-control",
                "envs": ["CartPole-v1"],
                "candidates": ["C1"],
                "budget": 1024,
                "numEnvs": 1,
                "storage": storage.model_dump(exclude_none=True),
            },
        }
    )
    owner = {
        "apiVersion": GROUP_VERSION,
        "kind": "CandidateSweep",
        "metadata": {"name": "pod-trial", "namespace": NS, "uid": "0e4a3c1e-0000-4000-8000-000000000001"},
    }
    trial = TrialArgs(
        sweep="pod-trial",
        library=get_library("classic-control"),
        env_id="CartPole-v1",
        candidate="C1",
        seed=0,
        budget=1024,
        num_envs=1,
        storage=storage,
    )
    unit = trial_unit(trial)
    return manifests.unit_manifest(owner, sweep, unit, 0, settings), unit


def test_trial_job_runs_as_a_pod_and_its_result_lands_in_s3(images: Images, s3_env: dict[str, str]) -> None:
    job, unit = trial_job(images, s3_env)
    spec = job["spec"]["template"]["spec"]
    (sidecar,) = spec["initContainers"]
    (trainer,) = spec["containers"]
    # what the pod runs is the rendered Job, not something the test made up
    assert sidecar["restartPolicy"] == "Always" and sidecar["startupProbe"]["tcpSocket"]
    assert sidecar["image"] == manifests.library_image(get_library("classic-control"), cluster_settings(images, s3_env))
    assert trainer["image"] == images.trainer and trainer["securityContext"]["readOnlyRootFilesystem"] is True
    runner = PodRunner(
        secrets={SECRET: {k: s3_env[k] for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")}}, namespace=NS
    )
    result = runner.run(spec, name="trial", timeout=600)
    assert result.succeeded, f"{result.reason}\n{result.logs}"
    assert result.exit_codes[trainer["name"]] == 0
    store = open_store("s3://ldm/store", endpoint=s3_env["local_endpoint"])
    record = json.loads(store.get_bytes(unit.done_key))
    assert record, record
    assert not store.exists(unit.failure_key)


def test_a_sidecar_probed_on_loopback_fails_its_startup_probe(images: Images, s3_env: dict[str, str]) -> None:
    # The kubelet probes the pod IP: the protocol is on 127.0.0.1, so the probe targets the health port, and a
    # health port that listens on 127.0.0.1 too never passes it.
    job, _ = trial_job(images, s3_env)
    spec = job["spec"]["template"]["spec"]
    sidecar = spec["initContainers"][0]
    health = sidecar["args"].index("--health") + 1
    sidecar["args"][health] = sidecar["args"][health].replace("tcp://:", "tcp://127.0.0.1:")
    sidecar["startupProbe"] = {**sidecar["startupProbe"], "periodSeconds": 1, "failureThreshold": 5}
    result = PodRunner(secrets={SECRET: {"AWS_ACCESS_KEY_ID": "x", "AWS_SECRET_ACCESS_KEY": "y"}}, namespace=NS).run(
        spec, name="loopback", timeout=120
    )
    assert result.phase == "Failed" and "startup probe failed" in result.reason, result.reason
    assert "trainer" not in result.exit_codes  # the main container never started


def test_run_as_non_root_is_enforced_like_the_kubelet(images: Images, s3_env: dict[str, str]) -> None:
    # runAsNonRoot with uid 0: the kubelet refuses to create the container (CreateContainerConfigError).
    job, _ = trial_job(images, s3_env)
    spec = job["spec"]["template"]["spec"]
    spec["initContainers"][0]["securityContext"]["runAsUser"] = 0
    with pytest.raises(PodSpecError, match="runAsNonRoot"):
        PodRunner(secrets={SECRET: {"AWS_ACCESS_KEY_ID": "x", "AWS_SECRET_ACCESS_KEY": "y"}}, namespace=NS).run(
            spec, name="root", timeout=60
        )
