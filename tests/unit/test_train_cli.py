"""`ldmctl pretrain`: flags → a valid PretrainJob (printed on --dry-run), bad flags → an error naming the field."""

from __future__ import annotations

import yaml
from typer.testing import CliRunner

from ldm_core.cli import app


def test_pretrain_dry_run_prints_the_job_built_from_flags() -> None:
    result = CliRunner().invoke(
        app,
        [
            "pretrain",
            "--dataset",
            "s3://b/datasets/d",
            "--preset",
            "tiny",
            "--nodes",
            "2",
            "--gpus",
            "4",
            "--steps",
            "50",
            "--batch-size",
            "64",
            "--sampling",
            "temperature",
            "--temperature",
            "3",
            "--dry-run",
            "-o",
            "yaml",
        ],
    )
    assert result.exit_code == 0, result.output
    docs = [d for d in yaml.safe_load_all(result.stdout) if d and d["kind"] == "PretrainJob"]
    assert len(docs) == 1 and docs[0]["metadata"]["name"] == "ldm"
    doc = docs[0]
    spec = doc["spec"]
    assert (spec["dataset"], spec["preset"], spec["nodes"], spec["gpusPerNode"], spec["steps"]) == (
        "s3://b/datasets/d",
        "tiny",
        2,
        4,
        50,
    )
    assert (spec["batchSize"], spec["sampling"], spec["temperature"]) == (64, "temperature", 3.0)


def test_pretrain_local_dry_run_and_bad_flag() -> None:
    ok = CliRunner().invoke(app, ["pretrain", "--dataset", "./d", "--preset", "tiny", "--local", "--dry-run"])
    assert ok.exit_code == 0 and yaml.safe_load(ok.stdout)["spec"]["preset"] == "tiny"
    bad = CliRunner().invoke(app, ["pretrain", "--dataset", "./d", "--sampling", "uniform", "--local"])
    assert bad.exit_code == 2 and "--sampling" in bad.output  # a choice of the spec's Literal, checked by the CLI
