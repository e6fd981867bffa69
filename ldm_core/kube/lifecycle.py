"""Pure decisions about children: what state a Job/TrainJob/PyTorchJob is in, whether to create, wait, retry or fail.

A unit's attempts are its children carrying the same unit label; attempt n+1 is created only after
attempt n failed and its backoff (`backoff_s · 2^(n)`) has elapsed, up to `max_retries` retries.
"""

from __future__ import annotations

import datetime as dt
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from ldm_core.kube.manifests import LABEL_ATTEMPT

ChildState = Literal["Pending", "Running", "Succeeded", "Failed"]


def _true_conditions(obj: dict[str, Any]) -> dict[str, dict[str, Any]]:
    conds = (obj.get("status") or {}).get("conditions") or []
    return {c.get("type", ""): c for c in conds if c.get("status") == "True"}


def child_state(obj: dict[str, Any]) -> ChildState:
    """The phase of a batch/v1 Job, a Kubeflow TrainJob or PyTorchJob from its status (conditions; a TrainJob's
    `jobsStatus`: active pods in one of its jobs)."""
    conds = _true_conditions(obj)
    if "Complete" in conds or "Succeeded" in conds:
        return "Succeeded"
    if "Failed" in conds:
        return "Failed"
    status = obj.get("status") or {}
    if status.get("active") or "Running" in conds or "Restarting" in conds:
        return "Running"
    if any(js.get("active") for js in status.get("jobsStatus") or []):
        return "Running"
    return "Pending"


def failure_reason(obj: dict[str, Any]) -> str:
    """`reason: message` of a failed child's Failed condition."""
    cond = _true_conditions(obj).get("Failed", {})
    reason, message = cond.get("reason", "Failed"), cond.get("message", "")
    return f"{reason}: {message}" if message else reason


@functools.lru_cache(maxsize=4096)  # children made together share their timestamps; passes read them again and again
def timestamp(raw: str) -> dt.datetime:
    """An RFC 3339 timestamp as the API server writes it ('…Z' or '…+00:00') → an aware datetime."""
    return dt.datetime.fromisoformat(raw.replace("Z", "+00:00"))


def _time(obj: dict[str, Any]) -> dt.datetime | None:
    cond = _true_conditions(obj).get("Failed", {})
    raw = cond.get("lastTransitionTime") or (obj.get("status") or {}).get("completionTime")
    return timestamp(raw) if raw else None


def pod_disrupted(pod: dict[str, Any]) -> bool:
    """Whether a pod was lost to a disruption (node drain, eviction, preemption): condition DisruptionTarget.

    A Job's own podFailurePolicy ignores such pods; a training job's controller has no such policy and fails the
    job as a whole, so the operator looks at a failed training job's pods (`ldm_operator.kube.disrupted`) and
    `decide` does not count that attempt against max_retries."""
    return "DisruptionTarget" in _true_conditions(pod)


def attempt_of(obj: dict[str, Any]) -> int:
    """The attempt number recorded in a child's labels."""
    return int(obj.get("metadata", {}).get("labels", {}).get(LABEL_ATTEMPT, "0"))


@dataclass(frozen=True)
class Decision:
    """What to do about one unit: create `attempt`, wait, or report the unit done / failed (with `reason`)."""

    action: Literal["create", "wait", "succeeded", "failed"]
    attempt: int = 0
    reason: str = ""
    state: ChildState = "Pending"
    retry_in_s: float | None = None  # a failed attempt's backoff left before its retry (0.0: due now)


def decide(
    attempts: list[dict[str, Any]],
    max_retries: int,
    backoff_s: float,
    now: dt.datetime | None = None,
    disrupted: Callable[[dict[str, Any]], bool] = lambda attempt: False,
) -> Decision:
    """Decide the next step of a unit from its existing attempts (any order).

    Failed attempts that were `disrupted` (a pod evicted or preempted: `pod_disrupted`) do not count against
    `max_retries`; the next attempt follows such an attempt without a backoff (nothing of ours failed)."""
    if not attempts:
        return Decision("create", 0)
    latest = max(attempts, key=attempt_of)
    n = attempt_of(latest)
    state = child_state(latest)
    if state == "Succeeded":
        return Decision("succeeded", n, state=state)
    if state != "Failed":
        return Decision("wait", n, state=state)
    reason = failure_reason(latest)
    if disrupted(latest):
        return Decision("create", n + 1, f"disrupted (not counted): {reason}", state="Running", retry_in_s=0.0)
    failures = sum(1 for a in attempts if child_state(a) == "Failed" and not disrupted(a))
    if failures > max_retries:
        return Decision("failed", n, f"failed {failures} times; last: {reason}", state=state)
    failed_at = _time(latest)
    now = now or dt.datetime.now(dt.UTC)
    left = None if failed_at is None else backoff_s * 2 ** (failures - 1) - (now - failed_at).total_seconds()
    if left is not None and left > 0:
        return Decision("wait", n, f"retrying after backoff; last: {reason}", state="Running", retry_in_s=left)
    return Decision("create", n + 1, reason, state="Running", retry_in_s=None if left is None else 0.0)


def retry_due_s(
    attempts: list[dict[str, Any]], max_retries: int, backoff_s: float, now: dt.datetime | None = None
) -> float | None:
    """Seconds until `decide` turns a unit's backoff wait into a retry (None when it is not waiting one out)."""
    return decide(attempts, max_retries, backoff_s, now).retry_in_s


def set_condition(
    conditions: list[dict[str, Any]],
    type_: str,
    status: bool,
    reason: str = "",
    message: str = "",
    now: str | None = None,
) -> list[dict[str, Any]]:
    """Return `conditions` with `type_` set; lastTransitionTime changes only when the status flips."""
    now = now or dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    value = "True" if status else "False"
    out, found = [], False
    for cond in conditions:
        if cond.get("type") == type_:
            found = True
            changed = cond.get("status") != value
            cond = {
                **cond,
                "status": value,
                "reason": reason,
                "message": message,
                "lastTransitionTime": now if changed else cond.get("lastTransitionTime", now),
            }
        out.append(cond)
    if not found:
        out.append({"type": type_, "status": value, "reason": reason, "message": message, "lastTransitionTime": now})
    return out


PHASE_CONDITIONS = ("Running", "Succeeded", "Failed")


def phase_conditions(
    conditions: list[dict[str, Any]], phase: str, reason: str, message: str = ""
) -> list[dict[str, Any]]:
    """Conditions for a phase: the phase's own condition True (with reason), the other phase conditions False."""
    for type_ in PHASE_CONDITIONS:
        active = type_ == phase
        conditions = set_condition(conditions, type_, active, reason if active else "", message if active else "")
    return conditions


# Waiting reasons of a container that will not fix themselves (the kubelet keeps retrying, the pod stays Pending
# or not ready): shown in the parent's status instead of a bare "Pending".
STUCK_REASONS = frozenset(
    {
        "ImagePullBackOff",
        "ErrImagePull",
        "InvalidImageName",
        "ErrImageNeverPull",
        "CreateContainerConfigError",
        "CreateContainerError",
        "RunContainerError",
        "CrashLoopBackOff",
    }
)


def queued(obj: dict[str, Any]) -> bool:
    """Whether a child waits in a Kueue queue: suspended (`spec.suspend` of a Job or TrainJob,
    `spec.runPolicy.suspend` of a PyTorchJob), or with a `Suspended` condition True or `QuotaReserved` False (its
    workload not admitted yet). Waiting by design: not stuck, and its pods are not looked at."""
    spec = obj.get("spec") or {}
    if spec.get("suspend") or (spec.get("runPolicy") or {}).get("suspend"):
        return True
    conditions = {c.get("type"): c.get("status") for c in (obj.get("status") or {}).get("conditions") or []}
    return conditions.get("Suspended") == "True" or conditions.get("QuotaReserved") == "False"


def waiting_unready(obj: dict[str, Any], grace_s: float = 0.0, now: dt.datetime | None = None) -> bool:
    """Whether a child may be stuck before its work starts: Pending, or a Job with active but no ready pods, for
    at least `grace_s` since it was created. A child `queued` by Kueue is waiting by design, not stuck."""
    if queued(obj):
        return False
    created = (obj.get("metadata") or {}).get("creationTimestamp")
    if grace_s and created:
        now = now or dt.datetime.now(dt.UTC)
        if (now - timestamp(created)).total_seconds() < grace_s:
            return False
    state = child_state(obj)
    status = obj.get("status") or {}
    return state == "Pending" or (obj.get("kind") == "Job" and state == "Running" and not status.get("ready"))


def pod_problem(pod: dict[str, Any]) -> tuple[str, str]:
    """(reason, message) of why a pod cannot make progress, or ("", "") when nothing is wrong.

    Reads the pod's status as the kubelet and the scheduler write it: a container (init/sidecar ones first)
    waiting with one of `STUCK_REASONS` (ImagePullBackOff: the image does not exist or cannot be pulled), or the
    PodScheduled condition False with reason Unschedulable.
    """
    status = pod.get("status") or {}
    for cs in [*(status.get("initContainerStatuses") or []), *(status.get("containerStatuses") or [])]:
        waiting = (cs.get("state") or {}).get("waiting") or {}
        reason = waiting.get("reason", "")
        if reason in STUCK_REASONS:
            message = waiting.get("message", "")
            return reason, f"container {cs.get('name', '?')}" + (f": {message}" if message else "")
    for cond in status.get("conditions") or []:
        if (
            cond.get("type") == "PodScheduled"
            and cond.get("status") == "False"
            and cond.get("reason") == "Unschedulable"
        ):
            return "Unschedulable", cond.get("message", "")
    return "", ""
