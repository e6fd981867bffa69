"""A stalled API server (accepts the connection, never answers) fails every call within its timeout instead of
pinning the caller: the operator's reconcile passes run in Kopf's worker threads, ldmctl in the user's shell."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("kubernetes")


@pytest.fixture()
def stalled_api(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A TCP server that accepts and then says nothing, and a kubeconfig pointing at it (timeout 0.2 s)."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        listener.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(listener.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    config = tmp_path / "kubeconfig"
    config.write_text(
        json.dumps(
            {
                "apiVersion": "v1",
                "kind": "Config",
                "current-context": "stalled",
                "clusters": [
                    {"name": "stalled", "cluster": {"server": f"http://127.0.0.1:{listener.getsockname()[1]}"}}
                ],
                "users": [{"name": "u", "user": {"token": "t"}}],
                "contexts": [{"name": "stalled", "context": {"cluster": "stalled", "user": "u", "namespace": "ml"}}],
            }
        )
    )
    import kubernetes

    monkeypatch.setenv("KUBECONFIG", str(config))  # read by kubernetes at import time: set its module value too
    monkeypatch.setattr(kubernetes.config.kube_config, "KUBE_CONFIG_DEFAULT_LOCATION", str(config))
    monkeypatch.setenv("LDM_API_TIMEOUT_S", "0.2")
    monkeypatch.delenv("KUBERNETES_SERVICE_HOST", raising=False)
    yield
    stop.set()
    thread.join(2)
    for conn in held:
        conn.close()
    listener.close()


def _fails_fast(call, *args) -> float:
    start = time.monotonic()
    with pytest.raises(Exception) as err:  # urllib3's ReadTimeoutError / MaxRetryError, whichever wraps it
        call(*args)
    assert "timed out" in str(err.value).lower() or "timeout" in type(err.value).__name__.lower()
    return time.monotonic() - start


@pytest.mark.timeout(60)
def test_operator_api_calls_time_out(stalled_api: None, monkeypatch: pytest.MonkeyPatch) -> None:
    from ldm_operator import kube

    monkeypatch.setattr(kube, "_client", None)
    monkeypatch.setattr(kube, "_timeout", None)
    owner = {"kind": "CandidateSweep", "metadata": {"name": "s", "namespace": "ml", "uid": "u"}}
    for call, args in ((kube.get, ("Job", "ml", "x")), (kube.children, ("RefPolicyRun", owner))):
        assert _fails_fast(call, *args) < 15  # a few urllib3 retries of 0.2 s each, not forever


@pytest.mark.timeout(60)
def test_ldmctl_api_calls_time_out(stalled_api: None) -> None:
    from ldm_core.kube import client

    assert _fails_fast(client.list_resources, "sweep") < 15
