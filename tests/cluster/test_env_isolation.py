"""A trial's env server is reachable only by its own trainer (issue 26 item 7), on the real cluster.

The trial pod is the operator's rendering: the env-library image's server as the native sidecar
(`manifests.env_server_container`: protocol on 127.0.0.1, health port on the pod address, the library's declared
imports) in `manifests.pod_spec`, admitted where PodSecurity enforces `restricted`, started once the kubelet's
startup probe of the health port passes. Its main container stands in for the trainer (the trainer image is not
loaded in this tier: tests/cluster/conftest.py) and speaks the protocol to 127.0.0.1 as the trainer does.
A second pod then tries what any pod of the cluster could: dial the protocol port on the trial pod's IP (refused:
nothing listens there), send a hello, garbage and a burst of connections to the health port (silence). The trial's
server still serves its trainer afterwards, has not restarted, and refuses a `make` of an undeclared module.

This cluster's CNI is the bridge plugin, which does not enforce NetworkPolicy: what holds here is the loopback
binding, not the chart's NetworkPolicy (tests/integration/test_helm_chart.py checks what that selects).
"""

from __future__ import annotations

import json
from typing import Any

from helpers.env_peer import SCRIPT, SERVED
from helpers.kube_cluster import Kube, wait_for

from ldm_core.envs.libraries import get_library
from ldm_core.kube import manifests
from ldm_core.kube.settings import ClusterSettings
from ldm_core.specs import Scheduling

NS = "ldm-env-isolation"
PYTHON = "/opt/venv/bin/python"


def _pod(name: str, spec: dict[str, Any]) -> dict[str, Any]:
    return {"apiVersion": "v1", "kind": "Pod", "metadata": {"name": name, "namespace": NS}, "spec": spec}


def _peer(image: str, args: list[str], settings: ClusterSettings) -> dict[str, Any]:
    """A container of the env-library image running the peer script (tests/helpers/env_peer.py)."""
    return {
        "name": "peer",
        "image": image,
        "imagePullPolicy": "Never",
        "command": [PYTHON, "-c", SCRIPT, *args],
        "resources": {"requests": {"cpu": "50m", "memory": "64Mi"}, "limits": {"memory": "256Mi"}},
        "securityContext": manifests.container_security(True, settings),
        "volumeMounts": [{"name": "tmp", "mountPath": "/tmp"}],
    }


def _logs(kube: Kube, pod: str, container: str) -> dict[str, Any]:
    return json.loads(kube.kubectl("logs", "-n", NS, pod, "-c", container).strip().splitlines()[-1])


def test_a_second_pod_cannot_step_make_or_crash_a_trials_env_server(kube: Kube, envlib_image: str) -> None:
    settings = ClusterSettings(
        image_pull_policy="Never",
        run_as_user=1000,
        envlib_resources={"requests": {"cpu": "50m", "memory": "128Mi"}, "limits": {"memory": "512Mi"}},
    )
    library = get_library("classic-control")
    sidecar = manifests.env_server_container(library, settings)
    sidecar["image"] = envlib_image  # the tier's build of the library's image, loaded on the node
    port, health = settings.env_server_port, settings.env_server_health_port
    # the trainer's stand-in waits to be asked (kubectl exec), as long as the test needs
    trainer = _peer(envlib_image, [], settings)
    trainer.update(name="trainer", command=[PYTHON, "-c", "import time; time.sleep(900)"])
    trial = _pod("trial", manifests.pod_spec([trainer], Scheduling(), settings, init_containers=[sidecar]))
    kube.kubectl("create", "namespace", NS)
    try:
        kube.apply([trial], namespace=NS)  # admitted under `restricted` (the cluster's enforced default)
        wait_for(
            "the trial pod to run (its sidecar's startup probe of the health port passed)",
            lambda: kube.get("pod", "trial", NS).get("status", {}).get("phase") == "Running",
            180,
        )
        ip = kube.get("pod", "trial", NS)["status"]["podIP"]
        use = [PYTHON, "-c", SCRIPT, "use", "127.0.0.1", str(port)]
        before = json.loads(kube.kubectl("exec", "-n", NS, "trial", "-c", "trainer", "--", *use).strip())
        assert before == SERVED
        intruder = manifests.pod_spec(
            [_peer(envlib_image, ["attack", ip, str(port), str(health)], settings)], Scheduling(), settings
        )
        kube.apply([_pod("intruder", intruder)], namespace=NS)
        wait_for(
            "the intruder pod to finish",
            lambda: kube.get("pod", "intruder", NS).get("status", {}).get("phase") in ("Succeeded", "Failed"),
            180,
        )
        seen = _logs(kube, "intruder", "peer")
        assert seen["protocol"] == {"connect": "ConnectionRefusedError"}, seen  # cannot step, cannot make
        assert seen["health_hello"] == seen["health_garbage"] == "silent", seen  # the health port speaks nothing
        assert seen["health_flood"] == 200, seen
        after = json.loads(kube.kubectl("exec", "-n", NS, "trial", "-c", "trainer", "--", *use).strip())
        assert after == before  # not crashed: its own trainer is still served
        status = kube.get("pod", "trial", NS)["status"]
        (server,) = status["initContainerStatuses"]
        assert server["restartCount"] == 0 and server["started"], server
    finally:
        kube.kubectl("delete", "namespace", NS, "--wait=false", check=False)
