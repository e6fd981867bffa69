"""`ldmctl bench train`: training throughput, with side-by-side baselines (`bench loader`: `bench/loader.py`).

* train: transitions per second of the tiny preset on CPU (1 process, 1 thread; and with all threads), of 2 gloo
  processes of 1 thread each on the same global batch (`ddp_scaling_2proc` = 2-process ÷ 1-process, the median
  of interleaved paired rounds, `ldm_core.bench.paired`), and on CUDA the 308M preset with its MFU against a
  bf16 matmul measured in the same run (`null` where no GPU).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from ldm_core.bench.paired import DEFAULT_PAIRS, paired_rounds
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.distributed import init_distributed, shutdown, spawn_local
from ldm_core.train.trainer import Trainer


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
            rates.append(spec.batch * trainer.config.context / (time.perf_counter() - t0))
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


def bench_train(steps: int = 8, warmup: int = 2, pairs: int = DEFAULT_PAIRS) -> dict[str, Any]:
    """Tiny-preset CPU throughput (1 vs 2 gloo processes, in paired rounds) and, on CUDA, 308M throughput and MFU."""
    with tempfile.TemporaryDirectory() as tmp:
        uri = write_rollout_dataset(open_store(str(Path(tmp) / "data")), streams=2, steps=1000)

        def spec(out: str, **kw: Any) -> PretrainJobSpec:
            base = dict(
                dataset=uri,
                output=str(Path(tmp) / out),
                preset="tiny",
                steps=steps + 1,
                batchSize=16,
                checkpointEvery=10**6,
                seed=0,
            )
            return PretrainJobSpec(**{**base, **kw})

        # One intra-op thread per process on both sides: the ratio is what the second process (core) adds.
        threads = torch.get_num_threads()
        runs = iter(range(10**6))  # a fresh output directory per measurement

        def one_process() -> float:
            torch.set_num_threads(1)
            try:
                return _throughput(spec(f"one-{next(runs)}"), warmup)["transitions_per_s"]
            finally:
                torch.set_num_threads(threads)

        def two_processes() -> float:
            return spawn_local(_throughput, (spec(f"two-{next(runs)}", nodes=2), warmup), 2)["transitions_per_s"]

        scaling = paired_rounds(two_processes, one_process, pairs)
        all_threads = _throughput(spec("all"), warmup)["transitions_per_s"]
        out: dict[str, Any] = {
            "train_transitions_per_s": round(statistics.median(scaling.b)),
            f"train_transitions_per_s_{threads}threads": round(all_threads),
            "train_2proc_transitions_per_s": round(statistics.median(scaling.a)),
            "ddp_scaling_2proc": round(scaling.median, 3),
            "ddp_scaling_2proc_paired": scaling.summary(digits=3),
            "gpu": None,
            "gpu_308m_transitions_per_s": None,
            "gpu_308m_mfu": None,
        }
        if torch.cuda.is_available():
            device = torch.device("cuda")
            peak = _matmul_flops(device, torch.bfloat16)
            gpu = _throughput(spec("gpu", preset="308M", batchSize=8, gpusPerNode=1, steps=steps + 3), warmup + 2)
            out.update(
                gpu=torch.cuda.get_device_name(device),
                gpu_308m_transitions_per_s=round(gpu["transitions_per_s"]),
                gpu_308m_mfu=round(gpu["transitions_per_s"] * gpu["flops_per_transition"] / peak, 3),
                gpu_bf16_matmul_tflops=round(peak / 1e12, 1),
            )
    return out
