"""The few Kubernetes API calls the operator makes, through the official `kubernetes` client.

Create is idempotent (409 → read what exists): with deterministic names, a restarted operator adopts its
children instead of duplicating them. Children are found by label selector and filtered again here on
the owner's uid, so nothing foreign is ever adopted.

Every call carries `_request_timeout` (`LDM_API_TIMEOUT_S`): the reconcile passes run in Kopf's worker
threads, and a stalled connection without a timeout would pin one of them forever.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from typing import Any, cast

import kubernetes

from ldm_core.kube.crds import KIND_INFO
from ldm_core.kube.lifecycle import child_state, pod_disrupted, pod_problem, waiting_unready
from ldm_core.kube.manifests import BACKEND_KINDS, LABEL_OWNER_UID, TRAINJOB, controlled_by, pod_selector
from ldm_core.kube.settings import ClusterSettings
from ldm_core.specs import API_GROUP, API_VERSION

log = logging.getLogger(__name__)
FINALIZER = f"{API_GROUP}/operator"  # Kopf's finalizer on our resources (handlers.configure)

_lock = threading.Lock()
_client: kubernetes.client.ApiClient | None = None
_timeout: float | None = None

# (group, version, plural) of every kind the operator creates or reads.
PLURALS = {
    "Job": ("batch", "v1", "jobs"),
    "PyTorchJob": ("kubeflow.org", "v1", "pytorchjobs"),
    "TrainJob": ("trainer.kubeflow.org", "v1alpha1", "trainjobs"),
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


def timeout() -> float:
    """Seconds every API call may take (connect and read), from the cluster settings."""
    global _timeout
    if _timeout is None:
        _timeout = ClusterSettings.from_env().api_timeout_s
    return _timeout


def _objects() -> kubernetes.client.CustomObjectsApi:
    return kubernetes.client.CustomObjectsApi(api_client())


def _batch() -> kubernetes.client.BatchV1Api:
    return kubernetes.client.BatchV1Api(api_client())


def _job_dict(job: Any) -> dict[str, Any]:
    """A batch/v1 Job as the client returns it (a V1Job model, without kind and apiVersion) → its JSON dict."""
    return {"kind": "Job", "apiVersion": "batch/v1", **api_client().sanitize_for_serialization(job)}


_backend: str | None = None


def pretrain_backend(settings: ClusterSettings) -> str:
    """The distributed-training backend PretrainJobs run on: the chart's `pretrain.backend`, else (`auto`) the one
    whose API the cluster serves — TrainJob (Kubeflow Trainer v2) when both or neither are, PyTorchJob when only
    the legacy training operator's is. Discovered once (a GET of each API's resource list) and kept, except while
    neither is served (a controller installed after the operator is found by a later pass)."""
    global _backend
    if settings.pretrain_backend != "auto":
        return settings.pretrain_backend
    if _backend is None:
        served_now = [backend for backend, kind in BACKEND_KINDS.items() if served(*PLURALS[kind])]
        if served_now:
            _backend = served_now[0]  # BACKEND_KINDS lists TrainJob first
            log.info("PretrainJobs run as %s (served: %s)", BACKEND_KINDS[_backend], served_now)
    return _backend or TRAINJOB


def create(obj: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Create `obj` unless it exists; returns (the object as stored, whether this call created it)."""
    kind = obj["kind"]
    ns = obj["metadata"]["namespace"]
    name = obj["metadata"]["name"]
    try:
        if kind == "Job":
            # the stubs want a V1Job; the client serialises a dict body as it is (what we render)
            job = _batch().create_namespaced_job(ns, obj, _request_timeout=timeout())  # type: ignore[arg-type]
            return _job_dict(job), True
        group, version, plural = PLURALS[kind]
        created = _objects().create_namespaced_custom_object(
            group, version, ns, plural, obj, _request_timeout=timeout()
        )
        return cast(dict[str, Any], created) or obj, True  # custom objects come back as JSON dicts
    except kubernetes.client.ApiException as exc:
        if exc.status != 409:
            raise
        existing = get(kind, ns, name) or obj
        return _label_owner_uid(existing, obj), False


def _label_owner_uid(existing: dict[str, Any], rendered: dict[str, Any]) -> dict[str, Any]:
    """Give a child made by an older operator (no `ldm.dev/owner-uid` label: invisible to the watches) that label,
    when its controller owner is the one `rendered` names; returns the child as it is now."""
    uid = (rendered["metadata"].get("labels") or {}).get(LABEL_OWNER_UID)
    meta = existing.get("metadata") or {}
    if not uid or (meta.get("labels") or {}).get(LABEL_OWNER_UID) or not controlled_by(existing, uid):
        return existing
    patch = {"metadata": {"labels": {LABEL_OWNER_UID: uid}}}
    if existing["kind"] == "Job":
        job = _batch().patch_namespaced_job(meta["name"], meta["namespace"], patch, _request_timeout=timeout())
        return _job_dict(job)
    group, version, plural = PLURALS[existing["kind"]]
    return cast(
        dict[str, Any],
        _objects().patch_namespaced_custom_object(
            group, version, meta["namespace"], plural, meta["name"], patch, _request_timeout=timeout()
        ),
    )


def patch_status(body: dict[str, Any], status: dict[str, Any]) -> dict[str, Any]:
    """Merge-patch `status` into an LDM resource through its status subresource; returns the resource as stored."""
    meta = body["metadata"]
    return cast(
        dict[str, Any],
        _objects().patch_namespaced_custom_object_status(
            API_GROUP,
            API_VERSION,
            meta["namespace"],
            KIND_INFO[body["kind"]].plural,
            meta["name"],
            {"status": status},
            _request_timeout=timeout(),
        ),
    )


def get(kind: str, namespace: str, name: str) -> dict[str, Any] | None:
    """One object as a dict, or None when it does not exist."""
    try:
        if kind == "Job":
            job = _batch().read_namespaced_job(name, namespace, _request_timeout=timeout())
            return _job_dict(job)
        group, version, plural = PLURALS[kind]
        return cast(
            dict[str, Any],
            _objects().get_namespaced_custom_object(
                group, version, namespace, plural, name, _request_timeout=timeout()
            ),
        )
    except kubernetes.client.ApiException as exc:
        if exc.status == 404:
            return None
        raise


def children(kind: str, owner: dict[str, Any]) -> list[dict[str, Any]]:
    """Objects of `kind` in the owner's namespace whose controller owner reference is `owner` (one LIST, selected
    by the owner's uid label)."""
    meta = owner["metadata"]
    selector = f"{LABEL_OWNER_UID}={meta['uid']}"
    if kind == "Job":
        listed = _batch().list_namespaced_job(meta["namespace"], label_selector=selector, _request_timeout=timeout())
        items = api_client().sanitize_for_serialization(listed).get("items", [])
    else:
        group, version, plural = PLURALS[kind]
        objects = _objects().list_namespaced_custom_object(
            group, version, meta["namespace"], plural, label_selector=selector, _request_timeout=timeout()
        )
        items = cast(dict[str, Any], objects).get("items", [])
    return [o for o in items if controlled_by(o, meta["uid"])]


def served(group: str, version: str, plural: str) -> bool:
    """Whether the API server serves `plural` of `group/version` (its CRD is installed), from API discovery."""
    try:
        found = _objects().get_api_resources(group, version, _request_timeout=timeout())
    except kubernetes.client.ApiException as exc:
        if exc.status == 404:
            return False
        raise
    return any(r.name == plural for r in (found.resources or []))


def post_event(body: dict[str, Any], type_: str, reason: str, message: str) -> None:
    """Post a core/v1 Event about an LDM resource (what `kubectl describe` shows), as Kopf's `kopf.event` would;
    the event-driven passes run outside Kopf's handler context, where `kopf.event` has no queue to post to."""
    meta = body["metadata"]
    now = dt.datetime.now(dt.UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")
    event = {
        "apiVersion": "v1",
        "kind": "Event",
        "metadata": {"generateName": "ldm-event-", "namespace": meta["namespace"]},
        "involvedObject": {
            "apiVersion": body["apiVersion"],
            "kind": body["kind"],
            "name": meta["name"],
            "namespace": meta["namespace"],
            "uid": meta["uid"],
        },
        "type": type_,
        "reason": reason,
        "message": message[:1024],
        "source": {"component": "ldm-operator"},
        "firstTimestamp": now,
        "lastTimestamp": now,
        "eventTime": None,
        "count": 1,
        "reportingComponent": "",
    }
    core = kubernetes.client.CoreV1Api(api_client())
    try:
        core.create_namespaced_event(meta["namespace"], event, _request_timeout=timeout())  # type: ignore[arg-type]
    except kubernetes.client.ApiException as exc:  # best effort, as Kopf's own events: never fails a pass
        log.warning("event %s on %s/%s not posted: %s %s", reason, body["kind"], meta["name"], exc.status, exc.reason)


class _Api:
    """The `reconcile.Lookup` of poll mode: a LIST of the owner's kind of children, a GET per related resource."""

    children = staticmethod(children)
    get = staticmethod(get)


API = _Api()


def _matches(labels: dict[str, str] | None, selector: str) -> bool:
    """Whether `labels` satisfy an equality-based label selector `k=v,k2=v2` (checked again on our side)."""
    have = labels or {}
    return all(have.get(k) == v for k, _, v in (term.partition("=") for term in selector.split(",") if term))


def pod_problems(child: dict[str, Any]) -> tuple[str, str]:
    """(reason, message) of why the pods of one child cannot make progress (ImagePullBackOff, Unschedulable,
    …), or ("", "")."""
    for pod in _pods(child):
        reason, message = pod_problem(pod)
        if reason:
            return reason, f"pod {pod['metadata']['name']}: {message}"
    return "", ""


def _pods(child: dict[str, Any]) -> list[dict[str, Any]]:
    """The pods of one child (a Job or training-job attempt), by its pod selector."""
    selector = pod_selector(child)
    if not selector:
        return []
    core = kubernetes.client.CoreV1Api(api_client())
    listed = core.list_namespaced_pod(
        child["metadata"]["namespace"], label_selector=selector, _request_timeout=timeout()
    )
    items = api_client().sanitize_for_serialization(listed).get("items", [])
    return [p for p in items if _matches(p["metadata"].get("labels"), selector)]


_disrupted: dict[str, bool] = {}  # failed training-job uid → whether a pod of it was disrupted (never changes)


def disrupted(child: dict[str, Any]) -> bool:
    """Whether a failed training job (PyTorchJob, TrainJob) lost a pod to a disruption (eviction, preemption, drain:
    `lifecycle.pod_disrupted`), so that its attempt does not count against max_retries. Its pods are listed once
    per failed attempt (the answer is kept: a failed attempt's pods no longer change); a Job ignores disruptions
    itself (podFailurePolicy), so Jobs are never looked at."""
    if child.get("kind") == "Job" or child_state(child) != "Failed":
        return False
    uid = child["metadata"].get("uid", "")
    if uid not in _disrupted:
        _disrupted[uid] = any(pod_disrupted(p) for p in _pods(child))
    return _disrupted[uid]


_checked: dict[str, tuple[float, tuple[str, str]]] = {}  # child uid → (when its pods were looked at, result)
STUCK_RECHECK_S = 30.0  # how often `stuck` lists a stuck child's pods again
_checked_lock = threading.Lock()


def stuck(
    children_: list[dict[str, Any]],
    grace_s: float,
    limit: int = 1,
    recheck_s: float = STUCK_RECHECK_S,
) -> tuple[str, str]:
    """(reason, message) of the first child whose pods cannot make progress, or ("", "").

    Looks at children that have been unready for `grace_s`; the pods of at most `limit` of them are listed per
    call, and each child's answer is reused for `recheck_s` (one LIST per stuck child every 30 s, not every
    pass), so passes stay cheap when many units wait and a pod that is merely starting costs nothing.
    """
    now = time.monotonic()
    listed = 0
    for child in children_:
        if not waiting_unready(child, grace_s):
            continue
        uid = child["metadata"].get("uid") or child["metadata"]["name"]
        with _checked_lock:
            cached = _checked.get(uid)
        if cached is None or now - cached[0] >= recheck_s:
            if listed >= limit:
                continue
            listed += 1
            cached = (now, pod_problems(child))
            with _checked_lock:
                _checked[uid] = cached
                for old in [k for k, (t, _) in _checked.items() if now - t > 10 * recheck_s]:
                    del _checked[old]
        reason, message = cached[1]
        if reason:
            return reason, f"{child['kind']} {child['metadata']['name']}, {message}"
    return "", ""


def release_finalizers(namespace: str = "") -> list[str]:
    """Remove the operator's finalizer from every LDM resource (in `namespace`, or everywhere).

    Run only while the operator is stopped (it would add the finalizer back): the chart's pre-delete hook.
    The patch carries the resourceVersion it read, so a concurrent change is a 409 and is read again.
    Returns `kind/namespace/name` of each resource released.
    """
    released = []
    for kind, info in KIND_INFO.items():
        if namespace:
            listed = _objects().list_namespaced_custom_object(
                API_GROUP, API_VERSION, namespace, info.plural, _request_timeout=timeout()
            )
        else:
            listed = _objects().list_cluster_custom_object(
                API_GROUP, API_VERSION, info.plural, _request_timeout=timeout()
            )
        for item in cast(dict[str, Any], listed).get("items", []):
            meta = item["metadata"]
            for _ in range(5):
                finalizers = meta.get("finalizers") or []
                if FINALIZER not in finalizers:
                    break
                patch = {
                    "metadata": {
                        "finalizers": [f for f in finalizers if f != FINALIZER],
                        "resourceVersion": meta.get("resourceVersion"),
                    }
                }
                try:
                    _objects().patch_namespaced_custom_object(
                        API_GROUP,
                        API_VERSION,
                        meta["namespace"],
                        info.plural,
                        meta["name"],
                        patch,
                        _request_timeout=timeout(),
                    )
                    released.append(f"{kind}/{meta['namespace']}/{meta['name']}")
                    break
                except kubernetes.client.ApiException as exc:
                    if exc.status == 404:
                        break
                    if exc.status != 409:
                        raise
                    fresh = _objects().get_namespaced_custom_object(
                        API_GROUP, API_VERSION, meta["namespace"], info.plural, meta["name"], _request_timeout=timeout()
                    )
                    meta = cast(dict[str, Any], fresh)["metadata"]
    return released


def stop_deployment(namespace: str, name: str, wait_s: float) -> None:
    """Scale a Deployment to 0 and wait (up to `wait_s`) until none of its pods is left."""
    apps = kubernetes.client.AppsV1Api(api_client())
    deployment = apps.read_namespaced_deployment(name, namespace, _request_timeout=timeout())
    apps.patch_namespaced_deployment(name, namespace, {"spec": {"replicas": 0}}, _request_timeout=timeout())
    labels = deployment.spec.selector.match_labels or {}
    selector = ",".join(f"{k}={v}" for k, v in sorted(labels.items()))
    core = kubernetes.client.CoreV1Api(api_client())
    deadline = time.monotonic() + wait_s
    while [
        p
        for p in core.list_namespaced_pod(namespace, label_selector=selector, _request_timeout=timeout()).items
        if p.metadata is not None and _matches(p.metadata.labels, selector)
    ]:
        if time.monotonic() > deadline:
            raise TimeoutError(f"the pods of deployment {namespace}/{name} did not stop within {wait_s:.0f}s")
        time.sleep(1.0)
