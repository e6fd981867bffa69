"""The shared-memory transport to a child server (Linux x86-64): two mailboxes, the socket as doorbell and lifeline.

`mm` is a shared mapping split in two equal halves: the client (`side` 0) writes frames into the first and reads
the second, the server (`side` 1) the other way round. A mailbox is a 64-byte head — the frame count published so
far, the current frame's length, and a flag "its reader sleeps" — then the frame bytes, exactly as on a socket. A
writer copies the frame in, sets its length, then bumps the count; on x86-64 other CPUs see stores in that order
and a reader loads in the reverse order, so a reader that sees the new count sees the whole frame. The protocol is
strict request/reply, so a mailbox is never rewritten before its frame was read.

The socket stays as the doorbell and the lifeline: a reader that has polled for `spin` seconds (see poll_until)
raises its flag and blocks on the socket; a writer that finds the flag raised sends one byte. The flag and the
count form Dekker's pattern, so each side puts a full memory barrier (a lock's atomic operation) between its store
and its load; a blocked reader also re-checks every RECHECK_S. A peer that dies closes the socket, which wakes the
reader with an error. Each frame starts afresh at the mailbox's beginning, so a malformed one never loses the
stream: it is a plain `ProtocolError`.
"""

from __future__ import annotations

import mmap
import platform
import socket
import sys
import threading
import time
from typing import Any, Optional

import numpy as np

from .frames import MAX_FRAME, PREFIX, ConnectionLost, ProtocolError, decode_frame, encode_frame
from .polling import poll_until
from .stream import set_receive_timeout

# SharedChannel relies on x86-64's store and load order (see above); elsewhere child servers use the socket
SHARED_MEMORY = sys.platform.startswith("linux") and platform.machine().lower() in ("x86_64", "amd64")
TRANSPORT_ENV = "LDM_ENV_TRANSPORT"
_BOX_HEAD = 64
_FENCE = threading.Lock()


class SharedChannel:
    """FramedSocket's interface over two mailboxes in shared memory (see the module docstring)."""

    RECHECK_S = 0.1

    def __init__(
        self,
        sock: socket.socket,
        mm: mmap.mmap,
        side: int,
        timeout: Optional[float] = None,
        spin: float = 0.0,
        max_frame: int = MAX_FRAME,
    ) -> None:
        self.sock = sock
        self.mm = mm
        half = len(mm) // 2
        out_at, in_at = (0, half) if side == 0 else (half, 0)
        self._out: Any = np.frombuffer(mm, np.uint64, 3, out_at)  # frames published, frame length, reader sleeps
        self._in: Any = np.frombuffer(mm, np.uint64, 3, in_at)
        view = memoryview(mm)
        self._out_data: Any = view[out_at + _BOX_HEAD : out_at + half]
        self._in_data: Any = view[in_at + _BOX_HEAD : in_at + half]
        self._sent = 0
        self._seen = 0
        self._bell = bytearray(64)
        self.spin = spin
        self.timeout = timeout
        self.max_frame = max_frame
        set_receive_timeout(sock, self.RECHECK_S)  # a sleeping reader re-checks this often, whatever `timeout`

    def set_timeout(self, timeout: Optional[float]) -> None:
        """Bound every receive by `timeout` seconds (None: wait forever)."""
        self.timeout = timeout

    def send(self, op: str, value: Any = None) -> None:
        """Send one message: into the mailbox, then the doorbell if the reader sleeps."""
        self._post(encode_frame(op, value))

    def _post(self, parts: list) -> None:
        """Publish one frame given as its buffers (prefix + header first)."""
        data = self._out_data
        pos = 0
        for part in parts:
            end = pos + len(part)
            if end > len(data):
                raise ProtocolError(
                    "a frame of more than %d bytes does not fit the shared mailbox (%d bytes); "
                    "set %s=socket" % (end, len(data), TRANSPORT_ENV)
                )
            data[pos:end] = part
            pos = end
        box = self._out
        box[1] = pos
        self._sent += 1
        box[0] = self._sent
        _fence()
        if box[2]:
            self.sock.sendall(b"\x01")

    def recv(self) -> tuple:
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
        if end - PREFIX.size > self.max_frame:
            raise ProtocolError(
                "a frame of %d bytes exceeds this receiver's limit of %d bytes" % (end - PREFIX.size, self.max_frame)
            )
        head = bytes(data[PREFIX.size : PREFIX.size + head_len])
        payload = bytearray(data[PREFIX.size + head_len : end]) if payload_len else b""
        return decode_frame(head, payload)

    def _wait(self, want: int) -> None:
        box = self._in
        if self.spin and poll_until(lambda: box[0] == want, self.spin):
            return
        deadline = None if self.timeout is None else time.perf_counter() + self.timeout
        while not self._sleep(want):
            if deadline is not None and time.perf_counter() > deadline:
                raise ConnectionLost("no answer within %ss" % self.timeout)

    def _sleep(self, want: int) -> bool:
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
            raise ConnectionLost("connection error: %s" % exc) from None
        box[2] = 0
        if box[0] == want:
            return True
        if rang == 0:
            raise ConnectionLost("connection closed by peer")
        return False

    def close(self) -> None:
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


def _fence() -> None:
    """A full memory barrier: an uncontended lock's acquire is an atomic read-modify-write (on x86-64: lock cmpxchg)."""
    _FENCE.acquire()
    _FENCE.release()
