"""The chart and the operator on the real local cluster (infra/cluster): `helm install --wait` of charts/ldm with
the S3 store running in the cluster, the operator's pod on the real kubelet in a namespace where the PodSecurity
admission plugin enforces `restricted` (the cluster's default, infra/cluster/up).
"""

from __future__ import annotations

from helpers.kube_cluster import NAMESPACE, Kube, operator_pods, ready, wait_for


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
