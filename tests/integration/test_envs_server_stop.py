"""SIGTERM / SIGINT stop the env server promptly: its envs are closed and it exits with status 0
(server.STOP_EXIT_CODE), also as PID 1 of a PID namespace — what a container makes of the env-library image's
ENTRYPOINT, and where Linux ignores every signal the process has no handler for (a pod deletion then waited its
whole grace period for the SIGKILL)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ldm_core.envs import server, wire
from ldm_core.envs.launch import SERVER_FILE

STOP_LIMIT_S = 5.0  # "promptly", with room for a loaded 2-core machine (the server waits at most STOP_GRACE_S)
# A wrapper whose close() leaves a mark: proof that the server closed its envs before it exited.
MARKER_MODULE = """\
import os
import gymnasium


class Marked(gymnasium.Wrapper):
    def close(self):
        with open(os.environ["LDM_TEST_CLOSED"], "a") as f:
            f.write("closed\\n")
        super().close()
"""
PID_NAMESPACE = ["unshare", "--user", "--map-root-user", "--pid", "--fork", "--kill-child"]


def _pid_namespaces_work() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run([*PID_NAMESPACE, "true"], capture_output=True, timeout=30).returncode == 0


@pytest.fixture
def marker(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """(the file the wrapper writes on close, the server's environment that finds the wrapper)."""
    (tmp_path / "closemark.py").write_text(MARKER_MODULE)
    closed = tmp_path / "closed.txt"
    return closed, {"PYTHONPATH": str(tmp_path), "LDM_TEST_CLOSED": str(closed), "PATH": "/usr/bin:/bin"}


def _make(framed: wire.FramedSocket) -> dict:
    """Make a marked CartPole on the connection and reset it; the hello reply (its pid)."""
    framed.send("hello")
    op, hello = framed.recv()
    assert op == "ok"
    framed.send("make", {"env_id": "CartPole-v1", "wrappers": ["closemark:Marked"]})
    assert framed.recv()[0] == "ok"
    framed.send("reset", {"seed": 0})
    assert framed.recv()[0] == "ok"
    return hello


def _wait_stopped(proc: subprocess.Popen, started: float) -> float:
    try:
        proc.wait(timeout=STOP_LIMIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the env server still runs {STOP_LIMIT_S}s after the signal (ignored?)")
    return time.monotonic() - started


def _server_pid(proc: subprocess.Popen, in_namespace: bool) -> int:
    """The server's pid as seen here: the process itself, or unshare's one child (PID 1 inside)."""
    if not in_namespace:
        return proc.pid
    deadline = time.monotonic() + 10
    while True:
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        if children:
            return int(children[0])
        assert time.monotonic() < deadline, "unshare started no child"
        time.sleep(0.05)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("pid1", [False, True], ids=["process", "pid1"])
def test_tcp_server_stops_on_signal_and_closes_its_envs(start_tcp_server, marker, sig: str, pid1: bool) -> None:
    if pid1 and not _pid_namespaces_work():
        pytest.skip("no PID namespace here (`unshare --user --pid` is refused)")
    closed, env = marker
    prefix = PID_NAMESPACE if pid1 else []
    address, proc = start_tcp_server(
        [*prefix, sys.executable, str(SERVER_FILE), "--imports", "gymnasium", "--wrappers", "closemark:Marked"],
        env=env,
        stderr=subprocess.PIPE,
    )
    host, port = address[len("tcp://") :].rsplit(":", 1)
    framed = wire.FramedSocket(socket.create_connection((host, int(port))), timeout=30)
    hello = _make(framed)
    if pid1:
        assert hello["pid"] == 1, "the server is the init of its PID namespace, as in a container"
    started = time.monotonic()
    os.kill(_server_pid(proc, pid1), getattr(signal, sig))
    elapsed = _wait_stopped(proc, started)
    assert proc.returncode == server.STOP_EXIT_CODE == 0, proc.stderr.read().decode()
    assert elapsed < STOP_LIMIT_S
    assert closed.read_text() == "closed\n", "the connection's env was closed before the exit"
    with pytest.raises(wire.ConnectionLost):  # the server ended the connection
        framed.recv()
    framed.close()
    stderr = proc.stderr.read().decode()
    assert f"stopped by {sig}" in stderr and "1 connection(s) ended" in stderr, stderr


def test_child_server_stops_on_sigterm_and_closes_its_envs(marker) -> None:
    """A child server (`--fd`, the local isolation mode) stops the same way."""
    closed, env = marker
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    proc = subprocess.Popen(
        [
            sys.executable,
            str(SERVER_FILE),
            "--fd",
            str(theirs.fileno()),
            "--api",
            "gymnasium",
            "--imports",
            "gymnasium",
            "--wrappers",
            "closemark:Marked",
        ],
        pass_fds=[theirs.fileno()],
        env=env,
        stderr=subprocess.PIPE,
    )
    theirs.close()
    try:
        framed = wire.FramedSocket(ours, timeout=60)
        _make(framed)
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _wait_stopped(proc, started)
        assert proc.returncode == 0, proc.stderr.read().decode()
        assert closed.read_text() == "closed\n"
        assert "stopped by SIGTERM" in proc.stderr.read().decode()
        framed.close()
    finally:
        proc.kill()
        proc.wait()
