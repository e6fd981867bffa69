"""The env server is reachable only by its own trainer (issue 26 item 7), against real `server.py` processes.

A sidecar server (`--listen tcp://127.0.0.1:P --health tcp://:H`, what the operator renders) serves the protocol on
loopback only — nothing on another address of the host reaches it — while its health port, on every address (IPv6
and IPv4), accepts and closes connections without reading or answering a byte. And `make`/`list` accept only the
modules and wrappers the server was started with: a request naming another module is refused before anything is
imported (a module here that leaves a mark when imported proves it), and the server goes on serving.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ldm_core.envs import wire
from ldm_core.envs.launch import SERVER_FILE
from ldm_core.train.distributed import free_port

# A module whose import leaves a file: proof that the server imported it.
MARKING_MODULE = """\
import os
open(os.environ["LDM_TEST_IMPORTED"], "a").close()


def Wrap(env):
    return env
"""
DECLARED_WRAPPER = "gymnasium.wrappers:RecordEpisodeStatistics"


def _host_address() -> str | None:
    """An IPv4 address of this host other than loopback (that of its default route), or None."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect(("192.0.2.1", 9))  # TEST-NET-1: nothing is sent, the kernel only picks a source address
        address = probe.getsockname()[0]
    except OSError:
        return None
    finally:
        probe.close()
    return None if address.startswith("127.") else address


def _ipv6() -> bool:
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


def _refused(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), timeout=5).close()
    except ConnectionRefusedError:
        return True
    return False


def _call(framed: wire.FramedSocket, op: str, value: object = None) -> tuple[str, object]:
    framed.send(op, value)
    return framed.recv()


@pytest.fixture
def sidecar(tmp_path: Path):
    """A server started as the sidecar is (loopback protocol, health port on every address), with the marking
    module importable; yields (protocol port, health port, the mark file)."""
    (tmp_path / "ldm_marking.py").write_text(MARKING_MODULE)
    mark = tmp_path / "imported"
    port, health = free_port(), free_port()
    cmd = [sys.executable, str(SERVER_FILE), "--listen", f"tcp://127.0.0.1:{port}", "--health", f"tcp://:{health}"]
    cmd += ["--imports", "gymnasium", "--wrappers", DECLARED_WRAPPER]
    env = {"PYTHONPATH": str(tmp_path), "LDM_TEST_IMPORTED": str(mark), "PATH": "/usr/bin:/bin"}
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", health), timeout=1).close()
            break
        except OSError:
            assert proc.poll() is None and time.monotonic() < deadline, "the server never opened its health port"
            time.sleep(0.1)
    yield port, health, mark
    proc.kill()
    proc.wait()
    proc.stderr.close()


def test_the_protocol_is_on_loopback_only_and_the_health_port_speaks_nothing(sidecar) -> None:
    port, health, _ = sidecar
    host = _host_address()
    if host is not None:  # the pod address, as another pod would dial it
        assert _refused(host, port), f"the protocol port answers on {host}"
    if _ipv6():
        assert _refused("::1", port)  # the IPv4 loopback only: not even IPv6 loopback
    # the health port: every address, dual-stack (an IPv6-only cluster probes [podIP])
    for address in ["127.0.0.1", *([host] if host else []), *(["::1"] if _ipv6() else [])]:
        prober = socket.create_connection((address, health), timeout=5)
        prober.settimeout(10)
        try:
            prober.sendall(b"".join(wire.encode_frame("hello")))  # a protocol request gets nothing back
            assert prober.recv(1) == b"", f"the health port on {address} answered"
        except ConnectionResetError:
            pass  # closed before our bytes arrived: also nothing answered
        finally:
            prober.close()
    framed = wire.FramedSocket(socket.create_connection(("127.0.0.1", port)), timeout=30)
    try:
        op, hello = _call(framed, "hello")
        assert op == "ok" and hello["protocol"] == wire.PROTOCOL_VERSION
    finally:
        framed.close()


@pytest.mark.parametrize(
    "op, request_",
    [
        ("make", {"env_id": "CartPole-v1", "imports": ["ldm_marking"]}),
        ("make", {"env_id": "CartPole-v1", "wrappers": ["ldm_marking:Wrap"]}),
        ("list", {"imports": ["ldm_marking"], "prefix": "Cart"}),
    ],
    ids=["make-imports", "make-wrappers", "list-imports"],
)
def test_a_request_cannot_make_the_server_import_what_its_library_does_not_declare(sidecar, op, request_) -> None:
    port, _, mark = sidecar
    framed = wire.FramedSocket(socket.create_connection(("127.0.0.1", port)), timeout=60)
    try:
        reply_op, error = _call(framed, op, request_)
        assert reply_op == "error" and error["type"] == "NotDeclared", error
        assert "ldm_marking" in error["message"] and "not declared" in error["message"]
        assert not mark.exists(), "the server imported a module no declaration names"
        # the declared ones still work on the same connection
        made_op, made = _call(framed, "make", {"env_id": "CartPole-v1", "wrappers": [DECLARED_WRAPPER]})
        assert made_op == "ok" and made["spec"]["id"] == "CartPole-v1", made
        assert _call(framed, "reset", {"seed": 0})[0] == "ok"
        step_op, (_, reward, *_) = _call(framed, "step", 0)
        assert step_op == "ok" and reward == 1.0
    finally:
        framed.close()
    assert not mark.exists()
