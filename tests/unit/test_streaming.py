"""The streaming loader: same windows as in memory, deterministic, exactly resumable, bounded, disjoint per rank;
the node-local shard cache: one fetch per shard per node, size cap."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from ldm_core.bench.loader import write_bench_dataset
from ldm_core.data.cache import InPlaceShards, ShardCache, shard_source
from ldm_core.data.schema import DatasetManifest
from ldm_core.data.streaming import Catalog, StreamingWindows, epoch_plan
from ldm_core.data.training_data import InMemoryData, StreamingData, open_training_data
from ldm_core.data.windows import WindowDataset, WindowSampler, open_manifest, read_runs
from ldm_core.layout import dataset_key
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import LocalStore, open_store
from ldm_core.testing.sample_data import write_rollout_dataset, write_synthetic_dataset
from ldm_core.train.distributed import spawn_local

CONTEXT = 48


@pytest.fixture(scope="module")
def dataset_uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    # 3 envs × 3 streams of 500 steps in shards of 128 rows: windows cross shard boundaries
    return write_rollout_dataset(open_store(str(tmp_path_factory.mktemp("store"))), streams=3, steps=500)


def _catalog(uri: str, context: int = CONTEXT, sampling: str = "runs") -> tuple[Catalog, LocalStore]:
    manifest = open_manifest(uri)
    store = open_store(manifest.store)
    manifests, runs = read_runs(manifest, store)
    return Catalog(manifests, runs, context, sampling), store  # type: ignore[arg-type, return-value]


def _windows(uri: str, **kw) -> StreamingWindows:
    catalog, store = _catalog(uri)
    args = dict(micro_batch=6, seed=7, buffer_bytes=40_000)
    return StreamingWindows(catalog, InPlaceShards(store), **{**args, **kw})


def _same(a, b) -> bool:
    return all(
        torch.equal(getattr(a, f), getattr(b, f))
        for f in ("obs", "target", "prev_action", "prev_reward", "prev_terminated", "valid", "env_index")
    )


def test_streamed_windows_are_the_in_memory_windows(dataset_uri: str) -> None:
    ds = WindowDataset.load(dataset_uri, CONTEXT)
    w = _windows(dataset_uri)
    crossing = 0
    for _ in range(40):
        b = w.next_batch()
        k = np.array([s for s, _ in w.last_windows])
        starts = np.array([a for _, a in w.last_windows])
        assert _same(b, ds.assemble(k, starts))  # catalog streams are in the in-memory order
        crossing += int(((starts % 128) > 128 - CONTEXT).sum())
    assert crossing > 0  # some windows ran across a shard boundary
    w.close()


def test_buffer_is_bounded_and_shards_are_read_once_per_epoch(dataset_uri: str) -> None:
    w = _windows(dataset_uri)
    catalog = w.catalog
    biggest = max(u.nbytes for u in catalog.units)
    assert biggest * 2 < w.buffer_bytes < sum(u.nbytes for u in catalog.units)
    seen = 0
    while w.epoch == 0:
        w.next_batch()
        seen = max(seen, len(w.resident))
        assert w._resident_bytes <= w.buffer_bytes
        assert len(w._data) + len(w._loads) <= len(w.resident) + w.prefetch
    assert seen >= 2
    plan = [u for u, _ in epoch_plan(catalog, 7, 0, 1)[0]]
    assert w.units_read[: len(plan)] == plan and len(set(plan)) == len(plan)
    w.close()


def test_same_seed_same_batches_other_seed_other_batches(dataset_uri: str) -> None:
    a, b, c = _windows(dataset_uri), _windows(dataset_uri), _windows(dataset_uri, seed=8)
    batches = [(a.next_batch(), b.next_batch(), c.next_batch()) for _ in range(8)]
    assert all(_same(x, y) for x, y, _ in batches)
    assert not all(_same(x, z) for x, _, z in batches)
    for w in (a, b, c):
        w.close()


def test_resume_from_state_yields_the_uninterrupted_batches(dataset_uri: str) -> None:
    ref = _windows(dataset_uri)
    for _ in range(25):
        ref.next_batch()
    state = ref.state()
    assert all(isinstance(v, (int, list)) for v in state.values())  # plain values: fits a weights_only checkpoint
    resumed = _windows(dataset_uri, state=state)
    for _ in range(25):
        assert _same(ref.next_batch(), resumed.next_batch())
    with pytest.raises(ValueError, match="world"):
        _windows(dataset_uri, world=2, state=state)
    ref.close()
    resumed.close()


def test_mixing_follows_the_sampling_weights(tmp_path: Path) -> None:
    # CartPole: 1 stream, Pendulum: 3 streams of the same length → runs: 1/2 each, transitions: 1/4 vs 3/4
    store = open_store(str(tmp_path))
    small = open_manifest(write_rollout_dataset(store, envs=("CartPole-v1",), streams=1, steps=600))
    big = open_manifest(write_rollout_dataset(store, envs=("Pendulum-v1",), streams=3, steps=600, seed=1, name="big"))
    merged = DatasetManifest(name="m", store=store.uri, runs=small.runs + big.runs, created=small.created)
    manifests, runs = read_runs(merged, store)
    for sampling, expect in (("runs", 0.5), ("transitions", 0.25)):
        catalog = Catalog(manifests, runs, 32, sampling)  # type: ignore[arg-type]
        w = StreamingWindows(catalog, InPlaceShards(store), micro_batch=16, seed=0, buffer_bytes=30_000)
        cart = catalog.envs.index("gymnasium/CartPole-v1")
        env = torch.cat([w.next_batch().env_index for _ in range(80)])
        assert abs(float((env == cart).float().mean()) - expect) < 0.08, sampling
        w.close()


def test_small_dataset_loads_whole_as_before(dataset_uri: str, tmp_path: Path) -> None:
    spec = PretrainJobSpec(dataset=dataset_uri, output=str(tmp_path / "out"), batchSize=8, seed=3)
    data = open_training_data(spec, CONTEXT)
    assert isinstance(data, InMemoryData)
    sampler = WindowSampler(WindowDataset.load(dataset_uri, CONTEXT), batch_size=8, micro_batch=8, seed=3)
    for step, micro, batch in data.batches(0, 3):
        assert _same(batch, sampler.batch(step, micro))
    tiny = spec.model_copy(update={"loaderBufferMB": 0.05})
    streamed = open_training_data(tiny, CONTEXT)
    assert isinstance(streamed, StreamingData)
    got = [b for _, _, b in streamed.batches(0, 2)]
    assert len(got) == 2 and got[0].shape == (8, CONTEXT)
    streamed.close()


def _epoch0_units(uri: str) -> list[list[int]]:
    """In each of 2 gloo ranks: the units the rank reads in epoch 0, gathered to rank 0."""
    import torch.distributed as dist

    from ldm_core.train.distributed import init_distributed, shutdown

    ctx = init_distributed(use_cuda=False)
    try:
        w = _windows(uri, rank=ctx.rank, world=ctx.world, micro_batch=4)
        while w.epoch == 0:
            w.next_batch()
        n0 = len(w.plan(0))
        mine = w.units_read[:n0]
        w.close()
        out: list = [None] * ctx.world
        dist.all_gather_object(out, mine)
        return out
    finally:
        shutdown(ctx)


def test_two_ranks_read_disjoint_shards(dataset_uri: str) -> None:
    per_rank = spawn_local(_epoch0_units, (dataset_uri,), 2)
    a, b = (set(r) for r in per_rank)
    assert a and b and not a & b
    catalog, _ = _catalog(dataset_uri)
    planned = [set(u for u, _ in p) for p in epoch_plan(catalog, 7, 0, 2)]
    assert [a, b] == planned
    # next epoch: reshuffled
    assert [set(u for u, _ in p) for p in epoch_plan(catalog, 7, 1, 2)] != planned


class _CountingStore(LocalStore):
    """A local store that counts reads (as a remote store would be fetched)."""

    def __init__(self, root: str) -> None:
        super().__init__(root)
        self.reads = 0
        self.lock = threading.Lock()

    def get_bytes(self, key: str) -> bytes:
        with self.lock:
            self.reads += 1
        return super().get_bytes(key)


def test_cache_fetches_each_shard_once_per_node_and_stays_under_its_cap(dataset_uri: str, tmp_path: Path) -> None:
    catalog, store = _catalog(dataset_uri)
    counting = _CountingStore(store.uri)
    shards = [sh for s in catalog.streams for sh in s.info.shards]
    size = max(len(store.get_bytes(sh.key)) for sh in shards)
    # two "ranks" of a node share the directory and fetch the same shard at once: one fetch
    ranks = [ShardCache(counting, tmp_path / "cache", cap_bytes=4 * size) for _ in range(2)]
    barrier = threading.Barrier(2)

    def fetch(cache: ShardCache) -> None:
        barrier.wait()
        cache.path(shards[0])

    threads = [threading.Thread(target=fetch, args=(c,)) for c in ranks]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counting.reads == 1 and sum(c.stats.hits for c in ranks) == 1
    for sh in shards:
        path = ranks[0].path(sh)
        assert path.read_bytes() == store.get_bytes(sh.key)
        assert ranks[0].usage() <= 4 * size
    assert ranks[0].stats.evicted > 0
    reads = counting.reads
    ranks[1].path(shards[-1])  # the most recent one is still cached
    assert counting.reads == reads and ranks[1].stats.hit_rate is not None
    assert not list((tmp_path / "cache").glob("*.tmp"))


def test_cache_rejects_a_corrupt_shard_naming_it(dataset_uri: str, tmp_path: Path) -> None:
    catalog, store = _catalog(dataset_uri)
    sh = catalog.streams[0].info.shards[0]
    bad = sh.model_copy(update={"sha256": "0" * 64})
    with pytest.raises(Exception, match="corrupt"):
        ShardCache(store, tmp_path / "c").path(bad)
    assert not list((tmp_path / "c").glob("*.parquet"))
    assert isinstance(shard_source(store), InPlaceShards)


def test_lazy_images_match_the_decoded_column(tmp_path: Path) -> None:
    uri = write_synthetic_dataset(
        open_store(str(tmp_path)), runs=1, streams=1, steps=3000, image=True, obs_dims=0, name="img"
    )
    ds = WindowDataset.load(uri, 600)
    catalog, store = _catalog(uri, context=600)
    w = StreamingWindows(
        catalog, InPlaceShards(store), micro_batch=3, seed=1, buffer_bytes=10**8, image_cache_bytes=3 * 1024 * 12288
    )
    for _ in range(4):
        b = w.next_batch()
        k = np.array([s for s, _ in w.last_windows])
        ref = ds.assemble(k, np.array([a for _, a in w.last_windows]))
        assert torch.equal(b.image, ref.image) and torch.equal(b.target, ref.target)
    assert w.images.bytes <= 3 * 1024 * 12288
    w.close()


def test_windows_across_image_shard_boundaries_match_the_decoded_column(tmp_path: Path) -> None:
    # shards of 1,000 rows, context 600: most windows run into the next shard (the unit's tail, lazy images)
    store = open_store(str(tmp_path))
    write_bench_dataset(store, 30 * 2**20, runs=1, streams=1, rows_per_shard=1000, image=True, name="img")
    uri = store.url(dataset_key("img"))
    ds = WindowDataset.load(uri, 600)
    catalog, _ = _catalog(uri, context=600)
    assert len(catalog.units) >= 2
    w = StreamingWindows(
        catalog, InPlaceShards(store), micro_batch=4, seed=2, buffer_bytes=10**8, image_cache_bytes=10**8
    )
    crossing = 0
    for _ in range(6):
        b = w.next_batch()
        k = np.array([s for s, _ in w.last_windows])
        starts = np.array([a for _, a in w.last_windows])
        ref = ds.assemble(k, starts)
        assert torch.equal(b.image, ref.image) and _same(b, ref)
        crossing += int(((starts % 1000) > 400).sum())
    assert crossing > 0
    w.close()


def test_in_place_reader_checks_each_shard_once_and_names_a_corrupt_or_missing_one(tmp_path: Path) -> None:
    uri = write_synthetic_dataset(open_store(str(tmp_path)), runs=1, streams=1, steps=300, name="one")
    catalog, store = _catalog(uri)
    shard = catalog.streams[0].info.shards[0]
    source = InPlaceShards(store)
    path = source.path(shard)
    assert source.stats.read_bytes == path.stat().st_size
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert source.path(shard) == path  # checked once per process: not read again
    with pytest.raises(Exception, match=f"{shard.key}.*corrupt"):
        InPlaceShards(store).path(shard)
    path.unlink()
    with pytest.raises(Exception, match=f"{shard.key}.*missing"):
        InPlaceShards(store).path(shard)
