"""`helm upgrade` and `helm uninstall` of charts/ldm on the real cluster, in the order docs/kubernetes.md gives
(*Uninstall*): the tier's last module, since it removes the release the other modules share."""

from __future__ import annotations

from typing import Any

from helpers.kube_cluster import NAMESPACE, OPERATOR, ROOT, Kube, operator_pods, ready, wait_for

LDM_KINDS = "envlibraries,candidatesweeps,refpolicyruns,pretrainjobs"


def unit_jobs(kube: Kube) -> dict[str, str]:
    """Job name → uid of every work unit's Job."""
    jobs = kube.get("jobs", selector="app.kubernetes.io/managed-by=ldm-operator")["items"]
    return {j["metadata"]["name"]: j["metadata"]["uid"] for j in jobs}


def ready_operator(kube: Kube, other_than: set[str]) -> dict[str, Any] | None:
    """A Ready operator pod whose uid is not in `other_than`."""
    return next((p for p in operator_pods(kube) if p["metadata"]["uid"] not in other_than and ready(p)), None)


def operator_uids(kube: Kube) -> set[str]:
    """The uids of the operator's pods."""
    return {p["metadata"]["uid"] for p in operator_pods(kube)}


def ldm_resources(kube: Kube) -> list[dict[str, Any]]:
    """Every LDM resource of the namespace."""
    return kube.get(LDM_KINDS).get("items", [])


def test_helm_upgrade_replaces_the_operator_and_adopts_what_exists(kube: Kube, release: str) -> None:
    before_jobs = unit_jobs(kube)
    before = {r["metadata"]["uid"]: (r.get("status") or {}).get("phase") for r in ldm_resources(kube)}
    old = operator_uids(kube)
    chart = str(ROOT / "charts" / "ldm")
    kube.helm(
        "upgrade",
        release,
        chart,
        "-n",
        NAMESPACE,
        "--reuse-values",
        "--set",
        "operator.maxRetries=3",
        "--wait",
        "--timeout",
        "300s",
    )
    deployment = kube.get("deployment", selector=OPERATOR)["items"][0]
    env = {e["name"]: e.get("value") for e in deployment["spec"]["template"]["spec"]["containers"][0]["env"]}
    assert env["LDM_MAX_RETRIES"] == "3", env
    wait_for("the upgraded operator's pod to be Ready", lambda: ready_operator(kube, old), 180)
    # the new operator lists everything and makes a pass over each resource: nothing is created again, no phase moves
    wait_for(
        "the old operator's pod to be gone",
        lambda: not old & operator_uids(kube),
        120,
    )
    after = {r["metadata"]["uid"]: (r.get("status") or {}).get("phase") for r in ldm_resources(kube)}
    assert after == before
    assert unit_jobs(kube) == before_jobs


def test_helm_uninstall_leaves_resources_that_delete_without_an_operator(kube: Kube, release: str) -> None:
    resources = ldm_resources(kube)
    assert resources, "the earlier modules left no LDM resource to uninstall around"
    kube.helm("uninstall", release, "-n", NAMESPACE, "--wait", "--timeout", "300s")
    assert not operator_pods(kube)  # the hook scaled it to 0, helm removed the rest
    assert not kube.get("deployment", selector=OPERATOR)["items"]
    # Helm never deletes CRDs: the resources stay, with no finalizer that only a running operator would remove
    crds = kube.kubectl("get", "crd", "-o", "name")
    assert all(f"{kind}.ldm.dev" in crds for kind in LDM_KINDS.split(",")), crds
    for resource in ldm_resources(kube):
        assert "ldm.dev/operator" not in resource["metadata"].get("finalizers", []), resource["metadata"]
    # deleting them later does not hang, and the garbage collector takes their Jobs with them
    kube.kubectl("delete", LDM_KINDS, "--all", "-n", NAMESPACE, "--timeout=120s")
    wait_for("the units' Jobs to be garbage-collected", lambda: not unit_jobs(kube), 180)
