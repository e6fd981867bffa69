"""Test kit of the cluster tier (tests/cluster): kubectl and helm against the local cluster of infra/cluster."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
INFRA = ROOT / "infra" / "cluster"
KUBECONFIG = Path(os.environ.get("LDM_KUBECONFIG", "/var/lib/ldm-cluster/kubeconfig"))
NAMESPACE = "ldm-system"
S3_SECRET = "ldm-s3"
S3_CREDENTIALS = {"AWS_ACCESS_KEY_ID": "ldm-cluster", "AWS_SECRET_ACCESS_KEY": "ldm-cluster-secret"}
RESTRICTED = {
    "runAsNonRoot": True,
    "allowPrivilegeEscalation": False,
    "capabilities": {"drop": ["ALL"]},
    "seccompProfile": {"type": "RuntimeDefault"},
}


def wait_for(what: str, probe: Callable[[], Any], timeout: float, every: float = 2.0) -> Any:
    """Poll `probe` until it returns something truthy; fail naming `what` after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


@dataclass(frozen=True)
class Kube:
    """kubectl and helm (infra/cluster/build's pinned programs) against the local cluster."""

    bin: Path
    kubeconfig: Path

    def run(self, program: str, *args: str, stdin: str | None = None, check: bool = True, timeout: float = 300) -> str:
        """Run kubectl or helm; its stdout. A failure fails the test with the command's stderr."""
        env = {**os.environ, "KUBECONFIG": str(self.kubeconfig)}
        cmd = [str(self.bin / program), *args]
        out = subprocess.run(cmd, input=stdin, capture_output=True, text=True, env=env, timeout=timeout)
        if check and out.returncode != 0:
            pytest.fail(f"`{program} {' '.join(args)}` failed ({out.returncode}): {out.stderr.strip()[-2000:]}")
        return out.stdout

    def attempt(self, *args: str) -> subprocess.CompletedProcess[str]:
        """`kubectl ARGS` that may fail: the finished process, for its exit status and stderr."""
        env = {**os.environ, "KUBECONFIG": str(self.kubeconfig)}
        return subprocess.run([str(self.bin / "kubectl"), *args], capture_output=True, text=True, env=env, timeout=120)

    def kubectl(self, *args: str, stdin: str | None = None, check: bool = True, timeout: float = 300) -> str:
        """`kubectl ARGS`; its stdout."""
        return self.run("kubectl", *args, stdin=stdin, check=check, timeout=timeout)

    def helm(self, *args: str, timeout: float = 600) -> str:
        """`helm ARGS`; its stdout."""
        return self.run("helm", *args, timeout=timeout)

    def apply(self, docs: list[dict[str, Any]], namespace: str = NAMESPACE) -> None:
        """`kubectl apply -f -` of a multi-document YAML."""
        self.kubectl("apply", "-n", namespace, "-f", "-", stdin=yaml.safe_dump_all(docs))

    def get(self, kind: str, name: str = "", namespace: str = NAMESPACE, selector: str = "") -> dict[str, Any]:
        """One object (or, without a name, the list) as a dict; {} when it does not exist."""
        args = ["get", kind, *([name] if name else []), "-n", namespace, "-o", "json"]
        out = self.kubectl(*args, *(["-l", selector] if selector else []), check=False)
        return json.loads(out) if out.strip() else {}
