"""Runs the infra/up.sh flow (a kind cluster, Docker) when kind and a cluster are reachable; skipped otherwise.
The local cluster of infra/cluster is tested by test_local_cluster.py."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.cluster


def _reachable() -> str:
    if not all(shutil.which(tool) for tool in ("kind", "docker", "kubectl", "helm")):
        return "kind, docker, kubectl and helm are needed on PATH (infra/up.sh makes a kind cluster)"
    if not (os.environ.get("KUBECONFIG") or (Path.home() / ".kube" / "config").exists()):
        return "no KUBECONFIG / ~/.kube/config"
    probe = subprocess.run(["kubectl", "version", "--request-timeout=5s"], capture_output=True, text=True)
    return "" if probe.returncode == 0 else f"cluster not reachable: {probe.stderr.strip()[:200]}"


@pytest.fixture(scope="module", autouse=True)
def cluster() -> None:
    reason = _reachable()
    if reason:
        pytest.skip(f"no Kubernetes cluster ({reason}); run infra/up.sh with Docker + kind to get one")


def test_infra_flow_runs_a_tiny_sweep() -> None:
    env = {**os.environ, "SKIP_BUILD": os.environ.get("SKIP_BUILD", "")}
    subprocess.run(["bash", str(ROOT / "infra" / "up.sh")], cwd=ROOT, env=env, check=True, timeout=3600)
    out = subprocess.run(
        [
            "kubectl",
            "-n",
            "ldm-system",
            "get",
            "candidatesweep",
            "kind-tiny",
            "-o",
            "jsonpath={.status.phase} {.status.selected}",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.startswith("Succeeded")
