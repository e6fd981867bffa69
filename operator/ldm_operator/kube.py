"""The few Kubernetes API calls the operator makes, through the official `kubernetes` client.

Create is idempotent (409 → read what exists): with deterministic names, a restarted operator adopts its
children instead of duplicating them. Children are found by label selector and filtered again here on
the owner's uid, so nothing foreign is ever adopted.
"""

from __future__ import annotations

import threading
from typing import Any

import kubernetes

from ldm_core.kube.crds import KIND_INFO
from ldm_core.specs import API_GROUP, API_VERSION

_lock = threading.Lock()
_client: kubernetes.client.ApiClient | None = None

# (group, version, plural) of every kind the operator creates or reads.
PLURALS = {
    "Job": ("batch", "v1", "jobs"),
    "PyTorchJob": ("kubeflow.org", "v1", "pytorchjobs"),
    **{kind: (API_GROUP, API_VERSION, info.plural) for kind, info in KIND_INFO.items()},
}


def api_client() -> kubernetes.client.ApiClient:
    """One shared API client: in-cluster service account, else the kubeconfig."""
    global _client
    with _lock:
        if _client is None:
            try:
                kubernetes.config.load_incluster_config()
            except kubernetes.config.ConfigException:
                kubernetes.config.load_kube_config()
            _client = kubernetes.client.ApiClient()
        return _client


def _objects() -> kubernetes.client.CustomObjectsApi:
    return kubernetes.client.CustomObjectsApi(api_client())


def create(obj: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Create `obj` unless it exists; returns (the object as stored, whether this call created it)."""
    kind = obj["kind"]
    ns = obj["metadata"]["namespace"]
    name = obj["metadata"]["name"]
    try:
        if kind == "Job":
            created = kubernetes.client.BatchV1Api(api_client()).create_namespaced_job(ns, obj)
            return api_client().sanitize_for_serialization(created), True
        group, version, plural = PLURALS[kind]
        created = _objects().create_namespaced_custom_object(group, version, ns, plural, obj)
        return created or obj, True
    except kubernetes.client.ApiException as exc:
        if exc.status != 409:
            raise
        return get(kind, ns, name) or obj, False


def get(kind: str, namespace: str, name: str) -> dict[str, Any] | None:
    """One object as a dict, or None when it does not exist."""
    try:
        if kind == "Job":
            job = kubernetes.client.BatchV1Api(api_client()).read_namespaced_job(name, namespace)
            return api_client().sanitize_for_serialization(job)
        group, version, plural = PLURALS[kind]
        return _objects().get_namespaced_custom_object(group, version, namespace, plural, name)
    except kubernetes.client.ApiException as exc:
        if exc.status == 404:
            return None
        raise


def children(kind: str, owner: dict[str, Any]) -> list[dict[str, Any]]:
    """Objects of `kind` in the owner's namespace whose controller owner reference is `owner`."""
    meta = owner["metadata"]
    selector = f"ldm.dev/owner-kind={owner['kind']}"
    if kind == "Job":
        listed = kubernetes.client.BatchV1Api(api_client()).list_namespaced_job(meta["namespace"],
                                                                                 label_selector=selector)
        items = api_client().sanitize_for_serialization(listed).get("items", [])
    else:
        group, version, plural = PLURALS[kind]
        items = _objects().list_namespaced_custom_object(group, version, meta["namespace"], plural,
                                                         label_selector=selector).get("items", [])
    return [o for o in items
            if any(r.get("uid") == meta["uid"] and r.get("controller")
                   for r in o.get("metadata", {}).get("ownerReferences") or [])]
