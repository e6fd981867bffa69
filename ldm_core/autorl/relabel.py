"""Relabel recorded observations with the final policy's deterministic action (the *reference action*)."""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from ldm_core.autorl.recorder import Reference

DEFAULT_BATCH = 4096


def _rows(obs: Any) -> int:
    return len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)


def _take(obs: Any, start: int, stop: int) -> Any:
    return {k: v[start:stop] for k, v in obs.items()} if isinstance(obs, dict) else obs[start:stop]


def predict_batched(model: BaseAlgorithm, obs: Any, batch: int = DEFAULT_BATCH) -> np.ndarray:
    """`model.predict(obs, deterministic=True)` over a batch of raw observations, `batch` rows at a time."""
    n = _rows(obs)
    parts = [model.predict(_take(obs, s, min(s + batch, n)), deterministic=True)[0] for s in range(0, n, batch)]
    return np.concatenate(parts) if parts else np.zeros(0)


def reference_of(model: BaseAlgorithm, batch: int = DEFAULT_BATCH) -> Reference:
    """The relabelling function a `TransitionRecorder.streams()` call takes: final policy, deterministic."""
    return lambda obs: predict_batched(model, obs, batch)
