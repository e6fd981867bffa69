"""Value tokenization: raw per-dim values → integer bins / categories, and back.

* Continuous observation dims and rewards: μ-law companding (Gato's ``F(x) = sgn(x)·log(1+μ|x|)/log(1+μM)``,
  μ=100, M=256 by default; |x| > M saturates at ±1) followed by ``n_bins`` uniform bins over [-1, 1].
  `decode_continuous` maps a bin to its centre and inverts the μ-law.
* Continuous **actions** (``TokenizerConfig.actions``):
  - ``"mu-law"`` (default, the paper's reading): the raw action value, clipped to its Box, goes through the
    same μ-law + uniform-bin grid as observations — one fixed grid over [-1, 1] for every env. The bins whose
    values lie outside the Box are masked at deployment (`action_class_range`: the classes from the bin of
    ``low`` to the bin of ``high``), and `decode_action` clips the bin's value into the Box. Unbounded Box
    dims need no bounds: every bin is valid, and values beyond ±M saturate like observations.
  - ``"linear"``: the value is clipped to [low, high], mapped linearly onto [-1, 1] and binned uniformly, so
    every bin covers ``(high-low)/n_bins`` of the Box (μ-law spends most bins near 0). Unbounded dims fall back
    to the μ-law grid (there is no span to divide).
  The same class index is the decoder's target and the previous-action input, so input and output share one
  action code. Checkpoints saved before the option existed load as ``"linear"`` (`checkpoint.load_config`).
* Categorical dims keep their 0-based category index (< `MAX_CATEGORIES`).

Non-finite values are rejected here, where every path into the model (training batches and deployment) passes,
with an error naming the field: a NaN in a shard fails the first batch that holds it instead of silently
landing in an edge bin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ldm_core.errors import PermanentError
from ldm_core.transition import MAX_CATEGORIES

ACTION_ENCODINGS = ("mu-law", "linear")


class TokenizationError(PermanentError, ValueError):
    """A value the model cannot tokenize (NaN, ±inf, category out of range); the message names the field."""


@dataclass(frozen=True)
class TokenizerConfig:
    """Settings of the value tokenizer (saved with every checkpoint)."""

    mu: float = 100.0
    M: float = 256.0
    n_bins: int = 1024
    actions: str = "mu-law"  # continuous-action code: one of ACTION_ENCODINGS (module docstring)

    def __post_init__(self) -> None:
        if self.actions not in ACTION_ENCODINGS:
            raise ValueError(f"tokenizer actions must be one of {ACTION_ENCODINGS}, got {self.actions!r}")
        if self.mu <= 0 or self.M <= 0:
            raise ValueError(f"tokenizer mu and M must be > 0, got mu={self.mu}, M={self.M}")
        if self.n_bins < 2 or self.n_bins < MAX_CATEGORIES:
            raise ValueError(f"tokenizer n_bins must be >= {MAX_CATEGORIES} (the category limit), got {self.n_bins}")


def check_finite(name: str, x: torch.Tensor, where: torch.Tensor | None = None) -> None:
    """Raise `TokenizationError` naming `name` if `x` (restricted to `where`) holds NaN or ±inf."""
    bad = ~torch.isfinite(x)
    if where is not None:
        bad &= where
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise TokenizationError(f"{name} holds a non-finite value ({float(x[idx])}) at index {idx}")


def mu_law(x: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """μ-law companding into [-1, 1] (saturating beyond ±M)."""
    y = torch.sign(x) * torch.log1p(cfg.mu * x.abs()) / math.log1p(cfg.mu * cfg.M)
    return y.clamp(-1.0, 1.0)


def inverse_mu_law(y: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """Inverse of `mu_law` on [-1, 1]."""
    return torch.sign(y) * torch.expm1(y.abs() * math.log1p(cfg.mu * cfg.M)) / cfg.mu


def uniform_bin(y: torch.Tensor, n_bins: int) -> torch.Tensor:
    """[-1, 1] → bin index in [0, n_bins) (int64); values outside are clamped to the edge bins."""
    return ((y + 1.0) * (n_bins / 2.0)).floor().clamp(0, n_bins - 1).long()


def bin_centre(idx: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Bin index → the centre of its interval in [-1, 1] (float32)."""
    return (idx.float() + 0.5) * (2.0 / n_bins) - 1.0


def encode_continuous(x: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """Unbounded continuous value (obs dim, reward) → bin index."""
    return uniform_bin(mu_law(x.float(), cfg), cfg.n_bins)


def decode_continuous(idx: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """Bin index → value (bin centre, μ-law inverted)."""
    return inverse_mu_law(bin_centre(idx, cfg.n_bins), cfg)


def _linear_dims(low: torch.Tensor, high: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """Which continuous action dims take the linear code (``actions="linear"`` and both bounds finite)."""
    if cfg.actions != "linear":
        return torch.zeros(torch.broadcast_shapes(low.shape, high.shape), dtype=torch.bool, device=low.device)
    return torch.isfinite(low) & torch.isfinite(high)


def encode_action(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """Continuous action → class index: clipped to the Box, then the μ-law grid or the linear code (module doc)."""
    x = x.float().clamp(min=low, max=high)
    linear = _linear_dims(low, high, cfg)
    cls = uniform_bin(mu_law(x, cfg), cfg.n_bins)
    if not bool(linear.any()):
        return cls
    lo, hi = torch.where(linear, low, 0.0), torch.where(linear, high, 1.0)  # finite stand-ins off the linear dims
    y = (x.clamp(min=lo, max=hi) - lo) / (hi - lo).clamp_min(1e-12) * 2.0 - 1.0
    return torch.where(linear, uniform_bin(y, cfg.n_bins), cls)


def decode_action(idx: torch.Tensor, low: torch.Tensor, high: torch.Tensor, cfg: TokenizerConfig) -> torch.Tensor:
    """Class index → continuous action (the bin's value on its grid), clipped into [low, high]."""
    y = bin_centre(idx, cfg.n_bins)
    value = inverse_mu_law(y, cfg)
    linear = _linear_dims(low, high, cfg)
    if bool(linear.any()):
        lo, hi = torch.where(linear, low, 0.0), torch.where(linear, high, 1.0)
        value = torch.where(linear, lo + (y + 1.0) * 0.5 * (hi - lo), value)
    return value.clamp(min=low, max=high)


def action_class_range(
    low: torch.Tensor, high: torch.Tensor, cfg: TokenizerConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The valid classes [first, last] of continuous action dims with these bounds: the bins holding ``low`` and
    ``high`` (the whole grid for unbounded dims and for the linear code). The deployment mask keeps these."""
    return encode_action(low, low, high, cfg), encode_action(high, low, high, cfg)


def encode_category(name: str, x: torch.Tensor, sizes: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """Categorical values (float indices) → int64 indices; raises if a value at `where` is not in [0, size)."""
    idx = torch.round(x).long()
    bad = where & ((idx < 0) | (idx >= sizes) | (idx.float() != x))
    if bool(bad.any()):
        pos = tuple(int(i) for i in bad.nonzero()[0])
        raise TokenizationError(
            f"{name} at index {pos} holds {float(x[pos])}, not a category index in [0, {int(sizes[pos])})"
        )
    return idx.clamp(0, MAX_CATEGORIES - 1)
