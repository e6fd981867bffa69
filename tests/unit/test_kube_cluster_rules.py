"""Rules a real cluster applies that kmock and the schemas accept: each test encodes one, on what we render.

(kubelet probes, native sidecars, the Job and Kubeflow training-operator controllers, object-name rules.)
"""

from __future__ import annotations

import datetime as dt
import json
import re

import pytest

from ldm_core.kube.lifecycle import pod_problem, waiting_unready
from ldm_core.kube.manifests import (
    DISTRIBUTED_NAME_LIMIT,
    owned_resource,
    pod_selector,
    probe_job,
    pytorchjob,
    trainjob,
    unit_job,
)
from ldm_core.kube.settings import ClusterSettings
from ldm_core.kube.validate import manifest_errors
from ldm_core.specs import EnvLibrary, PretrainJob, RefPolicyRun, SpecError

S = ClusterSettings(
    storage_uri="s3://ldm/store",
    s3_endpoint="http://minio:9000",
    s3_secret="ldm-s3",
    run_as_user=1000,
    unit_deadline_s=3600,
)
DNS_1123_LABEL = re.compile(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")
DNS_1035_LABEL = re.compile(r"^[a-z]([-a-z0-9]*[a-z0-9])?$")
LIB = EnvLibrary(
    metadata={"name": "minigrid"},
    spec={"envPrefix": "MiniGrid-", "imports": ["minigrid"], "image": "reg.example/minigrid:1"},
)


def owner(kind: str, name: str, uid: str = "u-1") -> dict:
    return {"apiVersion": "ldm.dev/v1alpha1", "kind": kind, "metadata": {"name": name, "namespace": "ml", "uid": uid}}


def _pod(job: dict) -> dict:
    return job["spec"]["template"]["spec"]


def _address(args: list[str], option: str) -> tuple[str, int]:
    host, port = re.fullmatch(r"tcp://(.*):(\d+)", args[args.index(option) + 1]).groups()
    return host.strip("[]"), int(port)


# --- kubelet probes and native sidecars ---------------------------------------------------------------------
def test_env_server_is_on_loopback_and_probed_where_the_kubelet_probes() -> None:
    """kubelet: a tcpSocket probe connects to the pod IP (its `host` defaults to the pod IP), never to the
    container's loopback. The protocol listens on 127.0.0.1 (the trainer shares the pod's network namespace; no
    other pod reaches it), so the startup probe targets the health port, which listens on every pod address (an
    empty host: IPv6 and IPv4, for IPv6-only and dual-stack clusters) and speaks nothing. The pod exposes no port
    of the protocol."""
    run = RefPolicyRun(
        metadata={"name": "r"}, spec={"library": "minigrid", "envId": "MiniGrid-Empty-5x5-v0", "candidate": "C1"}
    )
    for job in (
        probe_job(owner("EnvLibrary", "minigrid"), LIB, 0, S),
        unit_job(owner("RefPolicyRun", "r"), run, "refrun", 0, "refrun", [], S, LIB),
    ):
        pod = _pod(job)
        (sidecar,) = pod["initContainers"]
        host, port = _address(sidecar["args"], "--listen")
        assert host == "127.0.0.1", f"the protocol listens on {host}: other pods could reach it"
        health_host, health = _address(sidecar["args"], "--health")
        assert health_host == "" and health != port
        assert sidecar["startupProbe"]["tcpSocket"] == {"port": health} and "host" not in sidecar["startupProbe"]
        assert sidecar["ports"] == [{"containerPort": health, "name": "env-health", "protocol": "TCP"}]
        trainer = pod["containers"][0]
        assert {"name": "LDM_ENV_SERVER", "value": f"tcp://127.0.0.1:{port}"} in trainer["env"]
        # The image's ENTRYPOINT is the server: the pod gives arguments only, so `command` must stay unset.
        assert "command" not in sidecar
        assert sidecar["args"][sidecar["args"].index("--imports") + 1] == "minigrid"


def test_sidecar_is_native() -> None:
    """Kubernetes ≥ 1.29 native sidecars: an init container with restartPolicy Always runs beside the main
    containers and does not block Job completion; probes on an init container are rejected unless it is one."""
    pod = _pod(probe_job(owner("EnvLibrary", "minigrid"), LIB, 0, S))
    for init in pod["initContainers"]:
        if any(k in init for k in ("startupProbe", "readinessProbe", "livenessProbe")):
            assert init["restartPolicy"] == "Always"
    assert pod["restartPolicy"] == "Never"


# --- names --------------------------------------------------------------------------------------------------
def test_children_of_same_named_owners_of_different_kinds_differ() -> None:
    """API server: names are unique per (kind, namespace); EnvLibrary `minigrid` and CandidateSweep `minigrid` both
    make a probe Job, and with equal names the second create is a 409 for a Job the sweep does not own."""
    lib_job = probe_job(owner("EnvLibrary", "minigrid", "u-lib"), LIB, 0, S)
    sweep_job = probe_job(owner("CandidateSweep", "minigrid", "u-sweep"), LIB, 0, S)
    assert lib_job["metadata"]["name"] != sweep_job["metadata"]["name"]


def test_refpolicyrun_names_depend_on_the_sweep() -> None:
    """Two sweeps that plan the same reference run (same library, env, candidate, seed) each create their own
    RefPolicyRun: equal names would make the second a 409 and leave it waiting for a child it does not own."""
    run = RefPolicyRun(
        metadata={"name": "classic-control-cartpole-v1-c1-s0-0123456789"},
        spec={"library": "classic-control", "envId": "CartPole-v1", "candidate": "C1"},
    )
    a = owned_resource(owner("CandidateSweep", "sweep-a", "u-a"), run)
    b = owned_resource(owner("CandidateSweep", "sweep-b", "u-b"), run)
    assert a["metadata"]["name"] != b["metadata"]["name"]
    for doc in (a, b):
        assert DNS_1123_LABEL.match(doc["metadata"]["name"]) and len(doc["metadata"]["name"]) <= 63
        assert doc["metadata"]["annotations"]["ldm.dev/planned-name"] == run.metadata.name
        assert manifest_errors(doc) == []


@pytest.mark.parametrize("name", ["308m", "x", "a" * 63, "9-" + "b" * 61])
def test_job_names_are_dns_labels(name: str) -> None:
    """Job controller: the Job's name becomes the value of the pods' `batch.kubernetes.io/job-name` label,
    so it must be a DNS-1123 label of at most 63 characters."""
    lib = EnvLibrary(metadata={"name": name}, spec={"envIds": ["A-v0"], "image": "img:1"})
    job = probe_job(owner("EnvLibrary", name), lib, 12, S)
    assert DNS_1123_LABEL.match(job["metadata"]["name"]) and len(job["metadata"]["name"]) <= 63


@pytest.mark.parametrize("name", ["308m", "736m-run", "a" * 63])
def test_pytorchjob_names_are_dns_1035_with_room_for_replica_names(name: str) -> None:
    """Kubeflow training operator: its webhook requires the PyTorchJob name to be a DNS-1035 label (starts with
    a letter), and it names each replica's pod and headless Service `<job>-worker-<index>` (a DNS-1035 label,
    at most 63 characters)."""
    job = PretrainJob(metadata={"name": name}, spec={"dataset": "s3://b/d.json", "output": "s3://b/m", "nodes": 64})
    obj = pytorchjob(owner("PretrainJob", name), job, 20, S)
    job_name = obj["metadata"]["name"]
    assert DNS_1035_LABEL.match(job_name), job_name
    assert len(job_name) <= DISTRIBUTED_NAME_LIMIT
    assert len(f"{job_name}-worker-{job.spec.nodes - 2}") <= 63


@pytest.mark.parametrize("name", ["308m", "736m-run", "a" * 63])
def test_trainjob_names_are_dns_1035_with_room_for_the_pod_hostnames(name: str) -> None:
    """Kubeflow Trainer v2: its webhook requires the TrainJob name to be a DNS-1035 label; JobSet makes each node's
    pod hostname `<job>-node-0-<index>` (a DNS label, at most 63 characters), and rank 0's is the torchrun
    master address (`<job>-node-0-0.<job>`, under the job set's headless Service)."""
    job = PretrainJob(metadata={"name": name}, spec={"dataset": "s3://b/d.json", "output": "s3://b/m", "nodes": 64})
    job_name = trainjob(owner("PretrainJob", name), job, 20, S)["metadata"]["name"]
    assert DNS_1035_LABEL.match(job_name) and len(f"{job_name}-node-0-{job.spec.nodes - 1}") <= 63, job_name


def test_trainjob_pods_are_selected_by_their_job_set() -> None:
    """JobSet labels the pods it makes from the runtime's template with the job set's name (the TrainJob's); they
    carry none of the TrainJob's own labels."""
    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "output": "s3://b/m", "nodes": 2})
    obj = trainjob(owner("PretrainJob", "pt"), job, 0, S)
    assert pod_selector(obj) == f"jobset.sigs.k8s.io/jobset-name={obj['metadata']['name']}"


# --- PyTorchJob failure handling ----------------------------------------------------------------------------
def test_pytorchjob_restarts_as_a_whole_and_frees_its_gpus() -> None:
    """Training operator: with restartPolicy OnFailure one rank's pod restarts alone while the others wait in
    NCCL for it; with cleanPodPolicy None a failed attempt's running pods keep their GPUs while the next attempt
    needs them. So: no per-pod restarts (Never, backoffLimit 0: the LDM operator retries the whole job as a new
    attempt, which resumes from the checkpoint), running pods cleaned up when the job ends, and NCCL errors that
    abort instead of hanging."""
    job = PretrainJob(
        metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "output": "s3://b/m", "nodes": 2, "gpusPerNode": 8}
    )
    obj = pytorchjob(owner("PretrainJob", "pt"), job, 0, S)
    assert manifest_errors(obj) == []
    assert obj["spec"]["runPolicy"]["cleanPodPolicy"] == "Running"
    assert obj["spec"]["runPolicy"]["backoffLimit"] == 0
    for replica in obj["spec"]["pytorchReplicaSpecs"].values():
        assert replica["restartPolicy"] == "Never" and replica["template"]["spec"]["restartPolicy"] == "Never"
        env = {e["name"]: e["value"] for e in replica["template"]["spec"]["containers"][0]["env"]}
        assert env["TORCH_NCCL_ASYNC_ERROR_HANDLING"] == "1"
    master, worker = obj["spec"]["pytorchReplicaSpecs"]["Master"], obj["spec"]["pytorchReplicaSpecs"]["Worker"]
    assert master["template"] is not worker["template"]  # no shared objects between replicas


# --- relative URIs ------------------------------------------------------------------------------------------
def _resource_arg(obj: dict) -> dict:
    container = obj["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]["containers"][0]
    return json.loads(container["args"][container["args"].index("--unit") + 1])["args"]["job"]


def test_relative_pretrain_output_is_rebased_onto_the_chart_store() -> None:
    """A pod's filesystem is thrown away with the pod: checkpoints written to `./ldm-store/models/ldm` would be
    lost. A relative output (and dataset) goes to the chart's store."""
    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "./ldm-store/datasets/d/manifest.json"})
    spec = _resource_arg(pytorchjob(owner("PretrainJob", "pt"), job, 0, S))["spec"]
    assert spec["output"] == "s3://ldm/store/models/ldm"
    assert spec["dataset"] == "s3://ldm/store/datasets/d/manifest.json"
    assert spec["storage"]["uri"] == "s3://ldm/store"
    explicit = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "output": "s3://other/out"})
    assert _resource_arg(pytorchjob(owner("PretrainJob", "pt"), explicit, 0, S))["spec"]["output"] == "s3://other/out"


def test_relative_pretrain_output_without_a_chart_store_is_a_clear_error() -> None:
    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json"})
    with pytest.raises(SpecError, match=r"spec\.output: .*relative.*storage\.uri"):
        pytorchjob(owner("PretrainJob", "pt"), job, 0, ClusterSettings())


# --- Job controller -----------------------------------------------------------------------------------------
def test_job_ignores_disruptions_and_has_a_deadline() -> None:
    """Job controller: with backoffLimit 0 a pod evicted by a node drain fails the Job unless a podFailurePolicy
    rule ignores the DisruptionTarget condition (allowed only with restartPolicy Never); activeDeadlineSeconds
    ends a Job whose pod never starts (Pending forever) as DeadlineExceeded."""
    job = probe_job(owner("EnvLibrary", "minigrid"), LIB, 0, S)
    rules = job["spec"]["podFailurePolicy"]["rules"]
    assert {"action": "Ignore", "onPodConditions": [{"type": "DisruptionTarget", "status": "True"}]} in rules
    assert _pod(job)["restartPolicy"] == "Never"
    assert job["spec"]["activeDeadlineSeconds"] == 3600
    assert manifest_errors(job) == []
    assert "activeDeadlineSeconds" not in probe_job(owner("EnvLibrary", "m"), LIB, 0, ClusterSettings())["spec"]


# --- pod status → parent status -----------------------------------------------------------------------------
def _status(waiting: str = "", message: str = "", unschedulable: bool = False, init: bool = True) -> dict:
    statuses = (
        [{"name": "env-server", "state": {"waiting": {"reason": waiting, "message": message}}}] if waiting else []
    )
    conds = (
        [
            {
                "type": "PodScheduled",
                "status": "False",
                "reason": "Unschedulable",
                "message": "0/3 nodes are available: 3 Insufficient nvidia.com/gpu.",
            }
        ]
        if unschedulable
        else []
    )
    key = "initContainerStatuses" if init else "containerStatuses"
    return {"metadata": {"name": "p"}, "status": {"phase": "Pending", key: statuses, "conditions": conds}}


def test_pod_problem_names_image_pull_and_scheduling_failures() -> None:
    """kubelet / scheduler: a missing image shows only as the container's waiting reason (ErrImagePull, then
    ImagePullBackOff) and an unschedulable pod only as its PodScheduled condition; the Job stays `active`."""
    reason, message = pod_problem(_status("ImagePullBackOff", 'Back-off pulling image "reg/x:1"'))
    assert reason == "ImagePullBackOff" and "env-server" in message and "reg/x:1" in message
    assert pod_problem(_status("ErrImagePull", init=False))[0] == "ErrImagePull"
    assert pod_problem(_status(unschedulable=True)) == (
        "Unschedulable",
        "0/3 nodes are available: 3 Insufficient nvidia.com/gpu.",
    )
    assert pod_problem(_status("ContainerCreating")) == ("", "")  # transient: not a problem


def test_waiting_unready_and_pod_selector() -> None:
    job = probe_job(owner("EnvLibrary", "minigrid"), LIB, 2, S)
    assert waiting_unready(job)  # no status yet
    assert waiting_unready({**job, "status": {"active": 1}})  # active, no ready pod
    assert not waiting_unready({**job, "status": {"active": 1, "ready": 1}})
    assert not waiting_unready({**job, "spec": {**job["spec"], "suspend": True}})  # queued by Kueue
    young = {**job, "metadata": {**job["metadata"], "creationTimestamp": "2026-01-01T00:00:00Z"}}
    assert not waiting_unready(young, 60, now=dt.datetime(2026, 1, 1, 0, 0, 30, tzinfo=dt.UTC))
    assert waiting_unready(young, 60, now=dt.datetime(2026, 1, 1, 0, 5, tzinfo=dt.UTC))
    labels = job["spec"]["template"]["metadata"]["labels"]
    selector = dict(kv.split("=") for kv in pod_selector(job).split(","))
    assert selector.items() <= labels.items() and selector["ldm.dev/attempt"] == "2"


# --- cluster pass-throughs ----------------------------------------------------------------------------------
def test_pull_secrets_service_account_and_optional_uid() -> None:
    """The chart's imagePullSecrets reach every work-unit pod (a private registry otherwise ImagePullBackOffs);
    IRSA / Workload Identity need the units' serviceAccountName; OpenShift assigns the uid itself, so with
    runAsUser unset no uid is written."""
    settings = ClusterSettings(
        storage_uri="s3://ldm/store", image_pull_secrets=["regcred"], service_account_name="ldm-units"
    )
    lib = EnvLibrary(
        metadata={"name": "l"},
        spec={"envIds": ["A-v0"], "image": "img:1", "scheduling": {"imagePullSecrets": ["mine", "regcred"]}},
    )
    pod = _pod(probe_job(owner("EnvLibrary", "l"), lib, 0, settings))
    assert pod["imagePullSecrets"] == [{"name": "regcred"}, {"name": "mine"}]
    assert pod["serviceAccountName"] == "ldm-units" and pod["automountServiceAccountToken"] is False
    assert "runAsUser" not in pod["securityContext"] and pod["securityContext"]["runAsNonRoot"] is True
    assert all("runAsUser" not in c["securityContext"] for c in pod["containers"] + pod["initContainers"])


def test_settings_from_environment() -> None:
    """The chart → LDM_* → settings contract, parsed by pydantic-settings (JSON for lists and dicts)."""
    env = {
        "LDM_MAX_RETRIES": "5",
        "LDM_ENV_READ_ONLY_ROOT": "false",
        "LDM_IMAGE_PULL_SECRETS": '["a","b"]',
        "LDM_TRAINER_RESOURCES": '{"requests":{"cpu":"2"}}',
        "LDM_RUN_AS_USER": "",
        "LDM_API_TIMEOUT_S": "2.5",
    }
    settings = ClusterSettings.from_env(env)
    assert (settings.max_retries, settings.env_read_only_root, settings.image_pull_secrets) == (5, False, ["a", "b"])
    assert settings.trainer_resources == {"requests": {"cpu": "2"}} and settings.run_as_user is None
    assert settings.api_timeout_s == 2.5
    with pytest.raises(ValueError, match="max_retries"):
        ClusterSettings.from_env({"LDM_MAX_RETRIES": "many"})


def test_kueue_queue_priority_and_queued_children() -> None:
    """Kueue (issue 26 item 2): the queue name and the WorkloadPriorityClass are labels of the top-level object it
    admits (never of the pods); a child waiting for admission — suspended (a Job's / TrainJob's spec.suspend, a
    PyTorchJob's spec.runPolicy.suspend), Suspended True or QuotaReserved False — is queued, not stuck, so its pods
    are not looked at."""
    from ldm_core.kube.lifecycle import queued
    from ldm_core.kube.manifests import PRIORITY_LABEL, QUEUE_LABEL

    job = PretrainJob(
        metadata={"name": "p"},
        spec={"dataset": "s3://b/d", "nodes": 2, "scheduling": {"queueName": "gpu", "workloadPriorityClass": "high"}},
    )
    child = pytorchjob(owner("PretrainJob", "p"), job, 0, S)
    assert child["metadata"]["labels"][QUEUE_LABEL] == "gpu" and child["metadata"]["labels"][PRIORITY_LABEL] == "high"
    for replica in child["spec"]["pytorchReplicaSpecs"].values():
        assert not {QUEUE_LABEL, PRIORITY_LABEL} & set(replica["template"]["metadata"]["labels"])
    suspended = {**child, "spec": {**child["spec"], "runPolicy": {**child["spec"]["runPolicy"], "suspend": True}}}
    assert queued(suspended) and not waiting_unready(suspended)
    assert waiting_unready(child) and not queued(child)  # not suspended, no pod yet
    for conditions in ([{"type": "Suspended", "status": "True"}], [{"type": "QuotaReserved", "status": "False"}]):
        held = {**child, "status": {"conditions": conditions}}
        assert queued(held) and not waiting_unready(held)
    admitted = {**child, "status": {"conditions": [{"type": "QuotaReserved", "status": "True"}]}}
    assert not queued(admitted)


# --- object sizes -------------------------------------------------------------------------------------------
def test_a_trials_job_does_not_grow_with_its_sweep_or_its_library() -> None:
    """Rule: etcd takes objects up to 1.5 MiB and a Linux argument up to 128 KiB, and a relist returns every Job: a
    trial's Job must not carry its sweep's spec (every seed) nor its library's whole env list (issue 31 item 4)."""
    from ldm_core.pipeline.units import trial_units
    from ldm_core.specs import CandidateSweep

    def trial_job_bytes(seeds: int, env_ids: int) -> int:
        ids = ["CartPole-v1", *(f"Listed-v{i}" for i in range(env_ids - 1))]
        library = EnvLibrary(metadata={"name": "big"}, spec={"envIds": ids, "maxEnvs": env_ids})
        sweep = CandidateSweep(
            metadata={"name": "s"},
            spec={"library": "big", "envs": ["CartPole-v1"], "candidates": ["C1"], "seeds": list(range(seeds))},
        )
        unit = trial_units(sweep, library, [("CartPole-v1", "C1")])[-1]
        job = unit_job(owner("CandidateSweep", "s"), sweep, unit.id, 0, "trial", ["--unit", unit.arg()], S, library)
        args = job["spec"]["template"]["spec"]["containers"][0]["args"]
        assert "--resource" not in args and json.loads(unit.arg())["args"]["library"]["spec"]["envIds"] == [
            "CartPole-v1"
        ]
        return len(json.dumps(job))

    small, large = trial_job_bytes(seeds=3, env_ids=3), trial_job_bytes(seeds=10_000, env_ids=3_000)
    assert large - small < 64  # the seed's digits in its names and unit, nothing more (was 53 KB and 103 KB)
