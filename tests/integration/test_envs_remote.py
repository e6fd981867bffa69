"""The Environments API end to end: check_env through the remote client, determinism local vs remote, vector
envs (SAME_STEP autoreset), isolation modes, the TCP sidecar, SB3 through make_sb3_vec_env."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from ldm_core.envs.launch import SERVER_FILE, make_env, make_sb3_vec_env, make_vec_env

CHECKED = [
    ("classic-control", "CartPole-v1"),
    ("classic-control", "Pendulum-v1"),
    ("toy-text", "FrozenLake-v1"),
    ("toy-text", "Blackjack-v1"),
    ("box2d", "LunarLander-v3"),
    ("atari", "ALE/Pong-v5"),
    ("minigrid", "MiniGrid-Empty-5x5-v0"),
    ("highway", "highway-fast-v0"),
]


@pytest.mark.parametrize("library,env_id", CHECKED)
def test_check_env_passes_through_the_remote_client(library, env_id):
    env = make_env(library, env_id)
    try:
        check_env(env, skip_render_check=True)
        assert env.connection.server_info["pid"] != os.getpid()  # really in a server subprocess
    finally:
        env.close()


def _rollout(env, seed, steps):
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        out.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            out.append(env.reset()[0])
    return out


@pytest.mark.parametrize(
    "library,env_id", [("classic-control", "Pendulum-v1"), ("toy-text", "FrozenLake-v1"), ("atari", "ALE/Pong-v5")]
)
@pytest.mark.parametrize("isolation", ["inprocess", "subprocess"])
def test_same_seed_same_trajectory_locally_and_remotely(library, env_id, isolation):
    if library == "atari":
        import ale_py

        gym.register_envs(ale_py)
    local = gym.make(env_id)
    remote = make_env(library, env_id, isolation=isolation)
    try:
        steps = 40 if library == "atari" else 120
        for a, b in zip(_rollout(local, 7, steps), _rollout(remote, 7, steps), strict=True):
            np.testing.assert_equal(a, b)
    finally:
        local.close()
        remote.close()


def test_vector_env_matches_sync_vector_env_same_step():
    n, steps = 4, 120
    local = gym.vector.SyncVectorEnv(
        [lambda: gym.make("CartPole-v1") for _ in range(n)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    remote = make_vec_env("classic-control", "CartPole-v1", n)
    assert remote.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    assert remote.observation_space == local.observation_space and remote.action_space == local.action_space
    try:
        np.testing.assert_equal(local.reset(seed=3)[0], remote.reset(seed=3)[0])
        rng = np.random.default_rng(0)
        ended = 0
        for _ in range(steps):
            actions = rng.integers(0, 2, n)
            a, b = local.step(actions), remote.step(actions)
            for x, y in zip(a[:4], b[:4], strict=True):
                np.testing.assert_equal(x, y)
            assert sorted(a[4]) == sorted(b[4])
            if "final_obs" in a[4]:
                ended += int(a[4]["_final_obs"].sum())
                np.testing.assert_equal(a[4]["_final_obs"], b[4]["_final_obs"])
                for i in np.nonzero(a[4]["_final_obs"])[0]:
                    np.testing.assert_equal(a[4]["final_obs"][i], b[4]["final_obs"][i])
        assert ended > 0
        obs, _ = remote.reset(options={"reset_mask": np.array([True, False, False, False])})
        assert obs.shape == (n, 4)
    finally:
        local.close()
        remote.close()


@pytest.mark.parametrize("library,env_id", [("highway", "parking-v0"), ("toy-text", "Blackjack-v1")])
def test_dict_and_tuple_observations_in_a_vector(library, env_id):
    """Dict (highway's goal-conditioned parking) and Tuple (Blackjack) observations, stacked per member."""
    remote = make_vec_env(library, env_id, 3, isolation="inprocess")
    try:
        obs, _ = remote.reset(seed=0)
        assert obs in remote.observation_space
        for _ in range(5):
            obs, rewards, *_ = remote.step(remote.action_space.sample())
            assert obs in remote.observation_space and rewards.shape == (3,)
    finally:
        remote.close()
    single = make_env(library, env_id, isolation="inprocess")
    try:
        check_env(single, skip_render_check=True)
    finally:
        single.close()


def test_tcp_sidecar_via_ldm_env_server(monkeypatch, start_tcp_server):
    address, proc = start_tcp_server([sys.executable, str(SERVER_FILE)], stderr=subprocess.PIPE)
    monkeypatch.setenv("LDM_ENV_SERVER", address)
    env, venv = make_env("classic-control", "CartPole-v1"), make_vec_env("box2d", "LunarLander-v3", 3)
    try:
        assert env.connection.server_info["pid"] == proc.pid == venv.connection.server_info["pid"]
        check_env(env, skip_render_check=True)
        venv.reset(seed=0)
        obs, *_ = venv.step(np.zeros(3, dtype=np.int64))
        assert obs.shape == (3, 8)
    finally:
        env.close()
        venv.close()


def test_sb3_ppo_runs_through_make_sb3_vec_env():
    from stable_baselines3 import PPO

    venv = make_sb3_vec_env("classic-control", "CartPole-v1", 4, seed=0)
    try:
        model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0, device="cpu")
        model.learn(total_timesteps=512)
        assert model.num_timesteps >= 512
        assert len(model.ep_info_buffer) > 0  # episodes ended, were autoreset and monitored
        obs = venv.reset()
        obs, rewards, dones, infos = venv.step(model.predict(obs)[0])
        assert obs.shape == (4, 4) and rewards.dtype == np.float32 and len(infos) == 4
    finally:
        venv.close()


def test_sb3_adapter_matches_dummy_vec_env():
    """Same seeds and actions: the SB3 adapter returns what SB3's own DummyVecEnv returns, infos included."""
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    local = sb3_make_vec_env("CartPole-v1", n_envs=3, seed=5)
    remote = make_sb3_vec_env("classic-control", "CartPole-v1", 3, seed=5)
    try:
        np.testing.assert_equal(local.reset(), remote.reset())
        rng = np.random.default_rng(1)
        for _ in range(150):
            actions = rng.integers(0, 2, 3)
            (o1, r1, d1, i1), (o2, r2, d2, i2) = local.step(actions), remote.step(actions)
            np.testing.assert_equal((o1, r1, d1), (o2, r2, d2))
            for a, b in zip(i1, i2, strict=True):
                assert a.keys() == b.keys()
                for info in (a, b):
                    info.get("episode", {}).pop("t", None)  # wall-clock time of the episode
                np.testing.assert_equal(a, b)
    finally:
        local.close()
        remote.close()


@pytest.mark.parametrize("monitor", [True, False])
def test_sb3_adapter_monitors_episodes_like_vec_monitor(monitor):
    """Built-in monitoring: SB3's evaluate_policy takes the adapter as Monitor-wrapped and reads its episodes;
    without it, SB3 sees an unmonitored env."""
    import warnings

    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecMonitor

    venv = make_sb3_vec_env("classic-control", "CartPole-v1", 2, seed=3, monitor=monitor)
    try:
        assert venv.env_is_wrapped(Monitor) == [monitor, monitor]
        model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, seed=0, device="cpu")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            returns, lengths = evaluate_policy(model, venv, n_eval_episodes=4, return_episode_rewards=True)
        assert len(returns) == 4 and returns == [float(x) for x in lengths]  # CartPole: +1 per step
        assert any("not wrapped with a ``Monitor``" in str(w.message) for w in caught) is not monitor
        if monitor:
            with pytest.warns(UserWarning, match="already wrapped with a `Monitor`"):
                VecMonitor(venv)
    finally:
        venv.close()


def test_sb3_terminal_observation_and_truncation_flags():
    venv = make_sb3_vec_env("classic-control", "MountainCar-v0", 2, seed=1, monitor=False)
    try:
        venv.reset()
        for _ in range(200):
            obs, _, dones, infos = venv.step(np.zeros(2, dtype=np.int64))
        assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)  # 200-step time limit
        assert all(i["terminal_observation"].shape == (2,) for i in infos)
    finally:
        venv.close()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
@pytest.mark.parametrize("via_env", [False, True])
def test_pin_same_puts_caller_and_server_on_the_callers_cpu(monkeypatch, via_env):
    saved = os.sched_getaffinity(0)
    try:
        if via_env:
            monkeypatch.setenv("LDM_ENV_PIN", "same")
        env = make_env("classic-control", "CartPole-v1", isolation="subprocess", pin=None if via_env else "same")
        try:
            mine = os.sched_getaffinity(0)
            assert len(mine) == 1 and mine <= saved  # the caller is pinned to one of its own CPUs...
            assert os.sched_getaffinity(env.connection.server_info["pid"]) == mine  # ...and its server with it
            env.reset(seed=0)
            assert env.step(0)[0].shape == (4,)
        finally:
            env.close()
    finally:
        os.sched_setaffinity(0, saved)


def test_pin_off_by_default_and_bad_pin_named(monkeypatch):
    monkeypatch.delenv("LDM_ENV_PIN", raising=False)
    saved = os.sched_getaffinity(0)
    env = make_env("classic-control", "CartPole-v1", isolation="subprocess")
    try:
        assert os.sched_getaffinity(0) == saved
        assert os.sched_getaffinity(env.connection.server_info["pid"]) == saved  # inherited, not pinned
    finally:
        env.close()
    monkeypatch.setenv("LDM_ENV_PIN", "core7")
    with pytest.raises(ValueError, match="LDM_ENV_PIN"):
        make_env("classic-control", "CartPole-v1", isolation="subprocess")


def _server_spin_us(env) -> float:
    """The --spin-us the child server was started with (from its command line)."""
    with open(f"/proc/{env.connection.server_info['pid']}/cmdline", "rb") as f:
        args = f.read().decode().split("\0")
    return float(args[args.index("--spin-us") + 1])


@pytest.mark.skipif(
    not os.path.exists("/proc/self/cmdline") or not hasattr(os, "sched_setaffinity"),
    reason="reads a child's command line from /proc and sets CPU affinity (Linux)",
)
def test_auto_polling_is_one_connection_per_process_with_a_spare_cpu(monkeypatch):
    from ldm_core.envs.launch import AUTO_SPIN_US

    monkeypatch.delenv("LDM_ENV_SPIN_US", raising=False)
    monkeypatch.delenv("LDM_ENV_PIN", raising=False)
    saved = os.sched_getaffinity(0)
    if len(saved) < 2:
        pytest.skip("needs two CPUs")
    first = make_vec_env("classic-control", "CartPole-v1", 2, isolation="subprocess")
    second = make_env("classic-control", "CartPole-v1", isolation="subprocess")
    try:
        assert first.connection.framed.spin == pytest.approx(AUTO_SPIN_US * 1e-6)
        assert _server_spin_us(first) == AUTO_SPIN_US
        assert second.connection.framed.spin == 0.0 and _server_spin_us(second) == 0.0  # the slot is taken
        first.close()
        third = make_env("classic-control", "CartPole-v1", isolation="subprocess")  # the slot is free again
        assert _server_spin_us(third) == AUTO_SPIN_US
        third.close()
        os.sched_setaffinity(0, {min(saved)})
        one_cpu = make_env("classic-control", "CartPole-v1", isolation="subprocess")  # no spare CPU: no polling
        assert one_cpu.connection.framed.spin == 0.0 and _server_spin_us(one_cpu) == 0.0
        one_cpu.reset(seed=0)
        assert one_cpu.step(1)[0].shape == (4,)
        one_cpu.close()
    finally:
        os.sched_setaffinity(0, saved)
        first.close()
        second.close()


@pytest.mark.skipif(not os.path.exists("/proc/self/cmdline"), reason="reads a child's command line from /proc")
def test_ldm_env_spin_us_sets_both_ends_and_rejects_garbage(monkeypatch):
    monkeypatch.setenv("LDM_ENV_SPIN_US", "0")
    env = make_env("classic-control", "CartPole-v1", isolation="subprocess")
    try:
        assert env.connection.framed.spin == 0.0 and _server_spin_us(env) == 0.0
    finally:
        env.close()
    monkeypatch.setenv("LDM_ENV_SPIN_US", "150")
    saved = os.sched_getaffinity(0)
    env = make_env("classic-control", "CartPole-v1", isolation="subprocess", pin="same")  # explicit wins
    try:
        assert env.connection.framed.spin == pytest.approx(150e-6) and _server_spin_us(env) == 150.0
        env.reset(seed=0)
        assert env.step(0)[0].shape == (4,)
    finally:
        env.close()
        os.sched_setaffinity(0, saved)
    monkeypatch.setenv("LDM_ENV_SPIN_US", "fast")
    with pytest.raises(ValueError, match="LDM_ENV_SPIN_US must be a number of µs or 'auto'"):
        make_env("classic-control", "CartPole-v1", isolation="subprocess")


@pytest.mark.parametrize("transport", ["auto", "socket"])
def test_child_servers_talk_through_shared_memory_unless_told_otherwise(monkeypatch, transport):
    from ldm_core.envs import wire

    monkeypatch.setenv("LDM_ENV_TRANSPORT", transport)
    shared = transport == "auto" and wire.SHARED_MEMORY and hasattr(os, "memfd_create")
    local = gym.make("CartPole-v1")
    remote = make_env("classic-control", "CartPole-v1", isolation="subprocess")
    try:
        assert isinstance(remote.connection.framed, wire.SharedChannel if shared else wire.FramedSocket)
        np.testing.assert_array_equal(local.reset(seed=3)[0], remote.reset(seed=3)[0])
        for t in range(60):
            a, b = local.step(t % 2), remote.step(t % 2)
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1:4] == b[1:4]
            if a[2] or a[3]:
                break
    finally:
        local.close()
        remote.close()


def test_an_unknown_transport_is_named(monkeypatch):
    monkeypatch.setenv("LDM_ENV_TRANSPORT", "pipe")
    with pytest.raises(ValueError, match="LDM_ENV_TRANSPORT must be one of auto, socket"):
        make_env("classic-control", "CartPole-v1", isolation="subprocess")
