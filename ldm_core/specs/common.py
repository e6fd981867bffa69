"""Pieces shared by every LDM custom resource: metadata, status, storage and scheduling blocks."""

from __future__ import annotations

from typing import Literal, cast

from pydantic import BaseModel, ConfigDict, Field

from ldm_core.specs.fields import DnsLabel, StoreUri

API_GROUP = "ldm.dev"
API_VERSION = "v1alpha1"
# The type of every kind's `apiVersion` field (a type checker cannot read a Literal from an f-string).
GroupVersion = Literal["ldm.dev/v1alpha1"]
GROUP_VERSION = cast(GroupVersion, f"{API_GROUP}/{API_VERSION}")

Phase = Literal["Pending", "Running", "Succeeded", "Failed"]


class Strict(BaseModel):
    """Base model that rejects unknown fields, so a typo in a spec is an error naming the field."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class Metadata(BaseModel):
    """Kubernetes object metadata; only `name` is required, the rest passes through."""

    model_config = ConfigDict(extra="allow")

    name: DnsLabel
    namespace: str | None = None
    labels: dict[str, str] = Field(default_factory=dict)
    annotations: dict[str, str] = Field(default_factory=dict)


class Condition(BaseModel):
    """One Kubernetes-style status condition."""

    model_config = ConfigDict(extra="allow")

    type: str
    status: Literal["True", "False", "Unknown"]
    reason: str = ""
    message: str = ""
    lastTransitionTime: str | None = None


class Status(BaseModel):
    """Observed state; written by the executors, never by users."""

    model_config = ConfigDict(extra="allow")

    phase: Phase = "Pending"
    progress: str | None = None
    conditions: list[Condition] = Field(default_factory=list)


class StorageRef(Strict):
    """Where results live: a local directory (`file://…` or a plain path) or `s3://bucket/prefix`.

    S3 credentials come from the usual AWS variables, or on Kubernetes from the Secret named here.
    """

    uri: StoreUri = "./ldm-store"
    endpoint: str | None = None
    region: str | None = None
    secretName: str | None = None


class Toleration(BaseModel):
    """A Kubernetes toleration, passed through unchanged."""

    model_config = ConfigDict(extra="allow")

    key: str | None = None
    operator: Literal["Exists", "Equal"] | None = None
    value: str | None = None
    effect: Literal["NoSchedule", "PreferNoSchedule", "NoExecute"] | None = None


class Resources(Strict):
    """Container resource requests and limits (Kubernetes quantities)."""

    requests: dict[str, str] = Field(default_factory=dict)
    limits: dict[str, str] = Field(default_factory=dict)


class Scheduling(Strict):
    """Cluster conventions passed through to the Pods a resource creates (ignored by the local executor)."""

    queueName: str | None = Field(default=None, description="Kueue queue (kueue.x-k8s.io/queue-name)")
    nodeSelector: dict[str, str] = Field(default_factory=dict)
    tolerations: list[Toleration] = Field(default_factory=list)
    priorityClassName: str | None = None
    workloadPriorityClass: str | None = Field(
        default=None,
        description="Kueue WorkloadPriorityClass of the workload (label kueue.x-k8s.io/priority-class): its order "
        "in the queue and its preemption, apart from the pods' priorityClassName",
    )
    imagePullSecrets: list[str] = Field(default_factory=list)
    resources: Resources | None = None
