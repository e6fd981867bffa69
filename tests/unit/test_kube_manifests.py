"""Child manifests (pure builders) and the retry/backoff decisions, validated offline."""

from __future__ import annotations

import datetime as dt

import pytest

from ldm_core.images import envlib_image_ref
from ldm_core.kube.lifecycle import child_state, decide, phase_conditions
from ldm_core.kube.manifests import child_name, effective_storage, probe_job, pytorchjob, unit_job
from ldm_core.kube.settings import ClusterSettings
from ldm_core.kube.validate import manifest_errors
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


def test_unit_job_security_and_storage() -> None:
    run = RefPolicyRun(
        metadata={"name": "r"}, spec={"library": "classic-control", "envId": "CartPole-v1", "candidate": "C1"}
    )
    lib = EnvLibrary(metadata={"name": "classic-control"}, spec={"envIds": ["CartPole-v1"]})
    job = unit_job(owner("RefPolicyRun", "r"), run, "refrun", 0, "refrun", [], S, lib)
    assert manifest_errors(job) == []
    pod = job["spec"]["template"]["spec"]
    assert pod["automountServiceAccountToken"] is False and job["spec"]["backoffLimit"] == 0
    for c in pod["containers"] + pod["initContainers"]:
        sc = c["securityContext"]
        assert sc["runAsNonRoot"] and not sc["allowPrivilegeEscalation"] and sc["readOnlyRootFilesystem"]
    trainer = pod["containers"][0]
    assert trainer["envFrom"] == [{"secretRef": {"name": "ldm-s3"}}]
    assert '"uri":"s3://ldm/store"' in trainer["args"][1]  # the local default store became the chart's store
    assert "AWS_SECRET_ACCESS_KEY" not in str(job)  # credentials only by reference
    # No spec.image: the image `ldmctl library build` makes for the library, in the chart's registry.
    assert pod["initContainers"][0]["image"] == envlib_image_ref(lib, S.envlib_registry)
    # LDM_STORE / LDM_DATASET / LDM_OUTPUT were set and read nowhere: the --resource document carries the store.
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


def test_phase_conditions_keep_transition_time() -> None:
    first = phase_conditions([], "Running", "Started")
    again = phase_conditions(first, "Running", "Started")
    assert [c["lastTransitionTime"] for c in again] == [c["lastTransitionTime"] for c in first]
    done = {c["type"]: c["status"] for c in phase_conditions(again, "Succeeded", "Done")}
    assert done == {"Running": "False", "Succeeded": "True", "Failed": "False"}
