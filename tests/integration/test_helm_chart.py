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
MINIMAL = {"storage": {"uri": "s3://ldm/store"}}  # the one value without a default
DIGEST = "sha256:" + "ab" * 32
CUSTOM = {
    "watchNamespace": "research",
    "images": {
        "operator": {"repository": "reg.example/ldm-operator", "tag": "1"},
        "trainer": {"repository": "reg.example/trainer", "tag": "1"},
        "pretrain": {"repository": "reg.example/pretrain", "digest": DIGEST},
        "envlibRegistry": "reg.example:5000/envlibs",
        "pullPolicy": "Always",
    },
    "imagePullSecrets": ["regcred"],
    "serviceAccount": {"annotations": {"eks.amazonaws.com/role-arn": "arn:aws:iam::123:role/ldm"}},
    "workUnits": {"serviceAccountName": "ldm-units", "deadlineSeconds": 7200},
    "storage": {
        "uri": "s3://ldm/store",
        "endpoint": "http://minio.ldm-system:9000",
        "region": "eu-west-1",
        "secretName": "ldm-s3",
    },
    "kueue": {"queueName": "cpu-queue"},
    "pretrain": {"backend": "pytorchjob"},
    "operator": {"maxRetries": 5, "verbose": True, "nodeSelector": {"pool": "system"}, "runAsUser": None},
}


def render(values: dict | None, name: str = "ldm", namespace: str = "ldm-system") -> list[dict]:
    out = helm.Chart.load(str(CHART)).render(values, name=name, namespace=namespace)
    return [d for path, text in out.items() if path.endswith(".yaml") for d in yaml.safe_load_all(text) if d]


def notes(values: dict) -> str:
    out = helm.Chart.load(str(CHART)).render(values, name="ldm", namespace="ldm-system")
    return out["ldm/templates/NOTES.txt"]


def deployment(values: dict) -> dict:
    (deploy,) = [d for d in render(values) if d["kind"] == "Deployment"]
    return deploy


def operator_env(values: dict) -> dict[str, str]:
    container = deployment(values)["spec"]["template"]["spec"]["containers"][0]
    return {e["name"]: e["value"] for e in container["env"]}


@pytest.mark.parametrize("values", [MINIMAL, CUSTOM], ids=["defaults", "custom"])
def test_lint_clean(values: dict | None) -> None:
    report = helm.lint(str(CHART), values, strict=True, kube_version=f"v{kubernetes_version()}")
    assert report["errors"] == []
    assert all(m["severity"] < 2 for m in report["messages"]), report["messages"]


@pytest.mark.parametrize("values", [MINIMAL, CUSTOM], ids=["defaults", "custom"])
def test_rendered_manifests_are_valid(values: dict | None) -> None:
    docs = render(values)
    for doc in docs:
        assert manifest_errors(doc) == [], f"{doc['kind']}/{doc['metadata']['name']}"
    kinds = sorted(d["kind"] for d in docs)
    role = "ClusterRole" if values is MINIMAL else "Role"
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
        assert env["LDM_PRETRAIN_IMAGE"] == f"reg.example/pretrain:0.1.0@{DIGEST}"  # tag: the appVersion
        assert deploy["spec"]["template"]["spec"]["imagePullSecrets"] == [{"name": "regcred"}]


def test_rbac_is_least_privilege() -> None:
    docs = [d for d in render(MINIMAL) if "helm.sh/hook" not in d["metadata"].get("annotations", {})]
    rules = [r for d in docs if d["kind"] == "ClusterRole" for r in d["rules"]]
    verbs = {v for r in rules for v in r["verbs"]}
    assert "delete" not in verbs and "*" not in verbs
    assert not any("secrets" in r["resources"] or "*" in r["resources"] for r in rules)
    assert any("pytorchjobs" in r["resources"] and "create" in r["verbs"] for r in rules)


def test_chart_ships_the_generated_crds() -> None:
    chart = helm.Chart.load(str(CHART))
    shipped = sorted(
        yaml.safe_load(c["data"] if "data" in c else c.get("Data", ""))["metadata"]["name"] for c in chart.crds
    )
    assert shipped == sorted(d["metadata"]["name"] for d in all_crds())


@pytest.mark.parametrize(
    "bad,where",
    [
        ({"operator": {"maxRetries": -1}}, "/operator/maxRetries"),
        ({"images": {"pullPolicy": "Sometimes"}}, "/images/pullPolicy"),
        ({"storage": {"uri": "ftp://nope"}}, "/storage/uri"),
        ({"operator": {"envServerPort": 80}}, "/operator/envServerPort"),
        ({"pretrain": {"shmSizeLimit": "16G"}}, "/pretrain/shmSizeLimit"),
        ({"unknownKey": 1}, "unknownKey"),
        ({}, "/storage/uri"),  # required: a local default store would land on a pod's throwaway filesystem
        ({"storage": {"uri": "./ldm-store"}}, "/storage/uri"),
        ({"images": {"operator": {"repository": "r", "digest": "md5:00"}}}, "/images/operator/digest"),
        ({"pretrain": {"backend": "mpijob"}}, "/pretrain/backend"),
    ],
)
def test_wrong_values_rejected_by_schema(bad: dict, where: str) -> None:
    chart = helm.Chart.load(str(CHART))
    with pytest.raises(helm.HelmError) as err:
        chart.validate_schema(chart.merge_values({**MINIMAL, **bad} if bad else {}))
    assert where in str(err.value)


def test_deployment_env_configures_the_operator_settings() -> None:
    """The chart → LDM_* variables → ClusterSettings contract: every value reaches the operator."""
    from ldm_core.kube.settings import ClusterSettings

    settings = ClusterSettings.from_env(operator_env(CUSTOM))
    assert settings.trainer_image == "reg.example/trainer:1"
    assert settings.envlib_registry == "reg.example:5000/envlibs"
    assert settings.image_pull_secrets == ["regcred"] and settings.service_account_name == "ldm-units"
    assert settings.unit_deadline_s == 7200 and settings.run_as_user is None
    assert (settings.storage_uri, settings.s3_endpoint, settings.s3_secret) == (
        "s3://ldm/store",
        "http://minio.ldm-system:9000",
        "ldm-s3",
    )
    assert settings.queue_name == "cpu-queue" and settings.max_retries == 5 and settings.image_pull_policy == "Always"
    assert settings.trainer_resources == {
        "requests": {"cpu": "1", "memory": "2Gi", "ephemeral-storage": "1Gi"},
        "limits": {"memory": "4Gi"},
    }
    assert settings.env_read_only_root is True and settings.env_server_port == 5555
    assert settings.pretrain_backend == "pytorchjob"
    assert ClusterSettings.from_env(operator_env(MINIMAL)).pretrain_backend == "auto"  # "": the installed CRDs decide
    assert settings.env_server_health_port == 5556
    assert (settings.tmp_size_limit, settings.shm_size_limit, settings.pretrain_cache_volume) == ("10Gi", "16Gi", {})
    volume = {"persistentVolumeClaim": {"claimName": "shard-cache"}}
    custom = ClusterSettings.from_env(operator_env({**CUSTOM, "pretrain": {"cacheVolume": volume}}))
    assert custom.pretrain_cache_volume == volume
    assert settings.default_parallelism == 64  # a sweep without spec.parallelism is not every trial at once
    assert settings.watch_inactivity_s == 70.0 and settings.list_chunk == 500
    assert settings.namespace == "research" and settings.verbose is True  # watchNamespace, operator.verbose


def test_empty_envlib_registry_means_local_images() -> None:
    """images.envlibRegistry "" (allowed by the schema) reaches the operator as "": env-library images are named
    without a registry prefix (local images), not silently the default registry."""
    from ldm_core.envs.libraries import get_library
    from ldm_core.images import envlib_image_ref
    from ldm_core.kube.manifests import library_image
    from ldm_core.kube.settings import ClusterSettings

    values = {**MINIMAL, "images": {"envlibRegistry": ""}}
    chart = helm.Chart.load(str(CHART))
    chart.validate_schema(chart.merge_values(values))
    env = operator_env(values)
    assert env["LDM_ENVLIB_REGISTRY"] == ""
    lib = get_library("classic-control")
    assert library_image(lib, ClusterSettings.from_env(env)) == envlib_image_ref(lib, "")
    assert ClusterSettings.from_env(operator_env(MINIMAL)).envlib_registry == "ghcr.io/ldm-project"


def test_operator_gets_the_storage_credentials() -> None:
    """The operator reads the store itself (probe catalogs, trial results): without the Secret in its own
    environment the first pass that reads a catalog fails and no status is ever written."""
    container = deployment(CUSTOM)["spec"]["template"]["spec"]["containers"][0]
    assert container["envFrom"] == [{"secretRef": {"name": "ldm-s3"}}]
    env = operator_env(CUSTOM)
    assert env["AWS_ENDPOINT_URL"] == "http://minio.ldm-system:9000" and env["AWS_DEFAULT_REGION"] == "eu-west-1"
    assert "envFrom" not in deployment(MINIMAL)["spec"]["template"]["spec"]["containers"][0]  # IRSA: no Secret
    (sa,) = [d for d in render(CUSTOM) if d["kind"] == "ServiceAccount" and d["metadata"]["name"] == "ldm-operator"]
    assert sa["metadata"]["annotations"] == {"eks.amazonaws.com/role-arn": "arn:aws:iam::123:role/ldm"}


def _operator_rules(values: dict) -> list[dict]:
    return [
        r
        for d in render(values)
        if d["kind"] in ("ClusterRole", "Role") and "helm.sh/hook" not in d["metadata"].get("annotations", {})
        for r in d["rules"]
    ]


def _verbs(rules: list[dict], resource: str, group: str) -> set[str]:
    return {v for r in rules if resource in r["resources"] and group in r["apiGroups"] for v in r["verbs"]}


def test_rbac_grants_exactly_what_the_code_uses() -> None:
    """OwnerReferencesPermissionEnforcement (admission plugin, on in OpenShift and many hardened clusters): setting
    blockOwnerDeletion on a child's ownerReference needs `update` on the owner's `finalizers` subresource; every
    LDM kind owns children. And no verb the operator never calls (Jobs, TrainJobs and PyTorchJobs are listed and
    watched by the event-driven operator, patched only to label an older operator's children; events are created
    through the core API only)."""
    rules = _operator_rules(MINIMAL)
    for plural in ("envlibraries", "candidatesweeps", "refpolicyruns", "pretrainjobs"):
        assert _verbs(rules, f"{plural}/finalizers", "ldm.dev") == {"update"}
        assert _verbs(rules, f"{plural}/status", "ldm.dev") == {"patch"}
    assert _verbs(rules, "jobs", "batch") == {"get", "list", "watch", "create", "patch"}
    assert _verbs(rules, "pytorchjobs", "kubeflow.org") == {"get", "list", "watch", "create", "patch"}
    assert _verbs(rules, "trainjobs", "trainer.kubeflow.org") == {"get", "list", "watch", "create", "patch"}
    assert _verbs(rules, "events", "") == {"create"} and not _verbs(rules, "events", "events.k8s.io")
    assert _verbs(rules, "pods", "") == {"list"}
    assert _verbs(rules, "refpolicyruns", "ldm.dev") == {"get", "list", "watch", "patch", "create"}
    assert _verbs(rules, "pretrainjobs", "ldm.dev") == {"list", "watch", "patch"}
    assert not _verbs(_operator_rules(CUSTOM), "namespaces", "")  # namespaced: Kopf does not scan namespaces


def test_cluster_scoped_names_are_unique_per_release_namespace() -> None:
    """ClusterRoles and ClusterRoleBindings are shared by the whole cluster: two releases named `ldm` in two
    namespaces must not overwrite each other's."""
    names = [
        {d["metadata"]["name"] for d in render(MINIMAL, namespace=ns) if d["kind"].startswith("Cluster")}
        for ns in ("team-a", "team-b")
    ]
    assert names[0] and not names[0] & names[1]


def test_chart_conventions() -> None:
    """Helm chart conventions: names truncated to 63 characters (DNS labels), `app.kubernetes.io/managed-by`
    set to the release service, an image reference from repository + tag (default: the appVersion) + digest,
    runAsUser optional (OpenShift's restricted SCC assigns one), and NOTES.txt."""
    long_release = "r" * 53  # Helm's own limit for release names
    docs = render(MINIMAL, name=long_release)
    for doc in docs:
        if doc["kind"] not in ("ClusterRole", "ClusterRoleBinding"):
            assert len(doc["metadata"]["name"]) <= 63, doc["metadata"]["name"]
        assert doc["metadata"]["labels"]["app.kubernetes.io/managed-by"] == "Helm"
        assert all(len(v) <= 63 for v in doc["metadata"]["labels"].values())
    pod = deployment(MINIMAL)["spec"]["template"]["spec"]
    assert pod["containers"][0]["image"] == "ghcr.io/ldm-project/ldm-operator:0.1.0"
    assert pod["securityContext"]["runAsUser"] == 1000
    custom_pod = deployment(CUSTOM)["spec"]["template"]["spec"]
    assert "runAsUser" not in custom_pod["securityContext"] and custom_pod["securityContext"]["runAsNonRoot"]
    assert "LDM_RUN_AS_USER" not in operator_env(CUSTOM)
    text = notes(CUSTOM)
    assert "watching namespace research" in text and "helm uninstall ldm" in text


def test_uninstall_hook_stops_the_operator_and_releases_finalizers() -> None:
    """Kopf timers put a finalizer on every resource and only the running operator removes it: the pre-delete
    hook stops the operator, then removes the finalizer (operator/ldm_operator/release.py)."""
    hooks = [d for d in render(CUSTOM) if d["metadata"].get("annotations", {}).get("helm.sh/hook") == "pre-delete"]
    (job,) = [d for d in hooks if d["kind"] == "Job"]
    container = job["spec"]["template"]["spec"]["containers"][0]
    assert container["command"] == ["python", "-m", "ldm_operator.release"]
    env = {e["name"]: e["value"] for e in container["env"]}
    assert env["LDM_OPERATOR_DEPLOYMENT"] == "ldm-operator" and env["LDM_NAMESPACE"] == "research"
    weights = {d["kind"]: int(d["metadata"]["annotations"]["helm.sh/hook-weight"]) for d in hooks}
    assert weights["ServiceAccount"] < weights["Job"] and weights["Role"] < weights["Job"]
    rules = [r for d in hooks if d["kind"] in ("Role", "ClusterRole") for r in d["rules"]]
    assert _verbs(rules, "deployments", "apps") == {"get", "patch"}
    assert _verbs(rules, "envlibraries", "ldm.dev") == {"get", "list", "patch"}
    # Watching the release's own namespace: the hook's two Roles still have distinct names there.
    same_ns = render({**MINIMAL, "watchNamespace": "ldm-system"})
    objects = [(d["kind"], d["metadata"].get("namespace"), d["metadata"]["name"]) for d in same_ns]
    assert len(objects) == len(set(objects))
    assert not [
        d
        for d in render({**MINIMAL, "uninstallHook": {"enabled": False}})
        if "helm.sh/hook" in d["metadata"].get("annotations", {})
    ]


def _selects(selector: dict, labels: dict[str, str]) -> bool:
    """A Kubernetes label selector (matchLabels, matchExpressions In / NotIn / Exists / DoesNotExist) on `labels`."""
    if any(labels.get(k) != v for k, v in (selector.get("matchLabels") or {}).items()):
        return False
    for e in selector.get("matchExpressions") or []:
        has, value = e["key"] in labels, labels.get(e["key"])
        ok = {
            "In": has and value in e.get("values", []),
            "NotIn": not has or value not in e.get("values", []),
            "Exists": has,
            "DoesNotExist": not has,
        }[e["operator"]]
        if not ok:
            return False
    return True


def test_network_policy_denies_ingress_to_every_work_unit_pod() -> None:
    """Default-deny ingress for the pods the operator renders (a unit Job's with its env server, a PyTorchJob's
    ranks), in the namespace the units run in; the ranks of one training job reach each other, nothing else reaches
    a unit; the operator's own pod is not selected (its liveness port stays the kubelet's)."""
    from ldm_core.envs.libraries import get_library
    from ldm_core.kube.manifests import probe_job, pytorchjob
    from ldm_core.kube.settings import ClusterSettings
    from ldm_core.specs import PretrainJob

    settings = ClusterSettings(storage_uri="s3://ldm/store")
    lib = get_library("classic-control")
    owner = {"apiVersion": "ldm.dev/v1alpha1", "kind": "EnvLibrary", "metadata": {"name": "cc", "uid": "u"}}
    unit_pod = probe_job(owner, lib, 0, settings)["spec"]["template"]["metadata"]["labels"]
    job = PretrainJob(metadata={"name": "p"}, spec={"dataset": "s3://ldm/store/datasets/d", "nodes": 2})
    ranks = pytorchjob({**owner, "kind": "PretrainJob"}, job, 0, settings)["spec"]["pytorchReplicaSpecs"]
    rank_pods = [r["template"]["metadata"]["labels"] for r in ranks.values()]
    docs = render(CUSTOM)
    policies = {d["metadata"]["name"]: d for d in docs if d["kind"] == "NetworkPolicy"}
    assert set(policies) == {"ldm-operator-work-units", "ldm-operator-training"}
    assert {p["metadata"]["namespace"] for p in policies.values()} == {"research"}  # where the units run
    units, training = policies["ldm-operator-work-units"]["spec"], policies["ldm-operator-training"]["spec"]
    assert units["policyTypes"] == ["Ingress"] and not units.get("ingress")  # nothing may connect
    assert _selects(units["podSelector"], unit_pod) and not _selects(training["podSelector"], unit_pod)
    for labels in rank_pods:
        assert _selects(training["podSelector"], labels) and not _selects(units["podSelector"], labels)
        (rule,) = training["ingress"]
        assert [_selects(peer["podSelector"], labels) for peer in rule["from"]] == [True]
        assert not any(_selects(peer["podSelector"], unit_pod) for peer in rule["from"])
    operator_pod = deployment(CUSTOM)["spec"]["template"]["metadata"]["labels"]
    assert not any(_selects(p["spec"]["podSelector"], operator_pod) for p in policies.values())
    assert not [d for d in render({**MINIMAL, "networkPolicy": {"enabled": False}}) if d["kind"] == "NetworkPolicy"]
    named = render({**MINIMAL, "networkPolicy": {"namespaces": ["a", "b"]}})
    assert sorted(d["metadata"]["namespace"] for d in named if d["kind"] == "NetworkPolicy") == ["a", "a", "b", "b"]


def test_training_operator_v1_init_container_template_is_restricted_clean() -> None:
    """With trainingOperatorV1.restrictedInitContainer.enabled, the chart ships the init-pytorch template the
    training operator reads (--pytorch-init-container-template-file) in its namespace: every setting `restricted`
    asks of a container (tests/cluster/test_restricted_pods.py has the API server judge it)."""
    assert not [d for d in render(MINIMAL) if d["kind"] == "ConfigMap"]
    docs = render({**MINIMAL, "trainingOperatorV1": {"restrictedInitContainer": {"enabled": True}}})
    (config,) = [d for d in docs if d["kind"] == "ConfigMap"]
    assert (config["metadata"]["name"], config["metadata"]["namespace"]) == (
        "pytorch-init-container-restricted",
        "kubeflow",
    )
    text = config["data"]["initContainer.yaml"]
    assert text.strip() == (CHART / "files" / "pytorch-init-container.yaml").read_text().strip()
    for variable in ("{{.InitContainerImage}}", "{{.MaxTries}}", "{{.MasterAddr}}"):  # the operator fills these in
        assert variable in text
    (init,) = yaml.safe_load(text.replace("{{.InitContainerImage}}", "alpine").replace("{{.MaxTries}}", "1"))
    assert init["name"] == "init-pytorch"
    assert init["securityContext"] == {
        "runAsNonRoot": True,
        "runAsUser": 65534,
        "allowPrivilegeEscalation": False,
        "readOnlyRootFilesystem": True,
        "capabilities": {"drop": ["ALL"]},
        "seccompProfile": {"type": "RuntimeDefault"},
    }
