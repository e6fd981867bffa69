"""PretrainJob end to end: `ldmctl apply --local` on shards recorded from real envs, S3 storage, bad shards."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.data.windows import DatasetError
from ldm_core.model.checkpoint import load_model
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.checkpoint import LATEST
from ldm_core.train.distributed import free_port
from ldm_core.train.metrics import read_metrics
from ldm_core.train.trainer import train


def test_apply_local_on_real_env_shards_drives_loss_down(tmp_path: Path) -> None:
    dataset = write_rollout_dataset(open_store(str(tmp_path / "data")), streams=2, steps=400)
    out = tmp_path / "model-out"
    job = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": "e2e"},
        "spec": {
            "dataset": dataset,
            "output": str(out),
            "preset": "tiny",
            "context": 32,
            "steps": 80,
            "batchSize": 8,
            "checkpointEvery": 40,
            "lr": 3e-3,
            "sampling": "transitions",
        },
    }
    path = tmp_path / "pretrain.yaml"
    path.write_text(yaml.safe_dump(job))
    result = CliRunner().invoke(app, ["apply", "-f", str(path), "--local"])
    assert result.exit_code == 0, result.output
    records = read_metrics(open_store(str(out)))
    assert [r["step"] for r in records] == list(range(1, 81))
    first = sum(r["loss"] for r in records[:5]) / 5
    last = sum(r["loss"] for r in records[-5:]) / 5
    assert last < 0.7 * first, (first, last)
    for env in ("gymnasium/CartPole-v1", "gymnasium/FrozenLake-v1"):  # discrete actions: learnt outright
        acc = [r["accuracy_per_env"][env] for r in records if env in r["accuracy_per_env"]]
        assert sum(acc[-5:]) / 5 >= 0.9 > sum(acc[:5]) / 5, (env, acc[:5], acc[-5:])
    model = load_model(str(out / "model"))  # what evaluation loads
    assert model.cfg.context == 32


@pytest.fixture()
def s3(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A real S3-protocol server (moto) with bucket `ldm`; yields its endpoint."""
    import boto3

    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    endpoint = f"http://127.0.0.1:{port}"
    for k, v in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": endpoint,
    }.items():
        monkeypatch.setenv(k, v)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="ldm")
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_s3_dataset_and_output_with_loader_workers(s3: str, tmp_path: Path) -> None:
    dataset = write_rollout_dataset(
        open_store("s3://ldm/store", endpoint=s3), envs=("CartPole-v1",), streams=2, steps=100
    )
    assert dataset.startswith("s3://ldm/store/datasets/")
    spec = PretrainJobSpec(
        dataset=dataset,
        output="s3://ldm/models/m1",
        preset="tiny",
        context=16,
        steps=4,
        batchSize=4,
        checkpointEvery=2,
        loaderWorkers=2,
        storage={"endpoint": s3},
    )
    summary = train(spec, progress=False, tensorboard_dir=tmp_path / "tb")
    assert summary["step"] == 4 and summary["model"] == "s3://ldm/models/m1/model"
    out = open_store("s3://ldm/models/m1", endpoint=s3)
    assert out.get_json(LATEST)["step"] == 4
    assert [r["step"] for r in read_metrics(out)] == [1, 2, 3, 4]
    assert load_model(out.sub("model")).cfg.context == 16
    assert [k for k in out.list("tensorboard/")]  # events mirrored next to the checkpoints


@pytest.mark.parametrize("damage", ["corrupt", "missing"])
def test_bad_shard_fails_fast_naming_it_with_loader_workers(tmp_path: Path, damage: str) -> None:
    store = open_store(str(tmp_path / "data"))
    dataset = write_rollout_dataset(store, envs=("CartPole-v1", "Pendulum-v1"), streams=1, steps=300)
    victim = [k for k in store.list("runs/") if k.endswith(".parquet")][-1]
    if damage == "corrupt":
        store.put_bytes(victim, b"PAR1 not really parquet")
    else:
        store.delete(victim)
    spec = PretrainJobSpec(
        dataset=dataset, output=str(tmp_path / "out"), preset="tiny", context=16, steps=2, batchSize=4, loaderWorkers=2
    )
    with pytest.raises(DatasetError, match=f"{victim}.*{damage}"):
        train(spec, progress=False)
