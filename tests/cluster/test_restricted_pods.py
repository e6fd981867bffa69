"""Every pod LDM creates passes the `restricted` Pod Security Standard (issue 26 item 6), judged by the real API
server's PodSecurity admission plugin in a namespace labelled `pod-security.kubernetes.io/enforce: restricted`.

Each kind of work pod (tests/helpers/work_pods.py: the product's manifests for every unit kind, the env-server
sidecar and a 2-node training job's Master and Worker included), the chart's own pods (the operator, the uninstall
hook), and a training-operator v1 Worker pod with the `init-pytorch` container that operator injects — its built-in
template (refused) and the chart's restricted one (admitted) — are created with a server-side dry run, which runs
admission and stores nothing (no image is needed).
"""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest
import yaml
from helpers.kube_cluster import ROOT, Kube
from helpers.work_pods import work_pods

from ldm_core.kube.settings import ClusterSettings

NS = "ldm-restricted"
REFUSED = 'violates PodSecurity "restricted:latest"'
# training-operator v1's built-in init container (no securityContext), as it fills it in for a Worker pod
BUILT_IN_INIT = {
    "name": "init-pytorch",
    "image": "alpine:3.10",
    "command": ["sh", "-c", "until nslookup p-master-0; do sleep 2; done"],
    "resources": {"limits": {"cpu": "100m", "memory": "20Mi"}, "requests": {"cpu": "50m", "memory": "10Mi"}},
}


@pytest.fixture(scope="module")
def restricted(kube: Kube) -> str:
    """A namespace whose label says `enforce: restricted` (whatever the cluster's default is)."""
    namespace = {
        "apiVersion": "v1",
        "kind": "Namespace",
        "metadata": {
            "name": NS,
            "labels": {
                "pod-security.kubernetes.io/enforce": "restricted",
                "pod-security.kubernetes.io/enforce-version": "latest",
            },
        },
    }
    kube.kubectl("apply", "-f", "-", stdin=yaml.safe_dump(namespace))
    yield NS
    kube.kubectl("delete", "namespace", NS, "--wait=false", check=False)


def _refusal(kube: Kube, pod: dict[str, Any]) -> str:
    """'' when the API server admits `pod` in the restricted namespace (a server-side dry run), else its refusal."""
    pod = {**pod, "metadata": {**pod["metadata"], "namespace": NS}}
    done = kube.attempt("create", "--dry-run=server", "-f", "-", stdin=yaml.safe_dump(pod))
    return "" if done.returncode == 0 else done.stderr.strip()


def _chart_pods(kube: Kube) -> dict[str, dict[str, Any]]:
    """The chart's pods (operator Deployment, uninstall hook Job) as `helm template` renders them; the chart's
    ServiceAccounts they run as are created in the namespace (the ServiceAccount admission plugin needs them)."""
    server = json.loads(kube.kubectl("version", "-o", "json"))["serverVersion"]["gitVersion"]
    chart = str(ROOT / "charts" / "ldm")
    rendered = kube.helm(
        "template", "ldm", chart, "-n", NS, "--kube-version", server, "--set", "storage.uri=s3://ldm/s"
    )
    pods = {}
    docs = [d for d in yaml.safe_load_all(rendered) if d]
    kube.apply([d for d in docs if d["kind"] == "ServiceAccount"], namespace=NS)
    for doc in docs:
        if doc["kind"] in ("Deployment", "Job"):
            template = doc["spec"]["template"]
            name = f"chart-{doc['kind'].lower()}"
            pods[name] = {
                "apiVersion": "v1",
                "kind": "Pod",
                "metadata": {"name": name, "labels": template["metadata"].get("labels", {})},
                "spec": template["spec"],
            }
    return pods


def _chart_init_container() -> dict[str, Any]:
    """The chart's restricted init-pytorch template, filled in as training-operator v1 fills its Go template."""
    text = (ROOT / "charts" / "ldm" / "files" / "pytorch-init-container.yaml").read_text()
    for key, value in {"InitContainerImage": "alpine:3.10", "MaxTries": "100", "MasterAddr": "p-master-0"}.items():
        text = text.replace("{{." + key + "}}", value)
    (container,) = yaml.safe_load(text)
    return container


def test_every_pod_ldm_creates_is_admitted_under_restricted(kube: Kube, restricted: str) -> None:
    # the rule holds here: a pod without the restricted settings is refused
    bare = {
        "apiVersion": "v1",
        "kind": "Pod",
        "metadata": {"name": "bare"},
        "spec": {"containers": [{"name": "c", "image": "localhost/ldm-operator:dev"}]},
    }
    assert REFUSED in _refusal(kube, bare)
    pods = {**work_pods(ClusterSettings(storage_uri="s3://ldm/store", run_as_user=1000)), **_chart_pods(kube)}
    assert {"probe", "trial", "pretrain-master", "pretrain-worker", "evaluate", "chart-deployment", "chart-job"} <= set(
        pods
    )
    refused = {name: _refusal(kube, pod) for name, pod in pods.items()}
    assert not {k: v for k, v in refused.items() if v}, refused
    # and without the chart's uid (runAsUser: null, OpenShift assigns one): still admitted
    for name, pod in work_pods(ClusterSettings(storage_uri="s3://ldm/store")).items():
        assert _refusal(kube, pod) == "", name


def test_training_operator_v1_workers_need_the_charts_init_container(kube: Kube, restricted: str) -> None:
    worker = work_pods(ClusterSettings(storage_uri="s3://ldm/store", run_as_user=1000))["pretrain-worker"]
    injected = copy.deepcopy(worker)
    injected["spec"]["initContainers"] = [BUILT_IN_INIT]
    refusal = _refusal(kube, injected)
    assert REFUSED in refusal and "init-pytorch" in refusal, refusal
    injected["spec"]["initContainers"] = [_chart_init_container()]
    assert _refusal(kube, injected) == ""
