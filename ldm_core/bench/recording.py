"""`ldmctl bench recording`: cost of recording every transition, and relabel / shard-write throughput.

recording_overhead = wall time of SB3 PPO training with the recorder ÷ without it − 1, measured side by side
in this process (runs interleaved, the fastest of `repeats` kept for each side). The VecEnv is SB3's
in-process DummyVecEnv by default (the fastest env loop, so the strictest ratio) or the Environments API's
remote VecEnv (`vec="ldm"`).
"""

from __future__ import annotations

import tempfile
import time
from typing import Any

from ldm_core.autorl.recorder import TransitionRecorder
from ldm_core.autorl.relabel import reference_of
from ldm_core.autorl.trial import limit_torch_threads
from ldm_core.data.shards import StreamWriter
from ldm_core.envs.spaces import action_layout, obs_layout
from ldm_core.storage import LocalStore

GOAL = 0.03


def _venv(vec: str, env_id: str, num_envs: int, seed: int) -> Any:
    if vec == "ldm":
        from ldm_core.envs.launch import make_sb3_vec_env

        return make_sb3_vec_env("classic-control", env_id, num_envs, seed=seed)
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env(env_id, n_envs=num_envs, seed=seed)


def _train(vec: str, env_id: str, num_envs: int, steps: int, record: bool) -> tuple[float, Any, Any]:
    from stable_baselines3 import PPO

    venv = _venv(vec, env_id, num_envs, 0)
    env = TransitionRecorder(venv) if record else venv
    model = PPO("MlpPolicy", env, seed=0, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - start, model, env


def run(steps: int = 50_000, num_envs: int = 8, repeats: int = 2, vec: str = "sb3",
        env_id: str = "CartPole-v1") -> dict[str, Any]:
    """Measure and return the bench result (the final JSON line)."""
    limit_torch_threads()
    base, rec = [], []
    recorder = model = None
    for _ in range(repeats):
        t, _, env = _train(vec, env_id, num_envs, steps, record=False)
        env.close()
        base.append(t)
        t, model, recorder_env = _train(vec, env_id, num_envs, steps, record=True)
        rec.append(t)
        if recorder is not None:
            recorder.close()
        recorder = recorder_env
    transitions = recorder.transitions

    start = time.perf_counter()
    relabelled = list(recorder.streams(reference_of(model)))
    relabel_s = time.perf_counter() - start

    olay, alay = obs_layout(recorder.observation_space), action_layout(recorder.action_space)
    with tempfile.TemporaryDirectory() as tmp:
        store = LocalStore(tmp)
        writers = [StreamWriter(store, "bench", i, olay.dims, alay.dims) for i in range(recorder.num_envs)]
        start = time.perf_counter()
        for i, arrays in relabelled:
            writers[i].append(arrays)
        for w in writers:
            w.close()
        write_s = time.perf_counter() - start
    recorder.close()
    overhead = min(rec) / min(base) - 1.0
    return {
        "bench": "recording", "env": env_id, "vec": vec, "num_envs": num_envs, "steps": steps, "repeats": repeats,
        "baseline_s": round(min(base), 3), "recorded_s": round(min(rec), 3),
        "recording_overhead": round(overhead, 4), "goal": GOAL, "meets_goal": overhead <= GOAL,
        "transitions": transitions, "relabel_transitions_per_s": round(transitions / relabel_s),
        "shard_write_transitions_per_s": round(transitions / write_s),
    }
