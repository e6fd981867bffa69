"""The emulator behind the kmock tests and `ldmctl bench operator` keeps the API server's watch contract where kmock
alone does not: a watch that resumes from a resourceVersion gets the changes after it, not every object again, and
a version it no longer holds gets ERROR 410 Gone (the client then lists again). Kopf reconnects its watches every
few minutes; with kmock's replay, an operator of 10,000 Jobs would process 10,000 ADDED events each time."""

from __future__ import annotations

import json
import urllib.request
from typing import Any

import pytest

pytest.importorskip("kmock")

from ldm_core.testing.emulator import CLIENT_AGENT, NS, Cluster

JOBS = f"/apis/batch/v1/namespaces/{NS}/jobs"


def _job(name: str) -> dict[str, Any]:
    return {"apiVersion": "batch/v1", "kind": "Job", "metadata": {"name": name, "namespace": NS}, "spec": {}}


def _watch(cluster: Cluster, since: str, events: int) -> list[dict[str, Any]]:
    """The first `events` events of a watch of Jobs from resourceVersion `since` (the stream itself never ends)."""
    req = urllib.request.Request(
        f"{cluster.url}{JOBS}?watch=true&resourceVersion={since}", headers={"User-Agent": CLIENT_AGENT}
    )
    with urllib.request.urlopen(req, timeout=10) as resp:
        return [json.loads(resp.readline()) for _ in range(events)]


def test_a_watch_resumes_after_its_resource_version(cluster: Cluster):
    cluster.create(_job("emu-a"))
    listed = cluster.request("GET", JOBS)
    since = listed["metadata"]["resourceVersion"]
    assert since.isdigit() and any(j["metadata"]["name"] == "emu-a" for j in listed["items"])
    cluster.create(_job("emu-b"))
    cluster.patch_status(_job("emu-a"), {"succeeded": 1})
    events = _watch(cluster, since, 2)
    assert [(e["type"], e["object"]["metadata"]["name"]) for e in events] == [("ADDED", "emu-b"), ("MODIFIED", "emu-a")]
    versions = [int(e["object"]["metadata"]["resourceVersion"]) for e in events]
    assert int(since) < versions[0] < versions[1]
    assert events[1]["object"]["status"] == {"succeeded": 1}


def test_a_watch_from_a_version_no_longer_held_is_gone(cluster: Cluster):
    cluster.create(_job("emu-c"))
    since = cluster.request("GET", JOBS)["metadata"]["resourceVersion"]
    jobs_bus = next(bus for resource, bus in cluster.emulator._buses.items() if resource.plural == "jobs")
    jobs_bus.evicted = int(since) + 1  # as if the history had moved past it
    (event,) = _watch(cluster, since, 1)
    assert event["type"] == "ERROR" and event["object"]["code"] == 410
