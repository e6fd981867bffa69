"""The event-driven operator (the real `python -m ldm_operator` process) against the API emulator, on the rules of
a real API server and garbage collector that its lifecycle depends on (issue 31). Each test names its rule; the
real cluster's tier (tests/cluster/test_operator_lifecycle.py) shows the same on kube-apiserver.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("kmock")
pytest.importorskip("kopf")

from test_operator_kmock import children, phase_of, resource

from ldm_core.specs import GROUP_VERSION
from ldm_core.testing.emulator import Cluster, Operator, wait_for
from ldm_core.train.distributed import free_port

QUIET_S = 3.0  # how long "nothing is created" is watched: the operator answers a child's event within a second


def _run(cluster: Cluster, name: str, store: Path, library: str = "classic-control", **spec: Any) -> dict[str, Any]:
    body = {
        "library": library,
        "envId": "CartPole-v1",
        "candidate": "C1",
        "budget": 64,
        "storage": {"uri": str(store)},
        **spec,
    }
    return cluster.create(resource("RefPolicyRun", name, body))


def _jobs(cluster: Cluster, owner: dict[str, Any]) -> list[dict[str, Any]]:
    return children(cluster, "batch/v1", "Job", owner)


def _unit_library(job: dict[str, Any]) -> dict[str, Any]:
    args = job["spec"]["template"]["spec"]["containers"][0]["args"]
    return dict(json.loads(args[args.index("--unit") + 1])["args"]["library"])


def _status(cluster: Cluster, obj: dict[str, Any]) -> dict[str, Any]:
    return dict(cluster.get(obj["apiVersion"], obj["kind"], obj["metadata"]["name"]).get("status") or {})


# An S3 store that is down is given up on at once (no retry window), with credentials that are never checked.
S3_ENV = {
    "LDM_S3_RETRY_WINDOW": "0",
    "LDM_S3_MAX_ATTEMPTS": "1",
    "AWS_ACCESS_KEY_ID": "k",
    "AWS_SECRET_ACCESS_KEY": "s",
}


def _fresh_operator(cluster: Cluster, tmp_path: Path, **env: str) -> Operator:
    op = Operator(
        cluster.kubeconfig(tmp_path / "kubeconfig.json"),
        tmp_path / "operator.log",
        {"LDM_STORAGE_URI": str(tmp_path / "store"), **S3_ENV, **env},
    )
    op.start()
    wait_for("the operator's liveness endpoint", op.alive)
    return op


@pytest.fixture(scope="module")
def operator(cluster: Cluster, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Operator]:
    """This module's one operator process (after the start-up test's own)."""
    op = _fresh_operator(cluster, tmp_path_factory.mktemp("operator"))
    yield op
    op.stop()


def test_no_pass_before_every_watch_has_listed(cluster: Cluster, tmp_path: Path):
    """Rule: a controller's informers are synced before it acts (Kopf holds back only kinds with an index). The
    EnvLibrary list is slow here; a RefPolicyRun naming an applied library, and one naming an applied library that
    shadows the built-in of that name, must each run with the applied definition — not Failed/InvalidSpec, not the
    built-in."""
    store = tmp_path / "store"
    lib_spec = {"envIds": ["CartPole-v1"], "storage": {"uri": str(store)}}
    cluster.create(resource("EnvLibrary", "user-only", lib_spec))
    cluster.create(resource("EnvLibrary", "classic-control", {**lib_spec, "maxEnvs": 1}))
    user = _run(cluster, "on-user-lib", store, library="user-only")
    shadow = _run(cluster, "on-shadowing-lib", store)
    cluster.emulator.list_delay["envlibraries"] = 3.0
    op = _fresh_operator(cluster, tmp_path)
    try:
        (user_job,) = wait_for("the user library's run's Job", lambda: _jobs(cluster, user), timeout=60)
        (shadow_job,) = wait_for("the shadowing library's run's Job", lambda: _jobs(cluster, shadow), timeout=60)
        assert _status(cluster, user).get("phase") != "Failed", _status(cluster, user)
        assert _unit_library(user_job)["spec"]["envIds"] == ["CartPole-v1"]
        assert _unit_library(shadow_job)["spec"].get("maxEnvs") == 1  # the applied one, not the built-in
    finally:
        cluster.emulator.list_delay.clear()
        op.stop()


def test_a_watch_that_goes_silent_is_reconnected(cluster: Cluster, tmp_path: Path):
    """Rule: a watch stream can stop delivering without an error or a close (a proxy or load balancer that keeps a
    dead connection; Kopf's issues #1276, #996), and the API server sends a bookmark about once a minute on a live
    one: a stream silent past its inactivity timeout (here 2 s) is dead, and the operator reconnects it and catches
    up from its resourceVersion. Here every open connection is stalled by a proxy between the operator and the API
    server; the server-side watch timeout (300 s) would end it only much later."""
    import urllib.parse

    from helpers.tcp_proxy import TcpProxy

    url = urllib.parse.urlsplit(cluster.url)
    proxy = TcpProxy((url.hostname or "127.0.0.1", url.port or 80))
    config = json.loads(cluster.kubeconfig(tmp_path / "direct.json").read_text())
    config["clusters"][0]["cluster"]["server"] = proxy.endpoint
    (tmp_path / "kubeconfig.json").write_text(json.dumps(config))
    op = Operator(
        tmp_path / "kubeconfig.json",
        tmp_path / "operator.log",
        {"LDM_STORAGE_URI": str(tmp_path / "store"), "LDM_WATCH_TIMEOUT": "300", "LDM_WATCH_INACTIVITY_S": "2"},
    )
    op.start()
    try:
        wait_for("the operator's liveness endpoint", op.alive)
        run = _run(cluster, "silent-watch", tmp_path / "store")
        (job,) = wait_for("the run's Job", lambda: _jobs(cluster, run))
        wait_for("Running", lambda: phase_of(cluster, run, "Running"))
        proxy.stall()  # every watch stream open now delivers nothing more, and stays open
        cluster.patch_status(job, {"conditions": [{"type": "Complete", "status": "True"}], "succeeded": 1})
        wait_for("the Job's completion seen through a new stream", lambda: phase_of(cluster, run, "Failed"), 20)
    finally:
        op.stop()
        proxy.close()
    cluster.delete(run)


def test_lists_come_in_pages_and_a_restart_duplicates_nothing(cluster: Cluster, tmp_path: Path):
    """Rule: a LIST with `limit` returns one page and a `continue` token (every page at the first page's
    resourceVersion); an operator restarted under a sweep of 10,000 Jobs must not ask for them in one response.
    Three runs' Jobs (and any earlier test's) listed in pages of two: every Job found (none created again), in more
    than one LIST request."""
    runs = [_run(cluster, f"paged-{i}", tmp_path / "store") for i in range(3)]
    op = _fresh_operator(cluster, tmp_path, LDM_LIST_CHUNK="2")
    try:
        jobs = {r["metadata"]["uid"]: wait_for("its Job", lambda r=r: _jobs(cluster, r)) for r in runs}
    finally:
        op.stop()
    listed_before = cluster.emulator.counts_by_plural[("LIST", "jobs")]
    op = _fresh_operator(cluster, tmp_path, LDM_LIST_CHUNK="2")
    try:
        wait_for("the runs stepped again", lambda: all(phase_of(cluster, r, "Running") for r in runs))
        time.sleep(QUIET_S)
        assert {uid: _jobs(cluster, r) for uid, r in ((r["metadata"]["uid"], r) for r in runs)} == jobs
        pages = cluster.emulator.counts_by_plural[("LIST", "jobs")] - listed_before
        assert pages >= 2, f"{pages} LIST request(s) of the Jobs: not paginated"  # at least 3 Jobs, pages of 2
    finally:
        op.stop()
    for r in runs:
        cluster.delete(r)


def test_a_library_not_found_leaves_the_resource_pending(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Rule: objects arrive in any order (`kubectl apply -f` of several files, a GitOps sync): a resource naming a
    library not applied yet waits for it (Pending, reason LibraryNotFound) and runs once it is applied."""
    store = tmp_path / "store"
    run = _run(cluster, "waits-for-lib", store, library="applied-later")
    waiting = wait_for("Pending, waiting for the library", lambda: _status(cluster, run).get("waiting"))
    assert _status(cluster, run)["phase"] == "Pending" and waiting["reason"] == "LibraryNotFound", waiting
    assert "applied-later" in waiting["message"]
    cluster.create(resource("EnvLibrary", "applied-later", {"envIds": ["CartPole-v1"], "storage": {"uri": str(store)}}))
    wait_for("the run's Job once its library is applied", lambda: _jobs(cluster, run))
    wait_for("no longer waiting", lambda: "waiting" not in _status(cluster, run))


def test_nothing_is_created_for_a_resource_being_deleted(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Rule: foreground deletion (`kubectl delete --cascade=foreground`, `ldmctl delete`) sets the owner's
    deletionTimestamp and keeps it (finalizer foregroundDeletion) while the garbage collector deletes its
    dependents; each dependent's DELETED wakes the owner, which must create nothing."""
    run = _run(cluster, "deleted-fg", tmp_path / "store")
    (job,) = wait_for("the run's Job", lambda: _jobs(cluster, run))
    cluster.delete(job)  # the control: an owner not being deleted makes a child that vanished again
    (again,) = wait_for(
        "the Job made again", lambda: [j for j in _jobs(cluster, run) if j["metadata"]["uid"] != job["metadata"]["uid"]]
    )
    cluster.patch(run, {"metadata": {"finalizers": ["foregroundDeletion"]}})
    cluster.delete(run)  # as the API server answers a foreground delete: deletionTimestamp set, object kept
    assert cluster.get(GROUP_VERSION, "RefPolicyRun", "deleted-fg")["metadata"].get("deletionTimestamp")
    cluster.delete(again)  # the garbage collector deletes the dependent
    time.sleep(QUIET_S)
    assert _jobs(cluster, run) == [], "a child was created for a resource being deleted"
    cluster.patch(run, {"metadata": {"finalizers": []}})  # the GC is done: the owner goes


def test_a_resource_created_again_under_its_name_gets_its_own_children(
    cluster: Cluster, operator: Operator, tmp_path: Path
):
    """Rule: a name is not an identity — an object deleted and created again is a new object (a new uid), while the
    old one's children stay until the garbage collector deletes them (for good with `--cascade=orphan`). The new
    incarnation's children must not meet the old ones' (409) nor be filed under the old owner."""
    first = _run(cluster, "reborn", tmp_path / "store")
    (old_job,) = wait_for("the first incarnation's Job", lambda: _jobs(cluster, first))
    cluster.delete(first)  # no garbage collector here: the old Job stays, as with --cascade=orphan
    second = _run(cluster, "reborn", tmp_path / "store")
    assert second["metadata"]["uid"] != first["metadata"]["uid"]
    (new_job,) = wait_for("the second incarnation's own Job", lambda: _jobs(cluster, second))
    assert new_job["metadata"]["name"] != old_job["metadata"]["name"]
    cluster.delete(old_job)


def test_a_relist_drops_what_was_deleted_while_the_watch_was_down(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Rule: after 410 Gone a client lists again and gets what is there now — never a DELETED for what was deleted in
    the gap. A Job deleted then must be dropped from what the operator knows, and its unit planned again."""
    run = _run(cluster, "ghost", tmp_path / "store")
    (job,) = wait_for("the run's Job", lambda: _jobs(cluster, run))
    cluster.on_loop(cluster.emulator.vanish("jobs", job["metadata"]["name"]))  # deleted, no event sent
    cluster.on_loop(cluster.emulator.expire())  # the watches end with 410 Gone: the operator lists again
    (again,) = wait_for(
        "the unit's Job made again after the relist",
        lambda: [j for j in _jobs(cluster, run) if j["metadata"]["uid"] != job["metadata"]["uid"]],
        timeout=60,
    )
    assert again["metadata"]["name"] == job["metadata"]["name"]  # the same attempt: it never ran


def test_a_spec_change_of_a_finished_resource_is_acted_on(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Rule: the API server bumps metadata.generation on every spec change (never on a status write); a controller
    acts on generation != status.observedGeneration — also for a resource it had finished."""
    run = _run(cluster, "changed", tmp_path / "store")
    (job,) = wait_for("the run's Job", lambda: _jobs(cluster, run))
    cluster.patch_status(job, {"conditions": [{"type": "Complete", "status": "True"}], "succeeded": 1})
    failed = wait_for("Failed (its Job wrote no result)", lambda: phase_of(cluster, run, "Failed"))
    assert failed["metadata"]["generation"] == 1 and failed["status"]["observedGeneration"] == 1
    changed = cluster.patch(run, {"spec": {"budget": 128}})
    assert changed["metadata"]["generation"] == 2
    wait_for(
        "the new generation observed",
        lambda: (
            (cluster.get(GROUP_VERSION, "RefPolicyRun", "changed").get("status") or {}).get("observedGeneration") == 2
        ),
    )


def test_a_finished_resource_keeps_no_children_in_memory(tmp_path: Path):
    """Rule: Kubernetes keeps a finished Job until its TTL or its owner's deletion, and a relist delivers it again;
    an operator that kept every finished resource's children would grow with every sweep ever run. A finished
    resource is settled: its children are dropped and not kept when they change or are listed again after a restart;
    a spec change reopens it and its children are listed again (its own emulator: the counts are the whole
    registry's)."""
    own = Cluster()
    op = _fresh_operator(own, tmp_path)
    try:
        run = _run(own, "settles", tmp_path / "store")
        (job,) = wait_for("the run's Job", lambda: _jobs(own, run))
        wait_for("the Job kept", lambda: op.health()["registry"]["children"] == 1)
        own.patch_status(job, {"conditions": [{"type": "Complete", "status": "True"}], "succeeded": 1})
        wait_for("Failed (its Job wrote no result)", lambda: phase_of(own, run, "Failed"))
        wait_for("the Job dropped", lambda: op.health()["registry"] == {"resources": 1, "children": 0, "settled": 1})
        own.patch_status(job, {"succeeded": 1, "failed": 0})  # a change of a settled resource's child: not kept
        op.stop()
        op.start()  # listed again after a restart: the run is finished, its Job is not kept
        wait_for("the operator's liveness endpoint", op.alive)
        wait_for("the run settled again", lambda: op.health()["registry"].get("settled") == 1)
        time.sleep(1.0)
        assert op.health()["registry"] == {"resources": 1, "children": 0, "settled": 1}
        own.patch(run, {"spec": {"budget": 128}})  # reopened: its Job is listed again and its attempt counted
        wait_for("the new generation observed", lambda: _status(own, run).get("observedGeneration") == 2)
        assert "RefPolicyRun/settles changed after it finished: 1 children listed again" in op.log.read_text()
        assert [j["metadata"]["uid"] for j in _jobs(own, run)] == [job["metadata"]["uid"]]  # no attempt made again
        assert _status(own, run)["phase"] == "Failed"  # its one attempt (LDM_MAX_RETRIES=1) was used up
        wait_for("settled again", lambda: op.health()["registry"] == {"resources": 1, "children": 0, "settled": 1})
    finally:
        op.stop()
        own.close()


def test_a_store_the_operator_cannot_reach_is_shown_in_status(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Rule: what a controller cannot do is reported on the object (a condition `kubectl describe` shows), not only
    in its own log. The operator reads the run's store with its own identity; when that fails the run keeps its
    phase with reason StorageError and the store's error, and the pass is retried."""
    down = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    run = _run(cluster, "store-down", tmp_path, storage={"uri": "s3://ldm-test/down", "endpoint": down})
    waiting = wait_for("the storage error in status", lambda: _status(cluster, run).get("waiting"))
    assert waiting["reason"] == "StorageError" and "s3://ldm-test/down" in waiting["message"], waiting
    assert _status(cluster, run)["phase"] == "Pending"
