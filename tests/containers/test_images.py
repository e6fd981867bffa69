"""Entrypoint smoke of every image: it starts, answers `--help`, imports what it runs, runs as non-root.

Plus what each image must (not) carry: the operator has no torch, SB3, matplotlib, gymnasium, scipy, pyarrow or
numpy (it imports none of them: tests/unit/test_operator_light_imports.py), the trainer and pretrain images have
the torch of images/constraints.txt (the pin CI installs too), and the env-library image serves the Environments
API on every address of its pod under a read-only root.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import pytest
from helpers.env_peer import SCRIPT, SERVED
from helpers.images import Images
from podrunner import podman

from ldm_core.images import ENV_SERVER_HEALTH_PORT, ENV_SERVER_PORT

ROOT = Path(__file__).resolve().parents[2]


def run(image: str, *args: str, entrypoint: str | None = None) -> str:
    """`podman run --rm` as a pod would (read-only root, no capabilities); stdout; fails the test on error."""
    cmd = ["run", "--rm", "--read-only", "--read-only-tmpfs=false", "--cap-drop=ALL", "--tmpfs", "/tmp"]
    if entrypoint is not None:
        cmd += ["--entrypoint", entrypoint]
    return podman(*cmd, image, *args).stdout


def config(image: str) -> dict:
    return json.loads(podman("image", "inspect", image).stdout)[0]["Config"]


def pinned_torch() -> str:
    lines = [ln for ln in (ROOT / "images" / "constraints.txt").read_text().splitlines() if ln.startswith("torch==")]
    return lines[0].split("==")[1]


def test_operator_image_entrypoint_and_contents(images: Images) -> None:
    cfg = config(images.operator)
    assert cfg["Entrypoint"] == ["python", "-m", "ldm_operator"]
    assert cfg["User"] == "1000:1000"
    probe = (
        "import importlib.util as u, os, ldm_operator, kopf, kubernetes, boto3; "
        "print(os.getuid(), [m for m in ('torch', 'stable_baselines3', 'matplotlib', 'gymnasium', 'scipy', "
        "'pyarrow', 'numpy') if u.find_spec(m)])"
    )
    assert run(images.operator, "-c", probe, entrypoint="python").split(None, 1) == ["1000", "[]\n"]


def test_operator_entrypoint_starts_kopf(images: Images) -> None:
    # Without an API server the operator gets as far as Kopf's login, then exits non-zero saying so.
    result = podman("run", "--rm", "--read-only", "--cap-drop=ALL", images.operator, check=False, timeout=120)
    assert result.returncode != 0
    assert "LoginError" in result.stderr or "credentials" in result.stderr, result.stderr[-2000:]


def test_trainer_and_pretrain_images(images: Images) -> None:
    for image in (images.trainer, images.pretrain):
        cfg = config(image)
        assert cfg["User"] == "1000:1000" and cfg["Cmd"] == ["ldmctl", "--help"]
        # the commands the operator renders (tests/unit/test_cli_internal.py), with the image's `ldmctl` on PATH
        for command in ("unit", "progress-eval"):
            assert "usage" in run(image, "internal", command, "--help", entrypoint="ldmctl").lower(), command
        versions = run(
            image,
            "-c",
            "import torch, stable_baselines3, os; print(torch.__version__, os.getuid())",
            entrypoint="python",
        ).split()
        assert versions[0].split("+")[0] == pinned_torch() and versions[1] == "1000"
    # a PyTorchJob replica's command: torchrun starts `ldmctl` itself (--no-python)
    out = run(images.pretrain, "--no-python", "ldmctl", "internal", "unit", "--help", entrypoint="torchrun")
    assert "--unit" in out


def test_envlib_image_serves_on_loopback_and_is_probed_on_the_pod_address_read_only(images: Images) -> None:
    cfg = config(images.envlib)
    assert cfg["Entrypoint"] == ["/opt/venv/bin/python", "/opt/ldm-envlib/server.py"]
    assert cfg["User"] == "10001:10001"
    assert "--listen" in run(images.envlib, "--help")
    name = f"envlib-smoke-{int(time.time() * 1000)}"
    podman(
        "run",
        "-d",
        "--name",
        name,
        "--read-only",
        "--read-only-tmpfs=false",
        "--cap-drop=ALL",
        "--security-opt",
        "no-new-privileges",
        images.envlib,
    )
    try:
        ip = podman("inspect", name, "--format", "{{.NetworkSettings.Networks.podman.IPAddress}}").stdout.strip()
        deadline = time.monotonic() + 60
        while True:  # the kubelet's tcpSocket probe: from the node to the container's IP, on the health port
            try:
                socket.create_connection((ip, ENV_SERVER_HEALTH_PORT), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, podman("logs", name, check=False).stderr
                time.sleep(0.2)
        with pytest.raises(ConnectionRefusedError):  # the protocol is on the container's loopback only
            socket.create_connection((ip, ENV_SERVER_PORT), timeout=5)
        # its own trainer (same network namespace) is served: hello, make, reset, step; an undeclared import refused
        used = podman("exec", name, "/opt/venv/bin/python", "-c", SCRIPT, "use", "127.0.0.1", str(ENV_SERVER_PORT))
        assert json.loads(used.stdout) == SERVED
        # The server is the container's PID 1, which Linux sends no signal it has no handler for: `podman stop`
        # (SIGTERM, then SIGKILL after -t seconds, as a pod deletion) must end it at once, with status 0.
        started = time.monotonic()
        podman("stop", "-t", "20", name)
        assert time.monotonic() - started < 10, "SIGTERM was ignored: stopped only by the SIGKILL"
        assert podman("inspect", name, "--format", "{{.State.ExitCode}}").stdout.strip() == "0"
    finally:
        podman("rm", "-f", name, check=False)
