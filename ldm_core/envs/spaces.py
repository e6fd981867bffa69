"""How any Gymnasium space maps onto the model's fixed-size transition: the *layout* and the flattening rule.

Rule (documented in docs/dataset-format.md):

* Observation → up to ``MAX_OBS_DIMS`` scalar dims plus at most one image.
  - ``Box`` uint8 with shape HxW, HxWx1, HxWx3 or HxWx4 and H, W >= ``MIN_IMAGE_SIDE`` is an *image*: resized
    to 64x64x3 uint8 (grey replicated to RGB, alpha dropped).
  - any other ``Box`` → its values flattened in C order, each a *continuous* dim (size 0).
  - ``Discrete(n, start)`` → one *categorical* dim of size n holding ``x - start``.
  - ``MultiDiscrete(nvec, start)`` → one categorical dim per entry (size nvec[i]).
  - ``MultiBinary(n)`` → n categorical dims of size 2.
  - ``Tuple`` → its members in order; ``Dict`` → its members in the space's key order.
  - ``Text``, ``Graph`` and MiniGrid ``MissionSpace`` members are dropped.
* Action → up to ``MAX_ACT_DIMS`` dims by the same rule (no images); continuous dims keep their Box bounds.

A layout lists per dim its size (0 continuous, n>0 categorical) and, for continuous action dims, bounds. The
limits, the image rule and `Layout` are the transition contract (`ldm_core.transition`, standard library only).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from ldm_core.errors import PermanentError
from ldm_core.transition import IMAGE_SHAPE, MAX_ACT_DIMS, MAX_CATEGORIES, MAX_OBS_DIMS, Layout, image_shaped


class UnsupportedSpace(PermanentError, ValueError):
    """A space the model cannot represent (too many dims, two images, too many categories, …)."""


class ObservationMismatch(PermanentError, ValueError):
    """An env returned an observation its declared observation space does not hold (a deterministic fault of the
    env: running it again fails the same way)."""


def obs_mismatch(space: spaces.Space, obs: Any, where: str = "obs") -> str | None:
    """Why one observation does not fit `space`, naming the offending part (`obs['vel']`, `obs[2]`): a shape, a
    dtype of another kind (float for an integer space), a NaN or an infinity beyond a finite bound, a value
    outside a Discrete / MultiDiscrete / MultiBinary space; None when it fits. A Box value beyond its bounds is
    not a mismatch (many envs exceed their nominal bounds; the layout does not depend on them)."""
    if isinstance(space, spaces.Dict):
        if not isinstance(obs, dict):
            return f"{where}: a {type(obs).__name__}, the space is a Dict"
        missing = [key for key in space.spaces if key not in obs]
        if missing:
            return f"{where}[{missing[0]!r}]: missing"
        problems = (obs_mismatch(sub, obs[key], f"{where}[{key!r}]") for key, sub in space.spaces.items())
        return next((p for p in problems if p), None)
    if isinstance(space, spaces.Tuple):
        if not isinstance(obs, (tuple, list)) or len(obs) != len(space.spaces):
            return f"{where}: not a sequence of {len(space.spaces)}, the space is a Tuple of {len(space.spaces)}"
        problems = (obs_mismatch(sub, obs[i], f"{where}[{i}]") for i, sub in enumerate(space.spaces))
        return next((p for p in problems if p), None)
    if not isinstance(space, spaces.Box):
        return None if _is_dropped(space) or space.contains(obs) else f"{where}: {obs!r} is not in {space}"
    arr = np.asarray(obs)
    if arr.shape != space.shape:
        return f"{where}: shape {arr.shape}, the space's is {space.shape}"
    if not np.can_cast(arr.dtype, space.dtype, "same_kind"):
        return f"{where}: dtype {arr.dtype}, the space's is {space.dtype}"
    if arr.dtype.kind == "f":
        if np.isnan(arr).any():
            return f"{where}: NaN at {np.argwhere(np.isnan(arr))[0].tolist()}"
        beyond = (np.isposinf(arr) & np.isfinite(space.high)) | (np.isneginf(arr) & np.isfinite(space.low))
        if beyond.any():
            return f"{where}: infinity at {np.argwhere(beyond)[0].tolist()} beyond a finite bound"
    return None


def _is_image(space: spaces.Space) -> bool:
    if not isinstance(space, spaces.Box) or space.dtype != np.uint8:
        return False
    return image_shaped(space.shape)


def _is_dropped(space: spaces.Space) -> bool:
    # MiniGrid's MissionSpace is a free-text space that does not subclass spaces.Text.
    return isinstance(space, (spaces.Text, spaces.Graph)) or type(space).__name__ == "MissionSpace"


def _leaves(space: spaces.Space) -> list[spaces.Space]:
    if isinstance(space, spaces.Dict):
        return [leaf for sub in space.spaces.values() for leaf in _leaves(sub)]
    if isinstance(space, spaces.Tuple):
        return [leaf for sub in space.spaces for leaf in _leaves(sub)]
    if _is_dropped(space):
        return []
    return [space]


def _values(space: spaces.Space, x: Any) -> list[Any]:
    if isinstance(space, spaces.Dict):
        return [v for k, sub in space.spaces.items() for v in _values(sub, x[k])]
    if isinstance(space, spaces.Tuple):
        return [v for sub, xi in zip(space.spaces, x) for v in _values(sub, xi)]
    if _is_dropped(space):
        return []
    return [x]


def _layout(space: spaces.Space, max_dims: int, allow_image: bool, what: str) -> Layout:
    out = Layout()
    for leaf in _leaves(space):
        if allow_image and _is_image(leaf):
            if out.image:
                raise UnsupportedSpace(f"{what} space has more than one image: {space}")
            out.image = True
        elif isinstance(leaf, spaces.Box):
            n = int(np.prod(leaf.shape))
            out.sizes += [0] * n
            out.low += np.broadcast_to(leaf.low, leaf.shape).astype(np.float64).ravel().tolist()
            out.high += np.broadcast_to(leaf.high, leaf.shape).astype(np.float64).ravel().tolist()
        elif isinstance(leaf, spaces.Discrete):
            out.sizes.append(int(leaf.n))
        elif isinstance(leaf, spaces.MultiDiscrete):
            out.sizes += [int(v) for v in np.asarray(leaf.nvec).ravel()]
        elif isinstance(leaf, spaces.MultiBinary):
            out.sizes += [2] * int(np.prod(leaf.shape))
        else:
            raise UnsupportedSpace(f"{what} space {leaf} is not supported")
        if isinstance(leaf, (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)):
            out.low += [0.0] * (len(out.sizes) - len(out.low))
            out.high += [float(s - 1) for s in out.sizes[len(out.high) :]]
    if out.dims > max_dims:
        raise UnsupportedSpace(f"{what} space has {out.dims} dims; the model takes at most {max_dims}: {space}")
    if any(s > MAX_CATEGORIES for s in out.sizes):
        raise UnsupportedSpace(f"{what} space has more than {MAX_CATEGORIES} categories in a dim: {space}")
    if out.dims == 0 and not out.image:
        raise UnsupportedSpace(f"{what} space has nothing the model can read: {space}")
    return out


def obs_layout(space: spaces.Space) -> Layout:
    """Layout of an observation space (scalar dims + optional image)."""
    return _layout(space, MAX_OBS_DIMS, True, "observation")


def action_layout(space: spaces.Space) -> Layout:
    """Layout of an action space (scalar dims only). Unbounded Box dims are fine: the model's μ-law action grid
    needs no bounds (ldm_core.model.tokenizer)."""
    return _layout(space, MAX_ACT_DIMS, False, "action")


def resize_image(img: np.ndarray) -> np.ndarray:
    """Any HxW / HxWxC uint8 image → 64x64x3 uint8 (bilinear; grey to RGB, alpha dropped)."""
    from PIL import Image

    arr = np.asarray(img, dtype=np.uint8)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[:, :, :3]
    if arr.shape[:2] != IMAGE_SHAPE[:2]:
        arr = np.asarray(Image.fromarray(arr).resize(IMAGE_SHAPE[1::-1], Image.Resampling.BILINEAR))
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    return np.ascontiguousarray(arr)


def _scalar_offsets(leaf: spaces.Space) -> np.ndarray | float:
    if isinstance(leaf, spaces.Discrete):
        return float(leaf.start)
    if isinstance(leaf, spaces.MultiDiscrete):
        return np.asarray(leaf.start, dtype=np.float64).ravel()
    return 0.0


def flatten_obs(space: spaces.Space, obs: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """One observation → (float32 vector of its scalar dims, 64x64x3 uint8 image or None)."""
    parts: list[np.ndarray] = []
    image = None
    for leaf, x in zip(_leaves(space), _values(space, obs)):
        if _is_image(leaf):
            image = resize_image(x)
        else:
            parts.append(np.asarray(x, dtype=np.float64).ravel() - _scalar_offsets(leaf))
    vec = np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)
    return vec, image


def flatten_action(space: spaces.Space, action: Any) -> np.ndarray:
    """One action → float32 vector of its dims (categories as their 0-based index)."""
    parts = [
        np.asarray(x, dtype=np.float64).ravel() - _scalar_offsets(leaf)
        for leaf, x in zip(_leaves(space), _values(space, action))
    ]
    return np.concatenate(parts).astype(np.float32)


def unflatten_action(space: spaces.Space, vec: np.ndarray) -> Any:
    """Inverse of `flatten_action`: a dims vector → an action of `space` (clipped into bounds)."""
    vec = np.asarray(vec, dtype=np.float64).ravel()
    pos = 0

    def build(sp: spaces.Space) -> Any:
        nonlocal pos
        if isinstance(sp, spaces.Dict):
            return {k: build(sub) for k, sub in sp.spaces.items()}
        if isinstance(sp, spaces.Tuple):
            return tuple(build(sub) for sub in sp.spaces)
        if isinstance(sp, spaces.Box):
            n = int(np.prod(sp.shape))
            v = np.clip(vec[pos : pos + n].reshape(sp.shape), sp.low, sp.high).astype(sp.dtype)
            pos += n
            return v
        if isinstance(sp, spaces.Discrete):
            k = int(np.clip(round(vec[pos]), 0, sp.n - 1)) + int(sp.start)
            pos += 1
            return np.int64(k)
        if isinstance(sp, spaces.MultiDiscrete):
            n = int(np.prod(sp.shape))
            v = np.clip(np.rint(vec[pos : pos + n]).reshape(sp.shape), 0, sp.nvec - 1) + sp.start
            pos += n
            return v.astype(sp.dtype)
        if isinstance(sp, spaces.MultiBinary):
            n = int(np.prod(sp.shape))
            v = (vec[pos : pos + n] > 0.5).reshape(sp.shape).astype(sp.dtype)
            pos += n
            return v
        raise UnsupportedSpace(f"action space {sp} is not supported")

    return build(space)


def is_image_space(space: spaces.Space) -> bool:
    """Whether a (leaf) space is read as an image by the flattening rule."""
    return _is_image(space)


def leaf_spaces(space: spaces.Space) -> list[spaces.Space]:
    """The leaves of a space in flattening order (Dict in key order, Tuple in order; Text/Graph dropped)."""
    return _leaves(space)
