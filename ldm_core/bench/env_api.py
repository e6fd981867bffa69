"""`ldmctl bench env-api`: CartPole-v1 through the Environments API vs in-process, measured side by side.

* ``rtt_p50_us`` — median wall time of one single-env `step` round trip (subprocess server, socketpair);
  the in-process step and Gymnasium's AsyncVectorEnv(1) step are measured alongside as anchors.
* ``batch64_ratio`` — env-steps/s of a 64-env batched step through the API ÷ in-process SyncVectorEnv(64),
  the median of `BATCH_PAIRS` interleaved paired rounds (``batch64_ratio_paired``: median, min, max).
* ``ppo_overhead`` — SB3 PPO wall time (8 envs, rl-zoo's CartPole settings) through the API ÷ the same on
  in-process envs (SB3's DummyVecEnv), minus 1: the median of `ppo_rounds` (5) interleaved paired rounds
  (`ldm_core.bench.paired`; ``ppo_overhead_paired`` gives median, min, max, each ratio and the load average).

The headline fields use the defaults (no pinning, ``$LDM_ENV_SPIN_US`` unset: both ends poll before they block,
see ldm_core.envs.launch and wire.poll_until). ``no_polling`` repeats all three with
``LDM_ENV_SPIN_US=0`` and ``pin_same`` with ``pin="same"`` (this thread and the server pinned to one CPU,
polling then off). Context fields, so a
reader sees the machine's own floor: ``socketpair_rtt_us`` — a bare 32-byte round trip between this process and
a child Python echo process over a socketpair, placed by the kernel (``unpinned``) and with both on this
thread's CPU (``same_cpu``); ``cpus`` and ``loadavg_1m`` at the start. On a VM whose idle vCPUs halt, a
cross-vCPU wake-up goes through the hypervisor, so the unpinned figures depend on how idle the machine is.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from ldm_core.bench.paired import PairedRatio, load_average, paired_rounds
from ldm_core.envs.launch import current_cpu, make_env, make_sb3_vec_env, make_vec_env
from ldm_core.envs.wire import SPIN_ENV

ENV_ID = "CartPole-v1"
LIBRARY = "classic-control"
# rl-baselines3-zoo's tuned PPO for CartPole-v1 (8 envs), learning-rate and clip schedules made constant.
PPO_CARTPOLE: dict[str, Any] = dict(
    n_steps=32,
    batch_size=256,
    gae_lambda=0.8,
    gamma=0.98,
    n_epochs=20,
    ent_coef=0.0,
    learning_rate=1e-3,
    clip_range=0.2,
)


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


def _batch_seconds(env: Any, steps: int) -> float:
    """Wall seconds of `steps` batched steps of vector env `env`."""
    return float(_vector_step_times(env, steps).sum())


_ECHO = (
    "import socket, sys\ns = socket.socket(fileno=int(sys.argv[1]))\n"
    "while True:\n    d = s.recv(64)\n    if not d: break\n    s.sendall(d)\n"
)


def _socketpair_rtt_us(same_cpu: bool, trips: int = 5000) -> float:
    """Median bare round trip (µs) to a child echo process over a socketpair; `same_cpu` pins both to this CPU."""
    parent, child = socket.socketpair()
    proc = subprocess.Popen([sys.executable, "-c", _ECHO, str(child.fileno())], pass_fds=(child.fileno(),))
    child.close()
    saved = os.sched_getaffinity(0)
    try:
        if same_cpu:
            cpu = {current_cpu()}
            os.sched_setaffinity(0, cpu)
            os.sched_setaffinity(proc.pid, cpu)
        msg = b"x" * 32
        times = np.empty(trips)
        clock = time.perf_counter
        for k in range(trips + 500):  # the first 500: the child's start-up and warm-up
            t0 = clock()
            parent.sendall(msg)
            parent.recv(64)
            if k >= 500:
                times[k - 500] = clock() - t0
        return round(float(np.median(times)) * 1e6, 1)
    finally:
        os.sched_setaffinity(0, saved)
        parent.close()
        proc.wait(timeout=10)


class _Variant:
    """Run the enclosed measurement under one placement variant: `pin` for the factories, `spin` for
    $LDM_ENV_SPIN_US (None: unset, i.e. auto); this thread's CPU affinity and the variable are restored on exit."""

    def __init__(self, pin: str = "off", spin: str | None = None) -> None:
        self.pin, self.spin = pin, spin

    def __enter__(self) -> str:
        self.saved = os.sched_getaffinity(0), os.environ.get(SPIN_ENV)
        _set_env(SPIN_ENV, self.spin)
        return self.pin

    def __exit__(self, *exc: Any) -> None:
        affinity, spin = self.saved
        os.sched_setaffinity(0, affinity)
        _set_env(SPIN_ENV, spin)


def _set_env(name: str, value: str | None) -> None:
    if value is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = value


VARIANT_ROUNDS = 2  # PPO pairs of each context variant (the headline gets `ppo_rounds`)
BATCH_PAIRS = 5  # paired rounds of the 64-env batch, per variant
# name → variant; "default" (no pinning, polling on auto) gives the headline figures
VARIANTS = {"default": _Variant(), "no_polling": _Variant(spin="0"), "pin_same": _Variant("same")}


def _ppo_seconds(make: Callable[[], Any], steps: int, variant: _Variant = VARIANTS["default"]) -> float:
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    with variant:
        venv = make()
        try:
            model = PPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **PPO_CARTPOLE)
            t0 = time.perf_counter()
            model.learn(total_timesteps=steps)
            return time.perf_counter() - t0
        finally:
            venv.close()


def _rtt_us(variant: _Variant, steps: int) -> float:
    """Median single-env step round trip (µs) through a subprocess server under `variant`."""
    with variant as pin:
        remote = make_env(LIBRARY, ENV_ID, isolation="subprocess", pin=pin)
        try:
            _step_times(remote, min(500, steps))
            return float(np.median(_step_times(remote, steps))) * 1e6
        finally:
            remote.close()


def _batch64_ratio(variant: _Variant, steps: int, pairs: int) -> PairedRatio:
    """Paired rounds of the 64-env vector through the API (under `variant`) and SyncVectorEnv(64): each pair's
    ratio is SyncVectorEnv's time ÷ the API's, i.e. API env-steps/s ÷ SyncVectorEnv env-steps/s."""
    with variant as pin:
        api_vec = make_vec_env(LIBRARY, ENV_ID, 64, isolation="subprocess", pin=pin)
        sync_vec = gym.vector.SyncVectorEnv(
            [lambda: gym.make(ENV_ID) for _ in range(64)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
        )
        try:
            _vector_step_times(api_vec, 20)
            _vector_step_times(sync_vec, 20)
            return paired_rounds(lambda: _batch_seconds(sync_vec, steps), lambda: _batch_seconds(api_vec, steps), pairs)
        finally:
            api_vec.close()
            sync_vec.close()


def run_env_api_bench(
    rtt_steps: int = 5000,
    batch_steps: int = 300,
    ppo_steps: int = 20_000,
    ppo_rounds: int = 5,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the three measurements under every variant (headline: ``default``) and return the final JSON line."""
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    machine_load = load_average()
    machine = {"cpus": os.cpu_count(), "loadavg_1m": machine_load[0]}
    floor = {"unpinned": _socketpair_rtt_us(False), "same_cpu": _socketpair_rtt_us(True)}
    log(
        f"bare socketpair round trip: {floor['unpinned']} µs unpinned, {floor['same_cpu']} µs on one CPU "
        f"({machine['cpus']} CPUs, load {machine['loadavg_1m']})"
    )

    rtt = {name: _rtt_us(v, rtt_steps) for name, v in VARIANTS.items()}
    local = gym.make(ENV_ID)
    async_env = gym.vector.AsyncVectorEnv([lambda: gym.make(ENV_ID)])
    try:
        _step_times(local, min(500, rtt_steps))
        local_step = float(np.median(_step_times(local, rtt_steps))) * 1e6
        async_rtt = float(np.median(_vector_step_times(async_env, min(rtt_steps, 2000)))) * 1e6
    finally:
        local.close()
        async_env.close()
    log(
        f"single-env step: API {rtt['default']:.1f} µs (goal <= 40; "
        + ", ".join(f"{k} {v:.1f}" for k, v in rtt.items() if k != "default")
        + f"), in-process {local_step:.1f} µs, "
        f"AsyncVectorEnv {async_rtt:.1f} µs"
    )

    batch = {name: _batch64_ratio(v, batch_steps, BATCH_PAIRS) for name, v in VARIANTS.items()}
    env_steps = 64 * batch_steps
    api_sps = env_steps / statistics.median(batch["default"].b)
    sync_sps = env_steps / statistics.median(batch["default"].a)
    log(
        f"64-env batch: API {api_sps:,.0f} env-steps/s, SyncVectorEnv {sync_sps:,.0f} env-steps/s; paired ratio "
        + ", ".join(f"{k} {r.median:.3f}" for k, r in batch.items())
    )

    def api(pin: str) -> Any:
        return make_sb3_vec_env(LIBRARY, ENV_ID, 8, seed=0, isolation="subprocess", pin=pin)

    def in_process() -> Any:
        return sb3_make_vec_env(ENV_ID, n_envs=8, seed=0)

    def ppo_api(v: _Variant) -> Callable[[], float]:
        return lambda: _ppo_seconds(lambda: api(v.pin), ppo_steps, v)

    _ppo_seconds(in_process, 2048)  # warm-up: torch's first-use costs must not land on either side
    ppo = {
        name: paired_rounds(
            ppo_api(variant),
            lambda: _ppo_seconds(in_process, ppo_steps),
            ppo_rounds if name == "default" else min(ppo_rounds, VARIANT_ROUNDS),
            log=log,
            label=f"PPO API ({name}) / in-process",
        )
        for name, variant in VARIANTS.items()
    }
    head = ppo["default"]
    log(
        f"PPO {ppo_steps} steps, 8 envs, {ppo_rounds} pairs: overhead median {head.median - 1:.3f} "
        f"(min {min(head.ratios) - 1:.3f}, max {max(head.ratios) - 1:.3f}); "
        + ", ".join(f"{k} {r.median - 1:.3f}" for k, r in ppo.items() if k != "default")
    )
    return {
        "bench": "env-api",
        "env": ENV_ID,
        "rtt_p50_us": round(rtt["default"], 1),
        "rtt_goal_us": 40,
        "local_step_p50_us": round(local_step, 1),
        "async_vector_rtt_p50_us": round(async_rtt, 1),
        "batch64_ratio": round(batch["default"].median, 3),
        "batch64_goal": 0.85,
        "batch64_ratio_paired": batch["default"].summary(digits=3),
        "batch64_api_steps_per_s": round(api_sps),
        "batch64_sync_steps_per_s": round(sync_sps),
        "ppo_overhead": round(head.median - 1, 3),
        "ppo_goal": 0.05,
        "ppo_overhead_paired": head.summary(offset=1.0, digits=3),
        "ppo_api_s": round(statistics.median(head.a), 2),
        "ppo_inprocess_s": round(statistics.median(head.b), 2),
        "ppo_steps": ppo_steps,
        "ppo_rounds": ppo_rounds,
        **{
            name: {
                "rtt_p50_us": round(rtt[name], 1),
                "batch64_ratio": round(batch[name].median, 3),
                "ppo_overhead": round(ppo[name].median - 1, 3),
                "ppo_api_s": round(statistics.median(ppo[name].a), 2),
            }
            for name in VARIANTS
            if name != "default"
        },
        "socketpair_rtt_us": floor,
        **machine,
        "loadavg": {"start": machine_load, "end": load_average()},
    }
