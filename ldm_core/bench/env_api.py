"""`ldmctl bench env-api`: CartPole-v1 through the Environments API vs in-process, measured side by side.

* ``rtt_p50_us`` — median wall time of one single-env `step` round trip (subprocess server, socketpair);
  the in-process step and Gymnasium's AsyncVectorEnv(1) step are measured alongside as anchors.
* ``batch64_ratio`` — env-steps/s of a 64-env batched step through the API ÷ in-process SyncVectorEnv(64).
* ``ppo_overhead`` — SB3 PPO wall time (8 envs, rl-zoo's CartPole settings) through the API ÷ the same on
  in-process envs (SB3's DummyVecEnv), minus 1; interleaved runs, best of two per side.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from ldm_core.envs.launch import make_env, make_sb3_vec_env, make_vec_env

ENV_ID = "CartPole-v1"
LIBRARY = "classic-control"
# rl-baselines3-zoo's tuned PPO for CartPole-v1 (8 envs), learning-rate and clip schedules made constant.
PPO_CARTPOLE = dict(n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0,
                    learning_rate=1e-3, clip_range=0.2)


def _step_times(env: Any, steps: int) -> np.ndarray:
    env.reset(seed=0)
    times = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        t0 = clock()
        _, _, terminated, truncated, _ = env.step(k & 1)
        times[k] = clock() - t0
        if terminated or truncated:
            env.reset()
    return times


def _vector_step_times(env: Any, steps: int) -> np.ndarray:
    env.reset(seed=0)
    actions = np.ones(env.num_envs, dtype=np.int64)
    times = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        actions[:] = k & 1
        t0 = clock()
        env.step(actions)
        times[k] = clock() - t0
    return times


def _steps_per_s(envs: list[Any], steps: int, rounds: int = 5) -> list[float]:
    """Env-steps/s of each vector env: interleaved timed runs, best of `rounds` each (other load on the machine
    hits every side alike, and the best run is the least disturbed)."""
    best = [float("inf")] * len(envs)
    for _ in range(rounds):
        for i, env in enumerate(envs):
            best[i] = min(best[i], float(_vector_step_times(env, steps).sum()))
    return [env.num_envs * steps / t for env, t in zip(envs, best)]


def _ppo_seconds(make: Callable[[], Any], steps: int) -> float:
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    venv = make()
    try:
        model = PPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **PPO_CARTPOLE)
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps)
        return time.perf_counter() - t0
    finally:
        venv.close()


def run_env_api_bench(rtt_steps: int = 5000, batch_steps: int = 300, ppo_steps: int = 20_000,
                      log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the three measurements and return the result dict (the bench's final JSON line)."""
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    warm = min(500, rtt_steps)
    remote = make_env(LIBRARY, ENV_ID, isolation="subprocess")
    local = gym.make(ENV_ID)
    async_env = gym.vector.AsyncVectorEnv([lambda: gym.make(ENV_ID)])
    try:
        for env in (remote, local):
            _step_times(env, warm)
        rtt = float(np.median(_step_times(remote, rtt_steps))) * 1e6
        local_step = float(np.median(_step_times(local, rtt_steps))) * 1e6
        async_rtt = float(np.median(_vector_step_times(async_env, min(rtt_steps, 2000)))) * 1e6
    finally:
        remote.close()
        local.close()
        async_env.close()
    log(f"single-env step: API {rtt:.1f} µs (goal <= 40), in-process {local_step:.1f} µs, "
        f"AsyncVectorEnv {async_rtt:.1f} µs")

    api_vec = make_vec_env(LIBRARY, ENV_ID, 64, isolation="subprocess")
    sync_vec = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID) for _ in range(64)],
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    try:
        _vector_step_times(api_vec, 20)
        _vector_step_times(sync_vec, 20)
        api_sps, sync_sps = _steps_per_s([api_vec, sync_vec], batch_steps)
    finally:
        api_vec.close()
        sync_vec.close()
    log(f"64-env batch: API {api_sps:,.0f} env-steps/s, SyncVectorEnv {sync_sps:,.0f} env-steps/s")

    def api() -> Any:
        return make_sb3_vec_env(LIBRARY, ENV_ID, 8, seed=0, isolation="subprocess")

    def in_process() -> Any:
        return sb3_make_vec_env(ENV_ID, n_envs=8, seed=0)

    _ppo_seconds(in_process, 2048)  # warm-up: torch's first-use costs must not land on either side
    runs: dict[str, list[float]] = {"api": [], "local": []}
    for _ in range(2):  # interleaved, best of two per side: other load on the machine hits both alike
        runs["api"].append(_ppo_seconds(api, ppo_steps))
        runs["local"].append(_ppo_seconds(in_process, ppo_steps))
    ppo_api, ppo_local = min(runs["api"]), min(runs["local"])
    log(f"PPO {ppo_steps} steps, 8 envs: API {ppo_api:.1f} s, in-process {ppo_local:.1f} s")
    return {
        "bench": "env-api", "env": ENV_ID,
        "rtt_p50_us": round(rtt, 1), "rtt_goal_us": 40,
        "local_step_p50_us": round(local_step, 1), "async_vector_rtt_p50_us": round(async_rtt, 1),
        "batch64_ratio": round(api_sps / sync_sps, 3), "batch64_goal": 0.85,
        "batch64_api_steps_per_s": round(api_sps), "batch64_sync_steps_per_s": round(sync_sps),
        "ppo_overhead": round(ppo_api / ppo_local - 1, 3), "ppo_goal": 0.05,
        "ppo_api_s": round(ppo_api, 2), "ppo_inprocess_s": round(ppo_local, 2), "ppo_steps": ppo_steps,
    }
