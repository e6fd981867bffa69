"""The training/inference batch: raw per-step values of B windows of T transitions, shaped for the model.

Token t of a sequence is built from the observation at t and the previous step's action, reward and flags
(`prev_*`, zero where `first` is True: the first token of a context has no previous transition). The model
tokenizes raw values itself (μ-law bins, category lookups), so the loader stays in numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ldm_core.transition import MAX_ACT_DIMS, MAX_OBS_DIMS


@dataclass
class Batch:
    """B sequences × T steps. Per-sequence layouts use size 0 = continuous, n>0 = categorical, -1 = absent."""

    obs: torch.Tensor  # float32 (B, T, MAX_OBS_DIMS) raw obs values (categories as indices), 0 where absent
    obs_sizes: torch.Tensor  # int64 (B, MAX_OBS_DIMS)
    image: torch.Tensor | None  # uint8 (B, T, 64, 64, 3) or None when no sequence has images
    has_image: torch.Tensor  # bool (B,)
    prev_action: torch.Tensor  # float32 (B, T, MAX_ACT_DIMS) behaviour action of step t-1
    prev_reward: torch.Tensor  # float32 (B, T)
    prev_terminated: torch.Tensor  # bool (B, T)
    prev_truncated: torch.Tensor  # bool (B, T)
    first: torch.Tensor  # bool (B, T) no previous transition in context
    act_sizes: torch.Tensor  # int64 (B, MAX_ACT_DIMS)
    act_low: torch.Tensor  # float32 (B, MAX_ACT_DIMS)
    act_high: torch.Tensor  # float32 (B, MAX_ACT_DIMS)
    target: torch.Tensor  # float32 (B, T, MAX_ACT_DIMS) reference action at t
    valid: torch.Tensor  # bool (B, T) real (non-padding) steps
    env_index: torch.Tensor  # int64 (B,) index into the dataset's env list (metrics)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """The same batch on `device`."""
        moved = {}
        for f in fields(self):
            v = getattr(self, f.name)
            moved[f.name] = v.to(device, non_blocking=non_blocking) if isinstance(v, torch.Tensor) else v
        return Batch(**moved)

    @property
    def shape(self) -> tuple[int, int]:
        """(B, T)."""
        return tuple(self.obs.shape[:2])  # type: ignore[return-value]


__all__ = ["Batch", "MAX_OBS_DIMS", "MAX_ACT_DIMS"]
