"""`ldmctl bench model`: model FLOP utilisation of an LDM training step, against a matmul measured side by side.

* ``cpu_model_flops_util``: model FLOP/s of a forward+backward step (`LDM.loss` then ``backward``) of the preset
  on CPU ÷ FLOP/s of a large fp32 matmul (``matmul_size``³) measured in the same process with the same threads:
  the median of interleaved paired rounds (`ldm_core.bench.paired`, one model rate and one matmul rate per
  round), with their median, min, max and the load average in ``cpu_model_flops_util_paired``.
* ``gpu_mfu`` (CUDA only, else null): the same step under bf16 autocast (batch ``gpu_batch``) ÷ a bf16 8192³
  matmul's FLOP/s on that GPU.

Model FLOPs are counted analytically (`LDM.flops_per_transition`): ``6·N + 12·L·dim·T`` per transition, N the
matmul parameters (backbone, the full 28×1024 decoder, embedding projection), attention at full T×T (the
PaLM / nanoGPT / nanochat convention). The batch is the widest vector layout (128 continuous obs dims, 28
continuous action dims), so every
decoder dim is live, filled with random values (the values do not change the cost).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from ldm_core.bench.paired import DEFAULT_PAIRS, paired_rounds
from ldm_core.data.batch import Batch
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset
from ldm_core.transition import MAX_ACT_DIMS, MAX_OBS_DIMS

CPU_GOAL = 0.35
GPU_GOAL = 0.40


def synthetic_batch(batch: int, context: int, device: torch.device | str = "cpu", seed: int = 0) -> Batch:
    """B streams of `context` steps of the widest vector layout (128 obs dims, 28 action dims in [-1, 1])."""
    g = torch.Generator().manual_seed(seed)
    first = torch.zeros(batch, context, dtype=torch.bool)
    first[:, 0] = True
    action = torch.rand(batch, context, MAX_ACT_DIMS, generator=g) * 2 - 1
    return Batch(
        obs=torch.randn(batch, context, MAX_OBS_DIMS, generator=g),
        obs_sizes=torch.zeros(batch, MAX_OBS_DIMS, dtype=torch.long),
        image=None,
        has_image=torch.zeros(batch, dtype=torch.bool),
        prev_action=torch.roll(action, 1, dims=1) * ~first[..., None],
        prev_reward=torch.randn(batch, context, generator=g),
        prev_terminated=torch.zeros(batch, context, dtype=torch.bool),
        prev_truncated=torch.zeros(batch, context, dtype=torch.bool),
        first=first,
        act_sizes=torch.zeros(batch, MAX_ACT_DIMS, dtype=torch.long),
        act_low=-torch.ones(batch, MAX_ACT_DIMS),
        act_high=torch.ones(batch, MAX_ACT_DIMS),
        target=action,
        valid=torch.ones(batch, context, dtype=torch.bool),
        env_index=torch.zeros(batch, dtype=torch.long),
    ).to(device)


def timed(fn: Callable[[], Any], repeats: int, device: torch.device, warmup: bool = True) -> float:
    """Median wall time of `fn` over `repeats` calls (after one warm-up call unless `warmup` is False)."""

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    if warmup:
        fn()
        sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_flops(size: int, dtype: torch.dtype, device: torch.device, repeats: int = 3) -> float:
    """FLOP/s of a (size × size) @ (size × size) matmul."""
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    return 2 * size**3 / timed(lambda: a @ b, repeats, device)


def _step_rate(
    model: LDM, batch: Batch, repeats: int, device: torch.device, autocast: bool, warmup: bool = True
) -> float:
    def step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            loss, _ = model.loss(batch)
        loss.backward()
        model.zero_grad(set_to_none=True)

    b, t = batch.shape
    return model.flops_per_transition(t) * b * t / timed(step, repeats, device, warmup)


def run(
    preset: str = "308M",
    context: int | None = None,
    batch: int = 1,
    repeats: int = 1,
    matmul_size: int = 4096,
    gpu: bool = True,
    gpu_batch: int = 16,
    pairs: int = DEFAULT_PAIRS,
    progress: Callable[[str], None] = lambda s: None,
) -> dict:
    """Measure the CPU (and, when present, GPU) model FLOP utilisation; returns the result record."""
    torch.manual_seed(0)
    cfg = get_preset(preset, **({} if context is None else {"context": context}))
    cpu = torch.device("cpu")
    model = LDM(cfg)
    data = synthetic_batch(batch, cfg.context)
    progress(
        f"{pairs} pairs of ({preset} fwd+bwd, batch {batch} × context {cfg.context}; fp32 matmul {matmul_size}³) on CPU"
    )
    _step_rate(model, data, 1, cpu, autocast=False, warmup=False)  # warm-up, once
    util = paired_rounds(
        lambda: _step_rate(model, data, repeats, cpu, autocast=False, warmup=False),
        lambda: matmul_flops(matmul_size, torch.float32, cpu),
        pairs,
        log=progress,
        label="model / matmul FLOP/s",
    )
    cpu_rate, cpu_peak = statistics.median(util.a), statistics.median(util.b)
    out: dict[str, Any] = {
        "bench": "model",
        "preset": preset,
        "context": cfg.context,
        "batch": batch,
        "threads": torch.get_num_threads(),
        "params": model.param_breakdown()["total"],
        "flops_per_transition_train": model.flops_per_transition(cfg.context),
        "cpu_matmul_gflops": round(cpu_peak / 1e9, 2),
        "cpu_model_gflops": round(cpu_rate / 1e9, 2),
        "cpu_model_flops_util": round(util.median, 4),
        "cpu_model_flops_util_paired": util.summary(),
        "cpu_goal": CPU_GOAL,
        "gpu": None,
        "gpu_matmul_tflops": None,
        "gpu_model_tflops": None,
        "gpu_mfu": None,
        "gpu_goal": GPU_GOAL,
    }
    if gpu and torch.cuda.is_available():
        dev = torch.device("cuda")
        del model
        model = LDM(cfg).to(dev)
        progress("bf16 matmul on GPU")
        peak = matmul_flops(8192, torch.bfloat16, dev, repeats=10)
        progress(f"{preset} fwd+bwd bf16 on GPU")
        rate = _step_rate(model, synthetic_batch(gpu_batch, cfg.context, dev), max(repeats, 5), dev, autocast=True)
        out.update(
            gpu=torch.cuda.get_device_name(dev),
            gpu_batch=gpu_batch,
            gpu_matmul_tflops=round(peak / 1e12, 1),
            gpu_model_tflops=round(rate / 1e12, 1),
            gpu_mfu=round(rate / peak, 4),
        )
    return out
