"""`ldmctl bench inference`: KV-cached deployment step vs recomputing the whole context, same model, same run.

* baseline: one env step by recomputing the full forward over the ``context`` transitions in context (embed
  every token, run the backbone, decode the last token) — what a policy without a cache pays per step;
* cached: one env step as `ldm_core.evaluate.policy.Policy` takes it — embed the new transition, run the backbone
  on that one token against the KV cache (`StepView`), decode it — with the cache holding ``context - steps``
  prefilled transitions, so every timed step attends over ~``context`` transitions;
* ``kv_speedup_<context>`` = baseline latency ÷ cached latency (batch 1): the median of interleaved paired
  rounds (`ldm_core.bench.paired`; one full forward and the median of ``steps_per_pair`` cached steps per
  round), with the paired ratios' median, min, max and the load average in ``kv_speedup_<context>_paired``;
* ``kv_max_abs_diff`` = the largest |logit difference| between the cached steps and the full forward at the same
  positions (fp32; ~1e-5 expected).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from ldm_core.bench.model import synthetic_batch
from ldm_core.bench.paired import DEFAULT_PAIRS, paired_rounds
from ldm_core.data.batch import Batch
from ldm_core.model.ldm import LDM, KVCache, PrefillView, StepView
from ldm_core.model.presets import get_preset

GOAL = 50.0


TIME_FIELDS = ("obs", "prev_action", "prev_reward", "prev_terminated", "prev_truncated", "first", "target", "valid")


def _steps(batch: Batch, start: int, stop: int) -> Batch:
    """Steps [start, stop) of every stream."""
    return dataclasses.replace(batch, **{k: getattr(batch, k)[:, start:stop] for k in TIME_FIELDS})


@torch.inference_mode()
def run(
    preset: str = "308M",
    context: int | None = None,
    steps_per_pair: int = 4,
    pairs: int = DEFAULT_PAIRS,
    progress: Callable[[str], None] = lambda s: None,
) -> dict:
    """Measure cached vs full-recompute step latency in paired rounds and their logit agreement; the result."""
    torch.manual_seed(0)
    cfg = get_preset(preset, **({} if context is None else {"context": context}))
    model = LDM(cfg).eval()
    n = cfg.context
    data = synthetic_batch(1, n)
    steps = steps_per_pair * pairs
    if steps >= n:
        raise ValueError(f"steps_per_pair × pairs = {steps} must be below the context {n}")

    progress(f"full forward over {n} transitions (warm-up), prefill {n - steps}")
    hidden = model(data)  # warm-up, and the reference hidden states of every position
    full = model.logits(hidden[:, n - steps :])  # reference logits of the positions stepped below
    cache = KVCache(cfg, 1, "cpu", torch.float32)
    model.backbone(model.embed(_steps(data, 0, n - steps)), cache=PrefillView(cache, 0))
    state: dict[str, Any] = {"t": n - steps, "worst": 0.0}

    def full_step() -> float:
        t0 = time.perf_counter()
        model.logits(model(data)[:, -1])
        return time.perf_counter() - t0

    def cached_steps() -> float:
        """Median latency of the next `steps_per_pair` cached steps (each attends over ~`context` transitions)."""
        times = []
        for _ in range(steps_per_pair):
            t = state["t"]
            t0 = time.perf_counter()
            x = model.embed(_steps(data, t, t + 1))
            pos = torch.tensor([t])
            logits = model.logits(model.backbone(x, pos=pos, cache=StepView(cache, pos))[:, 0])
            times.append(time.perf_counter() - t0)
            state["worst"] = max(state["worst"], float((logits - full[:, t - (n - steps)]).abs().max()))
            state["t"] = t + 1
        return statistics.median(times)

    progress(f"{pairs} pairs of (full forward, {steps_per_pair} cached steps)")
    res = paired_rounds(full_step, cached_steps, pairs, log=progress, label="full / cached step")
    return {
        "bench": "inference",
        "preset": preset,
        "context": n,
        "batch": 1,
        "threads": torch.get_num_threads(),
        "full_step_ms": round(statistics.median(res.a) * 1e3, 2),
        "cached_step_ms": round(statistics.median(res.b) * 1e3, 3),
        f"kv_speedup_{n}": round(res.median, 1),
        f"kv_speedup_{n}_paired": res.summary(digits=1),
        "kv_max_abs_diff": state["worst"],
        "goal": GOAL,
    }
