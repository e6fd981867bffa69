"""Settings shared by every test."""

from __future__ import annotations

import os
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


@pytest.fixture(autouse=True)
def _fresh_runtime_settings() -> Iterator[None]:
    """Each test reads the `LDM_*` runtime settings afresh (a process reads them once: ldm_core.settings.runtime),
    so that a variable a test sets is what the code it runs sees."""
    from ldm_core.settings import runtime

    runtime.cache_clear()
    yield
    runtime.cache_clear()


@pytest.fixture(scope="module")
def moto_s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[[str], tuple[tuple[str, int], str]]]:
    """Start a real S3-protocol server (moto) on loopback with test credentials in the environment and a
    spool directory of its own; calling the fixture with a bucket name creates it and returns
    ((host, port), endpoint URL). The server stops and the environment is restored at teardown."""
    moto_server = pytest.importorskip("moto.server")
    import boto3

    env = {
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
        "LDM_SPOOL_DIR": str(tmp_path_factory.mktemp("spool")),
    }
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"

    def bucket(name: str) -> tuple[tuple[str, int], str]:
        boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket=name)
        return (host, port), endpoint

    yield bucket
    server.stop()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture
def tiny_disk(tmp_path: Any) -> Iterator[Any]:
    """A real 64 KiB tmpfs (needs root and mount rights; skipped elsewhere)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=True)
