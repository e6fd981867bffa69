"""Settings shared by every test."""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch

from ldm_core.train.distributed import free_port


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread() -> Iterator[None]:
    """Run every test on one torch intra-op thread.

    The models and SB3 policies in tests are tiny: a second thread gains nothing, and on a shared, loaded
    2-core machine OpenMP synchronisation makes every small op orders of magnitude slower.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def start_tcp_server() -> Iterator[Callable[..., tuple[str, subprocess.Popen]]]:
    """Start an env server command listening on a free loopback port; returns (its tcp:// address, process).

    Waits until the port accepts connections; every server started is killed at teardown.
    """
    procs: list[subprocess.Popen] = []

    def start(cmd: list[str], **popen_kw: Any) -> tuple[str, subprocess.Popen]:
        port = free_port()
        proc = subprocess.Popen([*cmd, "--listen", f"tcp://127.0.0.1:{port}"], **popen_kw)
        procs.append(proc)
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return f"tcp://127.0.0.1:{port}", proc
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"server {cmd} did not listen on port {port}") from None
                time.sleep(0.1)

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()
