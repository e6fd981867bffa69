"""The LDM env wire protocol: framing, value encoding and the JSON form of spaces (see docs/env-protocol.md).

Portable by contract: standard library + numpy only, Python >= 3.8, numpy >= 1.17. The env server loads this file
by path inside foreign virtual environments, so it must never import anything from ``ldm_core``.

A frame is ``<II`` (header length, payload length) + a UTF-8 JSON header + the payload (raw array buffers back to
back). The header is ``{"op": ..., "a": TREE, "b": [[dtype, shape], ...]}`` where TREE is any JSON value in which
numpy arrays and numpy scalars are replaced by ``{"__nd__": i}`` (the i-th buffer) and tuples by ``{"__tuple__": [..]}``.
Nothing is ever pickled.
"""

import json
import os
import socket
import struct
import time

import numpy as np

PROTOCOL_VERSION = 1
PREFIX = struct.Struct("<II")
MAX_FRAME = 1 << 31
_ND = "__nd__"
_TUPLE = "__tuple__"
_NP_SCALAR = "__scalar__"
_SPACE_TYPES = ("Box", "Discrete", "MultiDiscrete", "MultiBinary", "Dict", "Tuple", "Text")


class ProtocolError(RuntimeError):
    """A malformed frame or an unsupported value on the wire."""


class ConnectionLost(ProtocolError):
    """The peer closed the connection or did not answer in time."""


# ---------------------------------------------------------------------------------------------- value encoding

_PLAIN = (type(None), bool, int, float, str)
_ENCODER = json.JSONEncoder(separators=(",", ":"))
try:  # the C encoder without JSONEncoder.encode's per-call set-up (the hot path encodes tiny headers)
    _c_encode = json.encoder.c_make_encoder(None, _ENCODER.default, json.encoder.encode_basestring_ascii, None,
                                            ":", ",", False, False, True)

    def _dumps(obj):
        return "".join(_c_encode(obj, 0))
except (AttributeError, TypeError):  # pure-Python json (not CPython)
    _dumps = _ENCODER.encode
_DECODER = json.JSONDecoder()
_DTYPES = {}
_CAN_SPIN = hasattr(socket, "MSG_DONTWAIT") and hasattr(os, "sched_yield")


def _encode(x, bufs):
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


def _encode_other(x, bufs):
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


def _decode(x, arrays):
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


def encode_frame(op, value=None):
    """Encode one message; returns the list of buffers to send (prefix + header first, then the array buffers)."""
    bufs = []
    tree = _encode(value, bufs)
    if bufs:
        meta = []
        parts = [None]
        payload = 0
        for a in bufs:  # one pass: the header's array list, the payload views and their total size
            if not a.flags.c_contiguous:
                a = a.copy()
            meta.append([a.dtype.str, a.shape])
            if a.nbytes:
                parts.append(memoryview(a).cast("B"))
                payload += a.nbytes
        head = _dumps({"op": op, "a": tree, "b": meta}).encode("utf-8")
        parts[0] = PREFIX.pack(len(head), payload) + head
        return parts
    head = _dumps({"op": op, "a": tree}).encode("utf-8")
    return [PREFIX.pack(len(head), 0) + head]


def _dtype(name):
    dt = _DTYPES.get(name)
    if dt is None:
        dt = np.dtype(name)
        if dt.kind not in "biufc":
            raise ProtocolError("refusing array of dtype %s" % name)
        _DTYPES[name] = dt
    return dt


def decode_frame(head, payload):
    """Decode a header (str or UTF-8 bytes) and its payload (a writable bytes-like object) into ``(op, value)``."""
    try:
        header = _DECODER.raw_decode(head if type(head) is str else head.decode("utf-8"))[0]
        op = header["op"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ProtocolError("malformed frame header: %s" % exc)
    meta = header.get("b")
    if not meta:
        return op, _decode(header.get("a"), ())
    arrays = []
    pos = 0
    for dtype, shape in meta:
        dt = _dtype(dtype)
        count = 1
        for dim in shape:
            count *= dim
        end = pos + count * dt.itemsize
        if end > len(payload) or count < 0:
            raise ProtocolError("frame payload shorter than its arrays")
        arr = np.frombuffer(payload, dt, count, pos)
        arrays.append(arr if len(shape) == 1 else arr.reshape(shape))
        pos = end
    return op, _decode(header.get("a"), arrays)


class FramedSocket:
    """Send and receive frames on a connected stream socket (blocking; optional receive timeout in seconds).

    Receives go through one reusable buffer, so a small frame costs a single recv system call. With `spin` > 0
    (seconds), a receive first polls without blocking for up to that long, yielding the CPU between polls, and
    only then blocks: a thread that never sleeps is not parked, so the peer's answer needs no wake-up of an idle
    CPU (on a VM: no trip through the hypervisor).
    """

    def __init__(self, sock, timeout=None, spin=0.0):
        self.sock = sock
        self._buf = bytearray(1 << 16)
        self._view = memoryview(self._buf)
        self._start = 0
        self._end = 0
        self.spin = spin if _CAN_SPIN else 0.0
        self.set_timeout(timeout)

    def set_timeout(self, timeout):
        """Bound every receive by `timeout` seconds (None: wait forever) with a kernel-level SO_RCVTIMEO.

        The socket itself stays blocking, so a receive is one system call (no poll on the hot path).
        """
        self.timeout = timeout
        self.sock.setblocking(True)
        sec = 0 if timeout is None else int(timeout)
        usec = 0 if timeout is None else max(int((timeout - sec) * 1e6), 0 if sec else 1)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
        except (OSError, AttributeError, struct.error):  # platform without SO_RCVTIMEO: fall back to a timeout
            self.sock.settimeout(timeout)

    def send(self, op, value=None):
        """Send one message."""
        parts = encode_frame(op, value)
        if len(parts) == 1:
            self.sock.sendall(parts[0])
            return
        total = 0
        for p in parts:
            total += len(p)
        sent = self.sock.sendmsg(parts)
        if sent < total:  # rare partial scatter write: finish with one contiguous send
            self.sock.sendall(b"".join([bytes(p) for p in parts])[sent:])

    def _fill(self, need):
        """Make at least `need` bytes available from self._start."""
        if self._start + need > len(self._buf):
            rest = self._buf[self._start:self._end]
            if need > len(self._buf):
                self._buf = bytearray(max(need, 2 * len(self._buf)))
                self._view = memoryview(self._buf)
            self._buf[:len(rest)] = rest
            self._start, self._end = 0, len(rest)
        if self.spin and self._end - self._start < need:
            self._poll(need)
        while self._end - self._start < need:
            try:
                k = self.sock.recv_into(self._view[self._end:])
            except (socket.timeout, BlockingIOError):
                raise ConnectionLost("no answer within %ss" % self.timeout)
            except InterruptedError:
                continue
            except OSError as exc:
                raise ConnectionLost("connection error: %s" % exc)
            if k == 0:
                raise ConnectionLost("connection closed by peer")
            self._end += k

    def _poll(self, need):
        """Non-blocking receives for up to self.spin seconds (or until `need` bytes are there, or the peer closed)."""
        deadline = time.perf_counter() + self.spin
        while self._end - self._start < need:
            try:
                k = self.sock.recv_into(self._view[self._end:], 0, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                if time.perf_counter() > deadline:
                    return
                os.sched_yield()  # let anything else runnable on this CPU go first
                continue
            except OSError:
                return  # the blocking receive reports it
            if k == 0:
                return
            self._end += k

    def recv(self):
        """Receive one message as ``(op, value)``; its arrays are fresh, writable copies."""
        self._fill(PREFIX.size)
        head_len, payload_len = PREFIX.unpack_from(self._buf, self._start)
        if head_len + payload_len > MAX_FRAME:
            raise ProtocolError("frame of %d bytes exceeds the limit" % (head_len + payload_len))
        self._fill(PREFIX.size + head_len + payload_len)
        pos = self._start + PREFIX.size
        head = self._buf[pos:pos + head_len].decode("utf-8")
        payload = self._buf[pos + head_len:pos + head_len + payload_len] if payload_len else b""
        self._start = pos + head_len + payload_len
        if self._start == self._end:
            self._start = self._end = 0
        return decode_frame(head, payload)

    def close(self):
        """Close the socket (idempotent)."""
        try:
            self.sock.close()
        except OSError:
            pass


# ---------------------------------------------------------------------------------------------- spaces as JSON

def _bounds_json(arr):
    arr = np.asarray(arr)
    if arr.size and np.all(arr == arr.flat[0]):
        return _num(arr.flat[0])
    return [_num(v) for v in arr.ravel()]


def _num(v):
    v = v.item() if hasattr(v, "item") else v
    if isinstance(v, float) and not np.isfinite(v):
        return "inf" if v > 0 else "-inf"
    return v


def space_kind(space):
    """The wire type of a gym or gymnasium space: the first class in its MRO named like a supported space
    (so gym's and gymnasium's spaces and their subclasses all work), else its own class name."""
    for cls in type(space).__mro__:
        if cls.__name__ in _SPACE_TYPES:
            return cls.__name__
    return type(space).__name__


def space_to_json(space):
    """JSON form of a gym or gymnasium space."""
    kind = space_kind(space)
    if kind == "Box":
        return {"type": "Box", "shape": list(space.shape), "dtype": np.dtype(space.dtype).str,
                "low": _bounds_json(space.low), "high": _bounds_json(space.high)}
    if kind == "Discrete":
        return {"type": "Discrete", "n": int(space.n), "start": int(getattr(space, "start", 0))}
    if kind == "MultiDiscrete":
        start = getattr(space, "start", None)
        return {"type": "MultiDiscrete", "nvec": np.asarray(space.nvec).tolist(), "dtype": np.dtype(space.dtype).str,
                "start": np.asarray(start).tolist() if start is not None else None}
    if kind == "MultiBinary":
        n = space.n
        return {"type": "MultiBinary", "n": list(n) if isinstance(n, (list, tuple, np.ndarray)) else int(n)}
    if kind == "Dict":
        return {"type": "Dict", "spaces": [[k, space_to_json(v)] for k, v in space.spaces.items()]}
    if kind == "Tuple":
        return {"type": "Tuple", "spaces": [space_to_json(v) for v in space.spaces]}
    if kind == "Text":
        return {"type": "Text", "min_length": int(space.min_length), "max_length": int(space.max_length),
                "charset": "".join(sorted(space.character_set))}
    raise ProtocolError("space %r (%s) has no wire form; supported: %s"
                        % (space, type(space).__name__, ", ".join(_SPACE_TYPES)))
