"""The paper's evaluation protocol: per env, R fresh rollouts of E episodes, all envs stepped in one batch.

* A **rollout** is one env instance (through the Environments API, `ldm_core.envs.launch.make_env`) with its own
  context in the `Policy`. Its context is empty at the rollout's start and kept across its E episodes: after an
  episode ends, the env is reset and the new episode's first observation is fed with the last step's action,
  reward and terminated/truncated flags (exactly like a recorded stream crossing an episode boundary).
* Every rollout of every env is a slot of one `Policy` batch: each tick, one KV-cached forward serves all slots
  still running (a finished slot passes ``obs=None`` and is skipped).
* Actions are the policy's deterministic masked argmax.
* Rollout r of an env resets first with seed ``seed + r`` (later episodes continue the env's RNG), so the R
  rollouts see different initial states and a re-run gives the same numbers.
* ``max_steps`` (optional) truncates an episode after that many steps on top of the env's own TimeLimit.

An env whose server fails (cannot start, raises in step) fails alone: its result carries the error and the
other envs go on.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium as gym

EnvFactory = Callable[[str, str, int], gym.Env]


def api_env(library: str, env_id: str, seed: int) -> gym.Env:
    """The env `env_id` of `library` through the Environments API (the default `EnvFactory`)."""
    from ldm_core.envs.launch import make_env

    return make_env(library, env_id, seed=seed)


@dataclass
class EnvReturns:
    """Episode returns and lengths of each rollout of one env, or the error that stopped it."""

    library: str
    env_id: str
    returns: list[list[float]] = field(default_factory=list)
    lengths: list[list[int]] = field(default_factory=list)
    error: str | None = None


@dataclass
class _Slot:
    """One rollout in progress."""

    target: EnvReturns
    rollout: int
    env: gym.Env
    obs: Any = None
    prev_action: Any = None
    prev_reward: float = 0.0
    prev_terminated: bool = False
    prev_truncated: bool = False
    episode_return: float = 0.0
    episode_steps: int = 0
    done: bool = False


class Actor(Protocol):
    """What `run_rollouts` drives: a batched policy (an LDM `Policy`, the teacher, a `ShadowPolicy` pair)."""

    def reset(self, env_specs: Sequence[tuple[gym.Space, gym.Space]]) -> None:
        """Start over with one slot per (observation_space, action_space)."""

    def act(
        self,
        obs: Sequence[Any],
        prev_action: Sequence[Any] | None,
        prev_reward: Sequence[float],
        prev_terminated: Sequence[bool],
        prev_truncated: Sequence[bool],
    ) -> list[Any]:
        """One action per slot whose observation is not None."""
        ...


class RandomActor:
    """A uniformly random policy: each slot samples its action space, seeded `seed + slot` (a re-run gives the same
    returns). The threshold score's lower anchor (`ldm_core.evaluate.result.EnvResult.threshold_score`)."""

    def __init__(self, seed: int) -> None:
        """`seed`: the protocol's seed."""
        self.seed = seed
        self.spaces: list[gym.Space] = []

    def reset(self, env_specs: Sequence[tuple[gym.Space, gym.Space]]) -> None:
        """One seeded action space per slot."""
        self.spaces = [space for _, space in env_specs]
        for i, space in enumerate(self.spaces):
            space.seed(self.seed + i)

    def act(
        self,
        obs: Sequence[Any],
        prev_action: Sequence[Any] | None,
        prev_reward: Sequence[float],
        prev_terminated: Sequence[bool],
        prev_truncated: Sequence[bool],
    ) -> list[Any]:
        """A sampled action for every slot still running (None for the others)."""
        return [None if o is None else space.sample() for o, space in zip(obs, self.spaces)]


def _fail(slots: list[_Slot], target: EnvReturns, message: str) -> None:
    target.error = target.error or message
    for s in slots:
        if s.target is target:
            s.done = True


def run_rollouts(
    policy: Actor,
    envs: Sequence[tuple[str, str]],
    rollouts: int = 2,
    episodes: int = 10,
    seed: int = 1000,
    max_steps: int | None = None,
    make_env: EnvFactory = api_env,
    on_episode: Callable[[str, int, int, float], None] | None = None,
    on_slots: Callable[[list[str]], None] | None = None,
) -> list[EnvReturns]:
    """Evaluate `policy` on every ('library', 'env_id') of `envs` by the protocol above.

    `on_episode(key, rollout, episode, return)` is called after each finished episode (progress display).
    `on_slots(keys)` is called once before `policy.reset`, with the 'library/env_id' of each batch slot (a
    policy made of per-env parts, like the teacher, learns there which slot is which env).
    Returns one `EnvReturns` per env, in `envs` order.
    """
    if rollouts < 1 or episodes < 1:
        raise ValueError(f"rollouts and episodes must be >= 1, got {rollouts} and {episodes}")
    results = [EnvReturns(lib, env_id) for lib, env_id in envs]
    slots: list[_Slot] = []
    for res in results:
        res.returns = [[] for _ in range(rollouts)]
        res.lengths = [[] for _ in range(rollouts)]
        for r in range(rollouts):
            try:
                env = make_env(res.library, res.env_id, seed + r)
                obs, _ = env.reset(seed=seed + r)
            except Exception as exc:
                res.error = f"{type(exc).__name__}: {exc}"
                break
            slots.append(_Slot(res, r, env, obs))
    # Slots of a failed env that did start are dropped (the env is reported failed as a whole).
    for s in slots:
        if s.target.error is not None:
            s.done = True
    try:
        if on_slots is not None:
            on_slots([f"{s.target.library}/{s.target.env_id}" for s in slots])
        policy.reset([(s.env.observation_space, s.env.action_space) for s in slots])
        while not all(s.done for s in slots):
            actions = policy.act(
                obs=[None if s.done else s.obs for s in slots],
                prev_action=[s.prev_action for s in slots],
                prev_reward=[s.prev_reward for s in slots],
                prev_terminated=[s.prev_terminated for s in slots],
                prev_truncated=[s.prev_truncated for s in slots],
            )
            for s, action in zip(slots, actions):
                if s.done:
                    continue
                try:
                    _step(s, action, episodes, max_steps, seed, on_episode)
                except Exception as exc:
                    _fail(slots, s.target, f"{type(exc).__name__}: {exc}")
    finally:
        for s in slots:
            try:
                s.env.close()
            except Exception:
                pass
    for res in results:
        if res.error is not None:
            res.returns, res.lengths = [], []
    return results


def _step(
    s: _Slot,
    action: Any,
    episodes: int,
    max_steps: int | None,
    seed: int,
    on_episode: Callable[[str, int, int, float], None] | None,
) -> None:
    obs, reward, terminated, truncated, _ = s.env.step(action)
    s.episode_return += float(reward)
    s.episode_steps += 1
    truncated = bool(truncated) or (max_steps is not None and s.episode_steps >= max_steps and not terminated)
    s.prev_action, s.prev_reward = action, float(reward)
    s.prev_terminated, s.prev_truncated = bool(terminated), bool(truncated)
    if not (terminated or truncated):
        s.obs = obs
        return
    s.target.returns[s.rollout].append(s.episode_return)
    s.target.lengths[s.rollout].append(s.episode_steps)
    if on_episode is not None:
        key = f"{s.target.library}/{s.target.env_id}"
        on_episode(key, s.rollout, len(s.target.returns[s.rollout]), s.episode_return)
    s.episode_return, s.episode_steps = 0.0, 0
    if len(s.target.returns[s.rollout]) >= episodes:
        s.done = True
        return
    s.obs, _ = s.env.reset()  # same context: the next token carries this step's action, reward and flags
