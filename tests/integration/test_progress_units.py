"""The cluster's path of evaluation during training, for real and without a cluster: a trainer with
`LDM_PROGRESS_SNAPSHOTS_ONLY=1` (as the PyTorchJob's container has it) only saves its snapshots; the planner asks for
their `progress` units; running them (`run_unit`, what each Job's container does) evaluates each real snapshot on
its env and then draws the report — the same records the local trainer writes."""

from __future__ import annotations

from pathlib import Path

import pytest

from ldm_core import layout
from ldm_core.envs.libraries import builtin_libraries
from ldm_core.evaluate.progress import SNAPSHOTS_ONLY_ENV, training_progress
from ldm_core.pipeline import machine, units, worker
from ldm_core.specs import PretrainJob
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.job import run_pretrain_job


def _units(step: machine.Step) -> list[units.Unit]:
    return [a.unit for a in step.actions if isinstance(a, machine.RunUnit)]


@pytest.mark.slow  # ~30 s on the shared 2-core machine: a training, two evaluations on CartPole, the report
def test_snapshots_only_trainer_then_progress_units_evaluate_and_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = open_store(str(tmp_path / "data"))
    dataset = write_rollout_dataset(data, envs=("CartPole-v1",), streams=1, steps=100)
    key = dataset.rsplit("/data/", 1)[1]
    manifest = data.get_json(key)  # the sample's runs name the bare API; a pipeline's name their EnvLibrary
    data.put_json(key, {**manifest, "runs": [{**r, "library": "classic-control"} for r in manifest["runs"]]})
    job = PretrainJob.model_validate(
        {
            "metadata": {"name": "snap"},
            "spec": {
                "dataset": dataset,
                "output": str(tmp_path / "out"),
                "preset": "tiny",
                "context": 16,
                "steps": 4,
                "batchSize": 4,
                "checkpointEvery": 2,
                "evaluateEvery": 2,
                "lr": 1e-3,
                "seed": 1,
                "evaluation": {"rollouts": 1, "episodes": 1, "maxStepsPerEpisode": 20},
            },
        }
    )
    monkeypatch.setenv(SNAPSHOTS_ONLY_ENV, "1")
    summary = run_pretrain_job(job, progress=False)
    monkeypatch.delenv(SNAPSHOTS_ONLY_ENV)
    out = open_store(str(tmp_path / "out"))
    assert "progress" not in summary  # no report from the trainer: the executor writes it
    assert all(out.exists(layout.progress_model_config_key(s)) for s in (2, 4))
    assert not [k for k in out.list(layout.PROGRESS) if k.endswith("evaluation.json")]  # nor evaluations

    libs = builtin_libraries()
    obs = machine.Observed(lambda ref: open_store(ref.uri), lambda name: libs[name])
    job = job.model_copy(update={"spec": job.spec.model_copy(update={"evaluation": None})})  # snapshots only
    planned = _units(machine.step(job, obs))
    assert [u.id for u in planned] == ["progress-00000002", "progress-00000004"]
    for unit in planned:
        result = worker.run_unit(units.Unit.from_json(unit.arg()))  # as the Job's container receives it
        assert result["step"] == unit.args["step"] and result["envs"] == 1
    (report,) = _units(machine.step(job, obs))
    assert report.id == units.PROGRESS_REPORT_ID
    assert set(worker.run_unit(report)) == {"png", "csv", "json"}
    done = machine.step(job, obs)
    assert done.phase == "Succeeded" and done.status["snapshots"] == {"saved": 2, "evaluated": 2}
    rows = training_progress(out)
    assert [(r["step"], r["transitions"]) for r in rows] == [(2, 2 * 4 * 16), (4, 4 * 4 * 16)]
    assert out.get_bytes(layout.progress_report_key("png"))[:4] == b"\x89PNG"
