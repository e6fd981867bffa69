"""`ldmctl bench recording`: cost of recording every transition, and relabel / shard-write throughput.

``recording_overhead`` = wall time of SB3 PPO training with the recorder ÷ without it − 1, the **median of
interleaved paired rounds** (`ldm_core.bench.paired`: ``pairs`` rounds, recorded-then-plain and plain-then-
recorded alternately, one ratio per round); ``recording_overhead_paired`` gives the paired ratios' median,
min, max and the load average around them. ``recording_overhead_cpu`` is the same paired median on the CPU
time of this process (the training process: SB3, its DummyVecEnv and the recorder; with ``vec="ldm"`` the
env server's CPU is another process's).

``same_training`` says whether both sides trained identically (the same last 100 episodes, seeded): then the
recorder's own code is the only extra work. Two figures measure the recorder *inside* the PPO run instead of as
a difference of two noisy runs:

* ``recorder_in_ppo_us`` — wall µs per vector step spent in the recorder's own code while PPO trains (its
  ``step_async`` + ``step_wait`` minus the wrapped VecEnv's ``step_wait``, timed in the recorded runs, caches
  as PPO leaves them), and ``recorder_in_ppo_share`` — that time ÷ the recorded run's wall time, the cost
  PPO really pays (an upper bound: the timer calls — `perf_counter`, no system call — are included, and on
  a loaded machine so are the preemptions that land in that code);
* ``env_step_us`` / ``recorder_step_us`` — CPU µs per vector step of a random-action loop, and what the
  recorder adds to it (the isolated micro-measurement).

The VecEnv is SB3's in-process DummyVecEnv by default (the fastest env loop, so the strictest ratio) or the
Environments API's remote VecEnv (`vec="ldm"`). ``profile_dir`` writes a cProfile of one extra run of each
side (``plain.txt``, ``recorded.txt``: the top functions by own time) for a look at where the time goes.
"""

from __future__ import annotations

import cProfile
import io
import pstats
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stable_baselines3.common.vec_env import VecEnvWrapper

from ldm_core.autorl.recorder import TransitionRecorder
from ldm_core.autorl.relabel import reference_of
from ldm_core.autorl.trial import limit_torch_threads
from ldm_core.bench.paired import DEFAULT_PAIRS, PairedRatio, load_average, paired_rounds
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


class _InnerClock(VecEnvWrapper):
    """Sits between the recorder and the VecEnv: accumulates the wall time of the VecEnv's own step_wait."""

    def __init__(self, venv: Any) -> None:
        super().__init__(venv)
        self.seconds = 0.0

    def reset(self) -> Any:
        """Forward."""
        return self.venv.reset()

    def step_wait(self) -> Any:
        """Forward, timed."""
        t0 = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - t0
        return out


class _TimedRecorder(TransitionRecorder):
    """The recorder with its step calls timed (outer wall time; the VecEnv's share is `_InnerClock`'s)."""

    def __init__(self, venv: Any) -> None:
        self.clock = _InnerClock(venv)
        super().__init__(self.clock)
        self.seconds = 0.0

    def step_async(self, actions: Any) -> None:
        """Timed `TransitionRecorder.step_async`."""
        t0 = time.perf_counter()
        super().step_async(actions)
        self.seconds += time.perf_counter() - t0

    def step_wait(self) -> Any:
        """Timed `TransitionRecorder.step_wait`."""
        t0 = time.perf_counter()
        out = super().step_wait()
        self.seconds += time.perf_counter() - t0
        return out

    @property
    def own_seconds(self) -> float:
        """Wall time in the recorder's own code (its calls minus the wrapped VecEnv's step_wait)."""
        return self.seconds - self.clock.seconds


def _train(
    vec: str, env_id: str, num_envs: int, steps: int, record: bool, timed: bool = True
) -> tuple[float, float, Any, Any]:
    from stable_baselines3 import PPO

    venv = _venv(vec, env_id, num_envs, 0)
    env = (_TimedRecorder(venv) if timed else TransitionRecorder(venv)) if record else venv
    model = PPO("MlpPolicy", env, seed=0, device="cpu", verbose=0)
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - wall, time.process_time() - cpu, model, env


def _profile(vec: str, env_id: str, num_envs: int, steps: int, record: bool, path: Path, top: int = 40) -> None:
    """cProfile one training run; write the `top` functions by own time to `path`."""
    prof = cProfile.Profile()
    prof.enable()
    _, _, _, env = _train(vec, env_id, num_envs, steps, record, timed=False)
    prof.disable()
    env.close()
    text = io.StringIO()
    stats = pstats.Stats(prof, stream=text).sort_stats("tottime")
    stats.print_stats(top)
    stats.print_stats("autorl/recorder")  # the recorder's own functions, wherever they rank
    path.write_text(text.getvalue())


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


def run(
    steps: int = 50_000,
    num_envs: int = 8,
    pairs: int = DEFAULT_PAIRS,
    vec: str = "sb3",
    env_id: str = "CartPole-v1",
    profile_dir: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Measure and return the bench result (the final JSON line)."""
    limit_torch_threads()
    load_start = load_average()
    _train(vec, env_id, num_envs, 2048, False)[3].close()  # warm-up: first-use costs land on neither side
    cpu: dict[bool, list[float]] = {False: [], True: []}
    in_ppo: list[float] = []  # recorder's own seconds ÷ recorded run's wall, per recorded run
    per_step: list[float] = []
    kept: dict[str, Any] = {}

    def measure(record: bool) -> float:
        wall, cpu_s, model, env = _train(vec, env_id, num_envs, steps, record)
        cpu[record].append(cpu_s)
        kept[f"episodes_{record}"] = [(e["r"], e["l"]) for e in model.ep_info_buffer]
        if record:
            in_ppo.append(env.own_seconds / wall)
            per_step.append(env.own_seconds / env.steps * 1e6)
            if "recorder" in kept:
                kept["recorder"].close()
            kept.update(recorder=env, model=model)
        else:
            env.close()
        return wall

    wall = paired_rounds(lambda: measure(True), lambda: measure(False), pairs, log=log, label="PPO recorded/plain")
    cpu_pairs = PairedRatio(a=cpu[True], b=cpu[False], load_before=wall.load_before, load_after=wall.load_after)
    recorder, model = kept["recorder"], kept["model"]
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
    if profile_dir:
        out = Path(profile_dir)
        out.mkdir(parents=True, exist_ok=True)
        for record, name in ((False, "plain"), (True, "recorded")):
            _profile(vec, env_id, num_envs, steps, record, out / f"{name}.txt")
    overhead = wall.median - 1.0
    return {
        "bench": "recording",
        "env": env_id,
        "vec": vec,
        "num_envs": num_envs,
        "steps": steps,
        "pairs": pairs,
        "recording_overhead": round(overhead, 4),
        "goal": GOAL,
        "meets_goal": overhead <= GOAL,
        "recording_overhead_paired": wall.summary(offset=1.0),
        "recording_overhead_cpu": round(cpu_pairs.median - 1.0, 4),
        "recording_overhead_cpu_paired": cpu_pairs.summary(offset=1.0),
        "same_training": kept["episodes_True"] == kept["episodes_False"],
        "recorder_in_ppo_us": round(statistics.median(per_step), 2),
        "recorder_in_ppo_share": round(statistics.median(in_ppo), 5),
        "baseline_s_median": round(statistics.median(wall.b), 3),
        "recorded_s_median": round(statistics.median(wall.a), 3),
        **recorder_step_cost(vec, env_id, num_envs),
        "transitions": transitions,
        "relabel_transitions_per_s": round(transitions / relabel_s),
        "shard_write_transitions_per_s": round(transitions / write_s),
        "loadavg": {"start": load_start, "end": load_average()},
        **({"profile_dir": profile_dir} if profile_dir else {}),
    }
