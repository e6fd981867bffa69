"""Evaluation during training: `evaluateEvery` snapshots are evaluated in separate processes while training goes
on; the progress figure (envs ≥ 80% / ≥ 100% against transitions processed) and its comparison across jobs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.evaluate.progress import training_progress
from ldm_core.layout import progress_prefix, progress_report_key
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.metrics import read_metrics
from ldm_core.train.trainer import train


@pytest.mark.slow
def test_checkpoints_are_evaluated_during_training_and_drawn(tmp_path: Path) -> None:
    dataset = write_rollout_dataset(
        open_store(str(tmp_path / "data")), envs=("CartPole-v1", "Pendulum-v1"), streams=1, steps=200
    )
    evaluation = {"rollouts": 1, "episodes": 1, "maxStepsPerEpisode": 20}
    outs = []
    for preset_lr, name in ((1e-3, "a"), (3e-3, "b")):
        out = tmp_path / name
        spec = PretrainJobSpec(
            dataset=dataset,
            output=str(out),
            preset="tiny",
            context=16,
            steps=4,
            batchSize=4,
            checkpointEvery=2,
            evaluateEvery=2,
            lr=preset_lr,
            seed=1,
            evaluation=evaluation,
        )
        summary = train(spec, progress=False)
        assert set(summary["progress"]) == {"png", "csv", "json"}
        outs.append(out)
    store = open_store(str(outs[0]))
    for step in (2, 4):
        assert store.exists(progress_prefix(step) + "model/config.json")
    rows = training_progress(store)
    metrics = read_metrics(store)
    assert [r["step"] for r in rows] == [2, 4]
    assert rows[1]["transitions"] == sum(m["transitions"] for m in metrics) == 4 * 4 * 16
    assert all(r["envs"] == 2 and 0 <= r["at_least_100pct"] <= r["at_least_80pct"] <= 2 for r in rows)
    assert store.get_bytes(progress_report_key("png"))[:4] == b"\x89PNG"
    result = CliRunner().invoke(
        app,
        [
            "report",
            "--progress",
            "--compare",
            str(outs[0]),
            str(outs[1]),
            "--out",
            str(tmp_path / "cmp"),
            "--label",
            "lr",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    got = json.loads(result.output.strip().splitlines()[-1])
    assert set(got["points"]) == {str(outs[0]), str(outs[1])}
    assert (tmp_path / "cmp" / "compare" / "lr-progress.png").read_bytes()[:4] == b"\x89PNG"
    csv = (tmp_path / "cmp" / "compare" / "lr-progress.csv").read_text().splitlines()
    assert len(csv) == 1 + 4
