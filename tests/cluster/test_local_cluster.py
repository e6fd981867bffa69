"""The chart and the operator on the real local cluster (infra/cluster): `helm install --wait` of charts/ldm with
the S3 store running in the cluster, the operator's pod on the real kubelet in a namespace where the PodSecurity
admission plugin enforces `restricted` (the cluster's default, infra/cluster/up).
"""

from __future__ import annotations

from typing import Any

import pytest
from helpers.images import Images
from helpers.kube_cluster import NAMESPACE, ROOT, S3_SECRET, Kube, wait_for

OPERATOR = "app.kubernetes.io/name=ldm-operator"


def chart_values(images: Images, store: dict[str, str]) -> list[str]:
    """`helm --set` arguments: this tier's images (already on the node), the in-cluster store, small requests
    (the node has 2 CPUs) and short operator timers."""
    values = {
        "images.envlibRegistry": images.registry,
        "images.pullPolicy": "Never",
        "storage.uri": "s3://ldm/store",
        "storage.endpoint": store["endpoint"],
        "storage.secretName": S3_SECRET,
        "resources.trainer.requests.cpu": "100m",
        "resources.trainer.requests.memory": "256Mi",
        "resources.envlib.requests.cpu": "50m",
        "resources.envlib.requests.memory": "128Mi",
        "operator.reconcileIntervalSeconds": "2",
        "operator.retryBackoffSeconds": "2",
    }
    args = []
    for key, value in values.items():
        args += ["--set", f"{key}={value}"]
    for name in ("operator", "trainer", "pretrain"):
        repository, tag = getattr(images, name).rsplit(":", 1)
        args += ["--set", f"images.{name}.repository={repository}", "--set-string", f"images.{name}.tag={tag}"]
    return args


def operator_pods(kube: Kube) -> list[dict[str, Any]]:
    """The operator's pods (not the uninstall hook's)."""
    pods = kube.get("pods", selector=OPERATOR)["items"]
    return [p for p in pods if "job-name" not in p["metadata"].get("labels", {})]


def ready(pod: dict[str, Any]) -> bool:
    """Whether the kubelet reports the pod Ready (its probes pass)."""
    conditions = pod.get("status", {}).get("conditions") or []
    return any(c["type"] == "Ready" and c["status"] == "True" for c in conditions)


@pytest.fixture(scope="module")
def release(kube: Kube, images: Images, store: dict[str, str]) -> str:
    """charts/ldm installed with `helm install --wait`."""
    chart = str(ROOT / "charts" / "ldm")
    kube.helm("install", "ldm", chart, "-n", NAMESPACE, "--wait", "--timeout", "300s", *chart_values(images, store))
    return "ldm"


def test_the_operator_runs_on_the_kubelet_under_restricted(kube: Kube, release: str) -> None:
    # the rule: PodSecurity `restricted` is enforced here — a pod without the restricted settings is refused ...
    refused = kube.attempt(
        "run", "unrestricted", "-n", NAMESPACE, "--image=localhost/ldm-operator:dev", "--restart=Never"
    )
    assert refused.returncode != 0 and 'violates PodSecurity "restricted:latest"' in refused.stderr, refused.stderr
    # ... and the chart's operator pod was admitted, started, and passes its probes on the real kubelet
    (pod,) = wait_for("the operator's pod to be Ready", lambda: [p for p in operator_pods(kube) if ready(p)], 120)
    assert pod["spec"]["securityContext"]["runAsNonRoot"] is True
    (container,) = pod["status"]["containerStatuses"]
    assert container["ready"] and container["restartCount"] == 0, container
