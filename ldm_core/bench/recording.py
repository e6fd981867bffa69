"""`ldmctl bench recording`: cost of recording every transition, and relabel / shard-write throughput.

recording_overhead = wall time of SB3 PPO training with the recorder ÷ without it − 1, measured side by side
in this process (runs interleaved in alternating order, the fastest of `repeats` kept for each side);
`recording_overhead_cpu` is the same ratio on process CPU time, which other processes on a shared machine
disturb much less. `recorder_step_us` isolates the recorder's own cost per vector step (a random-action
step loop with and without it). The VecEnv is SB3's in-process DummyVecEnv by default (the fastest env
loop, so the strictest ratio) or the Environments API's remote VecEnv (`vec="ldm"`).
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


def _train(vec: str, env_id: str, num_envs: int, steps: int, record: bool) -> tuple[float, float, Any, Any]:
    from stable_baselines3 import PPO

    venv = _venv(vec, env_id, num_envs, 0)
    env = TransitionRecorder(venv) if record else venv
    model = PPO("MlpPolicy", env, seed=0, device="cpu", verbose=0)
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - wall, time.process_time() - cpu, model, env


def _step_loop_us(env: Any, steps: int) -> float:
    """CPU µs per vector step of a random-action loop."""
    import numpy as np

    env.reset()
    env.action_space.seed(0)
    actions = np.stack([env.action_space.sample() for _ in range(env.num_envs)])
    start = time.process_time()
    for _ in range(steps):
        env.step_async(actions)
        env.step_wait()
    return (time.process_time() - start) / steps * 1e6


def recorder_step_cost(vec: str, env_id: str, num_envs: int, steps: int = 5000, repeats: int = 3) -> dict:
    """The recorder's own CPU cost per vector step (best of `repeats`, alternating)."""
    plain, wrapped = _venv(vec, env_id, num_envs, 0), TransitionRecorder(_venv(vec, env_id, num_envs, 0))
    base = min(_step_loop_us(plain, steps) for _ in range(repeats))
    rec = min(_step_loop_us(wrapped, steps) for _ in range(repeats))
    plain.close()
    wrapped.close()
    return {"env_step_us": round(base, 1), "recorder_step_us": round(rec - base, 1)}


def run(steps: int = 50_000, num_envs: int = 8, repeats: int = 2, vec: str = "sb3",
        env_id: str = "CartPole-v1") -> dict[str, Any]:
    """Measure and return the bench result (the final JSON line)."""
    limit_torch_threads()
    times: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    recorder = model = None
    for k in range(repeats):
        for record in ((False, True) if k % 2 == 0 else (True, False)):
            wall, cpu, m, env = _train(vec, env_id, num_envs, steps, record)
            times[record].append((wall, cpu))
            if record:
                if recorder is not None:
                    recorder.close()
                recorder, model = env, m
            else:
                env.close()
    transitions = recorder.transitions

    start = time.perf_counter()
    relabelled = list(recorder.streams(reference_of(model)))
    relabel_s = time.perf_counter() - start

    olay, alay = obs_layout(recorder.observation_space), action_layout(recorder.action_space)
    with tempfile.TemporaryDirectory() as tmp:
        store = LocalStore(tmp)
        warm = StreamWriter(store, "warm-up", 0, olay.dims, alay.dims)  # first-use imports are not throughput
        warm.append(relabelled[0][1])
        warm.close()
        writers = [StreamWriter(store, "bench", i, olay.dims, alay.dims) for i in range(recorder.num_envs)]
        start = time.perf_counter()
        for i, arrays in relabelled:
            writers[i].append(arrays)
        for w in writers:
            w.close()
        write_s = time.perf_counter() - start
    recorder.close()
    base_wall, rec_wall = (min(w for w, _ in times[r]) for r in (False, True))
    base_cpu, rec_cpu = (min(c for _, c in times[r]) for r in (False, True))
    overhead = rec_wall / base_wall - 1.0
    return {
        "bench": "recording", "env": env_id, "vec": vec, "num_envs": num_envs, "steps": steps, "repeats": repeats,
        "baseline_s": round(base_wall, 3), "recorded_s": round(rec_wall, 3),
        "recording_overhead": round(overhead, 4), "goal": GOAL, "meets_goal": overhead <= GOAL,
        "baseline_cpu_s": round(base_cpu, 3), "recorded_cpu_s": round(rec_cpu, 3),
        "recording_overhead_cpu": round(rec_cpu / base_cpu - 1.0, 4),
        **recorder_step_cost(vec, env_id, num_envs),
        "transitions": transitions, "relabel_transitions_per_s": round(transitions / relabel_s),
        "shard_write_transitions_per_s": round(transitions / write_s),
    }
