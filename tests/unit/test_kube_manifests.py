"""Child manifests (pure builders) and the retry/backoff decisions, validated offline."""

from __future__ import annotations

import datetime as dt

import pytest

from ldm_core.images import envlib_image_ref
from ldm_core.kube.lifecycle import child_state, decide, phase_conditions, pod_disrupted
from ldm_core.kube.manifests import (
    child_name,
    effective_storage,
    for_cluster,
    probe_job,
    pytorchjob,
    trainjob,
    unit_manifest,
)
from ldm_core.kube.settings import ClusterSettings
from ldm_core.kube.validate import manifest_errors
from ldm_core.pipeline.units import refrun_unit
from ldm_core.specs import EnvLibrary, PretrainJob, RefPolicyRun, StorageRef

S = ClusterSettings(
    storage_uri="s3://ldm/store", s3_endpoint="http://minio:9000", s3_secret="ldm-s3", queue_name="default-q"
)


def owner(kind: str, name: str) -> dict:
    return {"apiVersion": "ldm.dev/v1alpha1", "kind": kind, "metadata": {"name": name, "namespace": "ml", "uid": "u"}}


@pytest.mark.parametrize("nodes,gpus", [(1, 0), (1, 8), (2, 8), (4, 4)])
def test_pytorchjob_shape(nodes: int, gpus: int) -> None:
    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "nodes": nodes, "gpusPerNode": gpus})
    obj = pytorchjob(owner("PretrainJob", "pt"), job, 0, S)
    assert manifest_errors(obj) == []
    replicas = obj["spec"]["pytorchReplicaSpecs"]
    assert replicas["Master"]["replicas"] == 1
    assert replicas.get("Worker", {}).get("replicas", 0) == nodes - 1
    assert obj["spec"]["nprocPerNode"] == str(gpus or 1)
    limits = replicas["Master"]["template"]["spec"]["containers"][0]["resources"].get("limits", {})
    assert limits.get("nvidia.com/gpu") == (str(gpus) if gpus else None)
    assert obj["metadata"]["labels"]["kueue.x-k8s.io/queue-name"] == "default-q"


@pytest.mark.parametrize("nodes,gpus", [(1, 0), (2, 0), (2, 8), (4, 4)])
def test_trainjob_shape(nodes: int, gpus: int) -> None:
    """Trainer v2: nodes × processes per node on the torch-distributed runtime, the PyTorchJob backend's container
    (command, env, volumes, GPUs), valid against the TrainJob CRD of the trainer module."""
    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "nodes": nodes, "gpusPerNode": gpus})
    obj = trainjob(owner("PretrainJob", "pt"), job, 0, S)
    assert manifest_errors(obj) == []
    assert obj["spec"]["runtimeRef"] == {
        "name": "torch-distributed",
        "apiGroup": "trainer.kubeflow.org",
        "kind": "ClusterTrainingRuntime",
    }
    trainer = obj["spec"]["trainer"]
    assert (trainer["numNodes"], trainer["numProcPerNode"]) == (nodes, gpus or 1)
    assert trainer["resourcesPerNode"].get("limits", {}).get("nvidia.com/gpu") == (str(gpus) if gpus else None)
    assert obj["metadata"]["labels"]["kueue.x-k8s.io/queue-name"] == "default-q"
    # the same training as on the PyTorchJob backend: command, arguments, environment and mounts of its container
    legacy = pytorchjob(owner("PretrainJob", "pt"), job, 0, S)["spec"]["pytorchReplicaSpecs"]["Master"]["template"]
    container = legacy["spec"]["containers"][0]
    assert (trainer["command"], trainer["args"], trainer["image"]) == (
        container["command"],
        container["args"],
        container["image"],
    )
    assert [e for e in trainer["env"] if "value" in e] == container["env"]
    (override,) = obj["spec"]["podSpecOverrides"]
    assert override["containers"] == [{"name": "node", "volumeMounts": container["volumeMounts"]}]
    assert override["volumes"] == legacy["spec"]["volumes"]
    # no envFrom on a TrainJob: the storage Secret's two keys one by one
    secret_refs = {e["name"]: e["valueFrom"]["secretKeyRef"] for e in trainer["env"] if "valueFrom" in e}
    assert container["envFrom"] == [{"secretRef": {"name": "ldm-s3"}}]
    assert secret_refs == {k: {"name": "ldm-s3", "key": k} for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")}


def test_trainjob_schema_rejects_what_the_crd_does() -> None:
    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "nodes": 2})
    obj = trainjob(owner("PretrainJob", "pt"), job, 0, S)
    obj["spec"]["trainer"]["replicas"] = 2  # not a TrainJob field (numNodes is)
    del obj["spec"]["runtimeRef"]["name"]
    errors = manifest_errors(obj)
    assert any("'replicas' was unexpected" in e for e in errors) and any("'name' is a required" in e for e in errors)


@pytest.mark.parametrize("backend,kind", [("auto", "TrainJob"), ("trainjob", "TrainJob"), ("pytorchjob", "PyTorchJob")])
def test_pretrain_backend_picks_the_kind(backend: str, kind: str) -> None:
    from ldm_core.pipeline.units import pretrain_unit

    job = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "nodes": 2})
    settings = S.model_copy(update={"pretrain_backend": backend})
    assert unit_manifest(owner("PretrainJob", "pt"), job, pretrain_unit(job), 0, settings)["kind"] == kind


def test_unit_job_security_and_storage() -> None:
    run = RefPolicyRun(
        metadata={"name": "r"}, spec={"library": "classic-control", "envId": "CartPole-v1", "candidate": "C1"}
    )
    lib = EnvLibrary(metadata={"name": "classic-control"}, spec={"envIds": ["CartPole-v1"]})
    # as the operator plans it: from the resource on the cluster (ldm_operator.reconcile)
    job = unit_manifest(owner("RefPolicyRun", "r"), run, refrun_unit(for_cluster(run, S).spec, lib), 0, S)
    assert manifest_errors(job) == []
    pod = job["spec"]["template"]["spec"]
    assert pod["automountServiceAccountToken"] is False and job["spec"]["backoffLimit"] == 0
    for c in pod["containers"] + pod["initContainers"]:
        sc = c["securityContext"]
        assert sc["runAsNonRoot"] and not sc["allowPrivilegeEscalation"] and sc["readOnlyRootFilesystem"]
    trainer = pod["containers"][0]
    assert trainer["envFrom"] == [{"secretRef": {"name": "ldm-s3"}}]
    # the local default store became the chart's store, in the unit (no --resource: the unit carries everything)
    assert trainer["args"][0] == "--unit" and '"uri":"s3://ldm/store"' in trainer["args"][1]
    assert "AWS_SECRET_ACCESS_KEY" not in str(job)  # credentials only by reference
    # No spec.image: the image `ldmctl library build` makes for the library, in the chart's registry.
    assert pod["initContainers"][0]["image"] == envlib_image_ref(lib, S.envlib_registry)
    # LDM_STORE / LDM_DATASET / LDM_OUTPUT were set and read nowhere: the unit carries the store.
    assert not {e["name"] for e in trainer["env"]} & {"LDM_STORE", "LDM_DATASET", "LDM_OUTPUT"}


def test_read_only_root_opt_out_by_annotation() -> None:
    lib = EnvLibrary(
        metadata={"name": "l", "annotations": {"ldm.dev/read-only-root-filesystem": "false"}},
        spec={"envIds": ["A-v0"], "image": "img:1"},
    )
    pod = probe_job(owner("EnvLibrary", "l"), lib, 0, S)["spec"]["template"]["spec"]
    assert pod["initContainers"][0]["securityContext"]["readOnlyRootFilesystem"] is False


def test_names_are_deterministic_and_dns_safe() -> None:
    a = child_name("CandidateSweep", "a-very-long-sweep-name-that-goes-on-and-on", "cartpole-v1-c13-s0-deadbeef", 3)
    assert a == child_name(
        "CandidateSweep", "a-very-long-sweep-name-that-goes-on-and-on", "cartpole-v1-c13-s0-deadbeef", 3
    )
    assert len(a) <= 63 and a.endswith("-3")
    assert child_name("CandidateSweep", "s", "u1", 0) != child_name("CandidateSweep", "s", "u2", 0)


def test_explicit_storage_is_kept() -> None:
    ref = StorageRef(uri="s3://other/x", secretName="mine")
    assert effective_storage(ref, S) == ref


def _job(attempt: int, state: str | None, minutes_ago: float = 10) -> dict:
    when = (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=minutes_ago)).isoformat()
    conds = (
        [
            {
                "type": state,
                "status": "True",
                "lastTransitionTime": when,
                "reason": "BackoffLimitExceeded",
                "message": "boom",
            }
        ]
        if state
        else []
    )
    return {"metadata": {"labels": {"ldm.dev/attempt": str(attempt)}}, "status": {"conditions": conds}}


def test_decide_create_wait_retry_fail() -> None:
    assert decide([], 2, 30).action == "create"
    assert decide([_job(0, None)], 2, 30).action == "wait"
    assert decide([_job(0, "Complete")], 2, 30).action == "succeeded"
    retry = decide([_job(0, "Failed")], 2, 30)
    assert (retry.action, retry.attempt) == ("create", 1)
    assert decide([_job(0, "Failed", minutes_ago=0)], 2, 30).action == "wait"  # inside the backoff
    final = decide([_job(0, "Failed"), _job(1, "Failed"), _job(2, "Failed")], 2, 30)
    assert final.action == "failed" and "failed 3 times" in final.reason and "boom" in final.reason


def test_child_state_of_pytorchjob() -> None:
    assert child_state({"status": {"conditions": [{"type": "Running", "status": "True"}]}}) == "Running"
    assert child_state({"status": {"conditions": [{"type": "Succeeded", "status": "True"}]}}) == "Succeeded"


def test_child_state_of_trainjob() -> None:
    """Trainer v2 reports Complete / Failed conditions and, while it runs, its jobs' active pods."""
    active = {"jobsStatus": [{"name": "node", "active": 2, "ready": 2, "succeeded": 0, "failed": 0, "suspended": 0}]}
    assert child_state({"kind": "TrainJob", "status": active}) == "Running"
    assert child_state({"kind": "TrainJob", "status": {"jobsStatus": [{"name": "node", "active": 0}]}}) == "Pending"
    assert child_state({"status": {"conditions": [{"type": "Complete", "status": "True"}]}}) == "Succeeded"
    failed = {"conditions": [{"type": "Failed", "status": "True", "reason": "JobSetFailed"}]}
    assert child_state({"kind": "TrainJob", "status": failed}) == "Failed"


def test_phase_conditions_keep_transition_time() -> None:
    first = phase_conditions([], "Running", "Started")
    again = phase_conditions(first, "Running", "Started")
    assert [c["lastTransitionTime"] for c in again] == [c["lastTransitionTime"] for c in first]
    done = {c["type"]: c["status"] for c in phase_conditions(again, "Succeeded", "Done")}
    assert done == {"Running": "False", "Succeeded": "True", "Failed": "False"}


def test_the_trainjob_schema_is_the_trainer_modules_crd() -> None:
    """ldm_core/kube/schemas/trainer.kubeflow.org_v1alpha1_trainjob.json is the TrainJob CRD's schema in the Kubeflow
    Trainer module that infra/cluster/controllers/trainer pins (and the cluster tier installs), descriptions left
    out."""
    import json
    import re
    import shutil
    import subprocess
    from pathlib import Path

    import yaml

    go = shutil.which("go") or "/usr/local/go/bin/go"
    if not Path(go).exists():
        pytest.skip("no Go toolchain to read the trainer module with")
    here = Path(__file__).resolve().parents[2] / "infra" / "cluster" / "controllers" / "trainer"
    version = re.search(r"github\.com/kubeflow/trainer/v2 (v\S+)", (here / "go.mod").read_text())
    assert version
    out = subprocess.run(
        [go, "mod", "download", "-json", f"github.com/kubeflow/trainer/v2@{version[1]}"],
        cwd=here,
        capture_output=True,
        text=True,
        check=True,
    )
    crd_file = Path(json.loads(out.stdout)["Dir"]) / "manifests/base/crds/trainer.kubeflow.org_trainjobs.yaml"
    crd = yaml.safe_load(crd_file.read_text())

    def strip(node: object) -> object:
        if isinstance(node, dict):
            return {k: strip(v) for k, v in node.items() if k != "description"}
        return [strip(v) for v in node] if isinstance(node, list) else node

    (served,) = crd["spec"]["versions"]
    shipped = Path(__file__).resolve().parents[2] / "ldm_core/kube/schemas/trainer.kubeflow.org_v1alpha1_trainjob.json"
    assert served["name"] == "v1alpha1" and strip(served["schema"]["openAPIV3Schema"]) == json.loads(
        shipped.read_text()
    )


def test_disrupted_training_attempts_do_not_use_up_retries() -> None:
    """Issue 26 item 3: a training job that failed because a pod of it was evicted or preempted (DisruptionTarget)
    is retried at once and does not count against max_retries; its own failures still do."""
    evicted = {"status": {"phase": "Failed", "conditions": [{"type": "DisruptionTarget", "status": "True"}]}}
    assert pod_disrupted(evicted) and not pod_disrupted({"status": {"phase": "Failed"}})
    lost = {1, 2}  # attempts 1 and 2 lost a pod to a disruption

    def by_attempt(child: dict) -> bool:
        return int(child["metadata"]["labels"]["ldm.dev/attempt"]) in lost

    attempts = [_job(0, "Failed"), _job(1, "Failed"), _job(2, "Failed", minutes_ago=0)]
    again = decide(attempts, 1, 30, disrupted=by_attempt)
    assert (again.action, again.attempt, again.retry_in_s) == ("create", 3, 0.0)  # no backoff after a disruption
    assert "disrupted" in again.reason
    assert decide(attempts, 1, 30).action == "failed"  # counted, the same attempts use up max_retries 1
    own = decide([*attempts, _job(3, "Failed")], 1, 30, disrupted=by_attempt)
    assert own.action == "failed" and "failed 2 times" in own.reason  # attempts 0 and 3: its own failures


def test_training_job_deadline() -> None:
    job = PretrainJob(metadata={"name": "p"}, spec={"dataset": "s3://b/d", "nodes": 2})
    owner = {"apiVersion": "ldm.dev/v1alpha1", "kind": "PretrainJob", "metadata": {"name": "p", "uid": "u"}}
    settings = ClusterSettings(storage_uri="s3://ldm/store")
    assert "activeDeadlineSeconds" not in pytorchjob(owner, job, 0, settings)["spec"]["runPolicy"]
    bounded = pytorchjob(owner, job, 0, settings.model_copy(update={"pretrain_deadline_s": 86400}))
    assert bounded["spec"]["runPolicy"]["activeDeadlineSeconds"] == 86400 and manifest_errors(bounded) == []
