"""Stable-Baselines3 adapter: a `VecEnv` over a `RemoteVectorEnv` (one round trip per step for all sub-envs)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn

from ldm_core.envs.client import RemoteVectorEnv


class RemoteSB3VecEnv(VecEnv):
    """SB3's VecEnv contract on top of the SAME_STEP autoreset of `RemoteVectorEnv`.

    As in SB3's DummyVecEnv, every info carries ``TimeLimit.truncated`` (truncated and not terminated), an ended
    sub-env's info carries ``terminal_observation``, and the returned observation is the reset one.

    With `monitor`, an ended sub-env's info also carries ``episode`` = {r, l, t} exactly as SB3's `VecMonitor`
    writes it, and `env_is_wrapped(Monitor)` says so (SB3's evaluate_policy then reads it). It is done here, not
    by wrapping a VecMonitor, because a wrapper's per-step Python costs as much as the rest of the adapter.
    """

    def __init__(self, venv: RemoteVectorEnv, monitor: bool = False) -> None:
        self.venv = venv
        self.render_mode = venv.render_mode
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: Any = None
        self.monitor = monitor
        self.t_start = time.time()
        self._reset_episodes()

    def _reset_episodes(self) -> None:
        self.episode_returns = np.zeros(self.num_envs, dtype=np.float32)
        self.episode_lengths = np.zeros(self.num_envs, dtype=np.int32)

    def reset(self) -> VecEnvObs:
        """Reset every sub-env with the seeds/options set by `seed()` / `set_options()` (then cleared)."""
        seeds = [None if s is None else int(s) for s in self._seeds]
        options = self._options[0] if all(o == self._options[0] for o in self._options) else None
        obs, infos = self.venv.connection.call("reset", {"seed": seeds, "options": options or None})
        self.reset_infos = [{} for _ in range(self.num_envs)]
        for i, info in infos:
            self.reset_infos[i] = info
        self._reset_seeds()
        self._reset_options()
        self._reset_episodes()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions; `step_wait` sends them."""
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """One batched step through the env server."""
        obs, rewards, terminated, truncated, sparse = self.venv.step_raw(self._actions)
        rewards = rewards.astype(np.float32)
        if self.monitor:
            self.episode_returns += rewards
            self.episode_lengths += 1
        if not sparse:  # the common step: an ended sub-env always has an info (its final_obs), so none ended
            return obs, rewards, terminated, [{"TimeLimit.truncated": False} for _ in range(self.num_envs)]
        dones = terminated | truncated
        time_limited = (truncated & ~terminated).tolist()
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": t} for t in time_limited]
        for i, info in sparse:
            if dones[i]:
                self.reset_infos[i] = {k: v for k, v in info.items() if k not in ("final_obs", "final_info")}
                infos[i] = dict(info.get("final_info") or {}, terminal_observation=info["final_obs"])
                if self.monitor:
                    infos[i]["episode"] = self._end_episode(i)
            else:
                infos[i] = dict(info)
            infos[i]["TimeLimit.truncated"] = time_limited[i]
        return obs, rewards, dones, infos

    def _end_episode(self, i: int) -> dict[str, Any]:
        episode = {
            "r": self.episode_returns[i],
            "l": self.episode_lengths[i],
            "t": round(time.time() - self.t_start, 6),
        }
        self.episode_returns[i] = 0
        self.episode_lengths[i] = 0
        return episode

    def close(self) -> None:
        """Close the sub-envs and their server."""
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """RGB frames of every sub-env (needs render_mode='rgb_array')."""
        return list(self.venv.render())

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """Only attributes known on the client side (render_mode, spec, spaces) are available remotely."""
        known = {
            "render_mode": self.render_mode,
            "spec": self.venv.spec,
            "observation_space": self.observation_space,
            "action_space": self.action_space,
        }
        if attr_name not in known:
            raise AttributeError(f"remote sub-envs do not expose {attr_name!r}")
        return [known[attr_name]] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Remote sub-envs cannot be mutated attribute by attribute."""
        raise AttributeError(f"cannot set {attr_name!r} on remote sub-envs")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        """Arbitrary remote method calls are not part of the wire protocol."""
        raise AttributeError(f"cannot call {method_name!r} on remote sub-envs")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """Remote sub-envs have no client-side wrappers; with `monitor`, they count as wrapped by SB3's Monitor."""
        from stable_baselines3.common.monitor import Monitor

        return [self.monitor and wrapper_class is Monitor] * len(list(self._get_indices(indices)))
