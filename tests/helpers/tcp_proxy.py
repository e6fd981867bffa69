"""A TCP proxy between a client under test and a real server: a plain relay, or one that injects outages."""

from __future__ import annotations

import socket
import struct
import threading
import time


class TcpProxy:
    """Accepts on `host` (a free port) and pipes each connection to `target`, each in threads of its own.

    Plain, it is a relay (a server that listens on loopback only, reached from a pod on the bridge). For faults:
    the first `fail` connections get an HTTP 503 and are closed (fail=-1: all of them), and `cut(seconds)` drops
    every open connection and resets new ones for that long (an outage). `failed` and `reset` count both.
    `stall()` makes every open connection whose last HTTP request asked for a watch (`watch=true`) silent for good
    (kept open, nothing passed on in either direction: a stream that stops delivering without an error), while
    other and new connections work.
    """

    def __init__(self, target: tuple[str, int], host: str = "127.0.0.1", fail: int = 0) -> None:
        self.target, self.fail, self.failed = target, fail, 0
        self.cut_until = 0.0
        self.reset = 0
        self.open: set[socket.socket] = set()
        self.stalled: set[socket.socket] = set()
        self.watching: dict[socket.socket, socket.socket] = {}  # client side → upstream, of connections whose last
        # request was a watch
        self.lock = threading.Lock()
        self.sock = socket.create_server((host, 0), backlog=64)
        self.host = "127.0.0.1" if host in ("", "0.0.0.0") else host
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    @property
    def endpoint(self) -> str:
        """The proxy as an HTTP endpoint URL."""
        return f"http://{self.host}:{self.port}"

    def cut(self, seconds: float) -> None:
        """An outage from now on for `seconds`: open connections are dropped, new ones reset."""
        with self.lock:
            self.cut_until = time.monotonic() + seconds
            for s in list(self.open):
                _shutdown(s)

    def stall(self) -> None:
        """Every open watch connection passes nothing on from now on, and stays open."""
        with self.lock:
            for conn, upstream in self.watching.items():
                self.stalled.update((conn, upstream))

    def close(self) -> None:
        """Stop accepting (connections already piped run until either side closes)."""
        self.sock.close()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        if time.monotonic() < self.cut_until:
            with self.lock:
                self.reset += 1
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # RST on close
            conn.close()
            return
        with self.lock:
            refuse = self.fail < 0 or self.failed < self.fail
            if refuse:
                self.failed += 1
        if refuse:
            try:
                conn.recv(65536)
                conn.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            finally:
                conn.close()
            return
        try:
            upstream = socket.create_connection(self.target)
        except OSError:
            conn.close()
            return
        with self.lock:
            self.open.update((conn, upstream))
        threading.Thread(target=self._pipe, args=(upstream, conn), daemon=True).start()
        self._pipe(conn, upstream, requests=True)

    def _pipe(self, src: socket.socket, dst: socket.socket, requests: bool = False) -> None:
        try:
            while data := src.recv(65536):
                if requests and data[:8].split(b" ")[0] in (b"GET", b"POST", b"PATCH", b"PUT", b"DELETE"):
                    with self.lock:
                        if b"watch=true" in data.split(b"\r\n", 1)[0]:
                            self.watching[src] = dst
                        else:
                            self.watching.pop(src, None)
                if src not in self.stalled:
                    dst.sendall(data)
        except OSError:
            pass
        finally:
            _shutdown(src)
            _shutdown(dst)
            with self.lock:
                self.open.difference_update((src, dst))
                self.watching.pop(src, None)


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
