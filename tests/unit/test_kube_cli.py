"""`ldmctl … --dry-run -o yaml` prints what would be created (resource + the operator's TrainJob), all valid."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.kube.validate import manifest_errors

LDMCTL = str(Path(sys.executable).parent / "ldmctl")
ROOT = Path(__file__).resolve().parents[2]


def _docs(args: list[str]) -> list[dict]:
    out = subprocess.run([LDMCTL, *args], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    return [d for d in yaml.safe_load_all(out) if d]


PRETRAIN_2X8 = ["pretrain", "--nodes", "2", "--gpus", "8", "--dataset", "s3://b/datasets/d/manifest.json"]


def test_pretrain_dry_run_shows_a_trainjob_by_default() -> None:
    docs = _docs([*PRETRAIN_2X8, "--dry-run", "-o", "yaml"])
    assert [d["kind"] for d in docs] == ["PretrainJob", "TrainJob"]
    for d in docs:
        assert manifest_errors(d) == []
    trainer = docs[1]["spec"]["trainer"]
    assert (trainer["numNodes"], trainer["numProcPerNode"]) == (2, 8)
    assert docs[1]["spec"]["runtimeRef"]["name"] == "torch-distributed"


def test_apply_dry_run_validates_without_a_cluster() -> None:
    docs = _docs(["apply", "-f", "examples/k8s/sweep-classic-control.yaml", "--dry-run", "-o", "yaml"])
    assert [d["kind"] for d in docs] == ["CandidateSweep"] and manifest_errors(docs[0]) == []


def test_unknown_kind_is_a_clear_error() -> None:
    proc = subprocess.run(
        [LDMCTL, "get", "widgets"],
        capture_output=True,
        text=True,
        env={"KUBECONFIG": "/nonexistent", "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode != 0 and "unknown kind 'widgets'" in proc.stderr


VALUES = {
    "storage": {"uri": "s3://ldm/store", "endpoint": "http://minio:9000", "secretName": "ldm-s3"},
    "imagePullSecrets": ["regcred"],
    "images": {"envlibRegistry": "reg.example/envlibs"},
    "workUnits": {"serviceAccountName": "ldm-units"},
}
LIBRARY_AND_SWEEP = """\
apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata: {name: classic-control}
spec: {envIds: [CartPole-v1], imports: [gymnasium]}
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata: {name: classic-control}
spec: {library: classic-control, envs: [CartPole-v1], refEnvs: [CartPole-v1], candidates: [C1, C8], budget: 256,
       numEnvs: 1, seeds: [0]}
---
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata: {name: 308m}
spec: {dataset: s3://b/datasets/d/manifest.json, nodes: 2, gpusPerNode: 8}
"""


def _files(tmp_path: Path) -> tuple[Path, Path]:
    spec, values = tmp_path / "spec.yaml", tmp_path / "values.yaml"
    spec.write_text(LIBRARY_AND_SWEEP)
    values.write_text(yaml.safe_dump(VALUES))
    return spec, values


def test_apply_dry_run_children_renders_what_the_operator_creates_first(tmp_path: Path) -> None:
    """The children under a Helm install with these values: the library's and the sweep's probe Jobs (distinct
    names, the env server sidecar listening where the kubelet probes) and the TrainJob (DNS-1035 name, output
    rebased onto the chart's store); all valid."""
    spec, values = _files(tmp_path)
    docs = _docs(["apply", "-f", str(spec), "--dry-run", "-o", "yaml", "--children", "--values", str(values)])
    assert [d["kind"] for d in docs] == ["EnvLibrary", "CandidateSweep", "PretrainJob", "Job", "Job", "TrainJob"]
    for d in docs:
        assert manifest_errors(d) == [], d["metadata"]["name"]
    lib_job, sweep_job, ptjob = docs[3:]
    assert {lib_job["metadata"]["ownerReferences"][0]["kind"], sweep_job["metadata"]["ownerReferences"][0]["kind"]} == {
        "EnvLibrary",
        "CandidateSweep",
    }
    assert lib_job["metadata"]["name"] != sweep_job["metadata"]["name"]
    pod = lib_job["spec"]["template"]["spec"]
    assert pod["imagePullSecrets"] == [{"name": "regcred"}] and pod["serviceAccountName"] == "ldm-units"
    sidecar = pod["initContainers"][0]
    assert sidecar["image"].startswith("reg.example/envlibs/ldm-envlib-classic-control:s-")
    assert sidecar["args"][:4] == ["--listen", "tcp://127.0.0.1:5555", "--health", "tcp://:5556"]
    assert pod["containers"][0]["envFrom"] == [{"secretRef": {"name": "ldm-s3"}}]
    assert ptjob["metadata"]["name"][0].isalpha()
    trainer = ptjob["spec"]["trainer"]
    resource = json.loads(trainer["args"][trainer["args"].index("--unit") + 1])["args"]["job"]
    assert resource["spec"]["output"] == "s3://ldm/store/models/ldm"


def test_apply_dry_run_children_with_an_observed_catalog_shows_the_trials(tmp_path: Path) -> None:
    """With the library's probe catalog in the observed store, the sweep's first children are its trial Jobs."""
    from ldm_core.envs.probe import probe_library
    from ldm_core.kube.dryrun import chart_settings
    from ldm_core.kube.manifests import for_cluster
    from ldm_core.pipeline.machine import probe_for
    from ldm_core.specs import load_documents

    spec, values = _files(tmp_path)
    lib, sweep, _ = load_documents(spec)
    settings, _ = chart_settings(values)
    probe_library(
        probe_for(for_cluster(sweep, settings), for_cluster(lib, settings)),
        str(tmp_path / "store"),
        isolation="inprocess",
        progress=False,
    )
    docs = _docs(
        [
            "apply",
            "-f",
            str(spec),
            "--dry-run",
            "-o",
            "yaml",
            "--children",
            "--values",
            str(values),
            "--observe-store",
            str(tmp_path / "store"),
        ]
    )
    trials = [
        d for d in docs if d["kind"] == "Job" and d["metadata"]["labels"]["ldm.dev/owner-kind"] == "CandidateSweep"
    ]
    assert len(trials) == 2
    for job in trials:
        container = job["spec"]["template"]["spec"]["containers"][0]
        assert container["command"] == ["ldmctl", "internal", "unit", "trial"]
        unit = json.loads(container["args"][container["args"].index("--unit") + 1])
        assert unit["kind"] == "trial" and unit["args"]["candidate"] in ("C1", "C8")
        assert job["spec"]["template"]["spec"]["initContainers"][0]["name"] == "env-server"


def test_apply_dry_run_bad_values_is_a_clear_error(tmp_path: Path) -> None:
    spec, values = _files(tmp_path)
    values.write_text(yaml.safe_dump({"storage": {"uri": "ftp://nope"}}))
    proc = subprocess.run(
        [LDMCTL, "apply", "-f", str(spec), "--dry-run", "-o", "yaml", "--children", "--values", str(values)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert proc.returncode != 0 and "/storage/uri" in proc.stderr


def test_apply_dry_run_children_with_the_pytorchjob_backend(tmp_path: Path) -> None:
    """The chart's `pretrain.backend: pytorchjob` (older clusters): the PretrainJob's child is a PyTorchJob."""
    spec, values = _files(tmp_path)
    values.write_text(yaml.safe_dump({**VALUES, "pretrain": {"backend": "pytorchjob"}}))
    docs = _docs(["apply", "-f", str(spec), "--dry-run", "-o", "yaml", "--children", "--values", str(values)])
    (ptjob,) = [d for d in docs if d["kind"] == "PyTorchJob"]
    assert manifest_errors(ptjob) == []
    replicas = ptjob["spec"]["pytorchReplicaSpecs"]
    assert (replicas["Master"]["replicas"], replicas["Worker"]["replicas"]) == (1, 1)


def test_pretrain_flags_are_derived_from_the_spec() -> None:
    """`ldmctl pretrain`'s spec flags take type, choices and help from PretrainJobSpec (issue 25 item 6): a preset
    added to the spec is a choice of --preset with no CLI edit, and a bad value is a usage error (exit 2)."""
    from typing import get_args

    from ldm_core.cli.train import SPEC_FLAGS
    from ldm_core.specs import PretrainJobSpec

    assert set(SPEC_FLAGS.values()) <= set(PretrainJobSpec.model_fields)
    runner = CliRunner()
    shown = runner.invoke(app, ["pretrain", "--help"], env={"COLUMNS": "250"}).output
    presets = get_args(PretrainJobSpec.model_fields["preset"].annotation)
    assert "|".join(presets) in shown and PretrainJobSpec.model_fields["steps"].description in shown
    bad = runner.invoke(app, ["pretrain", "--preset", "9B", "--local", "--dry-run"])
    assert bad.exit_code == 2 and "--preset" in bad.output
    ok = runner.invoke(app, [*PRETRAIN_2X8, "--steps", "7", "--no-compile", "--dry-run", "-o", "yaml"])
    assert ok.exit_code == 0 and "steps: 7" in ok.output and "compile: false" in ok.output, ok.output
