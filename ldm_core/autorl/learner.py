"""Learner-side wrappers: the view of an env its reference policy trains on, apart from what is recorded.

Image libraries train their policies on preprocessed frames (the SB3 / rl-zoo habit for ALE: 84×84 grey
frames, 4 stacked, rewards clipped to their sign): a NatureCNN on raw 210×160×3 frames is several times slower
on a CPU and learns worse. A library declares such wrappers (`EnvLibrarySpec.learnerWrappers`); they sit
*above* the recorder:

    env server → SB3 VecEnv → TransitionRecorder → LearnerVecEnv (the learner's view) → SB3 algorithm

so the recorder keeps recording the env's own observation (resized to 64×64×3 for the model, as for every
image env) and its true reward, while the algorithm sees the wrapped view. Relabelling must query the final
policy on that same view: `TransitionRecorder.streams(reference, view=…)` rebuilds it from the recorded
observations in order (the frame stack restarts where an episode did, exactly as `VecFrameStack` does live).

Only observation and reward transforms belong here. Wrappers that change the episodes themselves
(SB3's `AtariWrapper` also has no-op resets, fire-on-reset, end-of-life episodes and frame max-pooling) would
change what is recorded, so they are not offered: an env that needs them is a different env.

Wrappers (``name`` and its keyword arguments):

* ``warp-frame`` (``size`` 84, ``grey`` true): the image observation resized to size×size (area filter) and
  converted to one grey channel — SB3's `WarpFrame`;
* ``frame-stack`` (``n`` 4): the last n observations stacked on the channel axis — SB3's `VecFrameStack`;
* ``clip-reward``: the learner's reward is its sign — SB3's `ClipRewardEnv` (the recorded reward is the true one).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.stacked_observations import StackedObservations

from ldm_core.errors import PermanentError

LEARNER_WRAPPERS = ("warp-frame", "frame-stack", "clip-reward")


class LearnerWrapperError(PermanentError, ValueError):
    """A learner wrapper that does not fit the env (the message names it)."""


def _image_space(name: str, space: spaces.Space) -> spaces.Box:
    if not (isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3):
        raise LearnerWrapperError(f"learner wrapper {name!r} needs an HxWxC uint8 image observation, got {space}")
    return space


class _WarpFrame:
    def __init__(self, space: spaces.Space, size: int = 84, grey: bool = True) -> None:
        image = _image_space("warp-frame", space)
        self.size, self.grey = int(size), bool(grey)
        channels = 1 if self.grey else image.shape[2]
        self.space = spaces.Box(0, 255, (self.size, self.size, channels), np.uint8)

    def _one(self, frame: np.ndarray) -> np.ndarray:
        from PIL import Image

        img = Image.fromarray(np.ascontiguousarray(frame[..., :3] if frame.shape[2] >= 3 else frame[..., 0]))
        if self.grey:
            img = img.convert("L")
        out = np.asarray(img.resize((self.size, self.size), Image.Resampling.BOX), dtype=np.uint8)
        return out[..., None] if out.ndim == 2 else out

    def __call__(self, obs: np.ndarray, dones: np.ndarray | None, infos: list[dict]) -> tuple[np.ndarray, list]:
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = self._one(info["terminal_observation"])
        return np.stack([self._one(f) for f in obs]), infos


class _FrameStack:
    def __init__(self, space: spaces.Space, num_envs: int, n: int = 4) -> None:
        self.stack = StackedObservations(num_envs, int(n), _image_space("frame-stack", space), "last")
        self.space = self.stack.stacked_observation_space

    def __call__(self, obs: np.ndarray, dones: np.ndarray | None, infos: list[dict]) -> tuple[np.ndarray, list]:
        if dones is None:
            return self.stack.reset(obs), infos
        return self.stack.update(obs, dones, infos)


class LearnerView:
    """The learner's view of a VecEnv's observations: the declared wrappers in order, with their state.

    `reset(obs)` after a VecEnv reset, `step(obs, dones, infos)` after a step; `replay_step` rebuilds the view
    of recorded observations, row by row (after `restart`). `space` is the view's observation space;
    `clip_reward` whether the learner's rewards are clipped.
    """

    def __init__(self, wrappers: Sequence[Any], observation_space: spaces.Space, num_envs: int) -> None:
        self.wrappers = [_spec(w) for w in wrappers]
        self.observation_space, self.num_envs = observation_space, num_envs
        self.clip_reward = any(name == "clip-reward" for name, _ in self.wrappers)
        self._build()

    def _build(self) -> None:
        self.transforms, space = [], self.observation_space
        for name, kwargs in self.wrappers:
            try:
                if name == "warp-frame":
                    t: Any = _WarpFrame(space, **kwargs)
                elif name == "frame-stack":
                    t = _FrameStack(space, self.num_envs, **kwargs)
                else:
                    continue
            except TypeError as exc:
                raise LearnerWrapperError(f"learner wrapper {name!r}: {exc}") from None
            self.transforms.append(t)
            space = t.space
        self.space = space

    def reset(self, obs: np.ndarray) -> np.ndarray:
        """The view of the observations returned by a VecEnv reset."""
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        for t in self.transforms:
            obs, infos = t(obs, None, infos)
        return obs

    def step(self, obs: np.ndarray, dones: np.ndarray, infos: list[dict]) -> tuple[np.ndarray, list[dict]]:
        """The view of a step's observations (and of the terminal observations in `infos`)."""
        for t in self.transforms:
            obs, infos = t(obs, dones, infos)
        return obs, infos

    def replay_step(self, obs: np.ndarray, dones: np.ndarray | None) -> np.ndarray:
        """The view of one recorded row: the obs of every sub-env before a step, after the previous step's
        `dones` (None: a VecEnv reset came first). A copy: the frame stack reuses its buffer."""
        if dones is None:
            return self.reset(obs).copy()
        with warnings.catch_warnings():  # recorded rows carry no terminal observation, and need none
            warnings.filterwarnings("ignore", message="VecFrameStack wrapping a VecEnv without terminal")
            return self.step(obs, dones, [{} for _ in range(self.num_envs)])[0].copy()

    def restart(self) -> None:
        """Forget the wrappers' state (frame stacks): a replay of recorded observations starts here."""
        self._build()


class SlotViews:
    """Learner views of env slots driven one step at a time (a final policy evaluated as it was trained): one
    single-env `LearnerView` per slot, restarted at every episode start."""

    def __init__(self, wrappers: Sequence[Any]) -> None:
        self.wrappers = list(wrappers)
        self.views: dict[int, LearnerView] = {}

    def __call__(self, slot: int, space: spaces.Space, obs: np.ndarray, new_episode: bool) -> np.ndarray:
        """The learner's view of slot `slot`'s observation `obs` (its first of an episode if `new_episode`)."""
        view = self.views.get(slot)
        if view is None:
            view = self.views[slot] = LearnerView(self.wrappers, space, 1)
            new_episode = True
        return view.replay_step(np.asarray(obs)[None], None if new_episode else np.zeros(1, bool))[0]


def library_wrappers(key: str) -> list[Any]:
    """The learner wrappers of the built-in library of env key 'library/env_id' (none for other libraries)."""
    from ldm_core.envs.libraries import builtin_libraries

    lib = builtin_libraries().get(key.split("/", 1)[0])
    return list(lib.spec.learnerWrappers) if lib is not None else []


def _spec(wrapper: Any) -> tuple[str, dict[str, Any]]:
    """(name, kwargs) of a wrapper given as a `LearnerWrapper` spec, a dict or a bare name."""
    name: Any  # checked against LEARNER_WRAPPERS below
    if isinstance(wrapper, str):
        name, kwargs = wrapper, {}
    elif isinstance(wrapper, dict):
        name, kwargs = wrapper.get("name"), dict(wrapper.get("kwargs", {}))
    else:
        name, kwargs = wrapper.name, dict(wrapper.kwargs)
    if name not in LEARNER_WRAPPERS:
        raise LearnerWrapperError(f"unknown learner wrapper {name!r}; known: {', '.join(LEARNER_WRAPPERS)}")
    return name, kwargs


class LearnerVecEnv(VecEnvWrapper):
    """The learner's view of a VecEnv (above the recorder): `LearnerView` observations, clipped rewards."""

    def __init__(self, venv: VecEnv, wrappers: Sequence[Any]) -> None:
        self.view = LearnerView(wrappers, venv.observation_space, venv.num_envs)
        super().__init__(venv, observation_space=self.view.space)

    def reset(self) -> np.ndarray:
        """Reset the env, then the view."""
        return self.view.reset(cast(np.ndarray, self.venv.reset()))

    def step_wait(self) -> Any:
        """Step the env; return the view's observations (and terminal observations) and rewards."""
        obs, rewards, dones, infos = self.venv.step_wait()
        obs, infos = self.view.step(cast(np.ndarray, obs), dones, infos)
        if self.view.clip_reward:
            rewards = np.sign(rewards).astype(rewards.dtype)
        return obs, rewards, dones, infos
