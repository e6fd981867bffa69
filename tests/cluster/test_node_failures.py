"""Failures only a node shows, on the real kubelet: a trial's pod killed while it trains (its unit runs again and
the sweep still finishes) and an image that does not exist (the kubelet's reason in the parent's status)."""

from __future__ import annotations

from typing import Any

from helpers.kube_cluster import NAMESPACE, Kube, pipeline_docs, wait_for


def running_trial(kube: Kube, sweep: str) -> dict[str, Any] | None:
    """A trial pod of `sweep` whose trainer has been running (the env server started: the sidecar's probe passed)."""
    for pod in kube.get("pods", selector=f"ldm.dev/owner-kind=CandidateSweep,ldm.dev/owner={sweep}")["items"]:
        if not pod["spec"].get("initContainers") or pod["metadata"]["labels"]["ldm.dev/unit"].startswith("probe"):
            continue  # a trial: the sweep's units with the env server beside them, other than its probe
        trainer = {c["name"]: c for c in pod.get("status", {}).get("containerStatuses") or []}.get("trainer", {})
        if "running" in trainer.get("state", {}):
            return pod
    return None


def phase(kube: Kube, kind: str, name: str) -> str:
    """The resource's phase ('' before the operator's first pass)."""
    return (kube.get(kind, name).get("status") or {}).get("phase", "")


def test_a_trial_pod_killed_mid_run_runs_again_and_the_sweep_finishes(
    kube: Kube, release: str, library_image: str
) -> None:
    (library,) = [d for d in pipeline_docs() if d["kind"] == "EnvLibrary"]
    sweep = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "CandidateSweep",
        "metadata": {"name": "killed"},
        "spec": {
            "library": library["metadata"]["name"],
            "envs": ["CartPole-v1"],
            "refEnvs": ["CartPole-v1"],
            "candidates": ["C1"],
            "budget": 4096,  # long enough to be killed while it trains
            "refBudget": 1024,
            "numEnvs": 1,
            "seeds": [0],
            "topN": 1,
            "maxRefEnvs": 1,
            "curation": {"finalPolicyCheck": False},
        },
    }
    kube.apply([library, sweep])
    pod = wait_for("a running trial pod", lambda: running_trial(kube, "killed"), 300)
    unit = pod["metadata"]["labels"]["ldm.dev/unit"]
    kube.kubectl("delete", "pod", "-n", NAMESPACE, pod["metadata"]["name"], "--grace-period=1", "--wait=true")
    final = wait_for(
        "the sweep to finish",
        lambda: (
            phase(kube, "candidatesweep", "killed") in ("Succeeded", "Failed")
            and phase(kube, "candidatesweep", "killed")
        ),
        900,
        every=5,
    )
    assert final == "Succeeded", kube.get("candidatesweep", "killed")["status"]
    # the killed pod's unit ran again, in a pod of its own, to the end
    pods = kube.get("pods", selector=f"ldm.dev/owner=killed,ldm.dev/unit={unit}")["items"]
    again = [p for p in pods if p["metadata"]["uid"] != pod["metadata"]["uid"]]
    assert any(p["status"]["phase"] == "Succeeded" for p in again), [
        (p["metadata"]["name"], p["status"]["phase"]) for p in pods
    ]


def test_an_image_that_does_not_exist_is_named_in_the_status(kube: Kube, release: str) -> None:
    image = "ldm.local/ldm-envlib-absent:1"
    library = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "EnvLibrary",
        "metadata": {"name": "absent"},
        "spec": {"image": image, "envIds": ["CartPole-v1"]},
    }
    kube.apply([library])

    def stuck() -> dict[str, Any] | None:
        conditions = (kube.get("envlibrary", "absent").get("status") or {}).get("conditions") or []
        running = {c["type"]: c for c in conditions}.get("Running", {})
        return running if running.get("reason") in ("ErrImageNeverPull", "ErrImagePull", "ImagePullBackOff") else None

    # the operator looks at a child's pods once it has been unready for LDM_STUCK_AFTER_S (60 s)
    condition = wait_for("the image's reason in the EnvLibrary's status", stuck, 240)
    assert condition["reason"] == "ErrImageNeverPull"  # the chart's images.pullPolicy: Never (no registry here)
    assert image in condition["message"] and "env-server" in condition["message"], condition
    assert phase(kube, "envlibrary", "absent") == "Running"  # stuck, not Failed: an image can still arrive
    kube.kubectl("delete", "envlibrary", "-n", NAMESPACE, "absent", "--timeout=120s")
