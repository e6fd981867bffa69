"""Fixtures of the kmock tests: an emulated API server and the real operator process, one of each per module."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """The kmock API emulator on a background event loop (ldm_core.testing.emulator.Cluster)."""
    from ldm_core.testing.emulator import Cluster

    c = Cluster()
    yield c
    c.close()


@pytest.fixture(scope="module")
def operator(cluster: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """One operator process for the module (tests use distinct resources; one test restarts it)."""
    from ldm_core.testing.emulator import Operator, wait_for

    tmp = tmp_path_factory.mktemp("operator")
    # As a Helm install gives it: the chart requires storage.uri (the store of specs that keep the local default).
    op = Operator(
        cluster.kubeconfig(tmp / "kubeconfig.json"), tmp / "operator.log", {"LDM_STORAGE_URI": str(tmp / "store")}
    )
    op.start()
    wait_for("the operator's liveness endpoint", op.alive)
    yield op
    op.stop()
    if os.environ.get("LDM_SHOW_OPERATOR_LOG"):
        print((tmp / "operator.log").read_text()[-20000:])
