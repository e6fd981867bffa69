"""`ldmctl bench inference`: KV-cached deployment step vs recomputing the whole context, same model, same run.

* baseline: one env step by recomputing the full forward over the ``context`` transitions in context (embed
  every token, run the backbone, decode the last token) — what a policy without a cache pays per step;
* cached: one env step as `ldm_core.model.policy.Policy` takes it — embed the new transition, run the backbone
  on that one token against the KV cache (`StepView`), decode it — with the cache holding ``context - steps``
  prefilled transitions, so every timed step attends over ~``context`` transitions;
* ``kv_speedup_<context>`` = baseline latency ÷ cached latency (batch 1, median of the timed steps);
* ``kv_max_abs_diff`` = the largest |logit difference| between the cached steps and the full forward at the same
  positions (fp32; ~1e-5 expected).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Callable

import torch

from ldm_core.bench.model import synthetic_batch
from ldm_core.data.batch import Batch
from ldm_core.model.ldm import LDM, KVCache, PrefillView, StepView
from ldm_core.model.presets import get_preset

GOAL = 50.0


TIME_FIELDS = ("obs", "prev_action", "prev_reward", "prev_terminated", "prev_truncated", "first", "target", "valid")


def _steps(batch: Batch, start: int, stop: int) -> Batch:
    """Steps [start, stop) of every stream."""
    return dataclasses.replace(batch, **{k: getattr(batch, k)[:, start:stop] for k in TIME_FIELDS})


@torch.inference_mode()
def run(preset: str = "308M", context: int | None = None, steps: int = 16, full_repeats: int = 3,
        progress: Callable[[str], None] = lambda s: None) -> dict:
    """Measure cached vs full-recompute step latency and their logit agreement; returns the result record."""
    torch.manual_seed(0)
    cfg = get_preset(preset, **({} if context is None else {"context": context}))
    model = LDM(cfg).eval()
    n = cfg.context
    data = synthetic_batch(1, n)

    progress(f"full forward over {n} transitions ×{full_repeats + 1}")
    times = []
    for _ in range(full_repeats + 1):
        t0 = time.perf_counter()
        hidden = model(data)
        model.logits(hidden[:, -1])
        times.append(time.perf_counter() - t0)
    full_latency = statistics.median(times[1:])  # the first call warms up

    progress(f"prefill {n - steps} + {steps} cached steps")
    cache = KVCache(cfg, 1, "cpu", torch.float32)
    start = n - steps
    full = model.logits(hidden[:, start:])  # reference logits of the positions stepped below
    model.backbone(model.embed(_steps(data, 0, start)), cache=PrefillView(cache, 0))
    step_times, worst = [], 0.0
    for t in range(start, n):
        t0 = time.perf_counter()
        x = model.embed(_steps(data, t, t + 1))
        pos = torch.tensor([t])
        logits = model.logits(model.backbone(x, pos=pos, cache=StepView(cache, pos))[:, 0])
        step_times.append(time.perf_counter() - t0)
        worst = max(worst, float((logits - full[:, t - start]).abs().max()))
    cached_latency = statistics.median(step_times)
    return {
        "bench": "inference", "preset": preset, "context": n, "batch": 1, "threads": torch.get_num_threads(),
        "full_step_ms": round(full_latency * 1e3, 2), "cached_step_ms": round(cached_latency * 1e3, 3),
        f"kv_speedup_{n}": round(full_latency / cached_latency, 1), "kv_max_abs_diff": worst, "goal": GOAL,
    }

