"""Distributed pretraining on the real local cluster: a PretrainJob with `nodes: 2` and no GPU (two CPU ranks,
gloo) runs as a Kubeflow Trainer v2 TrainJob — the Trainer and JobSet controllers built from their Go modules and
installed from their modules' manifests (infra/cluster/controllers/install); its two pods find each other through
cluster DNS (the rank-0 pod's name under the job set's headless Service), train and checkpoint; one pod deleted
mid-run fails the attempt as a whole, and the operator's next attempt resumes from the last checkpoint. Through
Kueue (built and installed the same way): a ClusterQueue that admits a CPU Job and the TrainJob, and one that holds
them — suspended, and the PretrainJob waiting, not stuck.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from typing import Any

import pytest
from helpers.images import Images
from helpers.kube_cluster import INFRA, NAMESPACE, Kube, wait_for
from test_operator_lifecycle import operator_release  # noqa: F401  (the tier's one release of the chart)

from ldm_core.kube.lifecycle import STUCK_REASONS
from ldm_core.kube.manifests import JOBSET_NAME_LABEL
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_synthetic_dataset
from ldm_core.train.checkpoint import load_latest

ADMIT, HOLD = "ldm-admit", "ldm-hold"  # LocalQueues of ldm-system: one admits, one holds
STEPS, EVERY = 3000, 100


def install(*parts: str) -> None:
    """Controllers of infra/cluster/controllers running in the cluster (a warm install takes seconds)."""
    subprocess.run([str(INFRA / "controllers" / "install"), *parts], check=True, timeout=3600)


@pytest.fixture(scope="module")
def trainer(kube: Kube, request: pytest.FixtureRequest) -> None:
    """JobSet and Trainer v2 (with the torch-distributed runtime), then the chart (its operator finds TrainJobs
    served)."""
    install("jobset", "trainer")
    request.getfixturevalue("operator_release")


@pytest.fixture(scope="module")
def queues(kube: Kube, trainer: None) -> Iterator[None]:
    """Kueue: a ResourceFlavor, a ClusterQueue with quota for the tier's units (`admit`) and one whose policy holds
    every workload (`hold`: stopPolicy Hold), each with a LocalQueue in the release namespace."""
    install("kueue")
    quota = [
        {
            "name": "default",
            "resources": [{"name": r, "nominalQuota": q} for r, q in (("cpu", "4"), ("memory", "16Gi"))],
        }
    ]
    docs: list[dict[str, Any]] = [
        {"apiVersion": "kueue.x-k8s.io/v1beta2", "kind": "ResourceFlavor", "metadata": {"name": "default"}},
    ]
    for name, extra in ((ADMIT, {}), (HOLD, {"stopPolicy": "Hold"})):
        docs += [
            {
                "apiVersion": "kueue.x-k8s.io/v1beta2",
                "kind": "ClusterQueue",
                "metadata": {"name": name},
                "spec": {
                    "namespaceSelector": {},
                    "resourceGroups": [{"coveredResources": ["cpu", "memory"], "flavors": quota}],
                    **extra,
                },
            },
            {
                "apiVersion": "kueue.x-k8s.io/v1beta2",
                "kind": "LocalQueue",
                "metadata": {"name": name, "namespace": NAMESPACE},
                "spec": {"clusterQueue": name},
            },
        ]
    kube.apply(docs)
    yield
    kube.kubectl("delete", "-n", NAMESPACE, "localqueues", ADMIT, HOLD, "--wait=false", check=False)


@pytest.fixture(scope="module")
def dataset(s3_env: dict[str, str]) -> str:
    """A small curated dataset in the cluster's store (written through the store Service's cluster IP)."""
    store = open_store("s3://ldm/store", endpoint=s3_env["local_endpoint"])
    write_synthetic_dataset(store, runs=2, streams=1, steps=5000, obs_dims=4, act_dims=2, name="train-tier")
    return "s3://ldm/store/datasets/train-tier/manifest.json"


def pretrainjob(name: str, queue: str, dataset: str, **spec: Any) -> dict[str, Any]:
    """A CPU PretrainJob of the tiny preset on two nodes, in `queue` ("": none), small requests (the node has 2
    CPUs)."""
    return {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": name},
        "spec": {
            "dataset": dataset,
            "output": f"s3://ldm/store/models/{name}",
            "nodes": 2,
            "gpusPerNode": 0,
            "preset": "tiny",
            "context": 16,
            "batchSize": 4,
            "steps": STEPS,
            "checkpointEvery": EVERY,
            "lr": 1e-3,
            "cacheGB": 1,
            "scheduling": {
                **({"queueName": queue} if queue else {}),
                "resources": {"requests": {"cpu": "100m", "memory": "512Mi"}, "limits": {"memory": "3Gi"}},
            },
            **spec,
        },
    }


def trainjobs(kube: Kube, owner: str) -> list[dict[str, Any]]:
    """The TrainJobs the operator made for the PretrainJob `owner`, by attempt."""
    items = kube.get("trainjobs.trainer.kubeflow.org", selector=f"ldm.dev/owner={owner}").get("items", [])
    return sorted(items, key=lambda t: int(t["metadata"]["labels"]["ldm.dev/attempt"]))


def pods_of(kube: Kube, trainjob: str) -> list[dict[str, Any]]:
    """The pods JobSet made for a TrainJob (the job set carries its name)."""
    return kube.get("pods", selector=f"{JOBSET_NAME_LABEL}={trainjob}").get("items", [])


def running(pods: list[dict[str, Any]]) -> bool:
    """Whether every one of two pods runs."""
    return len(pods) == 2 and all(p.get("status", {}).get("phase") == "Running" for p in pods)


def test_pretrainjob_on_two_nodes_runs_as_a_trainjob_and_resumes_after_a_pod_is_deleted(
    kube: Kube, images: Images, trainer: None, dataset: str, s3_env: dict[str, str]
) -> None:
    subprocess.run([str(INFRA / "load-images"), images.pretrain], check=True, timeout=3600)
    kube.apply([pretrainjob("twonode", "", dataset)])
    first = wait_for("the PretrainJob's TrainJob", lambda: trainjobs(kube, "twonode"), 120)[0]
    name = first["metadata"]["name"]
    assert first["spec"]["trainer"]["numNodes"] == 2 and first["spec"]["trainer"]["numProcPerNode"] == 1
    pods = wait_for(
        "the TrainJob's two pods running", lambda: running(pods_of(kube, name)) and pods_of(kube, name), 600
    )
    # each pod is one node of a two-node group: rank from the completion index, rank 0's address a DNS name
    env = {e["name"]: e.get("value") for e in pods[0]["spec"]["containers"][0]["env"]}
    assert env["PET_NNODES"] == "2" and env["PET_MASTER_ADDR"] == f"{name}-node-0-0.{name}", env
    status = kube.get("pretrainjob", "twonode")["status"]
    assert status["backend"] == "trainjob" and status["trainingJob"] == name, status

    store = open_store("s3://ldm/store/models/twonode", endpoint=s3_env["local_endpoint"])

    def checkpointed() -> int:
        state = store.get_json("checkpoints/latest.json") if store.exists("checkpoints/latest.json") else None
        return int(state["step"]) if state else 0

    step = wait_for("the first checkpoint", checkpointed, 600, every=1)
    assert step < STEPS, "training finished before a pod could be deleted mid-run (raise STEPS)"
    rank1 = next(p for p in pods if p["metadata"]["labels"].get("batch.kubernetes.io/job-completion-index") == "1")
    kube.kubectl("delete", "pod", "-n", NAMESPACE, rank1["metadata"]["name"], "--wait=false")
    # the attempt fails as a whole (backoffLimit 0 in the runtime) and the operator starts the next one
    second = wait_for("the second attempt's TrainJob", lambda: trainjobs(kube, "twonode")[1:], 300)[0]
    again = second["metadata"]["name"]
    wait_for("the second attempt's pods running", lambda: running(pods_of(kube, again)), 600)
    done = wait_for(
        "the PretrainJob to finish",
        lambda: (
            kube.get("pretrainjob", "twonode").get("status", {}).get("phase") in ("Succeeded", "Failed")
            and kube.get("pretrainjob", "twonode")["status"]
        ),
        900,
        every=5,
    )
    assert done["phase"] == "Succeeded", done
    logs = "".join(
        kube.kubectl("logs", "-n", NAMESPACE, p["metadata"]["name"], check=False) for p in pods_of(kube, again)
    )
    resumed = [line for line in logs.splitlines() if line.startswith("resumed from step ")]
    assert resumed and int(resumed[0].split()[3]) >= step, logs[-3000:]
    # both ranks trained together to the end: the last checkpoint holds the loader states of two ranks
    latest = load_latest(store)
    assert latest is not None and latest["step"] == STEPS and len(latest["loader"]["ranks"]) == 2
    assert store.exists("model/config.json")


def cpu_job(name: str, queue: str, image: str) -> dict[str, Any]:
    """A plain batch Job of one short restricted pod in `queue`."""
    container = {
        "name": "c",
        "image": image,
        "command": ["python", "-c", "print('admitted')"],
        "resources": {"requests": {"cpu": "10m", "memory": "64Mi"}},
        "securityContext": {"allowPrivilegeEscalation": False, "capabilities": {"drop": ["ALL"]}},
    }
    pod = {
        "restartPolicy": "Never",
        "securityContext": {"runAsNonRoot": True, "seccompProfile": {"type": "RuntimeDefault"}},
        "containers": [container],
    }
    labels = {"kueue.x-k8s.io/queue-name": queue}
    return {
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": {"name": name, "labels": labels},
        "spec": {"template": {"spec": pod}},
    }


def admitted(kube: Kube, owner_name: str) -> bool:
    """Whether Kueue admitted the workload of the object named `owner_name` (its Workload's Admitted condition)."""
    for w in kube.get("workloads.kueue.x-k8s.io").get("items", []):
        if any(o.get("name") == owner_name for o in w["metadata"].get("ownerReferences", [])):
            conditions = w.get("status", {}).get("conditions", [])
            return any(c["type"] == "Admitted" and c["status"] == "True" for c in conditions)
    return False


def test_kueue_admits_through_one_queue_and_holds_through_the_other(
    kube: Kube, images: Images, queues: None, dataset: str
) -> None:
    held_job, admitted_job = cpu_job("held-cpu-job", HOLD, images.operator), cpu_job("cpu-job", ADMIT, images.operator)
    kube.apply([admitted_job, held_job, pretrainjob("admitted", ADMIT, dataset), pretrainjob("held", HOLD, dataset)])
    # the admitting queue: the CPU Job runs to completion, the TrainJob is admitted and unsuspended
    wait_for("the admitted Job to complete", lambda: kube.get("job", "cpu-job").get("status", {}).get("succeeded"), 300)
    assert admitted(kube, "cpu-job")
    train = wait_for("the admitted PretrainJob's TrainJob", lambda: trainjobs(kube, "admitted"), 120)[0]
    wait_for("Kueue to admit the TrainJob", lambda: admitted(kube, train["metadata"]["name"]), 180)
    assert not trainjobs(kube, "admitted")[0]["spec"].get("suspend")
    kube.kubectl("delete", "-n", NAMESPACE, "pretrainjob/admitted", "--wait=false")
    # the holding queue: suspended by Kueue, never admitted; the PretrainJob waits, not stuck
    held = wait_for("the held PretrainJob's TrainJob", lambda: trainjobs(kube, "held"), 120)[0]
    time.sleep(70)  # past the operator's stuck grace period (LDM_STUCK_AFTER_S, 60 s)
    assert kube.get("job", "held-cpu-job")["spec"]["suspend"] is True and not admitted(kube, "held-cpu-job")
    held = trainjobs(kube, "held")[0]
    assert held["spec"]["suspend"] is True and not pods_of(kube, held["metadata"]["name"])
    assert not admitted(kube, held["metadata"]["name"])
    status = kube.get("pretrainjob", "held")["status"]
    assert status["phase"] in ("Pending", "Running"), status
    reasons = {c.get("reason") for c in status.get("conditions", [])}
    assert not reasons & STUCK_REASONS, json.dumps(status)
    kube.kubectl("delete", "-n", NAMESPACE, "job/cpu-job", "job/held-cpu-job", "pretrainjob/held", check=False)
