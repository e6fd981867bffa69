"""Pretraining on a dataset larger than the loader buffer: streamed from S3 (a moto server) through the node
cache, and a run stopped at a checkpoint resumes with exactly the batches and losses of an uninterrupted one."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ldm_core.data.training_data import StreamingData, open_training_data
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.checkpoint import load_latest
from ldm_core.train.metrics import read_metrics
from ldm_core.train.trainer import ResumeMismatch, train

BUCKET = "ldm-stream"
TINY_BUFFER_MB = 0.05  # ~50 KB: the datasets below (~0.4 MB decoded) must stream


@pytest.fixture(scope="module")
def s3(moto_s3) -> str:
    """Endpoint of the moto server, with this module's bucket."""
    return moto_s3(BUCKET)[1]


def _same(a, b) -> bool:
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("obs", "target", "prev_action", "valid"))


def test_streaming_from_s3_through_the_node_cache_matches_local_disk(s3: str, tmp_path: Path) -> None:
    remote = write_rollout_dataset(open_store(f"s3://{BUCKET}/d", endpoint=s3), streams=2, steps=400)
    local = write_rollout_dataset(open_store(str(tmp_path / "local")), streams=2, steps=400)
    common = dict(
        output=str(tmp_path / "out"),
        batchSize=4,
        seed=5,
        loaderBufferMB=TINY_BUFFER_MB,
        cacheDir=str(tmp_path / "cache"),
        cacheGB=0.00004,
    )  # ~43 KB: under the ~110 KB of shards
    from_s3 = open_training_data(PretrainJobSpec(dataset=remote, storage={"endpoint": s3}, **common), 32)
    from_disk = open_training_data(PretrainJobSpec(dataset=local, **common), 32)
    assert isinstance(from_s3, StreamingData) and isinstance(from_disk, StreamingData)
    epochs = 0
    for (_, _, a), (_, _, b) in zip(from_s3.batches(0, 60), from_disk.batches(0, 60), strict=True):
        assert _same(a, b)
        epochs = from_s3.windows.epoch
    assert epochs >= 1  # the second epoch re-read shards: some from the cache, some fetched again after eviction
    from_s3.close()  # first: the loader's prefetch evicts cache files, racing the listing below
    from_disk.close()
    stats = from_s3.windows.source.stats
    assert stats.misses > 0 and stats.hits > 0 and stats.evicted > 0
    assert sum(f.stat().st_size for f in (tmp_path / "cache").glob("*.parquet")) <= 0.00004 * 2**30 + 20_000


def _spec(dataset: str, out: Path, **kw) -> PretrainJobSpec:
    base = dict(
        dataset=dataset,
        output=str(out),
        preset="tiny",
        context=16,
        steps=8,
        batchSize=4,
        checkpointEvery=4,
        lr=1e-3,
        seed=3,
        loaderBufferMB=TINY_BUFFER_MB,
    )
    return PretrainJobSpec(**{**base, **kw})


def test_streamed_run_resumes_exactly(tmp_path: Path) -> None:
    dataset = write_rollout_dataset(open_store(str(tmp_path / "data")), streams=2, steps=300)
    whole = train(_spec(dataset, tmp_path / "whole"), progress=False)
    stopped = train(_spec(dataset, tmp_path / "cut"), progress=False, stop_after=5)  # checkpoint at 4, 1 lost
    assert stopped["stopped"] and stopped["step"] == 5
    state = load_latest(open_store(str(tmp_path / "cut")))
    assert state["loader"]["ranks"][0]["draws"] == 4 * 4  # 4 steps × 4 windows, saved with the checkpoint
    resumed = train(_spec(dataset, tmp_path / "cut"), progress=False)
    assert resumed["step"] == whole["step"] == 8
    a = [m["loss"] for m in read_metrics(open_store(str(tmp_path / "whole")))]
    b = [m["loss"] for m in read_metrics(open_store(str(tmp_path / "cut")))]
    assert a == b
    with pytest.raises(ResumeMismatch, match="buffer_bytes"):  # another buffer draws other batches: refused
        train(_spec(dataset, tmp_path / "cut", steps=10, loaderBufferMB=0.06), progress=False)
