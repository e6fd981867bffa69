"""Child manifests as pure functions of (custom resource, cluster settings): Jobs, PyTorchJobs, RefPolicyRuns.

The operator calls these to decide *where* each work unit runs; `ldmctl … --dry-run -o yaml` calls them to
show what would be created. Names are deterministic (parent, unit key, attempt), so an operator that
restarts finds what exists instead of creating duplicates.
"""

from __future__ import annotations

import json
from typing import Any

from ldm_core.kube.settings import ClusterSettings
from ldm_core.specs import GROUP_VERSION, EnvLibrary, PretrainJob, Resource, Scheduling, StorageRef
from ldm_core.specs.common import dns_slug, short_digest

MANAGED_BY = "ldm-operator"
LABEL_KIND = "ldm.dev/owner-kind"
LABEL_OWNER = "ldm.dev/owner"
LABEL_UNIT = "ldm.dev/unit"
LABEL_ATTEMPT = "ldm.dev/attempt"
QUEUE_LABEL = "kueue.x-k8s.io/queue-name"
READ_ONLY_ROOT_ANNOTATION = "ldm.dev/read-only-root-filesystem"
APP_DIR = "/app"
DEFAULT_STORE = StorageRef().uri


def unit_label(unit_key: str) -> str:
    """A label value (≤63 chars, valid charset) that identifies a unit key uniquely."""
    return f"{dns_slug(unit_key, 52)}-{short_digest(unit_key, 10)}"


def child_name(parent: str, unit_key: str, attempt: int) -> str:
    """Deterministic DNS-1123 name (≤63 chars) of attempt `attempt` of a parent's unit."""
    digest = short_digest(f"{parent}/{unit_key}", 8)
    return f"{dns_slug(parent, 28)}-{dns_slug(unit_key, 20)}-{digest}-{attempt}"


def owner_reference(owner: dict[str, Any]) -> dict[str, Any]:
    """The controller owner reference pointing at `owner` (a resource body with metadata.uid)."""
    meta = owner["metadata"]
    return {"apiVersion": owner["apiVersion"], "kind": owner["kind"], "name": meta["name"], "uid": meta["uid"],
            "controller": True, "blockOwnerDeletion": True}


def child_metadata(owner: dict[str, Any], unit_key: str, attempt: int, scheduling: Scheduling,
                   settings: ClusterSettings) -> dict[str, Any]:
    """Metadata of a child object: name, namespace, labels (incl. the Kueue queue), owner reference."""
    meta = owner["metadata"]
    labels = {
        "app.kubernetes.io/managed-by": MANAGED_BY,
        "app.kubernetes.io/part-of": "ldm",
        LABEL_KIND: owner["kind"],
        LABEL_OWNER: dns_slug(meta["name"], 63),
        LABEL_UNIT: unit_label(unit_key),
        LABEL_ATTEMPT: str(attempt),
    }
    queue = scheduling.queueName or settings.queue_name
    if queue:
        labels[QUEUE_LABEL] = queue
    out: dict[str, Any] = {"name": child_name(meta["name"], unit_key, attempt), "labels": labels,
                           "annotations": {"ldm.dev/unit-key": unit_key}}
    if meta.get("namespace"):
        out["namespace"] = meta["namespace"]
    if meta.get("uid"):
        out["ownerReferences"] = [owner_reference(owner)]
    return out


def effective_storage(storage: StorageRef, settings: ClusterSettings) -> StorageRef:
    """On a cluster, a spec that kept the local default store uses the chart's store instead."""
    if storage.uri == DEFAULT_STORE and settings.storage_uri:
        return StorageRef(uri=settings.storage_uri, endpoint=settings.s3_endpoint or None,
                          region=settings.s3_region or None, secretName=settings.s3_secret or None)
    return storage


def for_cluster(resource: Resource, settings: ClusterSettings) -> Resource:
    """The resource as a work unit receives it: storage resolved for the cluster, status dropped."""
    spec = resource.spec.model_copy(update={"storage": effective_storage(resource.spec.storage, settings)})
    return resource.model_copy(update={"spec": spec, "status": type(resource.status)()})


def resource_arg(resource: Resource) -> str:
    """Compact JSON of a resource for a container's `--resource` argument."""
    doc = resource.model_dump(mode="json", exclude_none=True, exclude={"status"})
    doc["metadata"] = {k: v for k, v in doc["metadata"].items() if k in ("name", "namespace", "labels")}
    return json.dumps(doc, separators=(",", ":"), sort_keys=True)


def storage_env(storage: StorageRef, settings: ClusterSettings) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(env, envFrom) giving a container the store's endpoint and, from a Secret, its credentials."""
    env = [{"name": "LDM_STORE", "value": storage.uri}]
    if storage.endpoint:
        env += [{"name": "AWS_ENDPOINT_URL", "value": storage.endpoint}]
    if storage.region:
        env += [{"name": "AWS_DEFAULT_REGION", "value": storage.region}]
    secret = storage.secretName or settings.s3_secret
    env_from = [{"secretRef": {"name": secret}}] if secret else []
    return env, env_from


def container_security(read_only_root: bool, settings: ClusterSettings) -> dict[str, Any]:
    """Non-root, no privilege escalation, every capability dropped."""
    return {"runAsNonRoot": True, "runAsUser": settings.run_as_user, "allowPrivilegeEscalation": False,
            "readOnlyRootFilesystem": read_only_root, "capabilities": {"drop": ["ALL"]}}


def _resources(scheduling: Scheduling, default: dict[str, Any]) -> dict[str, Any]:
    if scheduling.resources is not None:
        return scheduling.resources.model_dump(exclude_defaults=True) or default
    return default


def pod_spec(containers: list[dict[str, Any]], scheduling: Scheduling, settings: ClusterSettings,
             init_containers: list[dict[str, Any]] | None = None, restart_policy: str = "Never",
             extra_volumes: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """A pod spec with the cluster pass-throughs (node selector, tolerations, priority, pull secrets)."""
    spec: dict[str, Any] = {
        "restartPolicy": restart_policy,
        "automountServiceAccountToken": False,
        "enableServiceLinks": False,
        "securityContext": {"runAsNonRoot": True, "runAsUser": settings.run_as_user,
                            "fsGroup": settings.run_as_user, "seccompProfile": {"type": "RuntimeDefault"}},
        "containers": containers,
        "volumes": [{"name": "tmp", "emptyDir": {}}, *(extra_volumes or [])],
    }
    if init_containers:
        spec["initContainers"] = init_containers
    if scheduling.nodeSelector:
        spec["nodeSelector"] = dict(scheduling.nodeSelector)
    if scheduling.tolerations:
        spec["tolerations"] = [t.model_dump(exclude_none=True) for t in scheduling.tolerations]
    if scheduling.priorityClassName:
        spec["priorityClassName"] = scheduling.priorityClassName
    if scheduling.imagePullSecrets:
        spec["imagePullSecrets"] = [{"name": n} for n in scheduling.imagePullSecrets]
    return spec


def library_image(library: EnvLibrary, settings: ClusterSettings) -> str:
    """The image hosting a library's env server: its own, or the chart's template for its name."""
    return library.spec.image or settings.envlib_image.format(library=library.metadata.name)


def env_server_container(library: EnvLibrary, settings: ClusterSettings) -> dict[str, Any]:
    """The library's env server as a native sidecar (init container, restartPolicy Always) on localhost.

    The trainer container starts once the sidecar's startup probe accepts TCP connections, and the Job
    completes when the trainer exits (Kubernetes ≥ 1.29 sidecar semantics).

    It runs third-party code: non-root, no token, read-only root unless the library's annotation
    `ldm.dev/read-only-root-filesystem: "false"` says it needs to write outside /tmp.
    """
    port = settings.env_server_port
    read_only = settings.env_read_only_root and \
        library.metadata.annotations.get(READ_ONLY_ROOT_ANNOTATION, "true").lower() != "false"
    return {
        "name": "env-server",
        "image": library_image(library, settings),
        "imagePullPolicy": settings.image_pull_policy,
        "restartPolicy": "Always",
        # The image's entrypoint is the env server (ldm_core/envs/server.py); these are its arguments.
        "args": ["--listen", f"tcp://127.0.0.1:{port}", "--api", library.spec.api,
                 "--imports", ",".join(library.spec.imports)],
        "env": [{"name": "HOME", "value": "/tmp"}, {"name": "PYTHONUNBUFFERED", "value": "1"}],
        "ports": [{"name": "env-server", "containerPort": port, "protocol": "TCP"}],
        "startupProbe": {"tcpSocket": {"port": port}, "periodSeconds": 2, "failureThreshold": 150},
        "resources": _resources(library.spec.scheduling, settings.envlib_resources),
        "securityContext": container_security(read_only, settings),
        "volumeMounts": [{"name": "tmp", "mountPath": "/tmp"}],
    }


def trainer_container(script: str, resource: Resource, args: list[str], settings: ClusterSettings,
                      image: str | None = None, name: str = "trainer") -> dict[str, Any]:
    """The LDM container running `python jobs/<script>.py --resource <json> …`."""
    env, env_from = storage_env(resource.spec.storage, settings)
    env += [{"name": "HOME", "value": "/tmp"}, {"name": "MPLCONFIGDIR", "value": "/tmp/matplotlib"},
            {"name": "PYTHONUNBUFFERED", "value": "1"}]
    container: dict[str, Any] = {
        "name": name,
        "image": image or settings.trainer_image,
        "imagePullPolicy": settings.image_pull_policy,
        "workingDir": APP_DIR,
        "command": ["python", f"{APP_DIR}/jobs/{script}.py"],
        "args": ["--resource", resource_arg(resource), *args],
        "env": env,
        "resources": _resources(resource.spec.scheduling, settings.trainer_resources),
        "securityContext": container_security(True, settings),
        "volumeMounts": [{"name": "tmp", "mountPath": "/tmp"}],
    }
    if env_from:
        container["envFrom"] = env_from
    return container


def unit_job(owner: dict[str, Any], resource: Resource, unit_key: str, attempt: int, script: str,
             args: list[str], settings: ClusterSettings, library: EnvLibrary | None = None) -> dict[str, Any]:
    """A batch/v1 Job for one work unit; with `library`, the library's env server rides along as sidecar.

    The Job itself never retries (backoffLimit 0): the operator retries with backoff as a new attempt,
    so every attempt and its failure reason stay visible.
    """
    resource = for_cluster(resource, settings)
    trainer = trainer_container(script, resource, args, settings)
    sidecars = []
    if library is not None:
        trainer["env"].append({"name": "LDM_ENV_SERVER", "value": f"tcp://127.0.0.1:{settings.env_server_port}"})
        sidecars.append(env_server_container(library, settings))
    meta = child_metadata(owner, unit_key, attempt, resource.spec.scheduling, settings)
    template_labels = {k: v for k, v in meta["labels"].items() if k != QUEUE_LABEL}
    return {
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": meta,
        "spec": {
            "backoffLimit": 0,
            "template": {
                "metadata": {"labels": template_labels},
                "spec": pod_spec([trainer], resource.spec.scheduling, settings, init_containers=sidecars),
            },
        },
    }


def probe_job(owner: dict[str, Any], library: EnvLibrary, attempt: int, settings: ClusterSettings) -> dict[str, Any]:
    """The EnvLibrary's probe: `jobs/probe.py` against the library's own env server in its image."""
    return unit_job(owner, library, "probe", attempt, "probe", [], settings, library=library)


def pytorchjob(owner: dict[str, Any], job: PretrainJob, attempt: int, settings: ClusterSettings) -> dict[str, Any]:
    """A Kubeflow PyTorchJob (kubeflow.org/v1): Master ×1 + Worker ×(nodes−1), torchrun, GPUs per node."""
    job = for_cluster(job, settings)
    spec = job.spec
    gpus = spec.gpusPerNode
    resources = _resources(spec.scheduling, settings.pretrain_resources)
    resources = {k: dict(v) for k, v in resources.items()}
    if gpus:
        for part in ("requests", "limits"):
            resources.setdefault(part, {})["nvidia.com/gpu"] = str(gpus)
    container = trainer_container("pretrain", job, [], settings, image=spec.image or settings.pretrain_image,
                                  name="pytorch")  # the training operator requires this container name
    # torchrun reads PET_NNODES, PET_NPROC_PER_NODE, PET_NODE_RANK, PET_MASTER_* set by the training operator.
    container["command"] = ["torchrun", f"{APP_DIR}/jobs/pretrain.py"]
    container["resources"] = resources
    container["env"] += [{"name": "LDM_DATASET", "value": spec.dataset}, {"name": "LDM_OUTPUT", "value": spec.output}]
    container["volumeMounts"].append({"name": "dshm", "mountPath": "/dev/shm"})
    container["ports"] = [{"name": "pytorchjob-port", "containerPort": 23456, "protocol": "TCP"}]
    meta = child_metadata(owner, "pretrain", attempt, spec.scheduling, settings)
    template_labels = {k: v for k, v in meta["labels"].items() if k != QUEUE_LABEL}
    shm = [{"name": "dshm", "emptyDir": {"medium": "Memory"}}]

    def replica(count: int) -> dict[str, Any]:
        return {"replicas": count, "restartPolicy": "OnFailure",
                "template": {"metadata": {"labels": template_labels},
                             "spec": pod_spec([container], spec.scheduling, settings, restart_policy="OnFailure",
                                              extra_volumes=shm)}}

    replicas = {"Master": replica(1)}
    if spec.nodes > 1:
        replicas["Worker"] = replica(spec.nodes - 1)
    return {
        "apiVersion": "kubeflow.org/v1",
        "kind": "PyTorchJob",
        "metadata": meta,
        "spec": {
            "nprocPerNode": str(gpus) if gpus else "1",
            "pytorchReplicaSpecs": replicas,
            "runPolicy": {"backoffLimit": settings.max_retries, "cleanPodPolicy": "None"},
        },
    }


def owned_resource(owner: dict[str, Any], resource: Resource) -> dict[str, Any]:
    """A custom resource (e.g. a planned RefPolicyRun) as a child of `owner`, same namespace."""
    doc = resource.model_dump(mode="json", exclude_none=True, exclude={"status"})
    meta = doc["metadata"]
    if owner["metadata"].get("namespace"):
        meta["namespace"] = owner["metadata"]["namespace"]
    meta.setdefault("labels", {}).update({"app.kubernetes.io/managed-by": MANAGED_BY, LABEL_KIND: owner["kind"],
                                          LABEL_OWNER: dns_slug(owner["metadata"]["name"], 63)})
    if owner["metadata"].get("uid"):
        meta["ownerReferences"] = [owner_reference(owner)]
    doc["apiVersion"] = GROUP_VERSION
    return doc
