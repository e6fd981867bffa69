"""`ldmctl bench loader --dataset-gb G [--s3] [--quick]`: the streaming loader on a dataset much larger than its
buffer, against today's in-memory loader on a dataset that fits, side by side.

A synthetic dataset of about G GB of Parquet shards is written (to a temporary directory, or through a moto S3
server on loopback with `--s3`): `RUNS` envs with 17-dim vector observations and 6-dim actions in shards of
65,536 rows, plus a separate image dataset (64×64×3, ~1.5 GB). Each run's shards come from one random template
(random floats: the worst case for zstd). On local disk the template's bytes are copied to every shard key of
the run (generation ≈ writing the bytes); through S3 every shard is encoded on its own with its own `t` column,
so that shards differ in checksum (the node cache is content-addressed and must not dedupe them).

Each figure is measured in a fresh child process so that its peak RSS (`VmHWM`) is its own:

* streaming, vector: steady-state transitions/s (timed after one full turnover of the buffer) of
  `BatchPrefetcher` (what the trainer iterates: unit reads and batch assembly in background threads), context
  2048 × batch 16, one rank, `loaderBufferMB` = 1024;
  the same on a 1 GB subset of the runs (`rss_growth` = peak RSS at G ÷ peak RSS at 1 GB);
* the same with `reuse` = 4 (each unit read yields 4× the windows: a quarter of the decode work);
* `resume_exact`: a second loader restored from the first one's state yields the same next batches;
* streaming, images: the same on the image dataset (context 512, batch 8), image columns decoded lazily;
* baseline: `WindowDataset` + `WindowSampler` (load whole, then slice) on a subset that fits in memory.

Each figure also gives its process CPU seconds (all threads: reads, decoding, assembly) per million transitions,
which a shared machine's load distorts far less than transitions/s; the load average before and after is in the
JSON. The temporary data is removed at the end (also on failure). `rss_growth` compares two streaming runs whose
buffers are both full: memory is set by `loaderBufferMB`, not by the dataset.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ldm_core.bench.paired import load_average, peak_rss_mb
from ldm_core.data.cache import shard_source
from ldm_core.data.schema import FORMAT_VERSION, RunManifest, ShardInfo, StreamInfo
from ldm_core.data.shards import DEFAULT_ROWS_PER_SHARD, StreamArrays, StreamWriter
from ldm_core.data.streaming import BatchPrefetcher, Catalog, StreamingWindows
from ldm_core.data.windows import WindowDataset, WindowSampler, open_manifest, read_runs
from ldm_core.layout import dataset_key, manifest_key, run_prefix, shard_key
from ldm_core.storage import Store, open_store
from ldm_core.testing.sample_data import run_manifest, synthetic_stream, write_dataset_manifest
from ldm_core.transition import Layout

GB = 2**30
RUNS = 16
STREAMS = 2
OBS_DIMS, ACT_DIMS = 17, 6
BUFFER_MB = 1024
LOADER_GOAL = 1_000_000


def _template(rows: int, obs_dims: int, act_dims: int, image: bool, seed: int) -> StreamArrays:
    return synthetic_stream(np.random.default_rng(seed), rows, obs_dims, act_dims, image)


def write_bench_dataset(
    store: Store,
    target_bytes: int,
    *,
    runs: int = RUNS,
    streams: int = STREAMS,
    rows_per_shard: int = DEFAULT_ROWS_PER_SHARD,
    image: bool = False,
    distinct: bool = True,
    name: str = "bench",
    version: int = FORMAT_VERSION,
) -> list[RunManifest]:
    """About `target_bytes` of shards in shard format `version` over `runs` × `streams` streams (a dataset
    manifest named `name`); the values depend on the run index only, so two formats hold the same transitions.

    `distinct`: every shard encoded on its own (its own `t` column, bytes and checksum); otherwise each run's
    first shard is encoded and its bytes copied to the run's other shard keys (same checksum: a content-addressed
    cache would hold them once, in-place reads don't care) — zstd on random floats runs at ~12–100 MB/s, so a
    16 GB dataset is only affordable this way.
    """
    obs_dims = 0 if image else OBS_DIMS
    obs_l = Layout(sizes=[0] * obs_dims, low=[-10.0] * obs_dims, high=[10.0] * obs_dims, image=image)
    act_l = Layout(sizes=[0] * ACT_DIMS, low=[-1.0] * ACT_DIMS, high=[1.0] * ACT_DIMS)
    manifests: list[RunManifest] = []
    shards_per_stream = 1
    for r in range(runs):
        run_id = f"{name}-{r}"
        tmpl = _template(rows_per_shard, obs_dims, ACT_DIMS, image, seed=r)
        first = StreamWriter(store, run_id, 0, obs_dims, ACT_DIMS, rows_per_shard, version)
        first.append(tmpl)
        head = first.close().shards[0]
        data = store.get_bytes(head.key)
        if r == 0:
            shards_per_stream = max(1, math.ceil(target_bytes / len(data) / (runs * streams)))
        infos = []
        for k in range(streams):
            if distinct:
                writer = StreamWriter(store, run_id, k, obs_dims, ACT_DIMS, rows_per_shard, version)
                for _ in range(shards_per_stream):
                    writer.append(tmpl)  # the writer numbers `t` on: every shard's bytes differ
                infos.append(writer.close())
                continue
            shards = [head] if k == 0 else []
            for i in range(len(shards), shards_per_stream):
                key = shard_key(run_id, k, i)
                store.put_bytes(key, data)
                shards.append(ShardInfo(key=key, rows=rows_per_shard, sha256=head.sha256))
            n = rows_per_shard * shards_per_stream
            infos.append(StreamInfo(index=k, transitions=n, episodes=math.ceil(n / 1000), shards=shards))
        m = run_manifest(
            run_id, f"{name.capitalize()}{r}-v0", "bench", obs_l, act_l, infos, 0, {}, {}, "synthetic", version
        )
        store.put_json(manifest_key(run_id), m.model_dump())
        manifests.append(m)
    write_dataset_manifest(store, name, manifests)
    return manifests


def _windows(
    uri: str,
    endpoint: str | None,
    context: int,
    batch: int,
    cache_dir: str | None,
    cache_gb: float,
    buffer_mb: float,
    state: dict | None = None,
    reuse: float = 1.0,
) -> StreamingWindows:
    manifest = open_manifest(uri, endpoint=endpoint)
    store = open_store(manifest.store, endpoint=endpoint)
    manifests, runs = read_runs(manifest, store)
    catalog = Catalog(manifests, runs, context, "runs", reuse=reuse)
    budget = int(buffer_mb * 2**20)
    return StreamingWindows(
        catalog,
        shard_source(store, cache_dir, cache_gb),
        micro_batch=batch,
        seed=0,
        buffer_bytes=budget * 3 // 4,
        image_cache_bytes=budget // 4,
        state=state,
    )


def _measure_streaming(
    uri: str,
    endpoint: str | None,
    context: int,
    batch: int,
    seconds: float,
    cache_dir: str | None,
    cache_gb: float,
    buffer_mb: float,
    check_resume: bool,
    reuse: float = 1.0,
) -> dict[str, Any]:
    """Child process: steady-state throughput of the streaming loader, its peak RSS and I/O counters.

    The clock starts once the buffer has turned over once (as many units read again as the first fill held),
    so the figure includes the reads of a loader in its steady state, not only the first fill."""
    w = _windows(uri, endpoint, context, batch, cache_dir, cache_gb, buffer_mb, reuse=reuse)
    t0 = time.perf_counter()
    feed = BatchPrefetcher(w, 1, 0, None)
    next(feed)
    startup = time.perf_counter() - t0
    first_fill = len(w.units_read)
    while len(w.units_read) < 2 * first_fill and time.perf_counter() - t0 < 20 * seconds:
        next(feed)
    stats0 = (w.source.stats.hits, w.source.stats.misses, w.source.stats.read_bytes)
    n, t1, cpu1 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t1 < seconds:
        _, _, b, state = next(feed)
        n += int(b.valid.sum())
    rate = n / (time.perf_counter() - t1)
    cpu = time.process_time() - cpu1  # every thread of the process: reads, decoding, assembly, this loop
    feed.close()
    hits, misses = w.source.stats.hits - stats0[0], w.source.stats.misses - stats0[1]
    out = {
        "transitions_per_s": rate,
        "cpu_s_per_million": cpu / max(n, 1) * 1e6,
        "startup_s": startup,
        "warmup_s": t1 - t0,
        "peak_rss_mb": peak_rss_mb(),
        "cache_hit_rate": hits / (hits + misses) if (hits + misses) and cache_dir else None,
        "bytes_per_transition": (w.source.stats.read_bytes - stats0[2]) / max(n, 1),
        "epochs": w.epoch,
        "units_read": len(w.units_read),
    }
    if check_resume:
        w.restore(state)  # rewind what the prefetcher assembled past the last batch taken
        twin = _windows(uri, endpoint, context, batch, cache_dir, cache_gb, buffer_mb, state=w.state(), reuse=reuse)
        out["resume_exact"] = all(
            bool((a.obs == b.obs).all() and (a.target == b.target).all())
            for a, b in ((w.next_batch(), twin.next_batch()) for _ in range(3))
        )
        twin.close()
    w.close()
    return out


def _measure_in_memory(uri: str, context: int, batch: int, seconds: float) -> dict[str, Any]:
    """Child process: today's loader (load whole, then slice) on a dataset that fits."""
    ds = WindowDataset.load(uri, context)
    sampler = WindowSampler(ds, batch_size=batch, micro_batch=batch, seed=0)
    sampler.batch(0, 0)
    n, step, t0, cpu0 = 0, 1, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        n += int(sampler.batch(step, 0).valid.sum())
        step += 1
    return {
        "transitions_per_s": n / (time.perf_counter() - t0),
        "cpu_s_per_million": (time.process_time() - cpu0) / max(n, 1) * 1e6,
        "peak_rss_mb": peak_rss_mb(),
    }


def _child(fn: Any, args: tuple) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


@contextlib.contextmanager
def _moto_s3() -> Iterator[str]:
    """A moto S3 server on loopback with a bucket `ldm-bench`; yields its endpoint."""
    from moto.server import ThreadedMotoServer

    for k, v in {
        "AWS_ACCESS_KEY_ID": "bench",
        "AWS_SECRET_ACCESS_KEY": "bench",
        "AWS_DEFAULT_REGION": "us-east-1",
    }.items():
        os.environ.setdefault(k, v)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        endpoint = f"http://{host}:{port}"
        import boto3

        boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="ldm-bench")
        yield endpoint
    finally:
        server.stop()


def bench_loader(
    dataset_gb: float = 16.0, s3: bool = False, quick: bool = False, seconds: float = 5.0, workdir: str | None = None
) -> dict[str, Any]:
    """Write the synthetic datasets, measure streaming vs in-memory in child processes, clean up."""
    context, batch = (256, 8) if quick else (2048, 16)
    buffer_mb = 4 if quick else BUFFER_MB
    rows = 4096 if quick else DEFAULT_ROWS_PER_SHARD
    seconds = 1.0 if quick else seconds
    tmp = Path(tempfile.mkdtemp(prefix="ldm-bench-loader-", dir=workdir))
    try:
        with _moto_s3() if s3 else contextlib.nullcontext() as endpoint:
            store = open_store("s3://ldm-bench/d" if s3 else str(tmp / "data"), endpoint=endpoint)
            t0 = time.perf_counter()
            manifests = write_bench_dataset(store, int(dataset_gb * GB), rows_per_shard=rows, distinct=s3)
            gen_s = time.perf_counter() - t0
            on_disk = sum(sh_bytes for sh_bytes in _shard_bytes(manifests, store))
            # the 1 GB reference (for rss_growth) and the in-memory baseline: subsets of the same runs
            per_run = on_disk / len(manifests)
            ref_runs = max(1, min(len(manifests), round((GB / 16 if quick else GB) / per_run)))
            ref_uri = write_dataset_manifest(store, "bench-ref", manifests[:ref_runs])
            fit_rows = 40_000 if quick else 1_600_000
            base_runs = max(1, min(len(manifests), fit_rows // manifests[0].transitions))
            img_store = open_store(str(tmp / "img"))
            write_bench_dataset(
                img_store,
                int((0.02 if quick else 1.5) * GB),
                runs=2,
                streams=1,
                rows_per_shard=rows,
                image=True,
                distinct=False,
                name="img",
            )
            cache_dir = str(tmp / "cache") if s3 else None
            cache_gb = dataset_gb / 2  # S3: the cache holds half the dataset, so it evicts and refetches
            common = (seconds, cache_dir, cache_gb, buffer_mb)
            load_before = load_average()[0]
            big = _child(_measure_streaming, (store.url(dataset_key("bench")), endpoint, context, batch, *common, True))
            ref = _child(_measure_streaming, (ref_uri, endpoint, context, batch, *common, False))
            reused = _child(
                _measure_streaming, (store.url(dataset_key("bench")), endpoint, context, batch, *common, False, 4.0)
            )
            img = _child(
                _measure_streaming, (img_store.url(dataset_key("img")), None, context // 4, batch // 2, *common, False)
            )
            base_store = store
            if s3:  # the baseline reads local disk: copy its runs' shards down first (outside the timing)
                base_store = open_store(str(tmp / "base"))
                for m in manifests[:base_runs]:
                    for key in store.list(run_prefix(m.run_id)):
                        base_store.put_bytes(key, store.get_bytes(key))
            base_uri = write_dataset_manifest(base_store, "bench-base", manifests[:base_runs])
            base = _child(_measure_in_memory, (base_uri, context, batch, seconds))
            load_after = load_average()[0]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "dataset_gb": round(on_disk / GB, 3),
        "loader_transitions_per_s": round(big["transitions_per_s"]),
        "image_transitions_per_s": round(img["transitions_per_s"]),
        "peak_rss_mb": round(big["peak_rss_mb"]),
        "rss_growth": round(big["peak_rss_mb"] / ref["peak_rss_mb"], 3),
        "cache_hit_rate": None if big["cache_hit_rate"] is None else round(big["cache_hit_rate"], 3),
        "bytes_per_transition": round(big["bytes_per_transition"], 1),
        "resume_exact": big["resume_exact"],
        "baseline_in_memory_transitions_per_s": round(base["transitions_per_s"]),
        "loader_goal_ratio": round(big["transitions_per_s"] / LOADER_GOAL, 3),
        # process CPU seconds (all threads) per million transitions: what a figure costs, less load-sensitive
        # than transitions/s on a shared machine (1 / this = transitions/s per fully available core)
        "cpu_s_per_million_transitions": round(big["cpu_s_per_million"], 3),
        "baseline_cpu_s_per_million_transitions": round(base["cpu_s_per_million"], 3),
        "cpu_s_per_million_transitions_reuse4": round(reused["cpu_s_per_million"], 3),
        "load_average": [load_before, load_after],
        "cpus": os.cpu_count(),
        "loader_transitions_per_s_reuse4": round(reused["transitions_per_s"]),
        "bytes_per_transition_reuse4": round(reused["bytes_per_transition"], 1),
        "ratio_vs_in_memory": round(big["transitions_per_s"] / base["transitions_per_s"], 3),
        "reference_gb": round(ref_runs * per_run / GB, 3),
        "reference_peak_rss_mb": round(ref["peak_rss_mb"]),
        "baseline_in_memory_peak_rss_mb": round(base["peak_rss_mb"]),
        "baseline_transitions": base_runs * manifests[0].transitions,
        "startup_s": round(big["startup_s"], 2),
        "warmup_s": round(big["warmup_s"], 1),
        "generate_s": round(gen_s, 1),
        "transitions": sum(m.transitions for m in manifests),
        "s3": s3,
        "context": context,
        "batch": batch,
        "buffer_mb": buffer_mb,
    }


def _shard_bytes(manifests: list[RunManifest], store: Store) -> Iterator[int]:
    """Bytes of each shard (one size probe per run: all shards of a run have the template's size ± a little)."""
    for m in manifests:
        first = store.get_bytes(m.streams[0].shards[0].key)
        yield len(first) * sum(len(s.shards) for s in m.streams)
