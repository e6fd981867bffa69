"""The cluster side of `ldmctl`: apply, get, delete LDM resources and read work-unit logs.

`kubernetes` is imported only when a function here is called (ldm_core never imports it at import time).
"""

from __future__ import annotations

from typing import Any

from ldm_core.kube.crds import KIND_INFO
from ldm_core.kube.validate import validate_manifest
from ldm_core.specs import API_GROUP, API_VERSION, Resource


def _timeout() -> float:
    """Seconds every API call may take (LDM_API_TIMEOUT_S): a stalled connection fails the command instead of
    hanging it."""
    from ldm_core.kube.settings import ClusterSettings

    return ClusterSettings.from_env().api_timeout_s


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


def dry_run_documents(
    resources: list[Resource], children: bool = False, values_file: Any = None, observe_store: str | None = None
) -> tuple[list[dict[str, Any]], list[str]]:
    """(every document a dry run shows, notes): the resources validated against our CRDs and, with `children`,
    what the operator's first pass creates for them under a Helm install with `values_file`
    (`ldm_core.kube.dryrun`), each validated as the API server would."""
    docs = [manifest(r) for r in resources]
    notes: list[str] = []
    if children:
        from ldm_core.kube.dryrun import chart_settings, first_children

        settings, notes = chart_settings(values_file)
        for child in first_children(resources, settings, observe_store=observe_store):
            validate_manifest(child)
            docs.append(child)
    return docs, notes


def apply_resources(resources: list[Resource]) -> list[tuple[str, str]]:
    """Create or update each resource on the cluster; returns (`kind.group/name`, "created" | "configured")."""
    import kubernetes

    api, _, namespace = _api()
    applied = []
    for resource in resources:
        doc = manifest(resource, namespace)
        ns, name, plural = doc["metadata"]["namespace"], doc["metadata"]["name"], KIND_INFO[resource.kind].plural
        try:
            api.create_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural, doc, _request_timeout=_timeout())
            verb = "created"
        except kubernetes.client.ApiException as exc:
            if exc.status != 409:
                raise
            patch = {"spec": doc["spec"], "metadata": {"labels": doc["metadata"].get("labels", {})}}
            api.patch_namespaced_custom_object(
                API_GROUP, API_VERSION, ns, plural, name, patch, _request_timeout=_timeout()
            )
            verb = "configured"
        applied.append((f"{resource.kind.lower()}.{API_GROUP}/{name}", verb))
    return applied


def list_resources(kind: str, name: str | None = None, namespace: str | None = None) -> list[dict[str, Any]]:
    """Resources of a kind (or the one named) in the namespace."""
    kind = _kind_of(kind)
    api, _, default_ns = _api()
    ns, plural = namespace or default_ns, KIND_INFO[kind].plural
    if name:
        return [api.get_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural, name, _request_timeout=_timeout())]
    return api.list_namespaced_custom_object(API_GROUP, API_VERSION, ns, plural, _request_timeout=_timeout()).get(
        "items", []
    )


def delete_resource(kind: str, name: str, namespace: str | None = None) -> None:
    """Delete one resource; its children go with it (owner references, foreground propagation)."""
    kind = _kind_of(kind)
    api, _, default_ns = _api()
    api.delete_namespaced_custom_object(
        API_GROUP,
        API_VERSION,
        namespace or default_ns,
        KIND_INFO[kind].plural,
        name,
        body={"propagationPolicy": "Foreground"},
        _request_timeout=_timeout(),
    )


def unit_logs(kind: str, name: str, namespace: str | None = None, container: str = "", tail: int = 200) -> str:
    """Logs of the pods of a resource's children (matched by the operator's owner labels)."""
    kind = _kind_of(kind)
    _, core, default_ns = _api()
    ns = namespace or default_ns
    pods = core.list_namespaced_pod(
        ns, label_selector=f"ldm.dev/owner-kind={kind},ldm.dev/owner={name}", _request_timeout=_timeout()
    ).items
    chunks = []
    for pod in sorted(pods, key=lambda p: p.metadata.name):
        for c in [container] if container else [c.name for c in pod.spec.containers]:
            text = core.read_namespaced_pod_log(
                pod.metadata.name, ns, container=c, tail_lines=tail, _request_timeout=_timeout()
            )
            chunks.append(f"==> {pod.metadata.name}/{c} <==\n{text}")
    return "\n".join(chunks)
