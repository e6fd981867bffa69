"""The whole pipeline on the real local cluster: `kubectl apply -f examples/k8s/pipeline.yaml` (one file: a user
EnvLibrary in an image built here, a CandidateSweep over it, a PretrainJob with evaluation) → every resource
`Succeeded` and the evaluation report in the store (moto in the cluster). The probes, trials and reference runs
run in real pods on the kubelet, the library's env server beside them as a native sidecar.
"""

from __future__ import annotations

import json
import time
from typing import Any

import pytest
from helpers.kube_cluster import NAMESPACE, PIPELINE, Kube, wait_for

from ldm_core.storage import open_store

TIMEOUT_S = 1200  # 2 CPUs shared with other work: minutes, not seconds
KINDS = ("envlibrary", "candidatesweep", "refpolicyrun", "pretrainjob")
NAMES = {"envlibrary": "my-control", "candidatesweep": "tiny", "pretrainjob": "tiny-ldm"}  # the example's


def phases(kube: Kube) -> dict[str, str]:
    """`kind/name` → phase of every LDM resource in the namespace."""
    out: dict[str, str] = {}
    for kind in KINDS:
        for item in kube.get(kind).get("items", []):
            out[f"{kind}/{item['metadata']['name']}"] = (item.get("status") or {}).get("phase", "")
    return out


def finished(kube: Kube) -> dict[str, str] | None:
    """The phases once the PretrainJob has finished, or any resource failed; None while running."""
    now = phases(kube)
    if now.get("pretrainjob/tiny-ldm") == "Succeeded" or "Failed" in now.values():
        return now
    return None


def unit_pods(kube: Kube, owner_kind: str) -> list[dict[str, Any]]:
    """The pods of the work units of resources of `owner_kind`."""
    return kube.get("pods", selector=f"ldm.dev/owner-kind={owner_kind}")["items"]


@pytest.mark.timeout(TIMEOUT_S + 300)
def test_one_file_runs_the_pipeline_to_succeeded(
    kube: Kube, release: str, library_image: str, s3_env: dict[str, str]
) -> None:
    start = time.monotonic()
    kube.kubectl("apply", "-n", NAMESPACE, "-f", str(PIPELINE))
    done = wait_for("the pipeline to finish", lambda: finished(kube), TIMEOUT_S, every=5)
    print(f"pipeline: Succeeded in {time.monotonic() - start:.0f} s: {done}")
    statuses = {kind: kube.get(kind, name) for kind, name in NAMES.items()}
    assert set(done.values()) == {"Succeeded"}, json.dumps({k: v.get("status") for k, v in statuses.items()})
    assert {f"{kind}/{name}" for kind, name in NAMES.items()} <= set(done)
    assert any(k.startswith("refpolicyrun/") for k in done), done

    # trials and reference runs: real pods, the user library's env server as a native sidecar that the kubelet
    # started (TCP startup probe on the pod IP) and stopped when the trainer exited (the pod Succeeded)
    sidecar_pods = [
        p
        for p in unit_pods(kube, "CandidateSweep") + unit_pods(kube, "RefPolicyRun")
        if p["spec"].get("initContainers")
    ]
    assert len(sidecar_pods) >= 3, [p["metadata"]["name"] for p in sidecar_pods]  # 2 trials + 1 reference run at least
    for pod in sidecar_pods:
        spec = pod["spec"]
        (server,) = spec["initContainers"]
        assert server["image"] == library_image and server["restartPolicy"] == "Always"
        # the kubelet probes the health port on the pod address; the protocol (5555) is on loopback only
        assert server["startupProbe"]["tcpSocket"]["port"] == 5556
        assert spec["restartPolicy"] == "Never" and spec["securityContext"]["runAsNonRoot"] is True
        for container in [server, *spec["containers"]]:
            assert container["securityContext"]["readOnlyRootFilesystem"] is True, container["name"]
        assert pod["status"]["phase"] == "Succeeded", pod["status"]
        (server_status,) = pod["status"]["initContainerStatuses"]
        assert "terminated" in server_status["state"], server_status
    # every unit's Job: no retries of our code by the Job controller, disruptions ignored, a deadline
    jobs = kube.get("jobs", selector="app.kubernetes.io/managed-by=ldm-operator")["items"]
    assert {j["metadata"]["labels"]["ldm.dev/owner-kind"] for j in jobs} >= {
        "EnvLibrary",
        "CandidateSweep",
        "PretrainJob",
    }
    for job in jobs:
        assert job["spec"]["backoffLimit"] == 0 and job["spec"]["activeDeadlineSeconds"] > 0
        assert job["spec"]["podFailurePolicy"]["rules"][0]["onPodConditions"][0]["type"] == "DisruptionTarget"

    # the evaluation and its report, in the store in the cluster
    status = statuses["pretrainjob"]["status"]
    store = open_store("s3://ldm/store", endpoint=s3_env["local_endpoint"])
    evaluation = store.get_json(status["evaluation"].removeprefix("s3://ldm/store/"))
    assert evaluation["envs"] and evaluation["model"].startswith("s3://ldm/store/models/tiny-ldm/"), evaluation
    assert store.exists(status["report"].removeprefix("s3://ldm/store/")), status["report"]
