"""Named model sizes: the paper's 32M / 70M / 308M / 736M scales, plus `tiny` for CPU tests and the quickstart.

Total parameter counts (`ldmctl model info`) are within ±15% of each name: 32M → 33.2M, 70M → 70.6M,
308M → 332.0M, 736M → 740.4M. The 308M preset is the paper's main model (12 layers, 12 heads, hidden 768,
context 2048); about two thirds of its parameters are the fused per-(dim, value) embedding tables, which cost
a lookup, not a matmul, per transition. Smaller presets narrow those tables (`embed_dim`) and project them.
All paper presets share the paper's context of 2048 transitions. `tiny` has 6.7M parameters (4.7M of them the
16-wide fused tables) and a context of 128.
"""

from __future__ import annotations

import dataclasses

from ldm_core.model.ldm import LDMConfig

PRESETS: dict[str, dict] = {
    "tiny": dict(n_layer=2, n_head=2, dim=64, context=128, embed_dim=16, image_channels=(8, 16, 16)),
    "32M": dict(n_layer=8, n_head=8, dim=256, context=2048, embed_dim=64),
    "70M": dict(n_layer=8, n_head=8, dim=512, context=2048, embed_dim=96),
    "308M": dict(n_layer=12, n_head=12, dim=768, context=2048),
    "736M": dict(n_layer=32, n_head=16, dim=1024, context=2048),
}


def get_preset(name: str, **overrides) -> LDMConfig:
    """The `LDMConfig` of preset `name`, with fields replaced by `overrides` (e.g. ``context=512``)."""
    if name not in PRESETS:
        raise KeyError(f"unknown model preset {name!r}; choose one of {', '.join(PRESETS)}")
    known = {f.name for f in dataclasses.fields(LDMConfig)}
    unknown = set(overrides) - known
    if unknown:
        raise TypeError(f"unknown LDMConfig field(s) {sorted(unknown)} for preset {name!r}")
    return LDMConfig(**{**PRESETS[name], **overrides})
