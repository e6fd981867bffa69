"""The event-driven operator against kmock: in steady state it LISTs nothing and patches no status that would not
change; a child's event is what makes it act. And `ldmctl bench operator --quick` runs end to end.

The emulator counts the requests it serves by verb (`ldm_core.testing.emulator`); the operator is the real
`python -m ldm_operator` process (events mode, the default).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("kmock")
pytest.importorskip("kopf")

from test_operator_kmock import children, phase_of, resource

from ldm_core.kube.manifests import LABEL_OWNER_UID
from ldm_core.specs import GROUP_VERSION
from ldm_core.testing.emulator import ROOT, Cluster, Operator, wait_for


def _cartpole_run(cluster: Cluster, name: str, tmp_path: Path) -> dict[str, Any]:
    """A RefPolicyRun of one small CartPole unit (one Job), as created."""
    spec = {
        "library": "classic-control",
        "envId": "CartPole-v1",
        "candidate": "C1",
        "budget": 64,
        "storage": {"uri": str(tmp_path / "store")},
    }
    return cluster.create(resource("RefPolicyRun", name, spec))


def _owned_jobs(cluster: Cluster, owner: dict[str, Any]) -> list[dict[str, Any]]:
    return children(cluster, "batch/v1", "Job", owner)


def _operator_requests(cluster: Cluster) -> dict[tuple[str, str], int]:
    return dict(cluster.emulator.counts_by_plural)


def _new(before: dict[tuple[str, str], int], after: dict[tuple[str, str], int]) -> dict[tuple[str, str], int]:
    return {k: n - before.get(k, 0) for k, n in after.items() if n != before.get(k, 0)}


def test_steady_state_lists_nothing_and_skips_unchanged_status(cluster: Cluster, operator: Operator, tmp_path: Path):
    run = _cartpole_run(cluster, "steady", tmp_path)
    (job,) = wait_for("the run's Job", lambda: _owned_jobs(cluster, run))
    assert job["metadata"]["labels"][LABEL_OWNER_UID] == run["metadata"]["uid"]  # what the watches select on
    wait_for(
        "phase Running",
        lambda: phase_of(cluster, run, "Running"),
    )
    # event handlers put no finalizer on the resource (Kopf's timers did): deleting it never waits on us
    assert not cluster.get(GROUP_VERSION, "RefPolicyRun", "steady")["metadata"].get("finalizers")

    time.sleep(1.0)  # the creation's own events settle
    before = _operator_requests(cluster)
    time.sleep(2.0)  # nothing happens: steady state (the poll design LISTed every 0.3 s tick here)
    cluster.patch_status(job, {"active": 1, "ready": 1})  # a child event that changes nothing in the run's status
    time.sleep(1.5)
    quiet = _new(before, _operator_requests(cluster))
    assert not {k: n for k, n in quiet.items() if k[0] == "LIST"}, quiet
    assert not quiet.get(("UPDATE", "refpolicyruns")), f"a status patch that changed nothing: {quiet}"

    # the positive control: a child's completion is what makes the operator act, with one status patch
    cluster.patch_status(job, {"conditions": [{"type": "Complete", "status": "True"}], "succeeded": 1})
    wait_for(
        "the run's new status",
        lambda: phase_of(cluster, run, "Failed"),
    )  # succeeded without its result
    acted = _new(before, _operator_requests(cluster))
    assert acted.get(("UPDATE", "refpolicyruns")) == 1, acted
    assert not {k: n for k, n in acted.items() if k[0] in ("LIST", "FETCH")}, acted


def test_a_child_made_before_the_owner_uid_label_is_labelled_and_adopted(
    cluster: Cluster, operator: Operator, tmp_path: Path
):
    """Upgrade from an operator that did not label children by owner uid: the watches cannot see such a child, so
    the create's 409 makes the operator label it (one PATCH), after which it is indexed like its own."""
    run = _cartpole_run(cluster, "legacy", tmp_path)
    (job,) = wait_for("the run's Job", lambda: _owned_jobs(cluster, run))
    operator.stop("kill")
    try:
        cluster.delete(job)
        old = {k: v for k, v in job.items() if k != "status"}
        old["metadata"] = {k: v for k, v in job["metadata"].items() if k in ("name", "namespace", "ownerReferences")}
        old["metadata"]["labels"] = {k: v for k, v in job["metadata"]["labels"].items() if k != LABEL_OWNER_UID}
        cluster.create(old)
    finally:
        operator.start()
    wait_for("the restarted operator", operator.alive)
    labelled = wait_for(
        "the old child labelled",
        lambda: [
            j
            for j in _owned_jobs(cluster, run)
            if j["metadata"]["labels"].get(LABEL_OWNER_UID) == run["metadata"]["uid"]
        ],
    )
    assert [j["metadata"]["name"] for j in _owned_jobs(cluster, run)] == [job["metadata"]["name"]]  # adopted
    cluster.patch_status(labelled[0], {"conditions": [{"type": "Complete", "status": "True"}], "succeeded": 1})
    wait_for(
        "its completion seen through the watch",
        lambda: phase_of(cluster, run, "Failed"),
    )


@pytest.mark.slow  # two operator processes, each with a sweep of 50 trial Jobs: about a minute
def test_bench_operator_quick_prints_both_designs():
    env = {**os.environ, "PYTHONPATH": str(ROOT / "operator")}
    proc = subprocess.run(
        [sys.executable, "-m", "ldm_core.cli", "bench", "operator", "--quick"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    keys = ("children", "list_per_min_steady", "requests_per_child_event", "status_p50_s", "status_p95_s", "rss_mb")
    for figures in (result, result["baseline"]):
        assert all(k in figures for k in keys), figures
        assert figures["children"] == 50 and 0 < figures["completed"] < 50
        assert figures["rss_mb"] > 0 and figures["requests_per_child_event"] > 0
        assert 0 < figures["status_p50_s"] <= figures["status_p95_s"]
    assert result["baseline"]["list_per_min_steady"] > 0  # the poll design LISTs on every tick
    assert set(result["ratios_events_over_baseline"]) >= {"status_p95_s", "rss_mb"}
