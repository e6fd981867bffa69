"""The event-driven operator (`LDM_OPERATOR_MODE=events`, the default): watches feed indexes, events trigger passes.

Kopf watches the LDM kinds and the children the operator creates (Jobs, TrainJobs and PyTorchJobs carrying the
`ldm.dev/owner-uid` label; RefPolicyRuns are an LDM kind and watched anyway). Each event updates the
`registry` and marks the resources it concerns dirty in the `dispatcher`:

- an LDM resource that is new or whose `spec` changed (a status-only change, our own status patch included,
  triggers nothing: the operator would otherwise chase its own writes);
- the owner of a child that changed (a Job finished, a PyTorchJob's replicas moved, a RefPolicyRun's phase);
- the PretrainJobs that curate a CandidateSweep whose phase changed, the resources naming an EnvLibrary whose
  spec changed.

A pass reads its children and the resources it refers to from the registry (no LIST, no GET), steps the planner,
creates what it plans, and writes status only when the status would change, through the status subresource.
It asks for a delayed wake-up when time alone changes something: a retry's backoff running out, a child unready
past the stuck grace period (its pods are then looked at), a running PretrainJob's progress in storage, and a
slow resync of every unfinished resource (`operator_resync_s`) as a safety net. Event handlers, unlike Kopf's
timers, put no finalizer on the resources.

Rules of the API server and the garbage collector this module keeps (issue 31):

- no pass before every watch has listed (`FirstLists`): a sweep stepped before its applied EnvLibrary is listed
  would meet the built-in one of that name, or none; a unit whose Job is not listed yet would be POSTed again;
- a resource being deleted (`metadata.deletionTimestamp`: under foreground deletion it stays while the garbage
  collector deletes its children, each DELETED waking it) gets no pass: nothing is created for it;
- a list that lacks what the registry holds (a relist after 410 Gone: what was deleted in the gap never gets a
  DELETED event) drops it (`streams`, `Registry.relisted`); a status write answered 404 drops the resource;
- what is a change of a resource is a new `metadata.generation` (the API server bumps it on every spec change,
  never on status); a finished resource (Succeeded/Failed) whose generation is past its `status.observedGeneration`
  gets passes again.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
from collections.abc import Callable
from typing import Any, cast

import kopf
import kubernetes

from ldm_core.kube.crds import KIND_INFO
from ldm_core.kube.lifecycle import retry_due_s, timestamp, waiting_unready
from ldm_core.kube.manifests import LABEL_OWNER_UID
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline.machine import TERMINAL
from ldm_core.specs import API_GROUP, API_VERSION
from ldm_operator import kube, streams
from ldm_operator.dispatcher import Dispatcher
from ldm_operator.planning import UnitStates
from ldm_operator.reconcile import STORAGE_ERROR, Outcome, run_pass, status_of
from ldm_operator.registry import REGISTRY, Body, owner_uid

log = logging.getLogger("ldm_operator.watch")
CHILD_KINDS = {kind: kube.PLURALS[kind] for kind in ("Job", "TrainJob", "PyTorchJob")}
KIND_OF_PLURAL = {plural: kind for kind, (_, _, plural) in kube.PLURALS.items()}
PLURAL_OF_KIND = {kind: plural for plural, kind in KIND_OF_PLURAL.items()}
CHILD_PLURALS = {plural for _, _, plural in CHILD_KINDS.values()}

SETTINGS = ClusterSettings.from_env()
DISPATCHER: Dispatcher | None = None
SERVED_CHILD_KINDS: list[str] = []  # the child kinds the API server serves (API discovery at start-up)


class _Indexed:
    """The `reconcile.Lookup` of events mode: the registry's children of the owner, its resources by name."""

    @staticmethod
    def children(kind: str, owner: dict[str, Any]) -> list[dict[str, Any]]:
        """The owner's children of `kind`, as last seen by the watches."""
        return REGISTRY.children(kind, owner["metadata"]["uid"])

    @staticmethod
    def get(kind: str, namespace: str, name: str) -> dict[str, Any] | None:
        """An LDM resource by name, as last seen by the watches."""
        return REGISTRY.named(kind, namespace, name)


LOOKUP = _Indexed()


def _mark(uid: str) -> None:
    if DISPATCHER is not None and uid:
        DISPATCHER.mark(uid)


def _phase(body: Body | None) -> str:
    return str(((body or {}).get("status") or {}).get("phase") or "")


def deleting(body: Body) -> bool:
    """Whether the object is being deleted (it has a `metadata.deletionTimestamp`): a controller creates nothing
    for it."""
    return bool((body.get("metadata") or {}).get("deletionTimestamp"))


def finished(body: Body, status: Body) -> bool:
    """Whether a resource needs no more passes: its phase is final for the generation it has (`status` as it stands,
    `Registry.status`). A spec change (a new `metadata.generation`) of a finished resource is acted on."""
    generation = body["metadata"].get("generation")
    seen = status.get("observedGeneration")
    return status.get("phase") in TERMINAL and (generation is None or seen is None or seen == generation)


class FirstLists:
    """Holds the dispatcher until every watch has listed and every listed object is in the registry.

    Kopf holds back only the handlers of kinds with an index; ours would otherwise step a sweep before its applied
    EnvLibrary is listed. A stream's list is over when `streams` says so (with the uids it held); the handlers of
    the listed objects may still be running then, so each object the handlers have put is counted too."""

    def __init__(self, plurals: set[str], release: Callable[[], None]) -> None:
        self._lock = threading.Lock()
        self._waiting = set(plurals)  # streams whose first list is not over
        self._handled: dict[str, set[str]] = {p: set() for p in plurals}  # uids put before the list's end
        self._pending: dict[str, set[str]] = {}  # listed uids not put yet
        self._release: Callable[[], None] | None = release

    def handled(self, plural: str, uid: str) -> None:
        """A handler has put (or dropped) the object `uid` of `plural`."""
        with self._lock:
            if self._release is None:
                return
            if plural in self._pending:
                self._pending[plural].discard(uid)
            elif plural in self._handled:
                self._handled[plural].add(uid)
        self._check()

    def listed(self, plural: str, uids: set[str]) -> None:
        """The first list of `plural` is over; it held `uids`."""
        with self._lock:
            if self._release is None or plural not in self._waiting:
                return
            self._waiting.discard(plural)
            self._pending[plural] = uids - self._handled.pop(plural, set())
        self._check()

    def _check(self) -> None:
        with self._lock:
            release = self._release
            if release is None or self._waiting or any(self._pending.values()):
                return
            self._release = None
        log.info("every watch has listed: passes start")
        release()


FIRST_LISTS: FirstLists | None = None


def _handled(body: Body) -> None:
    if FIRST_LISTS is not None:
        FIRST_LISTS.handled(PLURAL_OF_KIND.get(body.get("kind", ""), ""), body["metadata"].get("uid", ""))


def _selected(plural: str, body: Body) -> bool:
    """Whether the handlers see a listed object: a child only with its owner-uid label (the API server selects on
    it; a client-side filter of Kopf's drops what a server that ignores the selector would send anyway)."""
    return plural not in CHILD_PLURALS or LABEL_OWNER_UID in ((body.get("metadata") or {}).get("labels") or {})


def on_listed(plural: str, uids: set[str]) -> None:
    """A (re)list of `plural` is over: the first one may release the passes; every one drops the registry's ghosts
    of that kind and wakes their owners."""
    kind = KIND_OF_PLURAL.get(plural)
    if kind is None:
        return
    gone, owners = REGISTRY.relisted(kind, uids)
    for body in gone:
        log.info("%s/%s is gone (not in the list after a watch restart)", kind, body["metadata"]["name"])
        if DISPATCHER is not None:
            DISPATCHER.forget(body["metadata"]["uid"])
    for owner in owners:
        _mark(owner)
    if FIRST_LISTS is not None:
        FIRST_LISTS.listed(plural, uids)


def dependents(kind: str, namespace: str, name: str) -> list[str]:
    """Uids of the resources whose pass reads the LDM resource `kind/name`: PretrainJobs curating a sweep, sweeps
    and runs using a library (an applied EnvLibrary replaces the built-in one of that name)."""
    out = []
    for body in REGISTRY.resources():
        if body["metadata"].get("namespace") != namespace:
            continue
        spec = body.get("spec") or {}
        if (kind == "CandidateSweep" and body["kind"] == "PretrainJob" and name in (spec.get("sweeps") or [])) or (
            kind == "EnvLibrary" and body["kind"] in ("CandidateSweep", "RefPolicyRun") and spec.get("library") == name
        ):
            out.append(body["metadata"]["uid"])
    return out


# --- watch handlers (on Kopf's event loop: quick, no API calls) ---------------------------------------------
async def on_resource(event: kopf.RawEvent, **_: Any) -> None:
    """An LDM resource was listed, added, changed or deleted."""
    body = cast(Body, event["object"])
    meta = body["metadata"]
    old: Body | None
    if event["type"] == "DELETED":
        REGISTRY.drop_resource(body)
        if DISPATCHER is not None:
            DISPATCHER.forget(meta["uid"])
        changed, old = True, body
    else:
        old = REGISTRY.put_resource(body)
        changed = old is None or old["metadata"].get("generation") != meta.get("generation")
        if changed:
            REGISTRY.reopen(meta["uid"])
            _mark(meta["uid"])
        if finished(body, REGISTRY.status(body)):
            REGISTRY.settle(meta["uid"])  # e.g. listed finished after a restart: its children are not kept
    owner = REGISTRY.drop_child(body) if event["type"] == "DELETED" else REGISTRY.put_child(body)[0]
    _handled(body)
    if changed or _phase(old) != _phase(body):
        _mark_readers(body, owner)
    if body["kind"] == "EnvLibrary" and changed:
        _mark_dependents(body)


def _mark_dependents(body: Body) -> None:
    meta = body["metadata"]
    for uid in dependents(body["kind"], meta.get("namespace", ""), meta["name"]):
        _mark(uid)


def _mark_readers(body: Body, owner: str) -> None:
    """A resource's spec or phase changed: its owner (a sweep's RefPolicyRun) and, for a CandidateSweep, the
    PretrainJobs curating it need a pass. Called by the watch and by the pass that wrote a new phase: the watch
    event of that write may come after the registry holds the new phase, and then sees no change."""
    _mark(owner)
    if body["kind"] == "CandidateSweep":
        _mark_dependents(body)


async def on_child(event: kopf.RawEvent, **_: Any) -> None:
    """A Job, TrainJob or PyTorchJob of an LDM resource was listed, added, changed or deleted: its owner needs a
    pass."""
    body = cast(Body, event["object"])
    if event["type"] == "DELETED":
        _mark(REGISTRY.drop_child(body))
        _handled(body)
        return
    owner, changed = REGISTRY.put_child(body)
    _handled(body)
    if owner and changed:  # a re-listed, unchanged child (after a watch reconnect) changes nothing
        _mark(owner)


# --- the pass (in the dispatcher's worker threads) ----------------------------------------------------------
def next_wake_s(
    body: Body, outcome: Outcome, children: list[Body], settings: ClusterSettings, now: dt.datetime | None = None
) -> float | None:
    """Seconds until this resource needs a pass although no event may come (None: only events matter)."""
    if outcome.phase in TERMINAL:
        return None
    now = now or dt.datetime.now(dt.UTC)
    wakes = [settings.operator_resync_s]
    if outcome.reason == STORAGE_ERROR:
        wakes.append(max(1.0, 3 * settings.operator_interval))  # the store may be back: as a failed pass is retried
    if body["kind"] == "PretrainJob" and outcome.phase == "Running":
        wakes.append(settings.operator_interval)  # training progress is in storage, not in any watched object
    for attempts in UnitStates(children, settings).by_label.values():
        due = retry_due_s(attempts, settings.max_retries, settings.retry_backoff_s, now)
        if due is not None:
            wakes.append(due + 0.05)
    for child in children:
        created = child["metadata"].get("creationTimestamp")
        if created and waiting_unready(child, 0.0, now):  # stuck past the grace period: re-checked; else: at its end
            age = (now - timestamp(created)).total_seconds()
            wakes.append(kube.STUCK_RECHECK_S if age >= settings.stuck_after_s else settings.stuck_after_s - age + 0.05)
    return min(wakes)


def reconcile(uid: str) -> float | None:
    """One pass of the resource `uid` from the registry; writes status only when it changes."""
    body = REGISTRY.resource(uid)
    if body is None or deleting(body):
        return None

    def event(type_: str, reason: str, message: str) -> None:
        kube.post_event(body, type_, reason, message)

    status = REGISTRY.status(body)
    if finished(body, status):
        return None  # settled by its watch event (`on_resource`) or by the pass that finished it
    if REGISTRY.reopened(uid):
        _relist_children(body)
    created: list[Body] = []

    def index_created(obj: Body, new: bool) -> None:
        # indexed now, not only when its watch event comes (which then finds it unchanged and triggers nothing)
        REGISTRY.put_child(obj)
        if new:
            created.append(obj)

    outcome = run_pass({**body, "status": status}, SETTINGS, event, LOOKUP, index_created)
    new = status_of({**body, "status": status}, outcome)
    log.debug(
        "pass of %s/%s: %s %s %r",
        body["kind"],
        body["metadata"]["name"],
        outcome.phase,
        outcome.progress,
        outcome.message,
    )
    if any(status.get(k) != v for k, v in new.items()):
        try:
            updated = kube.patch_status(body, new)
        except kubernetes.client.ApiException as exc:
            if exc.status != 404:
                raise
            log.info("%s/%s is gone (404 on its status): forgotten", body["kind"], body["metadata"]["name"])
            REGISTRY.drop_resource(body)
            return None
        REGISTRY.put_resource(updated)
        REGISTRY.wrote_status(uid, new)
        if updated["metadata"].get("generation") != body["metadata"].get("generation"):
            return 0.0  # the spec changed during this pass; its watch event will find the registry up to date
        if status.get("phase") != outcome.phase:
            _mark_readers(updated, REGISTRY.put_child(updated)[0])
            event("Warning" if outcome.phase == "Failed" else "Normal", outcome.phase, outcome.message or outcome.phase)
            log.info(
                "%s/%s: phase %s -> %s: %s",
                body["kind"],
                body["metadata"]["name"],
                status.get("phase"),
                outcome.phase,
                outcome.message,
            )
    if outcome.phase in TERMINAL and not created:
        REGISTRY.settle(uid)
        return None
    if created:
        return 0.0  # the planner stepped before its children existed: one more pass sees them (e.g. "1 running")
    children = [c for kind in CHILD_KINDS for c in LOOKUP.children(kind, body)]
    return next_wake_s(body, outcome, children, SETTINGS)


def _relist_children(body: Body) -> None:
    """A finished resource's spec changed: its children, not kept while it was settled, are listed from the API
    (Jobs and training jobs, one LIST each by its uid label) and from the registry (its RefPolicyRuns)."""
    uid, listed = body["metadata"]["uid"], 0
    for kind in SERVED_CHILD_KINDS:
        group, version, _ = CHILD_KINDS[kind]
        for child in kube.children(kind, body):
            listed += bool(REGISTRY.put_child({"apiVersion": f"{group}/{version}", "kind": kind, **child})[0])
    for resource in REGISTRY.resources():
        if owner_uid(resource) == uid:
            listed += bool(REGISTRY.put_child(resource)[0])
    log.info(
        "%s/%s changed after it finished: %d children listed again", body["kind"], body["metadata"]["name"], listed
    )


@kopf.on.startup()
def start(settings: kopf.OperatorSettings, **_: Any) -> None:
    """Server-side selectors on the child watches (only our children are listed and streamed), then the
    dispatcher's workers, held until every watch has listed (`FirstLists`: the LDM kinds, and the child kinds the
    API server serves — Kopf watches no kind whose CRD is not installed)."""
    global DISPATCHER, FIRST_LISTS, SERVED_CHILD_KINDS
    settings.batching.batch_window = 0.02  # Kopf's wait for more events of one object (default 0.1 s): latency
    for group, version, plural in CHILD_KINDS.values():
        settings.watching.label_selectors[group, version, plural] = LABEL_OWNER_UID
    DISPATCHER = Dispatcher(
        reconcile,
        workers=SETTINGS.operator_workers,
        error_backoff_s=max(1.0, 3 * SETTINGS.operator_interval),
        held=True,
    )
    try:
        SERVED_CHILD_KINDS = [kind for kind, gvp in CHILD_KINDS.items() if kube.served(*gvp)]
    except kubernetes.config.ConfigException as exc:  # retrying cannot help: stop, saying so (Kopf's login would)
        why = f"no Kubernetes credentials (no in-cluster service account, no kubeconfig): {exc}"
        raise kopf.PermanentError(why) from None
    plurals = {info.plural for info in KIND_INFO.values()} | {CHILD_KINDS[k][2] for k in SERVED_CHILD_KINDS}
    FIRST_LISTS = FirstLists(plurals, DISPATCHER.release)
    streams.STREAMS.on_listed = on_listed
    streams.STREAMS.selects = _selected
    streams.install()
    DISPATCHER.start()


@kopf.on.probe(id="watch-streams")
def stream_ages(**_: Any) -> dict[str, float]:
    """Seconds since each watch stream last delivered (an event, a bookmark, a list's end), in `/healthz`."""
    return streams.STREAMS.ages()


@kopf.on.probe(id="registry")
def registry_counts(**_: Any) -> dict[str, int]:
    """How many resources and children the registry keeps, and how many resources are settled, in `/healthz`."""
    return REGISTRY.counts()


@kopf.on.cleanup()
def stop(**_: Any) -> None:
    """Let running passes finish."""
    if DISPATCHER is not None:
        DISPATCHER.stop()


for _info in KIND_INFO.values():
    kopf.on.event(API_GROUP, API_VERSION, _info.plural, id=f"index-{_info.singular}")(on_resource)
for _group, _version, _plural in CHILD_KINDS.values():
    kopf.on.event(_group, _version, _plural, labels={LABEL_OWNER_UID: kopf.PRESENT}, id=f"index-{_plural}")(on_child)
