"""The Helm chart through the real Helm engine (helm-python-sdk, offline): lint, render with default and
non-default values, every rendered manifest valid for Kubernetes, and wrong values rejected by the schema."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

helm = pytest.importorskip("helm_python")

from ldm_core.kube.crds import all_crds  # noqa: E402
from ldm_core.kube.validate import kubernetes_version, manifest_errors  # noqa: E402

CHART = Path(__file__).resolve().parents[2] / "charts" / "ldm"
CUSTOM = {
    "watchNamespace": "research",
    "images": {"operator": "reg.example/ldm-operator:1", "trainer": "reg.example/trainer:1",
               "pretrain": "reg.example/pretrain:1", "envlib": "reg.example/envlib-{library}:1", "pullPolicy": "Always"},
    "imagePullSecrets": ["regcred"],
    "storage": {"uri": "s3://ldm/store", "endpoint": "http://minio.ldm-system:9000", "secretName": "ldm-s3"},
    "kueue": {"queueName": "cpu-queue"},
    "operator": {"maxRetries": 5, "verbose": True, "nodeSelector": {"pool": "system"}},
}


def render(values: dict | None) -> list[dict]:
    out = helm.Chart.load(str(CHART)).render(values, name="ldm", namespace="ldm-system")
    return [d for text in out.values() for d in yaml.safe_load_all(text) if d]


@pytest.mark.parametrize("values", [None, CUSTOM], ids=["defaults", "custom"])
def test_lint_clean(values: dict | None) -> None:
    report = helm.lint(str(CHART), values, strict=True, kube_version=f"v{kubernetes_version()}")
    assert report["errors"] == []
    assert all(m["severity"] < 2 for m in report["messages"]), report["messages"]


@pytest.mark.parametrize("values", [None, CUSTOM], ids=["defaults", "custom"])
def test_rendered_manifests_are_valid(values: dict | None) -> None:
    docs = render(values)
    for doc in docs:
        assert manifest_errors(doc) == [], f"{doc['kind']}/{doc['metadata']['name']}"
    kinds = sorted(d["kind"] for d in docs)
    role = "ClusterRole" if values is None else "Role"
    assert kinds.count("Deployment") == 1 and "ServiceAccount" in kinds and role in kinds
    (deploy,) = [d for d in docs if d["kind"] == "Deployment"]
    assert deploy["spec"]["replicas"] == 1 and deploy["spec"]["strategy"]["type"] == "Recreate"
    container = deploy["spec"]["template"]["spec"]["containers"][0]
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    env = {e["name"]: e.get("value") for e in container["env"]}
    if values is CUSTOM:
        assert env["LDM_NAMESPACE"] == "research" and env["LDM_S3_SECRET"] == "ldm-s3"
        assert env["LDM_QUEUE_NAME"] == "cpu-queue" and env["LDM_MAX_RETRIES"] == "5"
        assert container["image"] == "reg.example/ldm-operator:1"
        assert deploy["spec"]["template"]["spec"]["imagePullSecrets"] == [{"name": "regcred"}]


def test_rbac_is_least_privilege() -> None:
    docs = render(None)
    rules = [r for d in docs if d["kind"] == "ClusterRole" for r in d["rules"]]
    verbs = {v for r in rules for v in r["verbs"]}
    assert "delete" not in verbs and "*" not in verbs
    assert not any("secrets" in r["resources"] or "*" in r["resources"] for r in rules)
    assert any("pytorchjobs" in r["resources"] and "create" in r["verbs"] for r in rules)


def test_chart_ships_the_generated_crds() -> None:
    chart = helm.Chart.load(str(CHART))
    shipped = sorted(yaml.safe_load(c["data"] if "data" in c else c.get("Data", ""))["metadata"]["name"]
                     for c in chart.crds)
    assert shipped == sorted(d["metadata"]["name"] for d in all_crds())


@pytest.mark.parametrize("bad,where", [
    ({"operator": {"maxRetries": -1}}, "/operator/maxRetries"),
    ({"images": {"pullPolicy": "Sometimes"}}, "/images/pullPolicy"),
    ({"storage": {"uri": "ftp://nope"}}, "/storage/uri"),
    ({"operator": {"envServerPort": 80}}, "/operator/envServerPort"),
    ({"unknownKey": 1}, "unknownKey"),
])
def test_wrong_values_rejected_by_schema(bad: dict, where: str) -> None:
    chart = helm.Chart.load(str(CHART))
    with pytest.raises(helm.HelmError) as err:
        chart.validate_schema(chart.merge_values(bad))
    assert where in str(err.value)



def test_deployment_env_configures_the_operator_settings() -> None:
    """The chart → LDM_* variables → ClusterSettings contract: every value reaches the operator."""
    from ldm_core.kube.settings import ClusterSettings

    (deploy,) = [d for d in render(CUSTOM) if d["kind"] == "Deployment"]
    env = {e["name"]: e["value"] for e in deploy["spec"]["template"]["spec"]["containers"][0]["env"]}
    settings = ClusterSettings.from_env(env)
    assert settings.trainer_image == "reg.example/trainer:1"
    assert settings.envlib_image.format(library="atari") == "reg.example/envlib-atari:1"
    assert (settings.storage_uri, settings.s3_endpoint, settings.s3_secret) == (
        "s3://ldm/store", "http://minio.ldm-system:9000", "ldm-s3")
    assert settings.queue_name == "cpu-queue" and settings.max_retries == 5 and settings.image_pull_policy == "Always"
    assert settings.trainer_resources == {"requests": {"cpu": "1", "memory": "2Gi"}, "limits": {"memory": "4Gi"}}
    assert settings.env_read_only_root is True and settings.env_server_port == 5555
