"""The stream transport: frames on a connected socket (a socketpair to a child server, TCP to a sidecar).

Built to face a hostile peer as well as a friendly one: a frame over the receiver's limit is refused before its
payload is read, a payload is read into a buffer that grows with what arrived (never to what a header claims),
a frame begun must be complete within the timeout, and the wait for the next frame can have a bound of its own.
"""

from __future__ import annotations

import socket
import struct
import time
from typing import Any, Optional

from .frames import MAX_FRAME, PREFIX, ConnectionLost, FramingError, decode_frame, encode_frame
from .polling import CAN_SPIN, poll_until

_INITIAL_BUFFER = 1 << 16


class FramedSocket:
    """Send and receive frames on a connected stream socket (blocking).

    `timeout` (seconds, None: forever) bounds the wait for a frame and the time a frame takes to arrive once it
    began; `idle_timeout` (a server's, ≥ `timeout`) instead bounds the wait for the first byte of the next frame.
    `max_frame` (bytes) is the largest frame accepted: a larger one is a `FramingError` (the stream is lost).
    Receives go through one reusable buffer, so a small frame costs a single recv system call; it grows (by
    doubling) only when full, so it holds at most twice what has arrived.

    With `spin` > 0 (seconds), a receive first polls without blocking for up to that long, yielding the CPU
    between polls, and only then blocks: a thread that never sleeps is not parked, so the peer's answer needs no
    wake-up of an idle CPU (on a VM: no trip through the hypervisor). Polling gives way to real work (poll_until).
    """

    def __init__(
        self,
        sock: socket.socket,
        timeout: Optional[float] = None,
        spin: float = 0.0,
        max_frame: int = MAX_FRAME,
        idle_timeout: Optional[float] = None,
    ) -> None:
        self.sock = sock
        self._buf = bytearray(_INITIAL_BUFFER)
        self._view = memoryview(self._buf)
        self._start = 0
        self._end = 0
        self._deadline: Optional[float] = None  # when the frame being received must be complete
        self._idle_until: Optional[float] = None  # when the wait for the next frame gives up
        self.spin = spin if CAN_SPIN else 0.0
        self.max_frame = max_frame
        self.idle_timeout = idle_timeout
        self.set_timeout(timeout)

    def set_timeout(self, timeout: Optional[float]) -> None:
        """Bound every receive by `timeout` seconds (None: wait forever) with a kernel-level SO_RCVTIMEO.

        The socket itself stays blocking, so a receive is one system call (no poll on the hot path).
        """
        self.timeout = timeout
        set_receive_timeout(self.sock, timeout)

    def send(self, op: str, value: Any = None) -> None:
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

    def recv(self) -> tuple:
        """Receive one message as ``(op, value)``; its arrays are fresh, writable copies.

        A malformed frame that was read whole is a `ProtocolError` and the next frame can be received; a frame
        over `max_frame` is a `FramingError`, a silent or vanished peer a `ConnectionLost`: the stream is lost.
        """
        self._deadline = self._idle_until = None
        if self._end - self._start < PREFIX.size:
            self._fill(PREFIX.size)
        head_len, payload_len = PREFIX.unpack_from(self._buf, self._start)
        if head_len + payload_len > self.max_frame:
            raise FramingError(
                "a frame of %d bytes exceeds this receiver's limit of %d bytes"
                % (head_len + payload_len, self.max_frame)
            )
        size = PREFIX.size + head_len + payload_len
        if self._end - self._start < size:
            self._fill(size)
        pos = self._start + PREFIX.size
        head = bytes(self._view[pos : pos + head_len])
        payload = self._buf[pos + head_len : pos + head_len + payload_len] if payload_len else b""
        self._start = pos + head_len + payload_len
        if self._start == self._end:
            self._start = self._end = 0
        return decode_frame(head, payload)

    def _fill(self, need: int) -> None:
        """Make at least `need` bytes available from self._start."""
        if self._start + need > len(self._buf):
            self._make_room(need)
        if self.spin:
            self._poll(need)
        while self._end - self._start < need:
            if self._end == len(self._buf):
                self._make_room(need)
            try:
                k = self.sock.recv_into(self._view[self._end :])
            except (socket.timeout, BlockingIOError):
                self._timed_out()
                continue
            except InterruptedError:
                continue
            except OSError as exc:
                raise ConnectionLost("connection error: %s" % exc) from None
            if k == 0:
                raise ConnectionLost(
                    "connection closed by peer" + (" in the middle of a frame" if self._end > self._start else "")
                )
            self._end += k
            if self.timeout is not None and self._end - self._start < need:
                self._partial(self.timeout)

    def _make_room(self, need: int) -> None:
        """Move the unread bytes to the front if `need` bytes would not fit after them, and grow a full buffer by
        doubling (up to `need`): its size follows what arrived, not what a header claims."""
        rest = self._end - self._start
        if self._start:
            self._buf[:rest] = self._buf[self._start : self._end]  # a copy first: the two ranges may overlap
            self._start, self._end = 0, rest
        if self._end == len(self._buf) and need > len(self._buf):
            grown = bytearray(min(need, 2 * len(self._buf)))
            grown[:rest] = self._view[:rest]
            self._buf = grown
            self._view = memoryview(grown)

    def _partial(self, timeout: float) -> None:
        """A frame is partly here: it must be complete within `timeout` of the moment this was first seen."""
        now = time.monotonic()
        if self._deadline is None:
            self._deadline = now + timeout
        elif now > self._deadline:
            raise ConnectionLost(
                "incomplete frame: %d bytes arrived, not the rest within %ss" % (self._end - self._start, timeout)
            )

    def _timed_out(self) -> None:
        """A receive timed out: keep waiting while idle between frames within `idle_timeout`, else give up."""
        if self._end > self._start:
            raise ConnectionLost(
                "incomplete frame: %d bytes arrived, not the rest within %ss" % (self._end - self._start, self.timeout)
            )
        if self.idle_timeout is not None and self.timeout is not None:
            now = time.monotonic()
            if self._idle_until is None:
                self._idle_until = now - self.timeout + self.idle_timeout
            if now < self._idle_until:
                return
            raise ConnectionLost("idle for %ss" % self.idle_timeout)
        raise ConnectionLost("no answer within %ss" % self.timeout)

    def _poll(self, need: int) -> None:
        """Non-blocking receives while polling (see poll_until): until `need` bytes are there, the buffer is full
        or the peer closed."""

        def ready() -> bool:
            try:
                k = self.sock.recv_into(self._view[self._end :], 0, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:
                return True  # the blocking receive reports it
            if k == 0:
                return True
            self._end += k
            return self._end - self._start >= need or self._end == len(self._buf)

        if self._end - self._start < need:
            poll_until(ready, self.spin)

    def close(self) -> None:
        """Close the socket (idempotent)."""
        try:
            self.sock.close()
        except OSError:
            pass


def set_receive_timeout(sock: socket.socket, timeout: Optional[float]) -> None:
    """A kernel-level SO_RCVTIMEO of `timeout` seconds (None: none) on a blocking socket, so that a receive stays
    one system call (no poll on the hot path)."""
    sock.setblocking(True)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _timeval(timeout))
    except (OSError, AttributeError, struct.error):  # platform without SO_RCVTIMEO: fall back to a timeout
        sock.settimeout(timeout)


def set_send_timeout(sock: socket.socket, timeout: Optional[float]) -> bool:
    """A kernel-level SO_SNDTIMEO: a send to a peer that stops reading fails (an OSError) after `timeout` seconds
    instead of blocking for ever. Whether the platform has it."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, _timeval(timeout))
        return True
    except (OSError, AttributeError, struct.error):
        return False


def _timeval(timeout: Optional[float]) -> bytes:
    sec = 0 if timeout is None else int(timeout)
    usec = 0 if timeout is None else max(int((timeout - sec) * 1e6), 0 if sec else 1)
    return struct.pack("ll", sec, usec)
