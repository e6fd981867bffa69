"""The AutoRL candidate pool C1–C19 (paper, appendix "Candidate algorithm/configuration pairs"), as data.

Each candidate is an SB3 / SB3-Contrib algorithm with its library defaults plus the listed non-default
keyword arguments, copied from the paper's table. Compatibility with an env follows from its spaces:

* DQN, QR-DQN: Discrete actions only.  DDPG, SAC, TD3, TQC: Box actions only.
* A2C, PPO, TRPO: Box, Discrete, MultiDiscrete and MultiBinary actions.  ARS: Box or Discrete actions, and
  only flat (non-image, non-Dict) observations, since it has no CNN or multi-input policy.
* Policy class: CnnPolicy for image observations SB3's NatureCNN can take (channel-last uint8, sides >= 36),
  MultiInputPolicy for Dict observations, MlpPolicy otherwise.  Tuple observations are not supported by SB3.
* The env must also fit the model's layout (`ldm_core.envs.spaces`): its transitions must be recordable.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

from ldm_core.envs.spaces import UnsupportedSpace, action_layout, obs_layout

NATURE_CNN_MIN_SIDE = 36
ALL_ACTIONS = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


@dataclass(frozen=True)
class Candidate:
    """One algorithm/configuration pair."""

    id: str
    algorithm: str
    cls: str  # 'module:Class' of the SB3 / SB3-Contrib algorithm
    kwargs: dict[str, Any] = field(default_factory=dict)
    actions: tuple[type, ...] = ALL_ACTIONS
    images: bool = True

    def algorithm_class(self) -> type:
        """The SB3 algorithm class."""
        module, name = self.cls.split(":")
        return getattr(importlib.import_module(module), name)

    def to_json(self) -> dict[str, Any]:
        """JSON-able description."""
        return {"id": self.id, "algorithm": self.algorithm, "class": self.cls, "kwargs": dict(self.kwargs),
                "actions": [a.__name__ for a in self.actions]}


_SB3 = "stable_baselines3"
_CONTRIB = "sb3_contrib"
_DISCRETE = (spaces.Discrete,)
_BOX = (spaces.Box,)

CANDIDATES: dict[str, Candidate] = {c.id: c for c in [
    Candidate("C1", "A2C", f"{_SB3}:A2C"),
    Candidate("C2", "A2C", f"{_SB3}:A2C", {"ent_coef": 0.01}),
    Candidate("C3", "ARS", f"{_CONTRIB}:ARS", actions=(spaces.Box, spaces.Discrete), images=False),
    Candidate("C4", "DDPG", f"{_SB3}:DDPG", actions=_BOX),
    Candidate("C5", "DDPG", f"{_SB3}:DDPG", {"learning_starts": 10000, "batch_size": 100, "train_freq": 50,
                                            "gradient_steps": -1}, actions=_BOX),
    Candidate("C6", "DDPG", f"{_SB3}:DDPG", {"learning_starts": 2000, "batch_size": 64, "train_freq": 50,
                                            "gradient_steps": -1, "learning_rate": 1e-4, "tau": 0.01},
              actions=_BOX),
    Candidate("C7", "DQN", f"{_SB3}:DQN", actions=_DISCRETE),
    Candidate("C8", "PPO", f"{_SB3}:PPO"),
    Candidate("C9", "PPO", f"{_SB3}:PPO", {"n_steps": 4000, "n_epochs": 4, "gae_lambda": 0.97, "ent_coef": 0.01,
                                          "batch_size": 512}),
    Candidate("C10", "PPO", f"{_SB3}:PPO", {"n_epochs": 4, "batch_size": 512}),
    Candidate("C11", "QR-DQN", f"{_CONTRIB}:QRDQN", actions=_DISCRETE),
    Candidate("C12", "SAC", f"{_SB3}:SAC", actions=_BOX),
    Candidate("C13", "SAC", f"{_SB3}:SAC", {"learning_starts": 10000, "batch_size": 100, "train_freq": 50,
                                          "gradient_steps": -1, "learning_rate": 1e-3}, actions=_BOX),
    Candidate("C14", "TD3", f"{_SB3}:TD3", actions=_BOX),
    Candidate("C15", "TD3", f"{_SB3}:TD3", {"learning_starts": 10000, "batch_size": 100, "train_freq": 50,
                                          "gradient_steps": -1}, actions=_BOX),
    Candidate("C16", "TQC", f"{_CONTRIB}:TQC", actions=_BOX),
    Candidate("C17", "TRPO", f"{_CONTRIB}:TRPO"),
    Candidate("C18", "TRPO", f"{_CONTRIB}:TRPO", {"n_steps": 4000, "n_critic_updates": 80, "gae_lambda": 0.97,
                                                "cg_max_steps": 10}),
    Candidate("C19", "TRPO", f"{_CONTRIB}:TRPO", {"n_steps": 1024, "target_kl": 0.001, "cg_max_steps": 10,
                                                "gae_lambda": 1.0, "cg_damping": 0.01, "learning_rate": 3e-4,
                                                "n_critic_updates": 3}),
]}


def get_candidate(cid: str) -> Candidate:
    """The candidate with id `cid`; KeyError naming the known ids otherwise."""
    try:
        return CANDIDATES[cid]
    except KeyError:
        raise KeyError(f"unknown candidate {cid!r}; known: {', '.join(CANDIDATES)}") from None


def _nature_cnn_image(space: spaces.Space) -> bool:
    from stable_baselines3.common.preprocessing import is_image_space

    if not is_image_space(space):
        return False
    h, w = space.shape[:2] if space.shape[2] in (1, 3, 4) else space.shape[1:]
    return min(h, w) >= NATURE_CNN_MIN_SIDE


def _has_image(space: spaces.Space) -> bool:
    if isinstance(space, spaces.Dict):
        return any(_has_image(s) for s in space.spaces.values())
    return obs_layout(space).image if isinstance(space, spaces.Box) else False


def policy_class(obs_space: spaces.Space) -> str:
    """The SB3 policy alias for an observation space."""
    if isinstance(obs_space, spaces.Dict):
        return "MultiInputPolicy"
    if _nature_cnn_image(obs_space):
        return "CnnPolicy"
    return "MlpPolicy"


def incompatibility(candidate: Candidate, obs_space: spaces.Space, act_space: spaces.Space) -> str | None:
    """Why `candidate` cannot run on an env with these spaces, or None when it can."""
    try:
        obs_layout(obs_space)
        action_layout(act_space)
    except UnsupportedSpace as exc:
        return f"not recordable: {exc}"
    if isinstance(obs_space, spaces.Tuple) or (
        isinstance(obs_space, spaces.Dict)
        and any(isinstance(s, (spaces.Tuple, spaces.Dict)) for s in obs_space.spaces.values())
    ):
        return "SB3 does not support Tuple or nested Dict observation spaces"
    if not isinstance(act_space, candidate.actions):
        allowed = "/".join(a.__name__ for a in candidate.actions)
        return f"{candidate.algorithm} needs {allowed} actions, env has {type(act_space).__name__}"
    if isinstance(act_space, spaces.Box) and not np.all(np.isfinite(act_space.low) & np.isfinite(act_space.high)):
        return "unbounded Box action space"
    if not candidate.images and (isinstance(obs_space, spaces.Dict) or _has_image(obs_space)):
        return f"{candidate.algorithm} has no image or multi-input policy"
    return None


def is_compatible(candidate: Candidate, obs_space: spaces.Space, act_space: spaces.Space) -> bool:
    """Whether `candidate` can run on an env with these spaces."""
    return incompatibility(candidate, obs_space, act_space) is None


def compatible(obs_space: spaces.Space, act_space: spaces.Space) -> list[Candidate]:
    """The candidates that can run on an env with these spaces, in C1..C19 order."""
    return [c for c in CANDIDATES.values() if is_compatible(c, obs_space, act_space)]
