"""Real-env rollouts turned into model `Batch`es (shared by the test_model_* files) and checks of that alignment.

A rollout runs a real Gymnasium env under a scripted reference policy (with ε-random behaviour actions) and
records, per step, the observation before the step, the behaviour action, the reference action, reward and
flags, across episode boundaries — the same content as a dataset stream.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from ldm_core.data.batch import Batch
from ldm_core.envs.spaces import action_layout, flatten_action, flatten_obs, obs_layout
from ldm_core.transition import IMAGE_SHAPE, MAX_ACT_DIMS, MAX_OBS_DIMS


class MultiDiscreteEcho(gym.Env):
    """A small real env with MultiDiscrete observations and actions: reward for echoing the observation."""

    def __init__(self) -> None:
        self.observation_space = spaces.MultiDiscrete([3, 4, 5])
        self.action_space = spaces.MultiDiscrete([3, 4, 5])
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._obs = self.np_random.integers(0, self.observation_space.nvec)
        return self._obs.copy(), {}

    def step(self, action):
        reward = float(np.sum(np.asarray(action) == self._obs))
        self._t += 1
        self._obs = self.np_random.integers(0, self.observation_space.nvec)
        return self._obs.copy(), reward, False, self._t >= 7, {}


def _minigrid() -> gym.Env:
    import minigrid  # noqa: F401  (registers the envs)
    from minigrid.wrappers import RGBImgPartialObsWrapper

    # MiniGrid's "mission" is a MissionSpace the flattening rule does not know; keep the Dict's other members.
    return gym.wrappers.FilterObservation(
        RGBImgPartialObsWrapper(gym.make("MiniGrid-Empty-5x5-v0")), ["direction", "image"]
    )


def _cartpole_ref(o: np.ndarray) -> int:
    return int(o[2] + 0.5 * o[3] > 0)


def _pendulum_ref(o: np.ndarray) -> np.ndarray:
    theta = np.arctan2(o[1], o[0])
    return np.clip([-4.0 * theta - 0.8 * o[2]], -2.0, 2.0).astype(np.float32)


ENVS: dict[str, tuple[Callable[[], gym.Env], Callable[[Any], Any]]] = {
    "CartPole-v1": (lambda: gym.make("CartPole-v1"), _cartpole_ref),
    "Pendulum-v1": (lambda: gym.make("Pendulum-v1"), _pendulum_ref),
    "FrozenLake-v1": (lambda: gym.make("FrozenLake-v1"), lambda o: int((7 * int(o) + 3) % 4)),
    # forward when the tile ahead (pixels around row 44, col 28 of the agent's view) is floor, else turn
    "MiniGrid-Dict-Image": (_minigrid, lambda o: 2 if o["image"][44, 28, 0] < 100 else int(o["direction"]) % 2),
    "MultiDiscreteEcho": (MultiDiscreteEcho, lambda o: np.asarray(o).copy()),
    "Blackjack-v1": (lambda: gym.make("Blackjack-v1"), lambda o: int(o[0] < 17)),
}


@dataclass
class Rollout:
    """One recorded stream of `steps` transitions of one env (native values and flattened ones)."""

    name: str
    obs_space: spaces.Space
    act_space: spaces.Space
    obs: list[Any] = field(default_factory=list)
    action: list[Any] = field(default_factory=list)
    ref_action: list[Any] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    truncated: list[bool] = field(default_factory=list)


def rollout(name: str, steps: int, seed: int = 0, eps: float = 0.3) -> Rollout:
    """Run env `name` of `ENVS` for `steps` transitions (resetting at episode ends)."""
    make, ref = ENVS[name]
    env = make()
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    out = Rollout(name, env.observation_space, env.action_space)
    o, _ = env.reset(seed=seed)
    for _ in range(steps):
        r_act = ref(o)
        a = env.action_space.sample() if rng.random() < eps else r_act
        o2, r, term, trunc, _ = env.step(a)
        out.obs.append(o)
        out.action.append(a)
        out.ref_action.append(r_act)
        out.reward.append(float(r))
        out.terminated.append(bool(term))
        out.truncated.append(bool(trunc))
        o = env.reset()[0] if term or trunc else o2
    env.close()
    return out


def make_batch(rollouts: list[Rollout], start: int = 0, stop: int | None = None) -> Batch:
    """Windows [start, stop) of each rollout as one Batch (trailing padding where a rollout is shorter).

    The window's first step is `first` only when it is the stream's step 0; otherwise its previous transition
    comes from the stream, as a loader reading a window out of a longer stream provides it.
    """
    stop = max(len(r.obs) for r in rollouts) if stop is None else stop
    b, t = len(rollouts), stop - start
    batch = Batch(
        obs=torch.zeros(b, t, MAX_OBS_DIMS),
        obs_sizes=torch.full((b, MAX_OBS_DIMS), -1, dtype=torch.long),
        image=torch.zeros(b, t, *IMAGE_SHAPE, dtype=torch.uint8),
        has_image=torch.zeros(b, dtype=torch.bool),
        prev_action=torch.zeros(b, t, MAX_ACT_DIMS),
        prev_reward=torch.zeros(b, t),
        prev_terminated=torch.zeros(b, t, dtype=torch.bool),
        prev_truncated=torch.zeros(b, t, dtype=torch.bool),
        first=torch.zeros(b, t, dtype=torch.bool),
        act_sizes=torch.full((b, MAX_ACT_DIMS), -1, dtype=torch.long),
        act_low=torch.zeros(b, MAX_ACT_DIMS),
        act_high=torch.zeros(b, MAX_ACT_DIMS),
        target=torch.zeros(b, t, MAX_ACT_DIMS),
        valid=torch.zeros(b, t, dtype=torch.bool),
        env_index=torch.arange(b),
    )
    for i, r in enumerate(rollouts):
        ol, al = obs_layout(r.obs_space), action_layout(r.act_space)
        batch.obs_sizes[i, : ol.dims] = torch.tensor(ol.sizes)
        batch.has_image[i] = ol.image
        batch.act_sizes[i, : al.dims] = torch.tensor(al.sizes)
        batch.act_low[i, : al.dims] = torch.tensor(al.low)
        batch.act_high[i, : al.dims] = torch.tensor(al.high)
        for j, step in enumerate(range(start, min(stop, len(r.obs)))):
            vec, img = flatten_obs(r.obs_space, r.obs[step])
            batch.obs[i, j, : vec.shape[0]] = torch.from_numpy(vec)
            if img is not None:
                batch.image[i, j] = torch.from_numpy(np.array(img))
            batch.target[i, j, : al.dims] = torch.from_numpy(flatten_action(r.act_space, r.ref_action[step]))
            batch.valid[i, j] = True
            if step == 0:
                batch.first[i, j] = True
                continue
            batch.prev_action[i, j, : al.dims] = torch.from_numpy(flatten_action(r.act_space, r.action[step - 1]))
            batch.prev_reward[i, j] = r.reward[step - 1]
            batch.prev_terminated[i, j] = r.terminated[step - 1]
            batch.prev_truncated[i, j] = r.truncated[step - 1]
    if not bool(batch.has_image.any()):
        batch.image = None
    return batch


def test_batch_aligns_previous_transition_with_observation() -> None:
    r = rollout("CartPole-v1", 40, seed=1, eps=1.0)
    batch = make_batch([r])
    assert batch.first[0, 0] and not batch.first[0, 1:].any()
    for t in range(1, 40):
        assert batch.prev_action[0, t, 0] == float(r.action[t - 1])
        assert batch.prev_reward[0, t] == r.reward[t - 1]
        assert bool(batch.prev_terminated[0, t]) == r.terminated[t - 1]
    assert any(r.terminated), "the window should cross an episode boundary"
    np.testing.assert_allclose(batch.obs[0, 5, :4].numpy(), r.obs[5])


def test_mixed_batch_layouts() -> None:
    names = list(ENVS)
    batch = make_batch([rollout(n, 10, seed=i) for i, n in enumerate(names)])
    sizes = {n: batch.obs_sizes[i] for i, n in enumerate(names)}
    assert (sizes["CartPole-v1"][:4] == 0).all() and (sizes["CartPole-v1"][4:] == -1).all()
    assert sizes["FrozenLake-v1"][0] == 16
    assert sizes["Blackjack-v1"][:3].tolist() == [32, 11, 2]
    assert batch.has_image.tolist() == [n == "MiniGrid-Dict-Image" for n in names]
    assert batch.act_sizes[names.index("MultiDiscreteEcho"), :3].tolist() == [3, 4, 5]
