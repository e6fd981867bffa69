"""Malformed frames, one of each kind, with what the env server's error reply must say (shared by the tests of
the wire limits and of the legacy Python 3.8 server)."""

from __future__ import annotations

import json

from ldm_core.envs import wire


def _header(op, a=None, b=None) -> bytes:
    header = {"op": op}
    if a is not None:
        header["a"] = a
    if b is not None:
        header["b"] = b
    return json.dumps(header).encode()


MALFORMED = {  # name: (header bytes, payload bytes, what the error says)
    "not UTF-8": (b'{"op":"hello\xff"}', b"", "malformed frame header: 'utf-8' codec can't decode"),
    "not JSON": (b"{not json", b"", "malformed frame header: Expecting property name"),
    "not an object": (b"[1, 2]", b"", "a list, not a JSON object"),
    "bytes after the object": (b'{"op":"hello"}{}', b"", "2 bytes after the JSON object"),
    "op an int": (_header(7), b"", "'op' must be a string, got 7"),
    "op a list": (_header(["step"]), b"", "'op' must be a string, got ['step']"),
    "no op": (b'{"a": 1}', b"", "'op' must be a string, got None"),
    "unknown op": (_header("fly"), b"", "unknown op 'fly'"),
    "reference out of range": (
        _header("step", {"__nd__": 1}, [["<f4", [1]]]),
        b"\0" * 4,
        "array reference 1, the frame has 1 arrays",
    ),
    "negative reference": (_header("step", {"__nd__": -1}, [["<f4", [1]]]), b"\0" * 4, "array reference -1"),
    "string reference": (_header("step", {"__nd__": "0"}, [["<f4", [1]]]), b"\0" * 4, "array reference '0'"),
    "reference without arrays": (_header("step", [{"__nd__": 0}]), b"", "the frame has 0 arrays"),
    "tuple of a number": (_header("step", {"__tuple__": 3}), b"", "__tuple__ must hold a list, got 3"),
    "nested too deeply": (b'{"op":"step","a":' + b"[" * 50_000 + b"]" * 50_000 + b"}", b"", "nested too deeply"),
    "nested deeper than the limit": (
        b'{"op":"step","a":' + b"[" * 150 + b"]" * 150 + b"}",
        b"",
        f"value nested deeper than {wire.frames.MAX_DEPTH}",
    ),
    "object dtype": (_header("step", {"__nd__": 0}, [["|O", [1]]]), b"\0" * 8, "refusing array of dtype '|O'"),
    "unknown dtype": (_header("step", {"__nd__": 0}, [["float99", [1]]]), b"\0" * 8, "unknown dtype 'float99'"),
    "dtype not a string": (_header("step", {"__nd__": 0}, [[4, [1]]]), b"\0" * 4, "is not [dtype, shape]"),
    "negative dim": (_header("step", {"__nd__": 0}, [["<f4", [-1]]]), b"", "array shape [-1]"),
    "shape a string": (_header("step", {"__nd__": 0}, [["<f4", "12"]]), b"", "is not [dtype, shape]"),
    "arrays not a list": (_header("step", {"__nd__": 0}, {"x": 1}), b"", "'b' must be a list"),
    "payload short": (
        _header("step", {"__nd__": 0}, [["<f8", [3]]]),
        b"\0" * 20,
        "payload of 20 bytes, but its arrays take 24",
    ),
    "payload long": (
        _header("step", {"__nd__": 0}, [["<f8", [1]]]),
        b"\0" * 9,
        "payload of 9 bytes, but its arrays take 8",
    ),
}
