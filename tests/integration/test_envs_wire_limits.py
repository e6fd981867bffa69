"""Hostile and broken peers against real env server processes: frames that claim gigabytes, connections that
stall or never end, more connections than allowed, and every kind of malformed frame (issue: "the TCP env server
can be taken down by a few 8-byte headers", "malformed frames end the serving thread").

The TCP server is `server.py --listen` in its own process (the Kubernetes sidecar's command); the child server is
the one `make_env` starts (socketpair, and shared memory where the platform has it).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from malformed_frames import MALFORMED

from ldm_core.envs import wire
from ldm_core.envs.client import RemoteEnvError
from ldm_core.envs.launch import SERVER_FILE, make_env, open_connection


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _connect(address: str, timeout: float = 10.0) -> wire.FramedSocket:
    host, _, port = address[len("tcp://") :].rpartition(":")
    return wire.FramedSocket(socket.create_connection((host, int(port)), timeout=5), timeout=timeout)


def _hello(address: str) -> dict:
    framed = _connect(address)
    try:
        framed.send("hello")
        op, info = framed.recv()
        assert op == "ok", info
        return info
    finally:
        framed.close()


def _closed_after_error(framed: wire.FramedSocket) -> dict:
    """The server's last word on a connection it drops: one error reply, then end of stream."""
    op, error = framed.recv()
    assert op == "error"
    with pytest.raises(wire.ConnectionLost, match="closed by peer"):
        framed.recv()
    return error


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads the server's RSS from /proc")
def test_headers_claiming_huge_frames_take_no_memory_and_do_not_stop_the_server(monkeypatch, start_tcp_server):
    """Four 8-byte headers claiming 2 GiB each once took the server to 5 GB RSS and a hello timed out. Now a claim
    over the limit is refused at once, a claim under it takes only the memory of the bytes that arrived, and a
    frame left incomplete is dropped after the frame timeout; a normal client is served all along."""
    address, proc = start_tcp_server(
        [sys.executable, str(SERVER_FILE), "--frame-timeout-s", "3"], stderr=subprocess.DEVNULL
    )
    monkeypatch.setenv("LDM_ENV_SERVER", address)
    env = make_env("classic-control", "CartPole-v1", seed=0)  # the server has imported gymnasium: RSS settles
    env.reset()
    before = _rss_mib(proc.pid)
    huge = [_connect(address) for _ in range(4)]
    for framed in huge:
        framed.sock.sendall(wire.PREFIX.pack(8, (1 << 31) - 16))
    under_limit = [_connect(address) for _ in range(4)]
    claim = wire.DEFAULT_SERVER_MAX_FRAME_MB * (1 << 20) - 64
    for framed in under_limit:
        framed.sock.sendall(wire.PREFIX.pack(16, claim) + b'{"op":"step","a"')  # then silence
    for framed in huge:
        assert (
            f"exceeds this receiver's limit of {wire.DEFAULT_SERVER_MAX_FRAME_MB << 20} bytes"
            in _closed_after_error(framed)["message"]
        )
    time.sleep(0.5)
    grown = _rss_mib(proc.pid) - before
    start = time.monotonic()
    assert _hello(address)["protocol"] == wire.PROTOCOL_VERSION  # a new connection is answered at once
    assert env.step(0)[1] == 1.0  # and so is the connection already open
    assert time.monotonic() - start < 5
    assert grown < 32, f"the server grew by {grown:.0f} MiB for 4 headers claiming {4 * claim >> 20} MiB"
    for framed in under_limit:
        assert "incomplete frame" in _closed_after_error(framed)["message"]
    assert proc.poll() is None
    env.close()
    for framed in huge + under_limit:
        framed.close()


def test_idle_connections_are_closed_and_their_slots_reused(start_tcp_server):
    """At most --max-connections at once: a newcomer takes the slot of the connection idle the longest (issue 28
    item 4: 16 idle connections locked every later client out until the 600 s idle timeout), which is told why;
    an idle connection is closed after --idle-timeout-s, which frees its slot. (A newcomer when every slot is busy
    gets ServerBusy: test_envs_faults.py::test_a_hung_step_past_the_servers_deadline_frees_its_slot.)"""
    address, proc = start_tcp_server(
        [sys.executable, str(SERVER_FILE), "--max-connections", "3", "--idle-timeout-s", "4", "--frame-timeout-s", "1"],
        stderr=subprocess.DEVNULL,
    )
    time.sleep(0.3)  # the readiness probe's connection has been served and released
    held = [_connect(address) for _ in range(3)]
    for framed in held:  # each is being served (a slot taken), the first idle the longest
        framed.send("hello")
        assert framed.recv()[0] == "ok"
        time.sleep(0.1)
    assert _hello(address)["protocol"] == wire.PROTOCOL_VERSION  # served: the oldest idle gave way
    error = _closed_after_error(held[0])
    assert error["type"] == "ConnectionEvicted", error
    assert "idle the longest" in error["message"] and "--max-connections 3" in error["message"]
    for framed in held[1:]:  # the others are still served
        framed.send("hello")
        assert framed.recv()[0] == "ok"
    start = time.monotonic()
    for framed in held[1:]:
        assert "idle for 4.0s" in _closed_after_error(framed)["message"]
    assert time.monotonic() - start < 8
    assert _hello(address)["protocol"] == wire.PROTOCOL_VERSION and proc.poll() is None


def test_a_bad_limit_is_named_at_startup():
    for args, env, name in (
        (["--max-frame-mb", "0"], {}, "--max-frame-mb"),
        ([], {"LDM_ENV_MAX_CONNECTIONS": "many"}, "--max-connections"),
    ):
        done = subprocess.run(
            [sys.executable, str(SERVER_FILE), "--listen", "tcp://127.0.0.1:0", *args],
            env=dict(os.environ, **env),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 2 and name in done.stderr


@pytest.mark.parametrize("transport", ["socket", "auto"])  # auto: shared-memory mailboxes where supported
def test_every_malformed_frame_gets_an_error_and_the_child_server_goes_on(monkeypatch, transport):
    """A child server (server.py --fd in its own process) once died of a non-UTF-8 header, an int op or a string
    array reference. Each malformed frame now gets a ProtocolError reply naming the problem; then the same
    connection makes and steps an env."""
    monkeypatch.setenv("LDM_ENV_TRANSPORT", transport)
    conn = open_connection("classic-control", isolation="subprocess")
    framed = conn.framed
    try:
        for name, (head, payload, message) in MALFORMED.items():
            frame = wire.PREFIX.pack(len(head), len(payload)) + head + payload
            if isinstance(framed, wire.SharedChannel):
                framed._post([frame])
            else:
                framed.sock.sendall(frame)
            op, error = framed.recv()
            assert op == "error" and error["type"] == "ProtocolError", name
            assert message in error["message"], (name, error["message"])
        assert conn.call("hello")["pid"] == conn.server_info["pid"]
        conn.call("make", {"env_id": "CartPole-v1", "num_envs": 2, "vector": True, "autoreset": True})
        conn.call("reset", {"seed": 1})
        obs, rewards, *_ = conn.call("step", np.zeros(2, np.int64))
        assert obs.shape == (2, 4) and rewards.tolist() == [1.0, 1.0]
        with pytest.raises(RemoteEnvError, match="invalid action"):
            conn.call("step", np.zeros(3, np.int64))
    finally:
        conn.close()


def test_a_frame_over_the_limit_closes_the_child_connection_with_an_error(monkeypatch):
    monkeypatch.setenv("LDM_ENV_TRANSPORT", "socket")
    monkeypatch.setenv("LDM_ENV_MAX_FRAME_MB", "1")
    conn = open_connection("classic-control", isolation="subprocess")
    try:
        conn.framed.sock.sendall(wire.PREFIX.pack(16, 2 << 20))
        error = _closed_after_error(conn.framed)
        assert "a frame of 2097168 bytes exceeds this receiver's limit of 1048576 bytes" in error["message"]
    finally:
        conn.abort()
