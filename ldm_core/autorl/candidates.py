"""The AutoRL candidate pool C1–C19 (paper, appendix "Candidate algorithm/configuration pairs"), as data.

Each candidate is an SB3 / SB3-Contrib algorithm with its library defaults plus the listed non-default
keyword arguments, copied from the paper's table. Compatibility with an env follows from its spaces:

* DQN, QR-DQN: Discrete actions only.  DDPG, SAC, TD3, TQC: Box actions only.
* A2C, PPO, TRPO: Box, Discrete, MultiDiscrete and MultiBinary actions.  ARS: Box or Discrete actions, and
  only flat (non-image, non-Dict) observations, since it has no CNN or multi-input policy.
* Policy class: CnnPolicy for image observations SB3's NatureCNN can take (channel-last uint8, sides >= 36),
  MultiInputPolicy for Dict observations, MlpPolicy otherwise.  Tuple observations are not supported by SB3.
* The env must also fit the model's layout (`ldm_core.envs.spaces`): its transitions must be recordable.

The rules read the spaces' JSON descriptions (`ldm_core.envs.wire.spaces`, the form a probe catalog stores), so
the planner decides compatibility from a catalog alone; a live space is described the same way first. This
module imports no third-party package (the operator plans sweeps with it): the wire code (numpy) is loaded only to
describe a live space, in a process that holds one and so has gymnasium and numpy anyway.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ldm_core.transition import image_shaped

if TYPE_CHECKING:  # no SB3 at run time here (see above)
    from stable_baselines3.common.base_class import BaseAlgorithm

NATURE_CNN_MIN_SIDE = 36
ALL_ACTIONS = ("Box", "Discrete", "MultiDiscrete", "MultiBinary")  # space types, as the JSON `type` names them


@dataclass(frozen=True)
class Candidate:
    """One algorithm/configuration pair."""

    id: str
    algorithm: str
    cls: str  # 'module:Class' of the SB3 / SB3-Contrib algorithm
    kwargs: dict[str, Any] = field(default_factory=dict)
    actions: tuple[str, ...] = ALL_ACTIONS  # the action space types it takes
    images: bool = True

    def algorithm_class(self) -> type[BaseAlgorithm]:
        """The SB3 algorithm class."""
        module, name = self.cls.split(":")
        return getattr(importlib.import_module(module), name)

    def to_json(self) -> dict[str, Any]:
        """JSON-able description."""
        return {
            "id": self.id,
            "algorithm": self.algorithm,
            "class": self.cls,
            "kwargs": dict(self.kwargs),
            "actions": list(self.actions),
        }


_SB3 = "stable_baselines3"
_CONTRIB = "sb3_contrib"
_DISCRETE = ("Discrete",)
_BOX = ("Box",)

CANDIDATES: dict[str, Candidate] = {
    c.id: c
    for c in [
        Candidate("C1", "A2C", f"{_SB3}:A2C"),
        Candidate("C2", "A2C", f"{_SB3}:A2C", {"ent_coef": 0.01}),
        Candidate("C3", "ARS", f"{_CONTRIB}:ARS", actions=("Box", "Discrete"), images=False),
        Candidate("C4", "DDPG", f"{_SB3}:DDPG", actions=_BOX),
        Candidate(
            "C5",
            "DDPG",
            f"{_SB3}:DDPG",
            {"learning_starts": 10000, "batch_size": 100, "train_freq": 50, "gradient_steps": -1},
            actions=_BOX,
        ),
        Candidate(
            "C6",
            "DDPG",
            f"{_SB3}:DDPG",
            {
                "learning_starts": 2000,
                "batch_size": 64,
                "train_freq": 50,
                "gradient_steps": -1,
                "learning_rate": 1e-4,
                "tau": 0.01,
            },
            actions=_BOX,
        ),
        Candidate("C7", "DQN", f"{_SB3}:DQN", actions=_DISCRETE),
        Candidate("C8", "PPO", f"{_SB3}:PPO"),
        Candidate(
            "C9",
            "PPO",
            f"{_SB3}:PPO",
            {"n_steps": 4000, "n_epochs": 4, "gae_lambda": 0.97, "ent_coef": 0.01, "batch_size": 512},
        ),
        Candidate("C10", "PPO", f"{_SB3}:PPO", {"n_epochs": 4, "batch_size": 512}),
        Candidate("C11", "QR-DQN", f"{_CONTRIB}:QRDQN", actions=_DISCRETE),
        Candidate("C12", "SAC", f"{_SB3}:SAC", actions=_BOX),
        Candidate(
            "C13",
            "SAC",
            f"{_SB3}:SAC",
            {
                "learning_starts": 10000,
                "batch_size": 100,
                "train_freq": 50,
                "gradient_steps": -1,
                "learning_rate": 1e-3,
            },
            actions=_BOX,
        ),
        Candidate("C14", "TD3", f"{_SB3}:TD3", actions=_BOX),
        Candidate(
            "C15",
            "TD3",
            f"{_SB3}:TD3",
            {"learning_starts": 10000, "batch_size": 100, "train_freq": 50, "gradient_steps": -1},
            actions=_BOX,
        ),
        Candidate("C16", "TQC", f"{_CONTRIB}:TQC", actions=_BOX),
        Candidate("C17", "TRPO", f"{_CONTRIB}:TRPO"),
        Candidate(
            "C18",
            "TRPO",
            f"{_CONTRIB}:TRPO",
            {"n_steps": 4000, "n_critic_updates": 80, "gae_lambda": 0.97, "cg_max_steps": 10},
        ),
        Candidate(
            "C19",
            "TRPO",
            f"{_CONTRIB}:TRPO",
            {
                "n_steps": 1024,
                "target_kl": 0.001,
                "cg_max_steps": 10,
                "gae_lambda": 1.0,
                "cg_damping": 0.01,
                "learning_rate": 3e-4,
                "n_critic_updates": 3,
            },
        ),
    ]
}


def get_candidate(cid: str) -> Candidate:
    """The candidate with id `cid`; KeyError naming the known ids otherwise."""
    try:
        return CANDIDATES[cid]
    except KeyError:
        raise KeyError(f"unknown candidate {cid!r}; known: {', '.join(CANDIDATES)}") from None


SpaceLike = Any  # a gymnasium / gym space, or its JSON description (a dict with a `type`)


def describe(space: SpaceLike) -> dict[str, Any]:
    """The JSON description of a space (`ldm_core.envs.wire.spaces`); a description is returned as it is."""
    if isinstance(space, dict):
        return space
    from ldm_core.envs.wire.spaces import space_to_json

    return space_to_json(space)


def _nature_cnn_image(space: SpaceLike) -> bool:
    from stable_baselines3.common.preprocessing import is_image_space

    if isinstance(space, dict) or not is_image_space(space):
        return False
    h, w = space.shape[:2] if space.shape[2] in (1, 3, 4) else space.shape[1:]
    return min(h, w) >= NATURE_CNN_MIN_SIDE


def is_image(desc: dict[str, Any]) -> bool:
    """Whether a described leaf space is an image by the layout rule (`ldm_core.envs.spaces`): a uint8 Box of
    shape HxW, HxWx1, HxWx3 or HxWx4 with H, W >= MIN_IMAGE_SIDE."""
    if desc.get("type") != "Box" or str(desc.get("dtype", "")).lstrip("<>|=") != "u1":
        return False
    return image_shaped(list(desc.get("shape") or []))


def _members(desc: dict[str, Any]) -> list[dict[str, Any]]:
    if desc["type"] == "Dict":
        return [sub for _, sub in desc["spaces"]]
    return list(desc["spaces"]) if desc["type"] == "Tuple" else []


def _has_image(desc: dict[str, Any]) -> bool:
    if desc["type"] in ("Dict", "Tuple"):
        return any(_has_image(sub) for sub in _members(desc))
    return is_image(desc)


def _bounded(bound: Any) -> bool:
    """Whether a Box bound of a description (a number, "inf"/"-inf", or a list of those) is finite everywhere."""
    if isinstance(bound, list):
        return all(_bounded(b) for b in bound)
    return math.isfinite(float(bound))


def policy_class(obs_space: SpaceLike) -> str:
    """The SB3 policy alias for an observation space."""
    if describe(obs_space)["type"] == "Dict":
        return "MultiInputPolicy"
    if _nature_cnn_image(obs_space):
        return "CnnPolicy"
    return "MlpPolicy"


def incompatibility(candidate: Candidate, obs_space: SpaceLike, act_space: SpaceLike) -> str | None:
    """Why `candidate` cannot run on an env with these spaces, or None when it can.

    For live spaces the model's layout is checked too (`ldm_core.envs.spaces`, which needs gymnasium, as any
    process holding a live space has); for JSON descriptions that check is the probe's: a catalog row is
    `usable` only when both layouts fit, and the planner plans only usable rows."""
    if not isinstance(obs_space, dict) or not isinstance(act_space, dict):
        from ldm_core.envs.spaces import UnsupportedSpace, action_layout, obs_layout

        try:
            obs_layout(obs_space)
            action_layout(act_space)
        except UnsupportedSpace as exc:
            return f"not recordable: {exc}"
    obs, act = describe(obs_space), describe(act_space)
    if obs["type"] == "Tuple" or (
        obs["type"] == "Dict" and any(sub["type"] in ("Tuple", "Dict") for sub in _members(obs))
    ):
        return "SB3 does not support Tuple or nested Dict observation spaces"
    if act["type"] not in candidate.actions:
        allowed = "/".join(candidate.actions)
        return f"{candidate.algorithm} needs {allowed} actions, env has {act['type']}"
    if act["type"] == "Box" and not (_bounded(act["low"]) and _bounded(act["high"])):
        return "unbounded Box action space: SB3 algorithms require finite action bounds (the model takes them)"
    if not candidate.images and (obs["type"] == "Dict" or _has_image(obs)):
        return f"{candidate.algorithm} has no image or multi-input policy"
    return None


def is_compatible(candidate: Candidate, obs_space: SpaceLike, act_space: SpaceLike) -> bool:
    """Whether `candidate` can run on an env with these spaces."""
    return incompatibility(candidate, obs_space, act_space) is None


def compatible(obs_space: SpaceLike, act_space: SpaceLike) -> list[Candidate]:
    """The candidates that can run on an env with these spaces, in C1..C19 order."""
    return [c for c in CANDIDATES.values() if is_compatible(c, obs_space, act_space)]
