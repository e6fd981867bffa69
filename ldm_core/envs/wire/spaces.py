"""Spaces as JSON, both directions (docs/env-protocol.md, "Spaces as JSON").

`space_to_json` runs in the env server, on gym's or gymnasium's spaces (recognised by class name), with numpy
only; `space_from_json` runs in the client and builds Gymnasium spaces, so it imports gymnasium when called.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .frames import ProtocolError

SPACE_TYPES = ("Box", "Discrete", "MultiDiscrete", "MultiBinary", "Dict", "Tuple", "Text")


def space_kind(space: Any) -> str:
    """The wire type of a gym or gymnasium space: the first class in its MRO named like a supported space
    (so gym's and gymnasium's spaces and their subclasses all work), else its own class name."""
    for cls in type(space).__mro__:
        if cls.__name__ in SPACE_TYPES:
            return cls.__name__
    return type(space).__name__


def space_to_json(space: Any) -> dict:
    """JSON form of a gym or gymnasium space; `ProtocolError` naming it for a space with no wire form."""
    kind = space_kind(space)
    if kind == "Box":
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": np.dtype(space.dtype).str,
            "low": _bounds_json(space.low),
            "high": _bounds_json(space.high),
        }
    if kind == "Discrete":
        return {"type": "Discrete", "n": int(space.n), "start": int(getattr(space, "start", 0))}
    if kind == "MultiDiscrete":
        start = getattr(space, "start", None)
        return {
            "type": "MultiDiscrete",
            "nvec": np.asarray(space.nvec).tolist(),
            "dtype": np.dtype(space.dtype).str,
            "start": np.asarray(start).tolist() if start is not None else None,
        }
    if kind == "MultiBinary":
        n = space.n
        return {"type": "MultiBinary", "n": list(n) if isinstance(n, (list, tuple, np.ndarray)) else int(n)}
    if kind == "Dict":
        return {"type": "Dict", "spaces": [[k, space_to_json(v)] for k, v in space.spaces.items()]}
    if kind == "Tuple":
        return {"type": "Tuple", "spaces": [space_to_json(v) for v in space.spaces]}
    if kind == "Text":
        return {
            "type": "Text",
            "min_length": int(space.min_length),
            "max_length": int(space.max_length),
            "charset": "".join(sorted(space.character_set)),
        }
    raise ProtocolError(
        "space %r (%s) has no wire form; supported: %s" % (space, type(space).__name__, ", ".join(SPACE_TYPES))
    )


def space_from_json(obj: dict) -> Any:
    """Inverse of `space_to_json`: the Gymnasium space described by `obj` (ValueError for an unknown type)."""
    from gymnasium import spaces

    kind = obj["type"]
    if kind == "Box":
        dtype = np.dtype(obj["dtype"])
        shape = tuple(obj["shape"])
        return spaces.Box(_bound(obj["low"], shape, dtype), _bound(obj["high"], shape, dtype), shape, dtype)
    if kind == "Discrete":
        return spaces.Discrete(obj["n"], start=obj.get("start", 0))
    if kind == "MultiDiscrete":
        start = obj.get("start")
        return spaces.MultiDiscrete(
            np.asarray(obj["nvec"]), dtype=obj.get("dtype", "int64"), start=None if start is None else np.asarray(start)
        )
    if kind == "MultiBinary":
        return spaces.MultiBinary(obj["n"])
    if kind == "Dict":
        return spaces.Dict({k: space_from_json(v) for k, v in obj["spaces"]})
    if kind == "Tuple":
        return spaces.Tuple([space_from_json(v) for v in obj["spaces"]])
    if kind == "Text":
        return spaces.Text(obj["max_length"], min_length=obj["min_length"], charset=obj["charset"])
    raise ValueError("unknown space type %r in %s" % (kind, obj))


def _bounds_json(arr: Any) -> Any:
    """A Box bound: one number when uniform, else the flat list; infinities as "inf" / "-inf"."""
    arr = np.asarray(arr)
    if arr.size and np.all(arr == arr.flat[0]):
        return _num(arr.flat[0])
    return [_num(v) for v in arr.ravel()]


def _num(v: Any) -> Any:
    v = v.item() if hasattr(v, "item") else v
    if isinstance(v, float) and not np.isfinite(v):
        return "inf" if v > 0 else "-inf"
    return v


def _bound(v: Any, shape: tuple, dtype: np.dtype) -> np.ndarray:
    """Inverse of `_bounds_json`: the bound broadcast to the Box's shape and dtype."""
    if isinstance(v, list):
        v = [float(x) if isinstance(x, str) else x for x in v]
    elif isinstance(v, str):
        v = float(v)
    return np.broadcast_to(np.asarray(v, dtype=np.float64), shape).astype(dtype)
