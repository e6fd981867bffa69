"""The event-driven operator's scheduling: the dispatcher's coalescing and wake-ups, and which watch events
trigger a pass (a status-only change of the resource itself must not: the operator would chase its own writes)."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any, cast

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "operator"))
pytest.importorskip("kopf")

from ldm_core.kube.manifests import LABEL_ATTEMPT, LABEL_OWNER_UID, LABEL_UNIT
from ldm_core.kube.settings import ClusterSettings
from ldm_operator import kube, watch
from ldm_operator.dispatcher import Dispatcher
from ldm_operator.reconcile import Outcome
from ldm_operator.registry import Registry


def until(probe: Any, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not probe():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_marks_during_a_pass_coalesce_into_one_more_pass():
    gate, started, passes = threading.Event(), threading.Event(), []

    def run(key: str) -> None:
        passes.append(key)
        started.set()
        gate.wait(5)

    d = Dispatcher(run, workers=2)
    d.start()
    try:
        d.mark("a")
        started.wait(5)
        for _ in range(50):  # a burst of child events while the pass runs
            d.mark("a")
        gate.set()
        until(lambda: d.passes == 2 and d.idle())
        time.sleep(0.1)
        assert passes == ["a", "a"]  # one pass, then exactly one more for the whole burst
    finally:
        d.stop()


def test_one_pass_per_key_at_a_time_and_keys_run_in_parallel():
    lock, running, overlap, concurrent = threading.Lock(), set(), [], []

    def run(key: str) -> None:
        with lock:
            overlap.append(key in running)
            running.add(key)
            concurrent.append(len(running))
        time.sleep(0.05)
        with lock:
            running.discard(key)

    d = Dispatcher(run, workers=3)
    d.start()
    try:
        for _ in range(5):
            for key in ("a", "b", "c"):
                d.mark(key)
            time.sleep(0.01)
        until(lambda: d.idle())
        assert not any(overlap)
        assert max(concurrent) > 1
    finally:
        d.stop()


def test_delayed_wake_up_and_a_failing_pass_is_retried():
    calls: list[tuple[str, float]] = []

    def run(key: str) -> float | None:
        calls.append((key, time.monotonic()))
        if key == "boom" and len([c for c in calls if c[0] == "boom"]) == 1:
            raise RuntimeError("API down")
        return 0.3 if len([c for c in calls if c[0] == key]) == 1 else None  # first pass asks for a wake-up

    d = Dispatcher(run, workers=1, error_backoff_s=0.2)
    d.start()
    try:
        t0 = time.monotonic()
        d.mark("a")
        d.mark("boom")
        until(lambda: len([c for c in calls if c[0] == "a"]) == 2)
        until(lambda: len([c for c in calls if c[0] == "boom"]) == 2)
        a = [t for k, t in calls if k == "a"]
        assert a[1] - t0 >= 0.3
        time.sleep(0.5)
        assert len([c for c in calls if c[0] == "a"]) == 2  # no wake-up asked for: no more passes
        d.wake("x", 10.0)
        d.wake("x", 0.05)  # the earlier wake-up wins
        until(lambda: any(k == "x" for k, _ in calls), timeout=2)
        d.wake("gone", 0.1)
        d.forget("gone")
        time.sleep(0.3)
        assert not any(k == "gone" for k, _ in calls)
    finally:
        d.stop()


def _resource(
    kind: str, name: str, uid: str, spec: dict[str, Any], status: dict[str, Any] | None = None, owner: str = ""
) -> dict[str, Any]:
    meta: dict[str, Any] = {"name": name, "namespace": "ml", "uid": uid}
    if owner:
        meta["labels"] = {LABEL_OWNER_UID: owner}
        meta["ownerReferences"] = [{"uid": owner, "controller": True, "kind": "CandidateSweep", "name": "s"}]
    return {"apiVersion": "ldm.dev/v1alpha1", "kind": kind, "metadata": meta, "spec": spec, "status": status or {}}


class Recorder:
    def __init__(self) -> None:
        self.marked: list[str] = []

    def mark(self, key: str) -> None:
        self.marked.append(key)

    def forget(self, key: str) -> None:
        self.marked.append(f"forget:{key}")


@pytest.fixture
def events(monkeypatch: pytest.MonkeyPatch) -> Recorder:
    rec = Recorder()
    monkeypatch.setattr(watch, "DISPATCHER", rec)
    monkeypatch.setattr(watch, "REGISTRY", Registry())
    return rec


def send(handler: Any, type_: str | None, body: dict[str, Any]) -> None:
    asyncio.run(handler(event={"type": type_, "object": body}))


def test_only_a_new_generation_of_a_resource_triggers_its_pass(events: Recorder):
    """Rule: the API server bumps metadata.generation on every spec change and on no status write."""
    sweep = _resource("CandidateSweep", "s", "u-s", {"library": "classic-control"})
    sweep["metadata"]["generation"] = 1
    send(watch.on_resource, None, sweep)  # listed at start-up: a pass
    assert events.marked == ["u-s"]
    send(watch.on_resource, "MODIFIED", {**sweep, "status": {"phase": "Running", "progress": "trials 1/9"}})
    assert events.marked == ["u-s"]  # our own status patch coming back: nothing
    changed = {**sweep, "spec": {"library": "classic-control", "topN": 2}}
    send(watch.on_resource, "MODIFIED", {**changed, "metadata": {**sweep["metadata"], "generation": 2}})
    assert events.marked == ["u-s", "u-s"]


def test_passes_wait_for_every_first_list_and_every_listed_object():
    """Rule: a controller acts only once its informers have synced — every kind listed, every listed object in its
    cache (Kopf holds back only kinds with an index)."""
    released: list[bool] = []
    first = watch.FirstLists({"jobs", "envlibraries"}, lambda: released.append(True))
    first.handled("jobs", "j1")  # a handler ran before its list's end reached us
    first.listed("jobs", {"j1", "j2"})
    first.listed("envlibraries", {"l1"})
    first.handled("jobs", "j2")
    assert not released  # l1 listed, not yet in the registry
    first.handled("envlibraries", "l1")
    assert released == [True]
    first.listed("jobs", set())  # a later relist changes nothing
    assert released == [True]


def test_a_relist_drops_the_registrys_ghosts():
    """Rule: after 410 Gone the client lists again; what was deleted in the gap gets no DELETED event."""
    reg = Registry()
    sweep = _resource("CandidateSweep", "s", "u-s", {})
    run = _resource("RefPolicyRun", "r", "u-r", {}, owner="u-s")
    for body in (sweep, run):
        reg.put_resource(body)
        reg.put_child(body)
    job = {"kind": "Job", "metadata": {**run["metadata"], "name": "j", "uid": "u-j"}, "status": {}}
    reg.put_child(job)
    assert reg.relisted("Job", {"u-j"}) == ([], [])
    assert reg.relisted("Job", set()) == ([], ["u-s"])  # the Job's owner is woken
    gone, owners = reg.relisted("RefPolicyRun", set())
    assert [b["metadata"]["uid"] for b in gone] == ["u-r"] and owners == ["u-s"]
    assert reg.resource("u-r") is None and reg.children("RefPolicyRun", "u-s") == []


def test_a_settled_resource_keeps_no_children_until_it_is_reopened():
    """A finished resource's children are dropped and not kept; a spec change reopens it, once."""
    reg = Registry()
    sweep = _resource("CandidateSweep", "s", "u-s", {})
    run = _resource("RefPolicyRun", "r", "u-r", {}, owner="u-s")
    reg.put_resource(sweep)
    assert reg.put_child(run) == ("u-s", True)
    assert reg.settle("u-s") == 1 and reg.children("RefPolicyRun", "u-s") == []
    assert reg.put_child(run) == ("u-s", False)  # its owner is still named: a finished run wakes nobody needlessly
    assert reg.counts() == {"resources": 1, "children": 0, "settled": 1}
    assert reg.reopened("u-s") is False and reg.reopen("u-s") is True
    assert reg.reopened("u-s") is True and reg.reopened("u-s") is False  # listed again once
    assert reg.put_child(run) == ("u-s", True)
    reg.drop_resource(sweep)
    assert reg.counts() == {"resources": 0, "children": 1, "settled": 0}


def test_child_events_mark_the_owner_and_a_sweeps_phase_marks_its_pretrainjobs(events: Recorder):
    sweep = _resource("CandidateSweep", "s", "u-s", {"library": "classic-control"})
    pj = _resource("PretrainJob", "pj", "u-pj", {"sweeps": ["s"]})
    other = _resource("PretrainJob", "other", "u-o", {"sweeps": ["t"]})
    for body in (sweep, pj, other):
        send(watch.on_resource, None, body)
    events.marked.clear()
    job = {
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": {
            "name": "j",
            "namespace": "ml",
            "uid": "u-j",
            "labels": {LABEL_OWNER_UID: "u-s"},
            "ownerReferences": [{"uid": "u-s", "controller": True}],
        },
        "status": {},
    }
    send(watch.on_child, None, job)
    send(watch.on_child, "ADDED", job)  # re-listed unchanged after a watch reconnect: nothing
    send(watch.on_child, "MODIFIED", {**job, "status": {"succeeded": 1}})
    assert events.marked == ["u-s", "u-s"]
    foreign = {**job, "metadata": {**job["metadata"], "uid": "u-f", "ownerReferences": []}}  # label copied
    send(watch.on_child, "ADDED", foreign)
    assert events.marked == ["u-s", "u-s"]
    events.marked.clear()
    send(watch.on_resource, "MODIFIED", {**sweep, "status": {"phase": "Succeeded"}})
    assert events.marked == ["u-pj"]  # the sweep itself: status only; the PretrainJob curating it: a pass
    run = _resource("RefPolicyRun", "r", "u-r", {"library": "classic-control"}, owner="u-s")
    events.marked.clear()
    send(watch.on_resource, "ADDED", run)
    send(watch.on_resource, "MODIFIED", {**run, "status": {"phase": "Succeeded"}})
    assert events.marked == ["u-r", "u-s", "u-s"]  # new run: its own pass and its sweep's; then its phase
    send(watch.on_resource, "DELETED", run)
    assert events.marked[-1] == "forget:u-r"  # and not its sweep's: it has finished (settled), nothing to wake


def test_the_registry_keeps_a_slim_copy_of_a_child_with_shared_strings():
    def job(i: int) -> dict[str, Any]:  # decoded on its own, as each watch event is
        doc = {
            "apiVersion": "batch/v1",
            "kind": "Job",
            "metadata": {
                "name": f"j{i}",
                "namespace": "ml",
                "uid": f"u-j{i}",
                "labels": {LABEL_OWNER_UID: "u-s", LABEL_UNIT: f"trial-{i}", LABEL_ATTEMPT: "0"},
                "ownerReferences": [{"uid": "u-s", "controller": True}],
                "creationTimestamp": "2026-12-15T12:00:00Z",
            },
            "spec": {"suspend": False, "template": {"spec": {"containers": [{"args": ["--unit", "{...}"]}]}}},
            "status": {"conditions": [{"type": "Complete", "status": "True"}], "succeeded": 1},
        }
        return cast(dict[str, Any], json.loads(json.dumps(doc)))

    reg = Registry()
    for i in range(2):
        assert reg.put_child(job(i))[0] == "u-s"
    a, b = sorted(reg.children("Job", "u-s"), key=lambda c: c["metadata"]["name"])
    assert a["spec"] == {"suspend": False}  # the pod template is not kept
    assert "ownerReferences" not in a["metadata"]  # checked once, when indexed
    assert a["metadata"]["labels"][LABEL_UNIT] == "trial-0" and a["status"] == job(0)["status"]
    key_a = next(k for k in a["metadata"]["labels"] if k == LABEL_OWNER_UID)
    key_b = next(k for k in b["metadata"]["labels"] if k == LABEL_OWNER_UID)
    assert key_a is key_b and a["metadata"]["labels"][key_a] is b["metadata"]["labels"][key_b]
    assert a["status"]["conditions"][0]["type"] is b["status"]["conditions"][0]["type"]


def test_wake_ups_for_what_only_time_changes():
    s = ClusterSettings(retry_backoff_s=30.0, stuck_after_s=60.0, operator_resync_s=600.0, operator_interval=10.0)
    now = dt.datetime(2026, 12, 15, 12, 0, tzinfo=dt.UTC)
    iso = lambda seconds_ago: (now - dt.timedelta(seconds=seconds_ago)).isoformat()
    body = _resource("RefPolicyRun", "r", "u-r", {})
    running = Outcome("Running")

    def job(attempt: int, created_ago: float, status: dict[str, Any]) -> dict[str, Any]:
        return {
            "kind": "Job",
            "metadata": {
                "name": f"j{attempt}",
                "creationTimestamp": iso(created_ago),
                "labels": {LABEL_UNIT: "u", LABEL_ATTEMPT: str(attempt)},
            },
            "status": status,
        }

    assert watch.next_wake_s(body, running, [], s, now) == 600.0  # the safety-net resync
    assert watch.next_wake_s(body, Outcome("Succeeded"), [], s, now) is None
    failed = job(0, 100, {"conditions": [{"type": "Failed", "status": "True", "lastTransitionTime": iso(10)}]})
    assert watch.next_wake_s(body, running, [failed], s, now) == pytest.approx(20.05)  # backoff 30 s, 10 s gone
    pending = job(0, 45, {})
    assert watch.next_wake_s(body, running, [pending], s, now) == pytest.approx(15.05)  # grace runs out
    assert watch.next_wake_s(body, running, [job(0, 120, {})], s, now) == kube.STUCK_RECHECK_S
    pj = _resource("PretrainJob", "pj", "u-pj", {})
    assert watch.next_wake_s(pj, running, [], s, now) == 10.0  # training progress lives in storage
