"""Frames: the ``<II`` prefix, the JSON header, value encoding, the checks a received header passes, the limits.

A frame is ``<II`` (header length, payload length) + a UTF-8 JSON header + the payload (raw array buffers back to
back). The header is ``{"op": ..., "a": TREE, "b": [[dtype, shape], ...]}`` where TREE is any JSON value in which
numpy arrays and numpy scalars are replaced by ``{"__nd__": i}`` (the i-th buffer) and tuples by
``{"__tuple__": [..]}``. Nothing is ever pickled. A received header is checked whole before anything is built
from it (`decode_frame`): a malformed one is a `ProtocolError` naming the problem, never another exception.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

PROTOCOL_VERSION = 1
PREFIX = struct.Struct("<II")
MAX_FRAME = (1 << 31) - 1  # the most any receiver accepts; a server's own limit is lower (MAX_FRAME_ENV)
MAX_FRAME_ENV = "LDM_ENV_MAX_FRAME_MB"  # a server's largest accepted request, MiB
DEFAULT_SERVER_MAX_FRAME_MB = 64
MAX_DEPTH = 100  # containers nested deeper than this in a header are refused (a hot loop nests about 6 deep)
_ND = "__nd__"
_TUPLE = "__tuple__"
_NP_SCALAR = "__scalar__"
_PLAIN = (type(None), bool, int, float, str)
_ENCODER = json.JSONEncoder(separators=(",", ":"))
_DECODER = json.JSONDecoder()
_DTYPES: dict = {}
_HEADERS: dict = {}  # shape key (see _shape_key) → a header template (see _template) (encode_frame)
_PARSED: dict = {}  # header bytes → (op, tree, array layout, payload size) (decode_frame)
_CACHE_SIZE = 256
_CACHEABLE_HEADER = 1024
_SLOT = "\x00"  # stands for a number while a header template is built; the encoder writes it as "\u0000"
_SLOT_JSON = b'"\\u0000"'


class ProtocolError(RuntimeError):
    """A malformed frame or an unsupported value on the wire; the connection is still in step."""


class FramingError(ProtocolError):
    """The byte stream cannot be followed any further (a frame over the limit): reply if possible, then close."""


class ConnectionLost(FramingError):
    """The peer closed the connection or did not answer in time."""


def max_frame_bytes(mb: Any, name: str = "max frame") -> int:
    """A frame limit given in MiB as bytes, capped at MAX_FRAME; ValueError (naming `name`) unless positive."""
    try:
        size = float(mb)
    except (TypeError, ValueError):
        raise ValueError("%s must be a number of MiB, got %r" % (name, mb)) from None
    if not size > 0:
        raise ValueError("%s must be a positive number of MiB, got %r" % (name, mb))
    return int(min(size * (1 << 20), MAX_FRAME))


# ---------------------------------------------------------------------------------------------- encoding


def _encode(x: Any, bufs: list) -> Any:
    t = type(x)
    if t in _PLAIN:
        return x
    if t is np.ndarray:
        if x.dtype.kind not in "biufc":
            raise ProtocolError("cannot send an array of dtype %s" % x.dtype)
        bufs.append(x)
        return {_ND: len(bufs) - 1}
    if t is list:
        return [_encode(v, bufs) for v in x]
    if t is dict:
        return {str(k): _encode(v, bufs) for k, v in x.items()}
    if t is tuple:
        return {_TUPLE: [_encode(v, bufs) for v in x]}
    return _encode_other(x, bufs)


def _encode_other(x: Any, bufs: list) -> Any:
    if isinstance(x, np.ndarray):
        return _encode(np.asarray(x), bufs)
    if isinstance(x, np.generic):
        if isinstance(x, (np.str_, np.bytes_)):
            return str(x)
        if x.dtype.kind not in "biufc":
            return repr(x)
        bufs.append(np.asarray(x))
        return {_ND: len(bufs) - 1, _NP_SCALAR: 1}
    if isinstance(x, _PLAIN):  # subclasses (IntEnum, a str subclass, ...)
        return x
    if isinstance(x, dict):
        return {str(k): _encode(v, bufs) for k, v in x.items()}
    if isinstance(x, tuple):
        return {_TUPLE: [_encode(v, bufs) for v in x]}
    if isinstance(x, list):
        return [_encode(v, bufs) for v in x]
    if isinstance(x, bytes):
        return x.decode("utf-8", "replace")
    return repr(x)  # an info value with no wire form (an object): sent as its repr, documented


def encode_frame(op: str, value: Any = None) -> list:
    """Encode one message; returns the list of buffers to send (prefix + header first, then the array buffers).

    A hot loop sends the same shape of message again and again (a step's action; its reply of observation,
    reward, terminated, truncated and an empty info), so a value that is an array, a number, or a list of arrays,
    numbers, booleans and empty containers takes its header from a template made for the same op, dtypes,
    shapes and types, with the numbers written into it, instead of going through the JSON encoder.
    """
    key = _shape_key(op, value)
    if key is None:
        return _encode_frame(op, value)
    template = _HEADERS.get(key)
    if template is None:
        template = _template(op, value)
        _remember(_HEADERS, key, template)
    form, slots, payload = template
    if slots:
        head = form % ((_number(value),) if slots[0] < 0 else tuple([_number(value[i]) for i in slots]))
        first = PREFIX.pack(len(head), payload) + head
    else:
        first = form
    if type(value) is np.ndarray:
        return [first, value.data.cast("B")] if value.nbytes else [first]
    if type(value) is list:
        return [first] + [a.data.cast("B") for a in value if type(a) is np.ndarray and a.nbytes]
    return [first]


def _shape_key(op: str, value: Any) -> Any:
    """What fixes a value's header up to its numbers: the op and, per element, an array's dtype and shape, an
    empty container's type, a number's type, a boolean or None itself; None for any other value (it goes the
    general way). Arrays must be C-contiguous."""
    t = type(value)
    if t is np.ndarray:
        return (op, t, value.dtype.str, value.shape) if value.flags.c_contiguous else None
    if t is int or t is float:
        return (op, t)
    if value is None:
        return (op, None)
    if t is not list:
        return None
    key = [op, list]  # the value's own type comes second: a list of one array is not that array
    for x in value:
        tx = type(x)
        if tx is np.ndarray:
            if not x.flags.c_contiguous:
                return None
            key.append(x.dtype.str)
            key.append(x.shape)
        elif tx is int or tx is float:
            key.append(tx)
        elif tx is bool or x is None:
            key.append((x,))  # a 1-tuple, so that True is never mistaken for the number 1
        elif (tx is list or tx is dict) and not x:
            key.append(tx)
        else:
            return None
    return tuple(key)


def _template(op: str, value: Any) -> tuple:
    """(the header as a bytes %-format with a ``%b`` per number, the index of each number in `value` (-1: the value
    itself), payload size); with no numbers, the whole prefix + header instead of the format."""
    marked: Any
    if type(value) is list:
        slots = tuple(i for i, x in enumerate(value) if type(x) is int or type(x) is float)
        marked = [_SLOT if i in slots else x for i, x in enumerate(value)]
    elif type(value) is int or type(value) is float:
        slots, marked = (-1,), _SLOT
    else:
        slots, marked = (), value
    parts = _encode_frame(op, marked)
    payload = sum(len(p) for p in parts[1:])
    head = bytes(parts[0][PREFIX.size :])
    if not slots:
        return parts[0], slots, payload
    return head.replace(b"%", b"%%").replace(_SLOT_JSON, b"%b"), slots, payload


def _number(x: Any) -> bytes:
    """The JSON text of an int or a float, as the encoder writes it (NaN and the infinities included)."""
    if type(x) is int:
        return b"%d" % x
    if x - x == 0.0:  # finite
        return float.__repr__(x).encode("ascii")
    if x != x:
        return b"NaN"
    return b"Infinity" if x > 0 else b"-Infinity"


def _remember(cache: dict, key: Any, item: Any) -> None:
    if len(cache) >= _CACHE_SIZE:  # a stream of ever-new shapes must not grow it without bound
        cache.clear()
    cache[key] = item


def _encode_frame(op: str, value: Any) -> list:
    bufs: list = []
    tree = _encode(value, bufs)
    if bufs:
        meta = []
        parts: list = [None]
        payload = 0
        for a in bufs:  # one pass: the header's array list, the payload views and their total size
            if not a.flags.c_contiguous:
                a = a.copy()
            meta.append([a.dtype.str, a.shape])
            if a.nbytes:
                parts.append(a.data.cast("B"))
                payload += a.nbytes
        head = _ENCODER.encode({"op": op, "a": tree, "b": meta}).encode("utf-8")
        parts[0] = PREFIX.pack(len(head), payload) + head
        return parts
    head = _ENCODER.encode({"op": op, "a": tree}).encode("utf-8")
    return [PREFIX.pack(len(head), 0) + head]


# ---------------------------------------------------------------------------------------------- decoding


def _decode(x: Any, arrays: Any) -> Any:
    t = type(x)
    if t is dict:
        if _ND in x:
            arr = arrays[x[_ND]]
            return arr[()] if _NP_SCALAR in x else arr
        if _TUPLE in x:
            return tuple([_decode(v, arrays) for v in x[_TUPLE]])
        return {k: _decode(v, arrays) for k, v in x.items()}
    if t is list:
        return [_decode(v, arrays) for v in x]
    return x


def decode_frame(head: Any, payload: Any) -> tuple:
    """Decode a header (UTF-8 bytes) and its payload (a writable bytes-like object) into ``(op, value)``.

    Raises `ProtocolError` (and nothing else) for a malformed header, a refused dtype, or a payload whose size
    is not that of its arrays. A header seen before is not parsed again: its op, value tree and array layout come
    from a cache keyed by the header's bytes (the tree is never handed out itself, `_decode` builds fresh
    containers).
    """
    if type(head) is not bytes and type(head) is not str:
        head = bytes(head)
    parsed = _PARSED.get(head)
    if parsed is None:
        parsed = _parse_header(head)
        if len(head) <= _CACHEABLE_HEADER:
            _remember(_PARSED, head, parsed)
    op, tree, layout, end = parsed
    if end != len(payload):
        raise ProtocolError("frame payload of %d bytes, but its arrays take %d" % (len(payload), end))
    if layout is None:
        return op, _decode(tree, ())
    arrays = []
    for dt, count, shape, pos in layout:
        arr = np.frombuffer(payload, dt, count, pos)
        arrays.append(arr if len(shape) == 1 else arr.reshape(shape))
    return op, _decode(tree, arrays)


def _parse_header(head: Any) -> tuple:
    """(op, value tree, [(dtype, count, shape, offset), ...] or None, payload size) of a frame header, checked:
    UTF-8 JSON, one object, a string op, a well-formed array list, every array reference in range, nesting bounded."""
    try:
        text = head if type(head) is str else head.decode("utf-8")
        header, stop = _DECODER.raw_decode(text)
    except RecursionError:
        raise ProtocolError("malformed frame header: nested too deeply") from None
    except ValueError as exc:  # not UTF-8, not JSON
        raise ProtocolError("malformed frame header: %s" % exc) from None
    if stop != len(text):
        raise ProtocolError("malformed frame header: %d bytes after the JSON object" % (len(text) - stop))
    if type(header) is not dict:
        raise ProtocolError("malformed frame header: a %s, not a JSON object" % type(header).__name__)
    op = header.get("op")
    if type(op) is not str:
        raise ProtocolError("malformed frame header: 'op' must be a string, got %s" % _brief(op))
    layout, end = _array_layout(header.get("b"))
    tree = header.get("a")
    _check_tree(tree, len(layout) if layout else 0, 0)
    return op, tree, layout, end


def _array_layout(meta: Any) -> tuple:
    """The checked layout of a header's array list ``[[dtype, shape], ...]``, and the payload size it implies."""
    if not meta:
        return None, 0
    if type(meta) is not list:
        raise ProtocolError("malformed frame header: 'b' must be a list of [dtype, shape], got %s" % _brief(meta))
    layout = []
    pos = 0
    for entry in meta:
        if type(entry) is not list or len(entry) != 2 or type(entry[0]) is not str or type(entry[1]) is not list:
            raise ProtocolError("malformed frame header: array entry %s is not [dtype, shape]" % _brief(entry))
        dt = _dtype(entry[0])
        count = 1
        for dim in entry[1]:
            if type(dim) is not int or dim < 0:
                raise ProtocolError("malformed frame header: array shape %s" % _brief(entry[1]))
            count *= dim
        layout.append((dt, count, tuple(entry[1]), pos))
        pos += count * dt.itemsize
    return layout, pos


def _check_tree(x: Any, arrays: int, depth: int) -> None:
    """Refuse a value tree nested deeper than MAX_DEPTH, an array reference that is not an index of one of the
    `arrays` arrays, and a tuple marker around anything but a list."""
    t = type(x)
    if t is not dict and t is not list:
        return
    if depth >= MAX_DEPTH:
        raise ProtocolError("malformed frame header: value nested deeper than %d" % MAX_DEPTH)
    if t is list:
        for v in x:
            _check_tree(v, arrays, depth + 1)
        return
    if _ND in x:
        i = x[_ND]
        if type(i) is not int or not 0 <= i < arrays:
            raise ProtocolError(
                "malformed frame header: array reference %s, the frame has %d arrays" % (_brief(i), arrays)
            )
        return
    if _TUPLE in x:
        if type(x[_TUPLE]) is not list:
            raise ProtocolError("malformed frame header: %s must hold a list, got %s" % (_TUPLE, _brief(x[_TUPLE])))
        _check_tree(x[_TUPLE], arrays, depth)
        return
    for v in x.values():
        _check_tree(v, arrays, depth + 1)


def _dtype(name: str) -> np.dtype:
    dt = _DTYPES.get(name)
    if dt is None:
        try:
            dt = np.dtype(name)
        except Exception:  # numpy parses dtype strings itself: TypeError, ValueError, SyntaxError...
            raise ProtocolError("malformed frame header: unknown dtype %s" % _brief(name)) from None
        if dt.kind not in "biufc" or dt.shape:
            raise ProtocolError("refusing array of dtype %s" % _brief(name))
        _DTYPES[name] = dt
    return dt


def _brief(x: Any) -> str:
    """A short repr for an error message (a hostile header may hold a huge value)."""
    text = repr(x)
    return text if len(text) <= 80 else text[:77] + "..."
