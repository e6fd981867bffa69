"""Learner-side wrappers: the learner sees 84×84 grey stacked frames and clipped rewards, the recorder records
the env's own frames and rewards, and relabelling queries the policy on exactly the view the learner saw."""

from __future__ import annotations

import ale_py
import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnvWrapper

from ldm_core.autorl.learner import LearnerVecEnv, LearnerView, LearnerWrapperError
from ldm_core.autorl.recorder import TransitionRecorder
from ldm_core.envs.libraries import get_library

gym.register_envs(ale_py)
ATARI = get_library("atari").spec.learnerWrappers


class _Seen(VecEnvWrapper):
    """Above the learner view: keeps every observation the learner was given, in order."""

    def __init__(self, venv) -> None:
        super().__init__(venv)
        self.seen: list[np.ndarray] = []

    def reset(self):
        obs = self.venv.reset()
        self.seen.append(obs.copy())
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.seen.append(obs.copy())
        self.rewards = rewards
        return obs, rewards, dones, infos


def _pong(n: int = 2):
    # short episodes so that the frame stack restarts inside the run (max_episode_steps)
    return make_vec_env("ALE/Pong-v5", n_envs=n, seed=0, env_kwargs={"max_episode_steps": 25})


def test_atari_catalog_declares_sb3_preprocessing() -> None:
    assert [(w.name, w.kwargs) for w in ATARI] == [
        ("warp-frame", {"size": 84, "grey": True}),
        ("frame-stack", {"n": 4}),
        ("clip-reward", {}),
    ]


def test_learner_sees_the_wrapped_view_while_the_recorder_keeps_raw_frames_and_true_rewards() -> None:
    raw = _pong()
    recorder = TransitionRecorder(raw, learner_wrappers=ATARI)
    learner = _Seen(LearnerVecEnv(recorder, ATARI))
    assert learner.observation_space.shape == (84, 84, 4) and learner.observation_space.dtype == np.uint8
    assert recorder.observation_space.shape == (210, 160, 3)
    learner.reset()
    rng = np.random.default_rng(0)
    for _ in range(60):  # crosses two episode ends (25 steps each)
        learner.step_async(rng.integers(0, 6, size=2))
        learner.step_wait()
    for _, arrays in recorder.streams():
        assert arrays.image.shape[1:] == (64, 64, 3)  # what the model is trained on: the raw frame, resized
    seen_by_reference: list[np.ndarray] = []

    def reference(obs: np.ndarray) -> np.ndarray:
        seen_by_reference.append(obs)
        return np.zeros(len(obs), np.int64)

    list(recorder.streams(reference))
    replayed = np.concatenate(seen_by_reference)
    live = np.stack(learner.seen[:-1]).reshape(-1, 84, 84, 4)  # the obs before each recorded step, (t, env) order
    assert replayed.shape == live.shape == (60 * 2, 84, 84, 4)
    np.testing.assert_array_equal(replayed, live)
    # the stack really restarted at the episode ends: the step after an end holds one frame, three zero planes
    assert (live[2 * 25][..., :3] == 0).all() and live[2 * 25][..., 3].any()
    recorder.close()


def test_clipped_rewards_reach_the_learner_only() -> None:
    scaled = make_vec_env(
        "CartPole-v1", n_envs=2, seed=0, wrapper_class=lambda e: gym.wrappers.TransformReward(e, lambda r: 5.0 * r)
    )
    recorder = TransitionRecorder(scaled)
    learner = LearnerVecEnv(recorder, ["clip-reward"])
    learner.reset()
    for _ in range(30):
        learner.step_async(np.ones(2, np.int64))
        _, rewards, _, _ = learner.step_wait()
        assert (rewards == 1.0).all()
    recorded = np.concatenate([a.reward for _, a in recorder.streams()])
    assert (recorded == 5.0).all() and recorder.episode_returns and all(r % 5 == 0 for r in recorder.episode_returns)
    recorder.close()


def test_view_spaces_and_bad_wrappers() -> None:
    space = gym.spaces.Box(0, 255, (210, 160, 3), np.uint8)
    view = LearnerView([{"name": "warp-frame", "kwargs": {"size": 42, "grey": False}}, "frame-stack"], space, 3)
    assert view.space.shape == (42, 42, 12)
    obs = view.reset(np.zeros((3, 210, 160, 3), np.uint8))
    assert obs.shape == (3, 42, 42, 12)
    with pytest.raises(LearnerWrapperError, match="unknown learner wrapper 'blur'"):
        LearnerView(["blur"], space, 1)
    with pytest.raises(LearnerWrapperError, match="image observation"):
        LearnerView(["frame-stack"], gym.spaces.Box(-1, 1, (4,)), 1)
    with pytest.raises(LearnerWrapperError, match="warp-frame"):
        LearnerView([{"name": "warp-frame", "kwargs": {"sise": 84}}], space, 1)


def test_slot_views_restart_at_episode_starts() -> None:
    from ldm_core.autorl.learner import SlotViews

    space = gym.spaces.Box(0, 255, (210, 160, 3), np.uint8)
    views = SlotViews(ATARI)
    frame = np.full((210, 160, 3), 200, np.uint8)
    first = views(0, space, frame, new_episode=True)
    assert first.shape == (84, 84, 4) and not first[..., :3].any() and first[..., 3].all()
    second = views(0, space, frame, new_episode=False)
    assert second[..., 2:].all() and not second[..., :2].any()
    assert not views(0, space, frame, new_episode=True)[..., :3].any()  # a new episode empties the stack
    assert not views(1, space, frame, new_episode=False)[..., :3].any()  # a slot's first call starts it


@pytest.mark.slow
def test_trial_trains_on_the_view_and_relabels_on_it() -> None:
    """The real trial path on ALE: SB3 trains on 84×84×4, the shards get 64×64×3 frames and valid relabels."""
    from ldm_core.autorl.relabel import reference_of
    from ldm_core.autorl.trial import train

    model, recorder = train("atari", "ALE/Pong-v5", "C1", 0, 40, 2, keep=True)
    try:
        assert model.observation_space.shape in ((84, 84, 4), (4, 84, 84))  # SB3 may transpose channels first
        streams = list(recorder.streams(reference_of(model)))
        assert streams and all(a.image.shape[1:] == (64, 64, 3) for _, a in streams)
        refs = np.concatenate([a.ref_action for _, a in streams])
        assert ((refs >= 0) & (refs < 6)).all()
    finally:
        recorder.close()
