"""`ldmctl bench loader` and `ldmctl bench train`: loader and training throughput, with side-by-side baselines.

* loader: windows × context per second assembled by `WindowSampler` from in-memory decoded streams, one
  process, on vector-observation (and, separately, image) shards written to a temporary local directory; the
  baseline, run in the same process, is a streaming reader decoding the window's Parquet shard on every draw.
* train: transitions per second of the tiny preset on CPU (1 process, 1 thread; and with all threads), of 2 gloo
  processes of 1 thread each on the same global batch (`ddp_scaling_2proc` = 2-process ÷ 1-process), and on CUDA the 308M preset with its MFU against a bf16
  matmul measured in the same run (`null` where no GPU).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ldm_core.data.shards import to_arrays
from ldm_core.data.schema import RunManifest
from ldm_core.data.windows import WindowDataset, WindowSampler, open_manifest
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import open_store
from ldm_core.train.distributed import init_distributed, shutdown, spawn_local
from ldm_core.train.sample_data import write_rollout_dataset, write_synthetic_dataset
from ldm_core.train.trainer import Trainer

LOADER_GOAL = 1_000_000


def _loader_rate(ds: WindowDataset, batch: int, seconds: float) -> float:
    sampler = WindowSampler(ds, batch_size=batch, micro_batch=batch, seed=0)
    sampler.batch(0, 0)
    n, step, t0 = 0, 1, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += int(sampler.batch(step, 0).valid.sum())
        step += 1
    return n / (time.perf_counter() - t0)


def _parquet_per_window_rate(uri: str, context: int, batch: int, seconds: float) -> float:
    """Baseline: a streaming reader that decodes the window's Parquet shard (its row group) on every draw.

    Shard bytes are held in memory, so this measures decoding and slicing, not disk reads.
    """
    manifest = open_manifest(uri)
    store = open_store(manifest.store)
    shards = []
    for entry in manifest.included:
        rm = RunManifest.model_validate(store.get_json(entry.manifest_key))
        shards += [(store.get_bytes(sh.key), sh.rows) for s in rm.streams for sh in s.shards if sh.rows >= context]
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(batch):
            data, rows = shards[rng.integers(len(shards))]
            start = int(rng.integers(rows - context + 1))
            arr = to_arrays(pq.read_table(pa.BufferReader(data)).slice(start, context))
            np.ascontiguousarray(arr.obs), np.ascontiguousarray(arr.ref_action), np.ascontiguousarray(arr.action)
            n += context
    return n / (time.perf_counter() - t0)


def bench_loader(seconds: float = 3.0, context: int = 2048, batch: int = 16) -> dict[str, Any]:
    """Loader throughput on vector and image shards in a temporary directory (one process)."""
    with tempfile.TemporaryDirectory() as tmp:
        vec_uri = write_synthetic_dataset(open_store(str(Path(tmp) / "vec")), runs=4, streams=2, steps=100_000)
        t0 = time.perf_counter()
        vec = WindowDataset.load(vec_uri, context)
        decode_s = time.perf_counter() - t0
        vec_rate = _loader_rate(vec, batch, seconds)
        base_rate = _parquet_per_window_rate(vec_uri, context, batch, seconds)
        del vec
        img_uri = write_synthetic_dataset(open_store(str(Path(tmp) / "img")), runs=2, streams=1, steps=4_000,
                                          image=True, name="img")
        img_rate = _loader_rate(WindowDataset.load(img_uri, 512), 8, seconds)
    return {
        "loader_transitions_per_s": round(vec_rate),
        "loader_goal_ratio": round(vec_rate / LOADER_GOAL, 3),
        "loader_parquet_per_window_baseline_per_s": round(base_rate),
        "loader_speedup_vs_parquet_per_window": round(vec_rate / base_rate, 2),
        "loader_image_transitions_per_s": round(img_rate),
        "loader_decode_s_800k": round(decode_s, 3),
        "context": context, "batch": batch, "obs_dims": 17,
    }


def _throughput(spec: PretrainJobSpec, warmup: int) -> dict[str, Any]:
    """Median transitions/s over the steps after `warmup` of a Trainer in this process (or DDP group).

    Runs `spec.steps - 1` steps, so the final-step checkpoint is never taken (it is not training time).
    """
    ctx = init_distributed(use_cuda=spec.gpusPerNode > 0)
    try:
        trainer = Trainer(spec, ctx, progress=False)
        rates = []
        for _ in range(spec.steps - 1):
            t0 = time.perf_counter()
            trainer.run(stop_after=1)
            if ctx.device.type == "cuda":
                torch.cuda.synchronize()
            rates.append(spec.batchSize * trainer.config.context / (time.perf_counter() - t0))
        flops = trainer.model.flops_per_transition()
        return {"transitions_per_s": statistics.median(rates[warmup:]), "flops_per_transition": flops}
    finally:
        shutdown(ctx)


def _matmul_flops(device: torch.device, dtype: torch.dtype, n: int = 8192, reps: int = 20) -> float:
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(3):
        a @ b
    torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    torch.cuda.synchronize(device)
    return 2 * n**3 * reps / (time.perf_counter() - t0)


def bench_train(steps: int = 8, warmup: int = 2) -> dict[str, Any]:
    """Tiny-preset CPU throughput (1 vs 2 gloo processes) and, on CUDA, 308M throughput and MFU."""
    with tempfile.TemporaryDirectory() as tmp:
        uri = write_rollout_dataset(open_store(str(Path(tmp) / "data")), streams=2, steps=1000)

        def spec(out: str, **kw: Any) -> PretrainJobSpec:
            base = dict(dataset=uri, output=str(Path(tmp) / out), preset="tiny", steps=steps + 1, batchSize=16,
                        checkpointEvery=10**6, seed=0)
            return PretrainJobSpec(**{**base, **kw})

        # One intra-op thread per process on both sides: the ratio is what the second process (core) adds.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        one = _throughput(spec("one"), warmup)["transitions_per_s"]
        torch.set_num_threads(threads)
        all_threads = _throughput(spec("all"), warmup)["transitions_per_s"]
        two = spawn_local(_throughput, (spec("two", nodes=2), warmup), 2)["transitions_per_s"]
        out: dict[str, Any] = {
            "train_transitions_per_s": round(one),
            f"train_transitions_per_s_{threads}threads": round(all_threads),
            "train_2proc_transitions_per_s": round(two),
            "ddp_scaling_2proc": round(two / one, 3),
            "gpu": None, "gpu_308m_transitions_per_s": None, "gpu_308m_mfu": None,
        }
        if torch.cuda.is_available():
            device = torch.device("cuda")
            peak = _matmul_flops(device, torch.bfloat16)
            gpu = _throughput(spec("gpu", preset="308M", batchSize=8, gpusPerNode=1, steps=steps + 3), warmup + 2)
            out.update(gpu=torch.cuda.get_device_name(device),
                       gpu_308m_transitions_per_s=round(gpu["transitions_per_s"]),
                       gpu_308m_mfu=round(gpu["transitions_per_s"] * gpu["flops_per_transition"] / peak, 3),
                       gpu_bf16_matmul_tflops=round(peak / 1e12, 1))
    return out
