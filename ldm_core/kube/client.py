"""The cluster side of `ldmctl`: apply, get, delete LDM resources and read work-unit logs.

`kubernetes` is imported only when a function here is called (ldm_core never imports it at import time).
"""

from __future__ import annotations

from typing import Any

import yaml

from ldm_core.kube.crds import KIND_INFO
from ldm_core.kube.validate import validate_manifest
from ldm_core.specs import API_GROUP, API_VERSION, Resource


def _kind_of(name: str) -> str:
    """Resolve a kind, plural, singular or short name (case-insensitive) to the kind."""
    low = name.lower()
    for kind, info in KIND_INFO.items():
        if low in (kind.lower(), info.plural, info.singular, *info.short_names):
            return kind
    raise ValueError(f"unknown kind {name!r}; expected one of {', '.join(KIND_INFO)} (or their short names)")


def _api() -> tuple[Any, Any, str]:
    import kubernetes

    try:
        kubernetes.config.load_incluster_config()
        namespace = open("/var/run/secrets/kubernetes.io/serviceaccount/namespace").read().strip()
    except kubernetes.config.ConfigException:
        kubernetes.config.load_kube_config()
        _, context = kubernetes.config.list_kube_config_contexts()
        namespace = context.get("context", {}).get("namespace", "default")
    client = kubernetes.client.ApiClient()
    return kubernetes.client.CustomObjectsApi(client), kubernetes.client.CoreV1Api(client), namespace


def manifest(resource: Resource, namespace: str | None = None) -> dict[str, Any]:
    """The custom resource document to submit (status dropped), validated against our CRD."""
    doc = resource.model_dump(mode="json", exclude_none=True, exclude={"status"})
    if namespace and not doc["metadata"].get("namespace"):
        doc["metadata"]["namespace"] = namespace
    validate_manifest(doc)
    return doc


def operator_children(resource: Resource, doc: dict[str, Any]) -> list[dict[str, Any]]:
    """What the operator creates right away for a resource, as far as it is known without the cluster.

    A PretrainJob's PyTorchJob is fully determined by its spec (and the cluster settings in LDM_* variables);
    sweeps plan their Jobs from the library's probe catalog, so they show only themselves.
    """
    from ldm_core.kube.manifests import pytorchjob
    from ldm_core.kube.settings import ClusterSettings

    if resource.kind == "PretrainJob":
        return [pytorchjob(doc, resource, 0, ClusterSettings.from_env())]  # type: ignore[arg-type]
    return []


def apply_resources(resources: list[Resource], dry_run: bool = False, output: str = "") -> list[dict[str, Any]]:
    """Create or update each resource on the cluster; with `dry_run`, print (`output="yaml"`) and submit nothing."""
    from ldm_core.cli.common import console, out

    if dry_run:
        docs = [manifest(r) for r in resources]
        if output in ("yaml", "json"):
            import json

            shown = docs + [c for r, d in zip(resources, docs) for c in operator_children(r, d)]
            text = "---\n".join(yaml.safe_dump(d, sort_keys=False) for d in shown) if output == "yaml" \
                else json.dumps(shown, indent=2)
            out.print(text, highlight=False, markup=False, soft_wrap=True)
        else:
            for d in docs:
                console.print(f"{d['kind']}/{d['metadata']['name']}: valid (dry run, nothing submitted)")
        return docs
    import kubernetes

    api, _, namespace = _api()
    applied = []
    for resource in resources:
        doc = manifest(resource, namespace)
        ns, name, plural = doc["metadata"]["namespace"], doc["metadata"]["name"], KIND_INFO[resource.kind].plural
        try:
            result = api.create_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural, doc)
            verb = "created"
        except kubernetes.client.ApiException as exc:
            if exc.status != 409:
                raise
            result = api.patch_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural, name,
                                                        {"spec": doc["spec"], "metadata": {"labels": doc["metadata"].get("labels", {})}})
            verb = "configured"
        console.print(f"{resource.kind.lower()}.{API_GROUP}/{name} {verb}")
        applied.append(result)
    return applied


def list_resources(kind: str, name: str | None = None, namespace: str | None = None) -> list[dict[str, Any]]:
    """Resources of a kind (or the one named) in the namespace."""
    kind = _kind_of(kind)
    api, _, default_ns = _api()
    ns, plural = namespace or default_ns, KIND_INFO[kind].plural
    if name:
        return [api.get_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural, name)]
    return api.list_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural).get("items", [])


def delete_resource(kind: str, name: str, namespace: str | None = None) -> None:
    """Delete one resource; its children go with it (owner references, foreground propagation)."""
    kind = _kind_of(kind)
    api, _, default_ns = _api()
    api.delete_namespaced_custom_object(API_GROUP, API_VERSION, namespace or default_ns, KIND_INFO[kind].plural,
                                        name, body={"propagationPolicy": "Foreground"})


def unit_logs(kind: str, name: str, namespace: str | None = None, container: str = "", tail: int = 200) -> str:
    """Logs of the pods of a resource's children (matched by the operator's owner labels)."""
    kind = _kind_of(kind)
    _, core, default_ns = _api()
    ns = namespace or default_ns
    pods = core.list_namespaced_pod(ns, label_selector=f"ldm.dev/owner-kind={kind},ldm.dev/owner={name}").items
    chunks = []
    for pod in sorted(pods, key=lambda p: p.metadata.name):
        for c in ([container] if container else [c.name for c in pod.spec.containers]):
            text = core.read_namespaced_pod_log(pod.metadata.name, ns, container=c, tail_lines=tail)
            chunks.append(f"==> {pod.metadata.name}/{c} <==\n{text}")
    return "\n".join(chunks)
