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

from helpers.images import Images

ROOT = Path(__file__).resolve().parents[2]
INFRA = ROOT / "infra" / "cluster"
KUBECONFIG = Path(os.environ.get("LDM_KUBECONFIG", "/var/lib/ldm-cluster/kubeconfig"))
NAMESPACE = "ldm-system"
# the local cluster's store's Secret (infra/cluster/s3.yaml): its name and dev credentials
_S3_SECRET_DOC = next(d for d in yaml.safe_load_all((INFRA / "s3.yaml").read_text()) if d and d["kind"] == "Secret")
S3_SECRET = _S3_SECRET_DOC["metadata"]["name"]
S3_CREDENTIALS = _S3_SECRET_DOC["stringData"]
OPERATOR = "app.kubernetes.io/name=ldm-operator"  # the chart's operator pods (and its uninstall hook's)
PIPELINE = ROOT / "examples" / "k8s" / "pipeline.yaml"  # the README's by-hand example, applied as written


def pipeline_docs() -> list[dict[str, Any]]:
    """The example pipeline's documents."""
    return [d for d in yaml.safe_load_all(PIPELINE.read_text()) if d]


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

    def attempt(self, *args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
        """`kubectl ARGS` that may fail: the finished process, for its exit status and stderr."""
        env = {**os.environ, "KUBECONFIG": str(self.kubeconfig)}
        cmd = [str(self.bin / "kubectl"), *args]
        return subprocess.run(cmd, input=stdin, capture_output=True, text=True, env=env, timeout=120)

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


def operator_pods(kube: Kube) -> list[dict[str, Any]]:
    """The operator's pods (not the uninstall hook's)."""
    pods = kube.get("pods", selector=OPERATOR)["items"]
    return [p for p in pods if "job-name" not in p["metadata"].get("labels", {})]


def ready(pod: dict[str, Any]) -> bool:
    """Whether the kubelet reports the pod Ready (its probes pass)."""
    conditions = pod.get("status", {}).get("conditions") or []
    return any(c["type"] == "Ready" and c["status"] == "True" for c in conditions)


def chart_values(images: Images) -> list[str]:
    """`helm` arguments: infra/cluster/values.yaml (the local cluster's values, as the README installs the chart)
    with this tier's image references (TAG)."""
    args = ["-f", str(INFRA / "values.yaml"), "--set", f"images.envlibRegistry={images.registry}"]
    for name in ("operator", "trainer", "pretrain"):
        repository, tag = getattr(images, name).rsplit(":", 1)
        args += ["--set", f"images.{name}.repository={repository}", "--set-string", f"images.{name}.tag={tag}"]
    return args
