"""`ldmctl … --dry-run -o yaml` prints what would be created (resource + the operator's PyTorchJob), all valid."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from ldm_core.kube.validate import manifest_errors

LDMCTL = str(Path(sys.executable).parent / "ldmctl")
ROOT = Path(__file__).resolve().parents[2]


def _docs(args: list[str]) -> list[dict]:
    out = subprocess.run([LDMCTL, *args], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    return [d for d in yaml.safe_load_all(out) if d]


def test_pretrain_dry_run_shows_the_pytorchjob() -> None:
    docs = _docs(["pretrain", "--nodes", "2", "--gpus", "8", "--dataset", "s3://b/datasets/d/manifest.json",
                  "--dry-run", "-o", "yaml"])
    assert [d["kind"] for d in docs] == ["PretrainJob", "PyTorchJob"]
    for d in docs:
        assert manifest_errors(d) == []
    replicas = docs[1]["spec"]["pytorchReplicaSpecs"]
    assert (replicas["Master"]["replicas"], replicas["Worker"]["replicas"]) == (1, 1)
    assert docs[1]["spec"]["nprocPerNode"] == "8"


def test_apply_dry_run_validates_without_a_cluster() -> None:
    docs = _docs(["apply", "-f", "examples/k8s/sweep-classic-control.yaml", "--dry-run", "-o", "yaml"])
    assert [d["kind"] for d in docs] == ["CandidateSweep"] and manifest_errors(docs[0]) == []


def test_unknown_kind_is_a_clear_error() -> None:
    proc = subprocess.run([LDMCTL, "get", "widgets"], capture_output=True, text=True,
                          env={"KUBECONFIG": "/nonexistent", "PATH": "/usr/bin:/bin"})
    assert proc.returncode != 0 and "unknown kind 'widgets'" in proc.stderr
