"""The LDM env wire protocol: framing, value encoding and the JSON form of spaces (see docs/env-protocol.md).

Portable by contract: standard library + numpy only, Python >= 3.8, numpy >= 1.17. The env server loads this file
by path inside foreign virtual environments, so it must never import anything from ``ldm_core``.

A frame is ``<II`` (header length, payload length) + a UTF-8 JSON header + the payload (raw array buffers back to
back). The header is ``{"op": ..., "a": TREE, "b": [[dtype, shape], ...]}`` where TREE is any JSON value in which
numpy arrays and numpy scalars are replaced by ``{"__nd__": i}`` (the i-th buffer) and tuples by ``{"__tuple__": [..]}``.
Nothing is ever pickled. Frames travel over a stream socket (`FramedSocket`) or, to a child server on Linux
x86-64, through shared-memory mailboxes with the socket as doorbell (`SharedChannel`); both may poll before they
block (`poll_until`).
"""

import json
import os
import platform
import socket
import struct
import sys
import threading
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
_HEADERS = {}  # (op, dtypes, shapes) → prefix + header bytes (encode_frame)
_PARSED = {}  # header bytes → (op, tree, array layout) (decode_frame)
_CACHE_SIZE = 256
_CACHEABLE_HEADER = 1024
_CAN_SPIN = hasattr(socket, "MSG_DONTWAIT") and hasattr(os, "sched_yield")
SPIN_ENV = "LDM_ENV_SPIN_US"  # µs to poll before blocking, both ends; "auto" or unset: the launcher decides
# SharedChannel relies on x86-64's store and load order (see there); elsewhere child servers use the socket
SHARED_MEMORY = sys.platform.startswith("linux") and platform.machine().lower() in ("x86_64", "amd64")
_BOX_HEAD = 64
_FENCE = threading.Lock()
YIELD_BUSY_S = 20e-6  # a sched_yield() this long let something else run
_LOADAVG = None  # fd of /proc/loadavg once opened, -1 if it cannot be
_SPARE = [True, -1.0]  # the last verdict of _cpus_to_spare and when it was taken
try:
    import resource

    _RUSAGE_THREAD = getattr(resource, "RUSAGE_THREAD", None)
except ImportError:  # not Unix
    _RUSAGE_THREAD = None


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
    """Encode one message; returns the list of buffers to send (prefix + header first, then the array buffers).

    A hot loop sends the same shape of message again and again (a step's actions; its reply of observation,
    reward, terminated and truncated arrays with no infos), so a value that is an array, or a list of arrays and
    empty containers, looks its prefix + header up by (op, dtypes, shapes) instead of building it.
    """
    key = _shape_key(op, value)
    if key is not None:
        head = _HEADERS.get(key)
        if head is not None:
            if type(value) is np.ndarray:
                return [head, memoryview(value).cast("B")] if value.nbytes else [head]
            return [head] + [memoryview(a).cast("B") for a in value if type(a) is np.ndarray and a.nbytes]
    parts = _encode_frame(op, value)
    if key is not None:
        _remember(_HEADERS, key, parts[0])
    return parts


def _shape_key(op, value):
    """(op, the dtype and shape of each array / the type of each empty container) for a value whose header is fixed
    by those alone; None for any other value (it goes the general way). Arrays must be C-contiguous."""
    t = type(value)
    if t is np.ndarray:
        return (op, value.dtype.str, value.shape) if value.flags.c_contiguous else None
    if t is not list:
        return None
    key = [op]
    for x in value:
        tx = type(x)
        if tx is np.ndarray:
            if not x.flags.c_contiguous:
                return None
            key.append(x.dtype.str)
            key.append(x.shape)
        elif (tx is list or tx is dict) and not x:
            key.append(tx)
        else:
            return None
    return tuple(key)


def _remember(cache, key, item):
    if len(cache) >= _CACHE_SIZE:  # a stream of ever-new shapes must not grow it without bound
        cache.clear()
    cache[key] = item


def _encode_frame(op, value):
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


def spin_from_env():
    """$LDM_ENV_SPIN_US as µs, or None for ``auto`` / unset; ValueError for anything else."""
    value = os.environ.get(SPIN_ENV, "").strip().lower()
    if value in ("", "auto"):
        return None
    try:
        return max(float(value), 0.0)
    except ValueError:
        raise ValueError("%s must be a number of µs or 'auto', got %r" % (SPIN_ENV, value))


def poll_until(ready, budget):
    """Call `ready()` until it returns True (→ True), yielding the CPU between calls, for up to `budget` seconds.

    Gives up (→ False) when the budget is spent or when this CPU is wanted: a poller must not take turns with real
    work, because a yield to a busy task costs a whole time slice while a blocked receiver is woken at once. So
    it does not start while the machine has more runnable tasks than CPUs, and it stops when a yield that took
    longer than YIELD_BUSY_S ran another task (not an interrupt: this thread's context-switch count grew since
    the previous long yield).
    """
    if not _cpus_to_spare():
        return False
    clock = time.perf_counter
    deadline = clock() + budget
    switches = None
    while not ready():
        before = clock()
        if before > deadline:
            return False
        os.sched_yield()
        if clock() - before > YIELD_BUSY_S:
            now = _context_switches()
            if now is None or (switches is not None and now > switches):
                return False
            switches = now
    return True


def _cpus_to_spare():
    """Whether every runnable task on this machine has a CPU now (Linux: /proc/loadavg's running count, which
    includes the caller; read at most every millisecond). True where that cannot be read."""
    global _LOADAVG
    now = time.perf_counter()
    if now - _SPARE[1] < 1e-3:
        return _SPARE[0]
    if _LOADAVG is None:
        try:
            _LOADAVG = os.open("/proc/loadavg", os.O_RDONLY)
        except OSError:
            _LOADAVG = -1
    verdict = True
    if _LOADAVG >= 0:
        try:
            running = int(os.pread(_LOADAVG, 128, 0).split()[3].split(b"/")[0])
            verdict = running <= (os.cpu_count() or 1)
        except (OSError, ValueError, IndexError):
            pass
    _SPARE[:] = [verdict, now]
    return verdict


def _context_switches():
    """Context switches of this thread so far (Linux), else None."""
    if _RUSAGE_THREAD is None:
        return None
    usage = resource.getrusage(_RUSAGE_THREAD)
    return usage.ru_nvcsw + usage.ru_nivcsw


def _dtype(name):
    dt = _DTYPES.get(name)
    if dt is None:
        dt = np.dtype(name)
        if dt.kind not in "biufc":
            raise ProtocolError("refusing array of dtype %s" % name)
        _DTYPES[name] = dt
    return dt


def decode_frame(head, payload):
    """Decode a header (UTF-8 bytes or str) and its payload (a writable bytes-like object) into ``(op, value)``.

    A header seen before is not parsed again: its op, value tree and array layout come from a cache keyed by the
    header's bytes (the decoded tree is never handed out itself, `_decode` builds fresh containers).
    """
    if type(head) is not str and type(head) is not bytes:
        head = bytes(head)
    parsed = _PARSED.get(head)
    if parsed is None:
        parsed = _parse_header(head)
        if len(head) <= _CACHEABLE_HEADER:
            _remember(_PARSED, head, parsed)
    op, tree, layout, end = parsed
    if layout is None:
        return op, _decode(tree, ())
    if end > len(payload):
        raise ProtocolError("frame payload shorter than its arrays")
    arrays = []
    for dt, count, shape, pos in layout:
        arr = np.frombuffer(payload, dt, count, pos)
        arrays.append(arr if len(shape) == 1 else arr.reshape(shape))
    return op, _decode(tree, arrays)


def _parse_header(head):
    """(op, value tree, [(dtype, count, shape, offset), ...] or None, payload size) of a frame header, checked."""
    try:
        header = _DECODER.raw_decode(head if type(head) is str else head.decode("utf-8"))[0]
        op = header["op"]
        meta = header.get("b")
        if not meta:
            return op, header.get("a"), None, 0
        layout = []
        pos = 0
        for dtype, shape in meta:
            dt = _dtype(dtype)
            shape = tuple(shape)
            count = 1
            for dim in shape:
                if type(dim) is not int or dim < 0:
                    raise ProtocolError("malformed frame header: array shape %r" % (shape,))
                count *= dim
            layout.append((dt, count, shape, pos))
            pos += count * dt.itemsize
    except (ValueError, KeyError, TypeError) as exc:
        raise ProtocolError("malformed frame header: %s" % exc)
    return op, header.get("a"), layout, pos


class FramedSocket:
    """Send and receive frames on a connected stream socket (blocking; optional receive timeout in seconds).

    Receives go through one reusable buffer, so a small frame costs a single recv system call. With `spin` > 0
    (seconds), a receive first polls without blocking for up to that long, yielding the CPU between polls, and
    only then blocks: a thread that never sleeps is not parked, so the peer's answer needs no wake-up of an idle
    CPU (on a VM: no trip through the hypervisor). Polling gives way to real work (see poll_until).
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
        _set_receive_timeout(self.sock, timeout)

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
        """Non-blocking receives while polling (see poll_until): until `need` bytes are there or the peer closed."""
        def ready():
            try:
                k = self.sock.recv_into(self._view[self._end:], 0, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:
                return True  # the blocking receive reports it
            if k == 0:
                return True
            self._end += k
            return self._end - self._start >= need

        poll_until(ready, self.spin)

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


class SharedChannel:
    """FramedSocket's interface over two mailboxes in shared memory (a child server's transport, Linux x86-64).

    `mm` is a shared mapping split in two equal halves: the client (`side` 0) writes frames into the first and
    reads the second, the server (`side` 1) the other way round. A mailbox is a 64-byte head — the frame count
    published so far, the current frame's length, and a flag "its reader sleeps" — then the frame bytes, exactly
    as on a socket. A writer copies the frame in, sets its length, then bumps the count; on x86-64 other CPUs see
    stores in that order and a reader loads in the reverse order, so a reader that sees the new count sees the
    whole frame. The protocol is strict request/reply, so a mailbox is never rewritten before its frame was read.

    The socket stays as the doorbell and the lifeline: a reader that has polled for `spin` seconds (see
    poll_until) raises its flag and blocks on the socket; a writer that finds the flag raised sends one byte. The
    flag and the count form Dekker's pattern, so each side puts a full memory barrier (a lock's atomic
    operation) between its store and its load; a blocked reader also re-checks every RECHECK_S. A peer that dies
    closes the socket, which wakes the reader with an error.
    """

    RECHECK_S = 0.1

    def __init__(self, sock, mm, side, timeout=None, spin=0.0):
        self.sock = sock
        self.mm = mm
        half = len(mm) // 2
        out_at, in_at = (0, half) if side == 0 else (half, 0)
        self._out = np.frombuffer(mm, np.uint64, 3, out_at)  # frames published, frame length, reader sleeps
        self._in = np.frombuffer(mm, np.uint64, 3, in_at)
        view = memoryview(mm)
        self._out_data = view[out_at + _BOX_HEAD:out_at + half]
        self._in_data = view[in_at + _BOX_HEAD:in_at + half]
        self._sent = 0
        self._seen = 0
        self._bell = bytearray(64)
        self.spin = spin
        self.timeout = timeout
        _set_receive_timeout(sock, self.RECHECK_S)  # a sleeping reader re-checks this often, whatever `timeout`

    def set_timeout(self, timeout):
        """Bound every receive by `timeout` seconds (None: wait forever)."""
        self.timeout = timeout

    def send(self, op, value=None):
        """Send one message: into the mailbox, then the doorbell if the reader sleeps."""
        parts = encode_frame(op, value)
        data = self._out_data
        pos = 0
        for part in parts:
            end = pos + len(part)
            if end > len(data):
                raise ProtocolError("a frame of more than %d bytes does not fit the shared mailbox (%d bytes); "
                                    "set LDM_ENV_TRANSPORT=socket" % (end, len(data)))
            data[pos:end] = part
            pos = end
        box = self._out
        box[1] = pos
        self._sent += 1
        box[0] = self._sent
        _fence()
        if box[2]:
            self.sock.sendall(b"\x01")

    def recv(self):
        """Receive one message as ``(op, value)``; its arrays are fresh, writable copies."""
        want = self._seen + 1
        if self._in[0] != want:
            self._wait(want)
        self._seen = want
        length = int(self._in[1])
        data = self._in_data
        head_len, payload_len = PREFIX.unpack_from(data, 0)
        end = PREFIX.size + head_len + payload_len
        if end != length or end > len(data):
            raise ProtocolError("mailbox frame of %d bytes announces %d" % (length, end))
        head = str(data[PREFIX.size:PREFIX.size + head_len], "utf-8")
        payload = bytearray(data[PREFIX.size + head_len:end]) if payload_len else b""
        return decode_frame(head, payload)

    def _wait(self, want):
        box = self._in
        if self.spin and poll_until(lambda: box[0] == want, self.spin):
            return
        deadline = None if self.timeout is None else time.perf_counter() + self.timeout
        while not self._sleep(want):
            if deadline is not None and time.perf_counter() > deadline:
                raise ConnectionLost("no answer within %ss" % self.timeout)

    def _sleep(self, want):
        """Block until frame `want` is published (→ True), at most RECHECK_S (→ False)."""
        box = self._in
        box[2] = 1
        _fence()
        if box[0] == want:
            box[2] = 0
            return True
        try:
            rang = self.sock.recv_into(self._bell)
        except (socket.timeout, BlockingIOError, InterruptedError):
            rang = None
        except OSError as exc:
            box[2] = 0
            raise ConnectionLost("connection error: %s" % exc)
        box[2] = 0
        if box[0] == want:
            return True
        if rang == 0:
            raise ConnectionLost("connection closed by peer")
        return False

    def close(self):
        """Close the socket and unmap the mailboxes (idempotent)."""
        try:
            self.sock.close()
        except OSError:
            pass
        self._out = self._in = self._out_data = self._in_data = None
        try:
            self.mm.close()
        except (BufferError, ValueError):  # a view of it is still referenced: the mapping goes with that
            pass


def _set_receive_timeout(sock, timeout):
    """A kernel-level SO_RCVTIMEO of `timeout` seconds (None: none) on a blocking socket, so that a receive stays
    one system call (no poll on the hot path)."""
    sock.setblocking(True)
    sec = 0 if timeout is None else int(timeout)
    usec = 0 if timeout is None else max(int((timeout - sec) * 1e6), 0 if sec else 1)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
    except (OSError, AttributeError, struct.error):  # platform without SO_RCVTIMEO: fall back to a timeout
        sock.settimeout(timeout)


def _fence():
    """A full memory barrier: an uncontended lock's acquire is an atomic read-modify-write (on x86-64: lock cmpxchg)."""
    _FENCE.acquire()
    _FENCE.release()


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
