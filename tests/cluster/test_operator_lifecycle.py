"""The operator's lifecycle on the real control plane (infra/cluster): what kube-apiserver, the garbage collector and
a restart of the operator's pod do to a sweep in flight (issue 31, issue 24 item 2). Each test names its rule.

The sweep's probe catalog is written into the store first (by the probe unit, run here), so the sweep goes straight
to its trials: eight trial Jobs, the control plane's part of a sweep. Whether their pods run (the trainer image on
the node) does not matter to these rules; the tests look at the Jobs the operator creates and the Events it posts.
In .ci/cluster-tier.sh since it passed on infra/cluster (2026-12-22).
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from helpers.images import Images
from helpers.kube_cluster import NAMESPACE, ROOT, S3_SECRET, Kube, chart_values, operator_pods, ready, wait_for

from ldm_core.envs.libraries import get_library
from ldm_core.kube.manifests import LABEL_ATTEMPT, LABEL_OWNER_UID
from ldm_core.pipeline import machine, units
from ldm_core.pipeline.worker import run_unit
from ldm_core.specs import GROUP_VERSION, CandidateSweep, StorageRef

TRIALS = 8  # 2 envs x 2 candidates x 2 seeds
QUIET_S = 10.0  # how long "nothing is created" is watched (the operator answers a child's event within a second)


@pytest.fixture(scope="module")
def operator_release(kube: Kube, images: Images, store: dict[str, str]) -> str:
    """charts/ldm installed (or, after test_local_cluster, kept) with `helm upgrade --install --wait`."""
    chart = str(ROOT / "charts" / "ldm")
    kube.helm(
        "upgrade",
        "--install",
        "ldm",
        chart,
        "-n",
        NAMESPACE,
        "--wait",
        "--timeout",
        "300s",
        *chart_values(images),
    )
    wait_for("the operator's pod to be Ready", lambda: [p for p in operator_pods(kube) if ready(p)], 120)
    return "ldm"


def _sweep(name: str, store: dict[str, str]) -> dict[str, Any]:
    spec = {
        "library": "classic-control",
        "envs": ["CartPole-v1", "Acrobot-v1"],
        "refEnvs": ["CartPole-v1"],
        "candidates": ["C1", "C2"],
        "seeds": [0, 1],
        "budget": 64,
        "numEnvs": 1,
        "storage": {"uri": f"s3://ldm/{name}", "endpoint": store["endpoint"], "secretName": S3_SECRET},
    }
    return {"apiVersion": GROUP_VERSION, "kind": "CandidateSweep", "metadata": {"name": name}, "spec": spec}


def _probed(doc: dict[str, Any], store: dict[str, str]) -> None:
    """Run the sweep's probe unit here, into the store (through its local endpoint), as its probe Job would."""
    sweep = CandidateSweep.model_validate({**doc, "metadata": {**doc["metadata"], "namespace": NAMESPACE}})
    local = StorageRef(uri=sweep.spec.storage.uri, endpoint=store["local_endpoint"])
    probe = units.probe_unit(machine.probe_for(sweep, get_library("classic-control")), local)
    run_unit(probe)


def _jobs(kube: Kube, uid: str) -> list[dict[str, Any]]:
    return list(kube.get("jobs", selector=f"{LABEL_OWNER_UID}={uid}").get("items", []))


def _first_trials(kube: Kube, uid: str) -> list[dict[str, Any]]:
    """The sweep's first attempts of its trials (its trial pods run for real: a retry or the rank unit's Job may
    follow them, which the rules below do not count)."""
    return [
        j
        for j in _jobs(kube, uid)
        if j["metadata"]["labels"].get(LABEL_ATTEMPT) == "0"
        and j["spec"]["template"]["spec"]["containers"][0]["command"][-1] == "trial"
    ]


def _created_events(kube: Kube, uid: str) -> list[dict[str, Any]]:
    """The operator's `Created` Events of a resource (one per pass that created children), kept after it is gone."""
    events = kube.get("events").get("items", [])
    return [e for e in events if e["involvedObject"].get("uid") == uid and e.get("reason") == "Created"]


def _status(kube: Kube, name: str) -> dict[str, Any]:
    return dict(kube.get("candidatesweep", name).get("status") or {})


def _started(kube: Kube, store: dict[str, str], name: str) -> tuple[str, list[dict[str, Any]]]:
    doc = _sweep(name, store)
    _probed(doc, store)
    kube.apply([doc])
    uid = kube.get("candidatesweep", name)["metadata"]["uid"]
    try:
        jobs = wait_for(
            f"the {TRIALS} trial Jobs of {name}",
            lambda: len(trials := _first_trials(kube, uid)) == TRIALS and trials,
            120,
        )
    except pytest.fail.Exception:
        names = [j["metadata"]["name"] for j in _jobs(kube, uid)]
        pytest.fail(f"no {TRIALS} trial Jobs of {name} in 120 s: status {_status(kube, name)}, Jobs {names}")
    # the pass that created them names them in one Event after its creates: counted from here on
    wait_for(f"the Created Event of {name}'s trial Jobs", lambda: _created_events(kube, uid), 60)
    return uid, jobs


def test_an_operator_restart_mid_sweep_duplicates_nothing(
    kube: Kube, operator_release: str, s3_env: dict[str, str]
) -> None:
    """Rule: a controller is level-based — a new process lists the cluster and goes on from what is there. After
    the operator's pod is deleted (its Deployment starts another), every trial Job is the one there was, none is
    created again, and the sweep is not Failed."""
    uid, jobs = _started(kube, s3_env, "restarted")
    before = {j["metadata"]["uid"] for j in jobs}
    created = len(_created_events(kube, uid))
    (old,) = [p["metadata"]["name"] for p in operator_pods(kube)]
    kube.kubectl("delete", "pod", "-n", NAMESPACE, old, "--wait=true")
    wait_for("a new operator pod Ready", lambda: [p for p in operator_pods(kube) if ready(p)], 180)
    time.sleep(QUIET_S)
    assert {j["metadata"]["uid"] for j in _first_trials(kube, uid)} == before
    assert len(_created_events(kube, uid)) == created
    assert _status(kube, "restarted").get("phase") == "Running", _status(kube, "restarted")
    kube.kubectl("delete", "candidatesweep", "restarted", "-n", NAMESPACE, "--wait=false")


@pytest.mark.parametrize("propagation", ["foreground", "background"])
def test_a_deleted_sweep_gets_no_new_children(
    kube: Kube, operator_release: str, s3_env: dict[str, str], propagation: str
) -> None:
    """Rule: `kubectl delete --cascade=foreground` keeps the owner (deletionTimestamp, finalizer
    foregroundDeletion) while the garbage collector deletes its dependents, each DELETED waking the operator;
    `--cascade=background` deletes the owner first, then the dependents. Either way the operator creates nothing
    for a resource being deleted, and everything goes."""
    name = f"deleted-{propagation}"
    uid, _ = _started(kube, s3_env, name)
    created = len(_created_events(kube, uid))
    kube.kubectl("delete", "candidatesweep", name, "-n", NAMESPACE, f"--cascade={propagation}", "--wait=true")
    wait_for("every trial Job deleted by the garbage collector", lambda: not _jobs(kube, uid), 180)
    time.sleep(QUIET_S)
    assert not _jobs(kube, uid)
    assert len(_created_events(kube, uid)) == created, "children were created for a sweep being deleted"


def test_a_sweep_created_again_under_its_name_runs_its_own_trials(
    kube: Kube, operator_release: str, s3_env: dict[str, str]
) -> None:
    """Rule: a name is not an identity — a sweep deleted with `--cascade=orphan` leaves its Jobs (their owner
    reference removed by the garbage collector); the sweep created again under that name is a new object (a new
    uid) and gets its own trial Jobs at once, not 409s against the old ones and a wait for the resync."""
    old_uid, old_jobs = _started(kube, s3_env, "reborn")
    kube.kubectl("delete", "candidatesweep", "reborn", "-n", NAMESPACE, "--cascade=orphan", "--wait=true")
    kube.apply([_sweep("reborn", s3_env)])
    new_uid = kube.get("candidatesweep", "reborn")["metadata"]["uid"]
    assert new_uid != old_uid
    new_jobs = wait_for("the new sweep's own trial Jobs", lambda: len(_first_trials(kube, new_uid)) == TRIALS, 60)
    assert new_jobs
    names = {j["metadata"]["name"] for j in _jobs(kube, new_uid)}
    assert not names & {j["metadata"]["name"] for j in old_jobs}
    kube.kubectl("delete", "candidatesweep", "reborn", "-n", NAMESPACE, "--wait=false")
    kube.kubectl("delete", "jobs", "-n", NAMESPACE, "-l", f"{LABEL_OWNER_UID}={old_uid}", "--wait=false")
