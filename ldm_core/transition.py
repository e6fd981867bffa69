"""The transition contract: the fixed-size transition the model reads, the data side writes and the env side
flattens every space into (the rule itself: `ldm_core.envs.spaces`, docs/dataset-format.md).

    MAX_OBS_DIMS, MAX_ACT_DIMS   scalar dims of an observation / an action
    MAX_CATEGORIES               the widest categorical dim
    IMAGE_SHAPE                  the one image an observation may carry, resized to it (uint8, H x W x C)
    image_shaped(shape)          which uint8 Box shapes are read as that image (on live spaces and catalog JSON)
    Layout                       per-dim sizes and bounds of one flattened space (stored in run manifests)

Standard library only: the model, the data side, the env side and the operator's planner import it, and none of
them pulls in another's dependencies (gymnasium, torch, pyarrow) through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

MAX_OBS_DIMS = 128
MAX_ACT_DIMS = 28
MAX_CATEGORIES = 1024
IMAGE_SHAPE = (64, 64, 3)
MIN_IMAGE_SIDE = 16


def image_shaped(shape: Sequence[int]) -> bool:
    """Whether a uint8 Box of this shape is an image: HxW, HxWx1, HxWx3 or HxWx4 with H, W >= MIN_IMAGE_SIDE."""
    if len(shape) == 2 or (len(shape) == 3 and shape[2] in (1, 3, 4)):
        return shape[0] >= MIN_IMAGE_SIDE and shape[1] >= MIN_IMAGE_SIDE
    return False


@dataclass
class Layout:
    """Per-dim description of a flattened space: size 0 continuous, n > 0 categorical; bounds of continuous
    action dims; whether the observation carries the image."""

    sizes: list[int] = field(default_factory=list)
    low: list[float] = field(default_factory=list)
    high: list[float] = field(default_factory=list)
    image: bool = False

    @property
    def dims(self) -> int:
        """Number of scalar dims."""
        return len(self.sizes)

    def to_json(self) -> dict[str, Any]:
        """JSON-able form (stored in manifests)."""
        return asdict(self)

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> Layout:
        """Inverse of `to_json`."""
        return cls(**obj)
