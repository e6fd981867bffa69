"""Training loop: exact resume, DDP == single process, checkpoint rotation, resume guard, metrics."""

from __future__ import annotations

import pytest
import torch

from ldm_core.model.checkpoint import load_model
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset
from ldm_core.specs.pretrain import PretrainJob, PretrainJobSpec
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.checkpoint import LATEST, load_latest
from ldm_core.train.distributed import spawn_local
from ldm_core.train.metrics import read_metrics
from ldm_core.train.trainer import ResumeMismatch, train


@pytest.fixture(scope="module")
def dataset_uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    return write_rollout_dataset(open_store(str(tmp_path_factory.mktemp("data"))), streams=2, steps=200)


def _spec(dataset: str, output, **kw) -> PretrainJobSpec:
    base = dict(
        dataset=dataset,
        output=str(output),
        preset="tiny",
        context=16,
        steps=6,
        batchSize=4,
        checkpointEvery=3,
        lr=1e-3,
        seed=5,
    )
    return PretrainJobSpec(**{**base, **kw})


def _params(output) -> dict[str, torch.Tensor]:
    return load_model(str(output / "model")).state_dict()


def test_resume_continues_the_same_curve_bit_for_bit(dataset_uri: str, tmp_path) -> None:
    whole = train(_spec(dataset_uri, tmp_path / "whole"), progress=False)
    assert whole["step"] == 6
    stopped = train(_spec(dataset_uri, tmp_path / "cut"), progress=False, stop_after=4)
    assert stopped["stopped"] and stopped["step"] == 4
    cut_store = open_store(str(tmp_path / "cut"))
    assert cut_store.get_json(LATEST)["step"] == 3  # step 4 was never checkpointed: it is lost, then redone
    resumed = train(_spec(dataset_uri, tmp_path / "cut"), progress=False)
    assert resumed["step"] == 6
    a, b = _params(tmp_path / "whole"), _params(tmp_path / "cut")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    curve_a = [(r["step"], r["loss"]) for r in read_metrics(open_store(str(tmp_path / "whole")))]
    curve_b = [(r["step"], r["loss"]) for r in read_metrics(cut_store)]
    assert curve_a == curve_b and [s for s, _ in curve_a] == list(range(1, 7))


def test_checkpoints_rotate_and_latest_points_to_newest(dataset_uri: str, tmp_path) -> None:
    train(_spec(dataset_uri, tmp_path, steps=8, checkpointEvery=2, keepCheckpoints=2), progress=False)
    store = open_store(str(tmp_path))
    assert [k for k in store.list("checkpoints/") if k.endswith(".pt")] == [
        "checkpoints/step-00000006.pt",
        "checkpoints/step-00000008.pt",
    ]
    state = load_latest(store)
    assert state is not None and state["step"] == 8 and state["loader"] == {"step": 8, "ranks": [{"step": 8}]}
    # a finished job re-applied does nothing and reports the same final step
    again = train(_spec(dataset_uri, tmp_path, steps=8, checkpointEvery=2, keepCheckpoints=2), progress=False)
    assert again["step"] == 8 and "loss" in again


def test_resume_refuses_a_different_job(dataset_uri: str, tmp_path) -> None:
    train(_spec(dataset_uri, tmp_path, steps=3), progress=False)
    with pytest.raises(ResumeMismatch, match="seed"):
        train(_spec(dataset_uri, tmp_path, steps=6, seed=6), progress=False)


def _ddp_worker(spec: PretrainJobSpec) -> dict:
    return train(spec, progress=False)


def test_two_process_ddp_equals_single_process_with_accumulation(dataset_uri: str, tmp_path) -> None:
    single = train(_spec(dataset_uri, tmp_path / "one", steps=3, batchSize=8, microBatchSize=4), progress=False)
    spec2 = _spec(dataset_uri, tmp_path / "two", steps=3, batchSize=8, microBatchSize=4, nodes=2)
    double = spawn_local(_ddp_worker, (spec2,), 2)
    assert double["step"] == single["step"] == 3
    assert double["loss"] == pytest.approx(single["loss"], rel=1e-5)
    assert double["accuracy_per_env"].keys() == single["accuracy_per_env"].keys()
    a, b = _params(tmp_path / "one"), _params(tmp_path / "two")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    # the update moved the weights: equality is not the trivial one of untouched parameters
    torch.manual_seed(5)  # the trainer's initial weights
    init = LDM(get_preset("tiny", context=16)).state_dict()
    assert any(not torch.equal(init[k], a[k]) for k in a)


def test_metrics_have_loss_accuracy_per_env_and_throughput(dataset_uri: str, tmp_path) -> None:
    job = PretrainJob(metadata={"name": "m"}, spec=_spec(dataset_uri, tmp_path, steps=2))
    from ldm_core.train.job import run_pretrain_job

    summary = run_pretrain_job(job, progress=False)
    assert summary["job"] == "m" and summary["model"].endswith("/model")
    records = read_metrics(open_store(str(tmp_path)))
    assert [r["step"] for r in records] == [1, 2]
    for r in records:
        assert r["loss"] > 0 and 0 <= r["accuracy"] <= 1 and r["transitions_per_s"] > 0
        assert set(r["accuracy_per_env"]) <= {
            "gymnasium/CartPole-v1",
            "gymnasium/Pendulum-v1",
            "gymnasium/FrozenLake-v1",
        }
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
