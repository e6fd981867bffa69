"""Isolation in the library's own venv: legacy gym 0.26.2 with numpy < 2 on Python 3.8, adapted to Gymnasium 1.x.

The venv is built once (about 15 s: python3.8 -m venv + pip from PyPI) and cached under ~/.cache/ldm/venvs.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from ldm_core.envs.launch import enumerate_envs, make_env, make_vec_env
from ldm_core.envs.libraries import get_library
from ldm_core.envs.venvs import VenvError, find_python

LIB = get_library("legacy-gym26")

try:
    find_python(LIB.spec.python)
except VenvError as exc:  # pragma: no cover - depends on the machine
    pytest.skip(f"legacy library needs its interpreter: {exc}", allow_module_level=True)


def test_legacy_server_runs_its_own_python_numpy_and_gym():
    env = make_env(LIB, "CartPole-v1")
    try:
        info = env.connection.server_info
        assert info["python"].startswith("3.8.") and info["numpy"].startswith("1.")
        assert info["gym"] == "gym26 0.26.2"
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_legacy_cartpole_steps_like_gymnasium_cartpole():
    """Same dynamics and seeding in gym 0.26 and Gymnasium: the same seed and actions give the same episode."""
    legacy = make_env(LIB, "CartPole-v1")
    modern = gym.make("CartPole-v1")
    try:
        obs_a, _ = legacy.reset(seed=11)
        obs_b, _ = modern.reset(seed=11)
        np.testing.assert_allclose(obs_a, obs_b, rtol=1e-6)
        for t in range(500):
            a = legacy.step(t % 3 == 0)
            b = modern.step(int(t % 3 == 0))
            np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)
            assert a[1:4] == b[1:4] and type(a[2]) is bool and type(a[3]) is bool
            if a[2] or a[3]:
                break
        assert a[2]  # terminated (not a done flag)
    finally:
        legacy.close()
        modern.close()


def test_legacy_vector_env_truncates_at_the_time_limit():
    venv = make_vec_env(LIB, "Pendulum-v1", 2, seed=0)
    try:
        venv.reset()
        for _ in range(200):
            obs, rewards, terminated, truncated, info = venv.step(np.zeros((2, 1), np.float32))
        assert truncated.all() and not terminated.any() and info["_final_obs"].all()
        assert obs.shape == (2, 3) and rewards.dtype == np.float64
    finally:
        venv.close()


def test_legacy_registry_is_enumerated_by_its_own_server():
    assert enumerate_envs(LIB) == LIB.spec.envIds


def test_image_layout_sidecar_serves_legacy_envs_over_tcp(tmp_path, monkeypatch, start_tcp_server):
    """What the library's image runs: only the env server's files (server.py and its wire package), in the
    library's own interpreter (no ldm_core there), configured by LDM_ENV_API / LDM_ENV_IMPORTS, reached through
    LDM_ENV_SERVER."""
    import os
    import shutil
    import subprocess

    from ldm_core.envs.venvs import ensure_venv
    from ldm_core.images import ENV_SERVER_DIR, ENV_SERVER_FILES

    for name in ENV_SERVER_FILES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ENV_SERVER_DIR / name, tmp_path / name)
    python = str(ensure_venv(LIB))
    assert subprocess.run([python, "-c", "import ldm_core"], cwd=tmp_path, capture_output=True).returncode != 0
    env = dict(os.environ, LDM_ENV_API="gym26", LDM_ENV_IMPORTS="")
    address, _ = start_tcp_server(
        [python, str(tmp_path / "server.py")], env=env, cwd=tmp_path, stderr=subprocess.DEVNULL
    )
    monkeypatch.setenv("LDM_ENV_SERVER", address)
    remote = make_env(LIB, "Acrobot-v1", seed=4)
    try:
        assert remote.connection.server_info["python"].startswith("3.8.")
        check_env(remote, skip_render_check=True)
        _malformed_frames_get_errors_and_the_server_goes_on(address)
        assert remote.step(remote.action_space.sample())[0].shape == (6,)
    finally:
        remote.close()


def _malformed_frames_get_errors_and_the_server_goes_on(address):
    """Each kind of malformed frame (malformed_frames.py) against this server in Python 3.8 + numpy 1.24."""
    import socket

    from malformed_frames import MALFORMED

    from ldm_core.envs import wire

    host, _, port = address[len("tcp://") :].rpartition(":")
    framed = wire.FramedSocket(socket.create_connection((host, int(port)), timeout=10), timeout=30)
    try:
        for name, (head, payload, message) in MALFORMED.items():
            framed.sock.sendall(wire.PREFIX.pack(len(head), len(payload)) + head + payload)
            op, error = framed.recv()
            assert op == "error" and message in error["message"], (name, error)
        framed.send("hello")
        assert framed.recv()[1]["python"].startswith("3.8.")
    finally:
        framed.close()
