"""Child manifests as pure functions of (custom resource, cluster settings): Jobs, TrainJobs / PyTorchJobs,
RefPolicyRuns.

The operator calls these to decide *where* each work unit runs; `ldmctl … --dry-run -o yaml` calls them to
show what would be created. Names are deterministic (parent, unit key, attempt), so an operator that
restarts finds what exists instead of creating duplicates.
"""

from __future__ import annotations

import copy
import functools
import math
import posixpath
from typing import Any, TypeVar, cast

from ldm_core.evaluate.progress import SNAPSHOTS_ONLY_ENV
from ldm_core.kube.settings import ClusterSettings
from ldm_core.layout import dns_slug, short_digest
from ldm_core.pipeline.units import pretrain_unit
from ldm_core.specs import GROUP_VERSION, EnvLibrary, PretrainJob, Resource, Scheduling, SpecError, StorageRef

MANAGED_BY = "ldm-operator"
LABEL_KIND = "ldm.dev/owner-kind"
LABEL_OWNER = "ldm.dev/owner"
LABEL_OWNER_UID = "ldm.dev/owner-uid"  # the owner's uid: the operator's watches select children by it
LABEL_UNIT = "ldm.dev/unit"
LABEL_ATTEMPT = "ldm.dev/attempt"
QUEUE_LABEL = "kueue.x-k8s.io/queue-name"
PRIORITY_LABEL = "kueue.x-k8s.io/priority-class"  # a WorkloadPriorityClass: the Kueue workload's priority
KUEUE_LABELS = (QUEUE_LABEL, PRIORITY_LABEL)  # on the top-level object only, never on its pods
READ_ONLY_ROOT_ANNOTATION = "ldm.dev/read-only-root-filesystem"
LABEL_ENV_SERVER = "ldm.dev/env-server"
# The ranks of a distributed training job: the chart's NetworkPolicy lets them (and only them) reach each other.
LABEL_DISTRIBUTED = "ldm.dev/distributed"
APP_DIR = "/app"
# The command of every LDM container: the hidden `ldmctl internal …` entry points (ldm_core/cli/internal.py).
LDMCTL = "ldmctl"
DEFAULT_STORE = StorageRef().uri
# The prefix of every child's name: the owner's kind, so that an EnvLibrary and a CandidateSweep of the same
# name never make the same child (and the name starts with a letter, as DNS-1035 requires).
KIND_PREFIX = {"EnvLibrary": "envlib", "CandidateSweep": "sweep", "RefPolicyRun": "refrun", "PretrainJob": "ptjob"}
NAME_LIMIT = 63
# The training operator names each replica's pod and headless Service `<job>-<replica type>-<index>`, Trainer v2
# (through JobSet) each pod's hostname `<job>-node-0-<index>` (DNS-1035 labels, ≤ 63): keep room for "-worker-"
# and a 4-digit index.
DISTRIBUTED_NAME_LIMIT = NAME_LIMIT - len("-worker-") - 4
# The distributed-training backends a PretrainJob runs on (chart value pretrain.backend; "auto": the operator picks
# from the installed CRDs, `ldmctl --dry-run` shows the default, a TrainJob).
TRAINJOB, PYTORCHJOB = "trainjob", "pytorchjob"
BACKEND_KINDS = {TRAINJOB: "TrainJob", PYTORCHJOB: "PyTorchJob"}
# Trainer v2: the runtime a TrainJob refers to, its trainer's replicated job and container, and the label JobSet
# puts on every pod of a job set (named after the TrainJob).
TRAINJOB_RUNTIME = "torch-distributed"
TRAINJOB_NODE = "node"
JOBSET_NAME_LABEL = "jobset.sigs.k8s.io/jobset-name"
# NCCL: a collective whose peer died times out (torch's process-group default, 10 minutes) and the watchdog
# aborts the process instead of hanging; then the attempt fails, its pods are cleaned up and the operator starts
# the next attempt, which resumes from the last checkpoint.
NCCL_ENV = (("TORCH_NCCL_ASYNC_ERROR_HANDLING", "1"), ("NCCL_DEBUG", "WARN"))
# Retry exits of the pod, not of our code: a pod evicted by a node drain or preemption (condition
# DisruptionTarget) is replaced without using up the unit's attempt.
DISRUPTION_POLICY = {
    "rules": [{"action": "Ignore", "onPodConditions": [{"type": "DisruptionTarget", "status": "True"}]}]
}

# The shard cache of a training pod: the variable ldm_core.settings.RuntimeSettings.cache_dir reads.
CACHE_ENV = "LDM_CACHE_DIR"
CACHE_DIR = "/cache"

R = TypeVar("R", bound=Resource)  # `for_cluster` returns the kind it is given


@functools.lru_cache(maxsize=65536)  # every pass looks up each of a sweep's (up to 10,000s of) units by its label
def unit_label(unit_key: str) -> str:
    """A label value (≤63 chars, valid charset) that identifies a unit key uniquely."""
    return f"{dns_slug(unit_key, 52)}-{short_digest(unit_key, 10)}"


def child_name(
    kind: str, parent: str, unit_key: str, attempt: int, limit: int = NAME_LIMIT, owner_uid: str = ""
) -> str:
    """Deterministic name of attempt `attempt` of a unit of the `kind` resource `parent` (of uid `owner_uid`).

    `<kind prefix>-<parent>-<unit>-<digest>-<attempt>`, at most `limit` characters: a DNS-1035 label (starts
    with a letter), so it is valid for Jobs (≤ 63: the Job controller copies it into the pods'
    `batch.kubernetes.io/job-name` label) and for Kubeflow PyTorchJobs (whose webhook requires DNS-1035).
    The digest covers the kind, the parent and the unit key, so truncation never makes two names equal, and the
    owner's uid: a resource deleted and created again under the same name is a new object (a new uid) whose children
    must not meet the old one's, still there while the garbage collector works (or for good with
    `--cascade=orphan`), with a 409.
    """
    prefix = KIND_PREFIX.get(kind) or dns_slug(kind, 8)
    tail = f"-{short_digest(f'{kind}/{parent}/{unit_key}' + (f'/{owner_uid}' if owner_uid else ''), 8)}-{attempt}"
    room = limit - len(prefix) - len(tail) - 2
    parent_part = dns_slug(parent, max(1, room * 3 // 5))
    unit_part = dns_slug(unit_key, max(1, room - len(parent_part)))
    return f"{prefix}-{parent_part}-{unit_part}{tail}"


def child_resource_name(owner: dict[str, Any], name: str) -> str:
    """The name of a custom resource (a planned RefPolicyRun) that `owner` creates from the planner's `name`.

    The planner names a reference run by its content (library, env, candidate, seed, budget), so two sweeps
    can plan the same run; the object's name also carries its owner, so the second sweep creates its own
    instead of meeting the first sweep's object (409) and waiting for a child it does not own; and its owner's
    uid, as `child_name`.
    """
    parent = owner["metadata"]["name"]
    uid = owner["metadata"].get("uid")
    digest = short_digest(f"{owner['kind']}/{parent}/{name}" + (f"/{uid}" if uid else ""), 10)
    return f"{dns_slug(parent, 20)}-{dns_slug(name, NAME_LIMIT - 20 - 12)}-{digest}"


def pod_selector(child: dict[str, Any]) -> str:
    """Label selector of the pods of one child (a Job or PyTorchJob attempt): its owner, unit and attempt labels,
    which the pod templates carry; a TrainJob's pods, made by JobSet from the runtime's template, by the job set's
    name (the TrainJob's)."""
    if child.get("kind") == "TrainJob":
        return f"{JOBSET_NAME_LABEL}={child['metadata']['name']}"
    labels = child.get("metadata", {}).get("labels", {})
    return ",".join(f"{k}={labels[k]}" for k in (LABEL_KIND, LABEL_OWNER, LABEL_UNIT, LABEL_ATTEMPT) if k in labels)


def controlled_by(obj: dict[str, Any], uid: str) -> bool:
    """Whether `obj`'s controller owner reference points at the resource with uid `uid`."""
    refs = (obj.get("metadata") or {}).get("ownerReferences") or []
    return any(r.get("uid") == uid and r.get("controller") for r in refs)


def owner_reference(owner: dict[str, Any]) -> dict[str, Any]:
    """The controller owner reference pointing at `owner` (a resource body with metadata.uid)."""
    meta = owner["metadata"]
    return {
        "apiVersion": owner["apiVersion"],
        "kind": owner["kind"],
        "name": meta["name"],
        "uid": meta["uid"],
        "controller": True,
        "blockOwnerDeletion": True,
    }


def child_metadata(
    owner: dict[str, Any],
    unit_key: str,
    attempt: int,
    scheduling: Scheduling,
    settings: ClusterSettings,
    name_limit: int = NAME_LIMIT,
) -> dict[str, Any]:
    """Metadata of a child object: name, namespace, labels (incl. the Kueue queue and workload priority class),
    owner reference."""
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
    if scheduling.workloadPriorityClass:
        labels[PRIORITY_LABEL] = scheduling.workloadPriorityClass
    out: dict[str, Any] = {
        "name": child_name(owner["kind"], meta["name"], unit_key, attempt, name_limit, meta.get("uid", "")),
        "labels": labels,
        "annotations": {"ldm.dev/unit-key": unit_key},
    }
    if meta.get("namespace"):
        out["namespace"] = meta["namespace"]
    if meta.get("uid"):
        labels[LABEL_OWNER_UID] = meta["uid"]
        out["ownerReferences"] = [owner_reference(owner)]
    return out


def is_relative_path(uri: str) -> bool:
    """Whether `uri` is a relative local path (no scheme, not absolute): meaningless inside a pod."""
    return bool(uri) and "://" not in uri and not uri.startswith("/")


def effective_storage(storage: StorageRef, settings: ClusterSettings) -> StorageRef:
    """On a cluster, a spec that kept the local default store uses the chart's store instead."""
    if storage.uri == DEFAULT_STORE and settings.storage_uri:
        return StorageRef(
            uri=settings.storage_uri,
            endpoint=settings.s3_endpoint or None,
            region=settings.s3_region or None,
            secretName=settings.s3_secret or None,
        )
    return storage


def cluster_uri(uri: str, field: str, storage: StorageRef, settings: ClusterSettings) -> str:
    """A URI of a spec as a pod must see it: a relative path is rebased onto the chart's store.

    `./ldm-store/models/ldm` (under the local default store) becomes `<chart store>/models/ldm`, any other
    relative path `p` becomes `<chart store>/p`; a pod's own filesystem is thrown away with the pod, so
    without a chart store (`storage.uri` of the values) a relative path is an error naming `field`.
    """
    if not is_relative_path(uri):
        return uri
    if not settings.storage_uri:
        raise SpecError(
            f"{field}: {uri!r} is a relative local path, which on a cluster would land on the pod's "
            "throwaway filesystem; give an s3:// URI, or install the chart with storage.uri set"
        )
    path = posixpath.normpath(uri)
    default = posixpath.normpath(DEFAULT_STORE)
    if path == default or path.startswith(default + "/"):
        path = path[len(default) :].lstrip("/")
    if path.startswith(".."):
        raise SpecError(f"{field}: {uri!r} points outside the store")
    base = storage.uri if not is_relative_path(storage.uri) else settings.storage_uri
    return base.rstrip("/") + ("/" + path if path and path != "." else "")


def for_cluster(resource: R, settings: ClusterSettings) -> R:
    """The resource as a work unit receives it: storage resolved for the cluster, status dropped.

    A PretrainJob's `dataset` and `output` given as relative paths are rebased onto the chart's store
    (`cluster_uri`); anything that cannot be placed is a `SpecError` naming the field.
    """
    storage = effective_storage(resource.spec.storage, settings)
    update: dict[str, Any] = {"storage": storage}
    if isinstance(resource, PretrainJob):
        for field in ("dataset", "output"):
            value = getattr(resource.spec, field)
            if isinstance(value, str):
                update[field] = cluster_uri(value, f"spec.{field}", storage, settings)
    spec = resource.spec.model_copy(update=update)
    # model_copy keeps the class; mypy widens R to its bound across the attribute access
    return cast(R, resource.model_copy(update={"spec": spec, "status": type(resource.status)()}))


def storage_env(storage: StorageRef, settings: ClusterSettings) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(env, envFrom) giving a container the store's endpoint and, from a Secret, its credentials.

    The store's URI itself travels in the unit.
    """
    env: list[dict[str, Any]] = []
    if storage.endpoint:
        env += [{"name": "AWS_ENDPOINT_URL", "value": storage.endpoint}]
    if storage.region:
        env += [{"name": "AWS_DEFAULT_REGION", "value": storage.region}]
    secret = storage.secretName or settings.s3_secret
    env_from = [{"secretRef": {"name": secret}}] if secret else []
    return env, env_from


def container_security(read_only_root: bool, settings: ClusterSettings) -> dict[str, Any]:
    """Non-root, no privilege escalation, every capability dropped; the uid only when the chart sets one."""
    out: dict[str, Any] = {
        "runAsNonRoot": True,
        "allowPrivilegeEscalation": False,
        "readOnlyRootFilesystem": read_only_root,
        "capabilities": {"drop": ["ALL"]},
    }
    if settings.run_as_user is not None:
        out["runAsUser"] = settings.run_as_user
    return out


def _resources(scheduling: Scheduling, default: dict[str, Any]) -> dict[str, Any]:
    if scheduling.resources is not None:
        return scheduling.resources.model_dump(exclude_defaults=True) or default
    return default


def pod_spec(
    containers: list[dict[str, Any]],
    scheduling: Scheduling,
    settings: ClusterSettings,
    init_containers: list[dict[str, Any]] | None = None,
    restart_policy: str = "Never",
    extra_volumes: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """A pod spec with the cluster pass-throughs (node selector, tolerations, priority, pull secrets, the
    work units' ServiceAccount for IRSA / Workload Identity) and a bounded /tmp (an emptyDir with a sizeLimit: a
    pod that overfills it is evicted alone, not the node's other pods under disk pressure).

    No API token is mounted: cloud identity webhooks project their own token, and work units never call
    the Kubernetes API.
    """
    security: dict[str, Any] = {"runAsNonRoot": True, "seccompProfile": {"type": "RuntimeDefault"}}
    if settings.run_as_user is not None:
        security.update(runAsUser=settings.run_as_user, fsGroup=settings.run_as_user)
    spec: dict[str, Any] = {
        "restartPolicy": restart_policy,
        "automountServiceAccountToken": False,
        "enableServiceLinks": False,
        "securityContext": security,
        "containers": containers,
        "volumes": [{"name": "tmp", "emptyDir": {"sizeLimit": settings.tmp_size_limit}}, *(extra_volumes or [])],
    }
    if settings.service_account_name:
        spec["serviceAccountName"] = settings.service_account_name
    if init_containers:
        spec["initContainers"] = init_containers
    if scheduling.nodeSelector:
        spec["nodeSelector"] = dict(scheduling.nodeSelector)
    if scheduling.tolerations:
        spec["tolerations"] = [t.model_dump(exclude_none=True) for t in scheduling.tolerations]
    if scheduling.priorityClassName:
        spec["priorityClassName"] = scheduling.priorityClassName
    pull_secrets = list(dict.fromkeys([*settings.image_pull_secrets, *scheduling.imagePullSecrets]))
    if pull_secrets:
        spec["imagePullSecrets"] = [{"name": n} for n in pull_secrets]
    return spec


def library_image(library: EnvLibrary, settings: ClusterSettings) -> str:
    """The image hosting a library's env server: its own, or the one `ldmctl library build` makes for it in
    the chart's registry (`ldm_core.images.envlib_image_ref`: the tag is a digest of the spec)."""
    from ldm_core.images import envlib_image_ref

    return library.spec.image or envlib_image_ref(library, settings.envlib_registry)


def env_server_container(library: EnvLibrary, settings: ClusterSettings) -> dict[str, Any]:
    """The library's env server as a native sidecar (init container, restartPolicy Always).

    The trainer container starts once the sidecar's startup probe passes, and the Job completes when the trainer
    exits (Kubernetes ≥ 1.29 sidecar semantics). The protocol listens on 127.0.0.1 only: the trainer shares the
    pod's network namespace, and no other pod can reach it. The kubelet's tcpSocket probe connects to the pod IP,
    so it probes the health port, which listens on every pod address (IPv6 and IPv4) and speaks nothing.
    A request may make only the library's declared imports and wrappers (`ldm_core.images.server_declaration`).

    It runs third-party code: non-root, no token, read-only root unless the library's annotation
    `ldm.dev/read-only-root-filesystem: "false"` says it needs to write outside /tmp.
    """
    from ldm_core.images import server_declaration, server_listen_args

    port, health = settings.env_server_port, settings.env_server_health_port
    read_only = (
        settings.env_read_only_root
        and library.metadata.annotations.get(READ_ONLY_ROOT_ANNOTATION, "true").lower() != "false"
    )
    return {
        "name": "env-server",
        "image": library_image(library, settings),
        "imagePullPolicy": settings.image_pull_policy,
        "restartPolicy": "Always",
        # The image's entrypoint is the env server (ldm_core/envs/server.py); these are its arguments.
        "args": [*server_listen_args(port, health), *server_declaration(library)],
        "env": [{"name": "HOME", "value": "/tmp"}, {"name": "PYTHONUNBUFFERED", "value": "1"}],
        "ports": [{"name": "env-health", "containerPort": health, "protocol": "TCP"}],
        "startupProbe": {"tcpSocket": {"port": health}, "periodSeconds": 2, "failureThreshold": 150},
        "resources": _resources(library.spec.scheduling, settings.envlib_resources),
        "securityContext": container_security(read_only, settings),
        "volumeMounts": [{"name": "tmp", "mountPath": "/tmp"}],
    }


def trainer_container(
    command: list[str],
    resource: Resource,
    args: list[str],
    settings: ClusterSettings,
    image: str | None = None,
    name: str = "trainer",
    scheduling: Scheduling | None = None,
) -> dict[str, Any]:
    """The LDM container running `ldmctl <command…> <args…>` for `resource` (the unit in `args` carries everything
    the work needs; the container gets the store's endpoint and credentials); its resources from `scheduling`
    (default: the resource's own)."""
    env, env_from = storage_env(resource.spec.storage, settings)
    env += [
        {"name": "HOME", "value": "/tmp"},
        {"name": "MPLCONFIGDIR", "value": "/tmp/matplotlib"},
        {"name": "PYTHONUNBUFFERED", "value": "1"},
    ]
    container: dict[str, Any] = {
        "name": name,
        "image": image or settings.trainer_image,
        "imagePullPolicy": settings.image_pull_policy,
        "workingDir": APP_DIR,
        "command": [LDMCTL, *command],
        "args": args,
        "env": env,
        "resources": _resources(scheduling or resource.spec.scheduling, settings.trainer_resources),
        "securityContext": container_security(True, settings),
        "volumeMounts": [{"name": "tmp", "mountPath": "/tmp"}],
    }
    if env_from:
        container["envFrom"] = env_from
    return container


def unit_job(
    owner: dict[str, Any],
    resource: Resource,
    unit_key: str,
    attempt: int,
    kind: str,
    args: list[str],
    settings: ClusterSettings,
    library: EnvLibrary | None = None,
    scheduling: Scheduling | None = None,
) -> dict[str, Any]:
    """A batch/v1 Job for one work unit of `kind` (`ldmctl internal unit <kind> …`); with `library`, the
    library's env server rides along as sidecar. `scheduling`: its placement (default: the resource's).

    The Job itself never retries a failure of its code (backoffLimit 0): the operator retries with backoff
    as a new attempt, so every attempt and its failure reason stay visible. A pod lost to a disruption
    (node drain, preemption) is replaced without counting (podFailurePolicy); with `unit_deadline_s` the
    Job fails as DeadlineExceeded instead of running (or pending) forever.
    """
    resource = for_cluster(resource, settings)
    scheduling = scheduling or resource.spec.scheduling
    trainer = trainer_container(["internal", "unit", kind], resource, args, settings, scheduling=scheduling)
    sidecars = []
    meta = child_metadata(owner, unit_key, attempt, scheduling, settings)
    template_labels = {k: v for k, v in meta["labels"].items() if k not in KUEUE_LABELS}
    if library is not None:
        trainer["env"].append({"name": "LDM_ENV_SERVER", "value": f"tcp://127.0.0.1:{settings.env_server_port}"})
        sidecars.append(env_server_container(library, settings))
        template_labels[LABEL_ENV_SERVER] = "true"  # lets a NetworkPolicy close the server's port to other pods
    return batch_job(
        meta,
        template_labels,
        pod_spec([trainer], scheduling, settings, init_containers=sidecars),
        settings,
    )


def batch_job(
    meta: dict[str, Any], template_labels: dict[str, str], pod: dict[str, Any], settings: ClusterSettings
) -> dict[str, Any]:
    """A batch/v1 Job of one pod that the Job controller never retries for our code's failures (backoffLimit 0;
    the operator retries as a new attempt), only for disruptions (podFailurePolicy), ended by the deadline."""
    spec: dict[str, Any] = {"backoffLimit": 0, "podFailurePolicy": DISRUPTION_POLICY}
    if settings.unit_deadline_s:
        spec["activeDeadlineSeconds"] = settings.unit_deadline_s
    return {
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": meta,
        "spec": {**spec, "template": {"metadata": {"labels": template_labels}, "spec": pod}},
    }


def unit_manifest(
    owner: dict[str, Any], resource: Resource, unit: Any, attempt: int, settings: ClusterSettings
) -> dict[str, Any]:
    """The child that runs one planned unit (`ldm_core.pipeline.units.Unit`): for pretraining a Job on one node (no
    distributed-training controller needed), on more a TrainJob (or, with the `pytorchjob` backend, a PyTorchJob);
    else a Job running `ldmctl internal unit <kind> --unit <json>`, with the unit's library's env server as its
    sidecar."""
    if unit.kind == "pretrain":
        job = cast(PretrainJob, unit.parsed().job)  # as planned: e.g. its dataset chosen by the planner
        if job.spec.nodes == 1:
            return pretrain_job(owner, job, attempt, settings)
        return (pytorchjob if settings.pretrain_backend == PYTORCHJOB else trainjob)(owner, job, attempt, settings)
    lib_doc = unit.args.get("library")
    library = EnvLibrary.model_validate(lib_doc) if lib_doc else None
    scheduling = evaluation_scheduling(resource) if isinstance(resource, PretrainJob) else None
    return unit_job(owner, resource, unit.id, attempt, unit.kind, ["--unit", unit.arg()], settings, library, scheduling)


def evaluation_scheduling(job: PretrainJob) -> Scheduling:
    """Where a PretrainJob's evaluation and progress Jobs run: `spec.evaluation.scheduling`, else off the GPU pool —
    no node selector, toleration, priority or resources of the training job (they come from the chart: its CPU
    trainer resources and default queue), only its pull secrets. They use no GPU."""
    if job.spec.evaluation is not None and job.spec.evaluation.scheduling is not None:
        return job.spec.evaluation.scheduling
    return Scheduling(imagePullSecrets=job.spec.scheduling.imagePullSecrets)


def probe_job(owner: dict[str, Any], library: EnvLibrary, attempt: int, settings: ClusterSettings) -> dict[str, Any]:
    """The EnvLibrary's probe Job (the planner's probe unit) against the library's own env server in its image."""
    from ldm_core.pipeline.units import probe_unit

    library = for_cluster(library, settings)
    return unit_manifest(owner, library, probe_unit(library, library.spec.storage), attempt, settings)


def _training_container(job: PretrainJob, settings: ClusterSettings, name: str) -> dict[str, Any]:
    """The container every node of a distributed PretrainJob runs, on either backend: `torchrun --no-python ldmctl
    internal unit pretrain --unit <the pretrain unit>` (torchrun reads PET_NNODES, PET_NPROC_PER_NODE, PET_NODE_RANK,
    PET_MASTER_* that the training controller sets; each process runs ldmctl itself), GPUs per node as requests =
    limits. The entry point and its failure records are those of every unit (rank 0 holds the unit's lease)."""
    spec = job.spec
    resources = {k: dict(v) for k, v in _resources(spec.scheduling, settings.pretrain_resources).items()}
    if spec.gpusPerNode:
        for part in ("requests", "limits"):
            resources.setdefault(part, {})["nvidia.com/gpu"] = str(spec.gpusPerNode)
    container = trainer_container(
        ["internal", "unit", "pretrain"],
        job,
        ["--unit", pretrain_unit(job).arg()],
        settings,
        image=spec.image or settings.pretrain_image,
        name=name,
    )
    container["command"] = ["torchrun", "--no-python", *container["command"]]
    container["resources"] = resources
    container["env"] += [{"name": k, "value": v} for k, v in NCCL_ENV]
    # Rank 0 only saves the `evaluateEvery` snapshots: each is evaluated by its own Job, which the planner plans
    # (ldm_core.pipeline.machine), and not inside this GPU pod.
    container["env"].append({"name": SNAPSHOTS_ONLY_ENV, "value": "1"})
    cache_mib, on_node = _cache_size(job, settings)
    mount = spec.cacheDir or CACHE_DIR
    container["volumeMounts"] += [
        {"name": "dshm", "mountPath": "/dev/shm"},
        {"name": "shard-cache", "mountPath": mount},
    ]
    if not spec.cacheDir:
        container["env"].append({"name": CACHE_ENV, "value": CACHE_DIR})
    # the node disk its emptyDirs may fill (cache + /tmp): the scheduler places the pod where that disk is free
    disk = _mebibytes(settings.tmp_size_limit) + (cache_mib if on_node else 0)
    resources.setdefault("requests", {}).setdefault("ephemeral-storage", f"{disk}Mi")
    return container


def _mebibytes(quantity: str) -> int:
    """A Kubernetes binary quantity (…Ki/Mi/Gi/Ti) in MiB, rounded up."""
    units = {"Ki": 2**-10, "Mi": 1, "Gi": 2**10, "Ti": 2**20}
    for suffix, factor in units.items():
        if quantity.endswith(suffix):
            return math.ceil(float(quantity[: -len(suffix)]) * factor)
    raise SpecError(f"{quantity!r}: give a binary quantity (Ki, Mi, Gi or Ti)")


def _cache_size(job: PretrainJob, settings: ClusterSettings) -> tuple[int, bool]:
    """(the shard cache's size in MiB, whether it is an emptyDir on the node's disk)."""
    return math.ceil(job.spec.cacheGB * 1024), not settings.pretrain_cache_volume


def training_volumes(job: PretrainJob, settings: ClusterSettings) -> list[dict[str, Any]]:
    """The volumes of a training pod (`_training_container` mounts them), every one bounded: a memory-backed
    /dev/shm with a sizeLimit, and the shard cache (`spec.cacheGB`) at `spec.cacheDir` (default /cache, as
    LDM_CACHE_DIR) — the chart's `pretrain.cacheVolume` (a PVC, or a generic ephemeral volume of a local-SSD
    StorageClass), else an emptyDir with a sizeLimit of the cache's size. A pod past a sizeLimit is evicted alone,
    not the node's other pods under disk pressure."""
    cache_mib, on_node = _cache_size(job, settings)
    cache = {"emptyDir": {"sizeLimit": f"{cache_mib}Mi"}} if on_node else copy.deepcopy(settings.pretrain_cache_volume)
    return [
        {"name": "dshm", "emptyDir": {"medium": "Memory", "sizeLimit": settings.shm_size_limit}},
        {"name": "shard-cache", **cache},
    ]


def pretrain_job(owner: dict[str, Any], job: PretrainJob, attempt: int, settings: ClusterSettings) -> dict[str, Any]:
    """A single-node PretrainJob as a batch/v1 Job: torchrun standalone (its own rendezvous on the pod, one process
    per GPU, one on a CPU), so one node needs no distributed-training controller. Failures as every unit's: the
    operator retries as a new attempt, which resumes from the last checkpoint in `spec.output`."""
    job = for_cluster(job, settings)
    spec = job.spec
    container = _training_container(job, settings, "trainer")
    container["env"] += [
        {"name": "PET_STANDALONE", "value": "1"},
        {"name": "PET_NNODES", "value": "1"},
        {"name": "PET_NPROC_PER_NODE", "value": str(spec.gpusPerNode or 1)},
    ]
    meta = child_metadata(owner, "pretrain", attempt, spec.scheduling, settings)
    template_labels = {k: v for k, v in meta["labels"].items() if k not in KUEUE_LABELS}
    pod = pod_spec([container], spec.scheduling, settings, extra_volumes=training_volumes(job, settings))
    return batch_job(meta, template_labels, pod, settings)


def pytorchjob(owner: dict[str, Any], job: PretrainJob, attempt: int, settings: ClusterSettings) -> dict[str, Any]:
    """A Kubeflow PyTorchJob (kubeflow.org/v1): Master ×1 + Worker ×(nodes−1), torchrun, GPUs per node.

    Failure handling is whole-job: replicas never restart on their own (restartPolicy Never, backoffLimit 0;
    a lone restarted rank would wait in NCCL for peers that are gone), the training operator deletes the
    remaining running pods when the job ends (cleanPodPolicy Running: a failed attempt frees its GPUs before
    the next one needs them), and the LDM operator starts the next attempt, which resumes from the last
    checkpoint in `spec.output`.
    """
    job = for_cluster(job, settings)
    spec = job.spec
    container = _training_container(job, settings, "pytorch")  # the training operator requires this name
    container["ports"] = [{"name": "pytorchjob-port", "containerPort": 23456, "protocol": "TCP"}]
    meta = child_metadata(owner, "pretrain", attempt, spec.scheduling, settings, DISTRIBUTED_NAME_LIMIT)
    template_labels = {k: v for k, v in meta["labels"].items() if k not in KUEUE_LABELS}
    template_labels[LABEL_DISTRIBUTED] = "true"

    def replica(count: int) -> dict[str, Any]:
        # Each replica its own copy: no object shared between the two (nor YAML aliases when printed).
        return copy.deepcopy(
            {
                "replicas": count,
                "restartPolicy": "Never",
                "template": {
                    "metadata": {"labels": template_labels},
                    "spec": pod_spec(
                        [container],
                        spec.scheduling,
                        settings,
                        restart_policy="Never",
                        extra_volumes=training_volumes(job, settings),
                    ),
                },
            }
        )

    run_policy: dict[str, Any] = {"backoffLimit": 0, "cleanPodPolicy": "Running"}
    if settings.pretrain_deadline_s:  # the attempt fails as DeadlineExceeded instead of running (or pending) forever
        run_policy["activeDeadlineSeconds"] = settings.pretrain_deadline_s
    replicas = {"Master": replica(1)}
    if spec.nodes > 1:
        replicas["Worker"] = replica(spec.nodes - 1)
    return {
        "apiVersion": "kubeflow.org/v1",
        "kind": "PyTorchJob",
        "metadata": meta,
        "spec": {
            "nprocPerNode": str(spec.gpusPerNode) if spec.gpusPerNode else "1",
            "pytorchReplicaSpecs": replicas,
            "runPolicy": run_policy,
        },
    }


def trainjob(owner: dict[str, Any], job: PretrainJob, attempt: int, settings: ClusterSettings) -> dict[str, Any]:
    """A Kubeflow Trainer v2 TrainJob (trainer.kubeflow.org/v1alpha1) on the `torch-distributed`
    ClusterTrainingRuntime: `trainer.numNodes` nodes × `numProcPerNode` processes (the GPUs per node, 1 on CPU),
    the same container, volumes and environment as the PyTorchJob backend.

    A TrainJob sets only the trainer's image, command, args, env and resources and, through `podSpecOverrides`,
    volumes, mounts, node selector, tolerations and ServiceAccount; the rest of the pod comes from the runtime's
    template — so the whole-job failure handling (restartPolicy Never, backoffLimit 0, disruptions ignored) and
    the restricted securityContext are the runtime's (docs/kubernetes.md, infra/cluster/controllers/runtime). The
    storage Secret's keys are single `secretKeyRef` variables: a TrainJob has no `envFrom`.
    """
    job = for_cluster(job, settings)
    spec = job.spec
    container = _training_container(job, settings, TRAINJOB_NODE)
    meta = child_metadata(owner, "pretrain", attempt, spec.scheduling, settings, DISTRIBUTED_NAME_LIMIT)
    env = list(container["env"])
    for source in container.get("envFrom", []):
        secret = source["secretRef"]["name"]
        env += [
            {"name": key, "valueFrom": {"secretKeyRef": {"name": secret, "key": key}}}
            for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")
        ]
    pod = pod_spec([container], spec.scheduling, settings, extra_volumes=training_volumes(job, settings))
    override: dict[str, Any] = {
        "targetJobs": [{"name": TRAINJOB_NODE}],
        "volumes": pod["volumes"],
        "containers": [{"name": TRAINJOB_NODE, "volumeMounts": container["volumeMounts"]}],
    }
    for key in ("serviceAccountName", "nodeSelector", "tolerations"):
        if key in pod:
            override[key] = pod[key]
    return {
        "apiVersion": "trainer.kubeflow.org/v1alpha1",
        "kind": "TrainJob",
        "metadata": meta,
        "spec": {
            "runtimeRef": {
                "name": TRAINJOB_RUNTIME,
                "apiGroup": "trainer.kubeflow.org",
                "kind": "ClusterTrainingRuntime",
            },
            "trainer": {
                "image": container["image"],
                "command": container["command"],
                "args": container["args"],
                "env": env,
                "numNodes": spec.nodes,
                "numProcPerNode": spec.gpusPerNode or 1,
                "resourcesPerNode": container["resources"],
            },
            "podSpecOverrides": [override],
        },
    }


def owned_resource(owner: dict[str, Any], resource: Resource) -> dict[str, Any]:
    """A custom resource (e.g. a planned RefPolicyRun) as a child of `owner`, same namespace, named by
    `child_resource_name` (the planner's name is kept in the `ldm.dev/planned-name` annotation)."""
    doc = resource.model_dump(mode="json", exclude_none=True, exclude={"status"})
    meta = doc["metadata"]
    meta.setdefault("annotations", {})["ldm.dev/planned-name"] = meta["name"]
    meta["name"] = child_resource_name(owner, meta["name"])
    if owner["metadata"].get("namespace"):
        meta["namespace"] = owner["metadata"]["namespace"]
    meta.setdefault("labels", {}).update(
        {
            "app.kubernetes.io/managed-by": MANAGED_BY,
            LABEL_KIND: owner["kind"],
            LABEL_OWNER: dns_slug(owner["metadata"]["name"], 63),
        }
    )
    if owner["metadata"].get("uid"):
        meta["labels"][LABEL_OWNER_UID] = owner["metadata"]["uid"]
        meta["ownerReferences"] = [owner_reference(owner)]
    doc["apiVersion"] = GROUP_VERSION
    return doc
