"""Runs the infra/ flow (kind-agnostic: any cluster in KUBECONFIG) when a cluster is reachable; skipped otherwise."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.cluster


def _reachable() -> str:
    if not shutil.which("kubectl") or not shutil.which("helm"):
        return "kubectl and helm are needed on PATH"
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
