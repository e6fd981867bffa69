"""One reconcile pass per custom resource: observe, ask the planner, translate its actions into API calls.

The planner (`ldm_core.pipeline.machine.step`) decides what happens next from the resource, storage and the
state of its children; this module only translates: RunUnit → a Job (a PyTorchJob for pretraining) with the
unit as its `--unit` argument, WriteJSON → a write to storage, CreateResource → an owned child resource.
Every pass is level-based and idempotent (deterministic child names, storage as the record of what is done),
so the operator can restart at any moment, and a finished unit whose Job was deleted is not run again.

A 4xx answer of the API server to a create (a webhook or quota rejection, an invalid object) is deterministic:
the resource becomes Failed with the server's reason instead of retrying forever. Other API errors propagate
and Kopf retries the pass with its backoff.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import kubernetes

from ldm_core.errors import PermanentError
from ldm_core.kube import manifests
from ldm_core.kube.lifecycle import attempt_of, child_state, phase_conditions, queued
from ldm_core.kube.settings import ClusterSettings
from ldm_core.leases import clear_dead
from ldm_core.pipeline import machine
from ldm_core.pipeline.units import Unit, store_of
from ldm_core.specs import PretrainJob, SpecError, parse_document
from ldm_core.storage import StorageError
from ldm_operator import kube, planning

EventFn = Callable[[str, str, str], None]  # (type, reason, message)
PLANNED_NAME = "ldm.dev/planned-name"
# Units started per pass in events mode: bounds the manifests and API answers one pass holds (a sweep of 10,000
# trials); a pass that created children is followed at once by another (watch.reconcile): the next ones.
LAUNCH_PER_PASS = 500


@dataclass
class Outcome:
    """What a pass concluded: the phase, a progress string, a condition reason/message and extra status."""

    phase: str
    progress: str = ""
    reason: str = ""
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


class Lookup(Protocol):
    """Where a pass finds a resource's children and the resources it refers to: the watch indexes
    (`ldm_operator.watch`) or the API itself (`kube.API`, poll mode)."""

    def children(self, kind: str, owner: dict[str, Any]) -> list[dict[str, Any]]:
        """Objects of `kind` whose controller owner is `owner`."""

    def get(self, kind: str, namespace: str, name: str) -> dict[str, Any] | None:
        """One LDM resource by name, or None."""


def status_of(body: dict[str, Any], outcome: Outcome) -> dict[str, Any]:
    """The status fields a pass writes for `outcome` (conditions keep their lastTransitionTime unless they flip)."""
    status = body.get("status") or {}
    out: dict[str, Any] = {"phase": outcome.phase}
    if body["metadata"].get("generation") is not None:
        out["observedGeneration"] = body["metadata"]["generation"]
    out["progress"] = outcome.progress
    out["conditions"] = phase_conditions(
        list(status.get("conditions") or []), outcome.phase, outcome.reason, outcome.message
    )
    # Pending has no condition of its own: what it waits for (LibraryNotFound, a sweep) is `status.waiting`, removed
    # (a merge patch's null) once it waits no more
    waiting = {"reason": outcome.reason, "message": outcome.message}
    out["waiting"] = waiting if outcome.phase == "Pending" and outcome.reason else None
    if out["waiting"] is None and "waiting" not in status:
        del out["waiting"]
    out.update(outcome.extra)
    return out


STORAGE_ERROR = "StorageError"
EVENT_NAMES = 5  # children named in one pass's summary Event


def storage_outcome(body: dict[str, Any], exc: Exception) -> Outcome:
    """A pass that could not read or write the resource's store: its phase as it was (a passing outage is not a
    verdict), with reason StorageError and what failed, so that `kubectl get`/`describe` show it (the pass is
    retried, `watch.next_wake_s`). The operator reaches every store with its own credentials (the chart's
    `storage.secretName`), not the resource's `spec.storage.secretName`, which only its units' pods get."""
    phase = (body.get("status") or {}).get("phase") or "Pending"
    phase = "Pending" if phase in machine.TERMINAL else phase
    return Outcome(
        phase,
        (body.get("status") or {}).get("progress", ""),
        STORAGE_ERROR,
        f"the operator's storage access failed: {exc}",
    )


class Rejected(PermanentError):
    """The API server refused to create a child (4xx other than 409): deterministic."""


def _parse(body: dict[str, Any]) -> Any:
    return parse_document(body, f"{body['kind']}/{body['metadata']['name']}")


def _related(
    body: dict[str, Any],
    resource: Any,
    lookup: Lookup,
) -> tuple[dict[tuple[str, str], str], dict[tuple[str, str], Any]]:
    """(kind, planned name) → phase, and → the resource, of what the planner looks at besides `resource`: the
    owner's RefPolicyRuns, and the CandidateSweeps a PretrainJob curates."""
    out: dict[tuple[str, str], str] = {}
    found: dict[tuple[str, str], Any] = {}
    if body["kind"] == "CandidateSweep":
        for run in lookup.children("RefPolicyRun", body):
            meta = run["metadata"]
            name = (meta.get("annotations") or {}).get(PLANNED_NAME, meta["name"])
            out[("RefPolicyRun", name)] = (run.get("status") or {}).get("phase") or "Pending"
    if isinstance(resource, PretrainJob):
        for name in resource.spec.sweeps:
            sweep = lookup.get("CandidateSweep", body["metadata"]["namespace"], name)
            if sweep is not None:
                out[("CandidateSweep", name)] = (sweep.get("status") or {}).get("phase") or "Pending"
                found[("CandidateSweep", name)] = _parse(sweep)
    return out, found


def _create(obj: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    try:
        return kube.create(obj)
    except kubernetes.client.ApiException as exc:
        if 400 <= (exc.status or 0) < 500 and exc.status not in (409, 429):
            raise Rejected(
                f"the API server rejected {obj['kind']} {obj['metadata'].get('name')}: "
                f"{exc.status} {exc.reason}: {(exc.body or '')[:300]}"
            ) from None
        raise


def _unit_manifest(
    body: dict[str, Any], resource: Any, unit: Unit, attempt: int, settings: ClusterSettings
) -> dict[str, Any]:
    return manifests.unit_manifest(body, resource, unit, attempt, settings)


def run_pass(
    body: dict[str, Any],
    settings: ClusterSettings,
    event: EventFn,
    lookup: Lookup = kube.API,
    created: Callable[[dict[str, Any], bool], None] = lambda obj, new: None,
) -> Outcome:
    """Reconcile once: observe (through `lookup`), step the planner, apply its actions (`created(obj, new)` is
    told of every child a create left existing, and whether this create made it), return the status to write."""
    try:
        resource = manifests.for_cluster(_parse(body), settings)
        namespace = body["metadata"]["namespace"]
        training: list[dict[str, Any]] = []
        if isinstance(resource, PretrainJob):
            settings = settings.model_copy(update={"pretrain_backend": kube.pretrain_backend(settings)})
            training = lookup.children(manifests.BACKEND_KINDS[settings.pretrain_backend], body)
        children = lookup.children("Job", body) + training
        states = planning.UnitStates(children, settings, kube.disrupted)
        phases, related = _related(body, resource, lookup)
        obs = machine.Observed(
            open_store=store_of,
            library=lambda name: planning.resolve_library(name, lookup.get("EnvLibrary", namespace, name)),
            units=states,
            phases=phases,
            resources=related,
            default_parallelism=settings.default_parallelism or None,
            # poll mode (the bench's baseline, the previous design) waits a tick between passes: no bound there
            launch_per_step=LAUNCH_PER_PASS if settings.operator_mode == "events" else None,
            status=body.get("status") or {},
        )
        step = machine.step(resource, obs)
        chosen = step.status.get("dataset") if isinstance(resource, PretrainJob) else None
        if chosen and resource.spec.dataset is None and chosen != obs.status.get("dataset"):
            event("Normal", "DatasetResolved", f"spec.dataset unset: the newest curated dataset in the store, {chosen}")
        made: list[str] = []  # "<kind> <name> for unit <id>" of this pass: one summary Event, not one per child
        for action in step.actions:
            if isinstance(action, machine.WriteJSON):
                store_of(action.storage).put_json(action.key, action.value)
            elif isinstance(action, machine.CreateResource):
                created(*_create(manifests.owned_resource(body, action.resource)))
            elif isinstance(action, machine.RunUnit):
                decision = states.decision(action.unit.id)
                attempt = 0 if decision is None else decision.attempt
                obj, new = _create(_unit_manifest(body, resource, action.unit, attempt, settings))
                created(obj, new)
                if new and attempt:
                    event(
                        "Warning", "Retrying", f"unit {action.unit.id}: attempt {attempt + 1} after {decision.reason}"
                    )
                elif new:
                    made.append(f"{obj['kind']} {obj['metadata']['name']} for unit {action.unit.id}")
        if made:
            more = f" (and {len(made) - EVENT_NAMES} more)" if len(made) > EVENT_NAMES else ""
            event("Normal", "Created", f"{len(made)} created: " + "; ".join(made[:EVENT_NAMES]) + more)
    except SpecError as exc:
        return Outcome("Failed", "", "InvalidSpec", str(exc))
    except Rejected as exc:
        return Outcome("Failed", "", "Rejected", str(exc))
    except StorageError as exc:
        return storage_outcome(body, exc)
    if step.phase == "Succeeded" and (body.get("status") or {}).get("phase") != "Succeeded":
        try:  # the dead leases of its done units (a worker killed with -9), which no later pass visits
            clear_dead(store_of(resource.spec.storage))
        except StorageError as exc:
            event("Warning", "LeasesNotCleared", f"dead leases of done units stay: {exc}")
    extra = dict(step.status)
    if isinstance(resource, PretrainJob):
        extra["backend"] = settings.pretrain_backend
        if training:
            latest = max(training, key=attempt_of)
            extra["trainingJob"] = latest["metadata"]["name"]
            observed = latest.get("status") or {}
            extra["replicaStatuses"] = observed.get("replicaStatuses") or {
                js["name"]: {k: v for k, v in js.items() if k != "name"} for js in observed.get("jobsStatus") or []
            }
        try:
            extra.update(planning.training_progress(resource))
        except StorageError as exc:
            return storage_outcome(body, exc)
        step.progress = f"step {extra.get('step', 0)}/{resource.spec.steps}" + (
            f", {step.progress}" if step.progress and "pretrain" not in step.progress else ""
        )
    if step.phase == "Running":  # a unit whose pod cannot start (ImagePullBackOff, Unschedulable) says so
        stuck_reason, stuck_message = kube.stuck(children, settings.stuck_after_s)
        if stuck_reason:
            step.reason, step.message = stuck_reason, f"{step.message}; {stuck_message}"
        held = [c for c in children if queued(c) and child_state(c) not in ("Succeeded", "Failed")]
        if held and not stuck_reason:  # waiting for admission (Kueue), by design: reported, never stuck
            names = ", ".join(sorted(c["metadata"]["name"] for c in held)[:3])
            step.reason, step.message = "Queued", f"{step.message}; {len(held)} waiting for admission: {names}"
    return Outcome(step.phase, step.progress, step.reason, step.message, extra)
