"""`ldmctl library build NAME` on a machine that reaches no registry (issue 28 item 11): the real podman, with a
store of the test's own, fails to pull the default base; the error says what failed and how to build here."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from ldm_core.cli import app
from ldm_core.cli.common import run_cli


@pytest.fixture
def own_podman_store(tmp_path, monkeypatch):
    """Podman with a storage of its own under tmp_path (vfs), so the test neither reads nor changes the host's."""
    if shutil.which("podman") is None:
        pytest.skip("podman is not installed")
    conf = tmp_path / "storage.conf"
    conf.write_text(f'[storage]\ndriver = "vfs"\ngraphroot = "{tmp_path / "root"}"\nrunroot = "{tmp_path / "run"}"\n')
    monkeypatch.setenv("CONTAINERS_STORAGE_CONF", str(conf))
    if subprocess.run(["podman", "info"], capture_output=True, timeout=60).returncode != 0:
        pytest.skip("podman does not answer here")
    pulled = subprocess.run(["podman", "pull", "python:3.11-slim"], capture_output=True, timeout=120)
    if pulled.returncode == 0:
        pytest.skip("this machine reaches a registry")


def test_a_base_that_cannot_be_pulled_says_so_and_names_base_local(own_podman_store, capsys):
    code = run_cli(app, ["library", "build", "toy-text", "--builder", "podman"])
    captured = capsys.readouterr()
    result = json.loads(captured.out.strip().splitlines()[-1])
    assert code == 1 and result["built"] == {}, result
    error = result["failed"]["toy-text"]
    assert "base image python:3.11-slim is not in podman's store and cannot be pulled" in error, error
    assert "no such host" in error and "--base local" in error, error
    assert "exit status 125" not in error, error
