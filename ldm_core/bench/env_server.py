"""`ldmctl bench env-server`: what serving each TCP connection in a child process costs, against the in-thread path.

A TCP env server (the Kubernetes sidecar) serves each connection in a child process forked when it is accepted,
so that a request past `--step-timeout-s` can be ended with its process (issue 28 item 3). The baseline is the
path it replaced: the same `serve_connection` of the same server file on a thread of the listening process
(`_THREAD_SERVER`, started here). Both serve CartPole-v1 on loopback TCP to this process, with the same limits.

* ``step_rtt_ratio`` — median single-env `step` round trip through the child-process server ÷ the same through
  the in-thread one, the median of `pairs` interleaved paired rounds (``step_rtt_ratio_paired``);
  ``step_rtt_us`` gives each side's median of medians.
* ``connect_ratio`` — the same for a new connection's connect + `hello` (the fork happens there), with
  ``connect_us`` beside it.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from ldm_core.bench.paired import load_average, paired_rounds
from ldm_core.envs import client
from ldm_core.envs.launch import SERVER_FILE

ENV_ID = "CartPole-v1"

# The in-thread baseline: the server file's own serve_connection, one thread per accepted connection.
_THREAD_SERVER = """
import runpy, socket, sys, threading
server = runpy.run_path(sys.argv[1], run_name="ldm_env_server_baseline")
wire, limits = server["wire"], server["TcpLimits"]
listener = socket.socket()
listener.bind(("127.0.0.1", 0))
listener.listen(64)
print(listener.getsockname()[1], flush=True)
frame_timeout, idle_timeout = server["DEFAULT_FRAME_TIMEOUT_S"], server["DEFAULT_IDLE_TIMEOUT_S"]
while True:
    conn, _ = listener.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    framed = wire.FramedSocket(conn, frame_timeout, 0.0, wire.max_frame_bytes(64), idle_timeout)
    wire.set_send_timeout(conn, frame_timeout)
    threading.Thread(target=server["serve_connection"], args=(framed,), daemon=True).start()
"""


def _start(cmd: list[str]) -> tuple[subprocess.Popen, int]:
    """Start a server that prints nothing before it listens; → (process, port)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    return proc, int(proc.stdout.readline())


def _child_server() -> tuple[subprocess.Popen, int]:
    with socket.socket() as probe:  # a free port (the server prints nothing on stdout)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, str(SERVER_FILE), "--listen", f"tcp://127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc, port
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the env server did not listen on port {port}") from None
            time.sleep(0.05)


def _connect(port: int) -> client.SocketConnection:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn = client.SocketConnection(sock, f"bench@{port}", 30.0, spin_us=0.0)
    conn.hello()
    return conn


def _step_rtt_us(port: int, steps: int) -> float:
    """Median µs of one single-env CartPole step round trip on a fresh connection."""
    conn = _connect(port)
    try:
        conn.call("make", {"env_id": ENV_ID})
        conn.call("reset", {"seed": 0})
        times = []
        clock = time.perf_counter
        for k in range(steps):
            t0 = clock()
            _, _, terminated, truncated, _ = conn.call("step", k & 1)
            times.append(clock() - t0)
            if terminated or truncated:
                conn.call("reset", {"seed": k})
        return statistics.median(times) * 1e6
    finally:
        conn.close()


def _connect_us(port: int, connections: int) -> float:
    """Median µs of connect + hello (+ close) of a new connection."""
    times = []
    for _ in range(connections):
        t0 = time.perf_counter()
        conn = _connect(port)
        times.append(time.perf_counter() - t0)
        conn.close()
    return statistics.median(times) * 1e6


def run_env_server_bench(
    steps: int = 3000, connections: int = 50, pairs: int = 5, log: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """The child-process server against the in-thread path, in paired rounds → the JSON result."""
    child, child_port = _child_server()
    thread, thread_port = _start([sys.executable, "-c", _THREAD_SERVER, str(SERVER_FILE)])
    try:
        load = load_average()
        for port in (child_port, thread_port):  # warm: the first make imports gymnasium
            _step_rtt_us(port, 200)
        rtt = paired_rounds(
            lambda: _step_rtt_us(child_port, steps), lambda: _step_rtt_us(thread_port, steps), pairs, log, "step"
        )
        conn = paired_rounds(
            lambda: _connect_us(child_port, connections),
            lambda: _connect_us(thread_port, connections),
            pairs,
            log,
            "connect",
        )
    finally:
        for proc in (child, thread):
            proc.kill()
            proc.wait()
    return {
        "bench": "env-server",
        "env": ENV_ID,
        "steps": steps,
        "connections": connections,
        "step_rtt_ratio": round(rtt.median, 4),
        "step_rtt_ratio_paired": rtt.summary(),
        "step_rtt_us": {"child": round(statistics.median(rtt.a), 1), "thread": round(statistics.median(rtt.b), 1)},
        "connect_ratio": round(conn.median, 4),
        "connect_ratio_paired": conn.summary(),
        "connect_us": {"child": round(statistics.median(conn.a), 1), "thread": round(statistics.median(conn.b), 1)},
        "cpus": len(os.sched_getaffinity(0)),
        "loadavg": load,
    }
