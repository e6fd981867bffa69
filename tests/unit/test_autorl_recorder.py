"""The transition recorder on real Gymnasium envs: counts, obs alignment across autoreset, flags, returns."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from ldm_core.autorl.recorder import TransitionRecorder, flatten_action_batch, flatten_obs_batch
from ldm_core.autorl.relabel import reference_of
from ldm_core.envs.spaces import flatten_action, flatten_obs


def cartpole(n, max_steps=25, seed=0):
    return make_vec_env("CartPole-v1", n_envs=n, seed=seed, env_kwargs={"max_episode_steps": max_steps})


def drive(recorder, steps, seed=0):
    """Random actions through the recorder; returns what the caller saw at each step."""
    rng = np.random.default_rng(seed)
    seen = [recorder.reset()]
    log = []
    for _ in range(steps):
        actions = rng.integers(0, 2, size=recorder.num_envs)
        recorder.step_async(actions)
        obs, rewards, dones, infos = recorder.step_wait()
        log.append((actions, rewards.copy(), dones.copy(), infos))
        seen.append(obs.copy())
    return seen, log


def collect(recorder, reference=None):
    streams = {}
    for i, part in recorder.streams(reference):
        streams.setdefault(i, []).append(part)
    return {
        i: {
            f: np.concatenate([getattr(p, f) for p in parts])
            for f in ("obs", "action", "ref_action", "reward", "terminated", "truncated", "episode")
        }
        for i, parts in streams.items()
    }


@pytest.mark.parametrize("chunk_steps,spill_bytes", [(1024, 1 << 30), (7, 1 << 30), (7, 0)])
def test_every_transition_recorded_in_order(chunk_steps, spill_bytes):
    n, steps = 3, 100
    rec = TransitionRecorder(cartpole(n), chunk_steps=chunk_steps, spill_bytes=spill_bytes)
    seen, log = drive(rec, steps)
    assert rec.transitions == n * steps
    streams = collect(rec)
    assert sorted(streams) == list(range(n))
    n_trunc = n_term = 0
    for i, s in streams.items():
        assert len(s["obs"]) == steps
        episode = 0
        for t in range(steps):
            actions, rewards, dones, infos = log[t]
            # obs recorded at t = what the agent saw before step t (after a done: the reset obs)
            np.testing.assert_array_equal(s["obs"][t], seen[t][i])
            assert s["action"][t] == actions[i] and s["reward"][t] == rewards[i]
            assert s["episode"][t] == episode
            trunc = bool(dones[i] and infos[i].get("TimeLimit.truncated", False))
            assert s["truncated"][t] == trunc and s["terminated"][t] == (bool(dones[i]) and not trunc)
            if dones[i]:
                terminal = infos[i]["terminal_observation"]
                if t + 1 < steps:  # never the terminal obs: the next recorded obs is the reset one
                    assert not np.array_equal(s["obs"][t + 1], terminal)
                    np.testing.assert_array_equal(s["obs"][t + 1], seen[t + 1][i])
                episode += 1
                n_trunc += trunc
                n_term += not trunc
        # the stream's episodes: lengths of truncated ones are exactly the time limit
        ends = np.flatnonzero(s["terminated"] | s["truncated"])
        starts = np.concatenate([[0], ends[:-1] + 1])
        assert all(e - b + 1 == 25 for b, e in zip(starts, ends) if s["truncated"][e])
    assert n_trunc > 0 and n_term > 0, "the test must cover both kinds of episode end"
    rec.close()


def test_episode_returns_match_recorded_rewards():
    rec = TransitionRecorder(cartpole(2), chunk_steps=16)
    drive(rec, 120)
    streams = collect(rec)
    expected = []
    for i, s in streams.items():
        ends = np.flatnonzero(s["terminated"] | s["truncated"])
        start = 0
        for e in ends:
            expected.append((e, i, float(s["reward"][start : e + 1].sum())))
            start = e + 1
    expected.sort()
    assert [r for _, _, r in expected] == pytest.approx(rec.episode_returns)
    assert [i for _, i, _ in expected] == rec.episode_envs
    rec.close()


def test_reset_mid_episode_cuts_episodes_as_truncated():
    rec = TransitionRecorder(cartpole(2, max_steps=500), chunk_steps=4)
    drive(rec, 5)
    returns_before = list(rec.episode_returns)
    seen, _ = drive(rec, 3)  # drive() calls reset() first: both running episodes are cut
    s = collect(rec)
    for i in range(2):
        assert s[i]["truncated"][4] and s[i]["episode"][5] == s[i]["episode"][4] + 1
        np.testing.assert_array_equal(s[i]["obs"][5], seen[0][i])
    assert rec.episode_returns == returns_before  # a cut episode has no return
    rec.close()


def test_keep_false_records_returns_only():
    rec = TransitionRecorder(cartpole(2), keep=False)
    drive(rec, 60)
    assert rec.transitions == 120 and rec.episode_returns
    with pytest.raises(RuntimeError):
        next(rec.streams())
    rec.close()


def test_box_actions_are_what_the_env_received():
    """PPO's Gaussian samples exceed Pendulum's bounds; the env (and the recorder) get the clipped action."""
    venv = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    rec = TransitionRecorder(venv, chunk_steps=32)
    model = PPO("MlpPolicy", rec, n_steps=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    s = collect(rec)
    acts = np.concatenate([s[i]["action"] for i in s])
    assert acts.shape[1] == 1 and np.all(np.abs(acts) <= 2.0) and np.any(np.abs(acts) == 2.0)
    rec.close()


def test_relabel_equals_final_policy_predictions():
    rec = TransitionRecorder(cartpole(4), chunk_steps=50)
    model = PPO("MlpPolicy", rec, n_steps=64, n_epochs=2, seed=1, device="cpu")
    model.learn(512)
    s = collect(rec, reference_of(model, batch=37))
    for i in s:
        expected, _ = model.predict(s[i]["obs"], deterministic=True)
        np.testing.assert_array_equal(s[i]["ref_action"][:, 0], expected)
    assert any((s[i]["ref_action"] != s[i]["action"]).any() for i in s)  # behaviour actions are exploratory
    rec.close()


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Box(-1, 1, (2, 3)),
        gym.spaces.Discrete(4, start=2),
        gym.spaces.MultiDiscrete([3, 2]),
        gym.spaces.Dict({"a": gym.spaces.Box(0, 1, (2,)), "b": gym.spaces.Discrete(3)}),
    ],
)
def test_batch_flattening_follows_the_shared_rule(space):
    from stable_baselines3.common.vec_env.util import dict_to_obs, obs_space_info

    space.seed(0)
    rows = [space.sample() for _ in range(5)]
    keys, _, _ = obs_space_info(space)
    batch = dict_to_obs(space, {k: np.stack([r if k is None else r[k] for r in rows]) for k in keys})
    vec, image = flatten_obs_batch(space, batch, 5)
    assert image is None
    np.testing.assert_array_equal(vec, np.stack([flatten_obs(space, r)[0] for r in rows]))
    if not isinstance(space, gym.spaces.Dict):
        acts = flatten_action_batch(space, batch, 5)
        np.testing.assert_array_equal(acts, np.stack([flatten_action(space, r) for r in rows]))


def test_image_observations_relabelled_on_raw_frames_stored_64x64():
    """Atari frames (210x160x3): SB3's CnnPolicy relabels the original frames; shards get 64x64x3."""
    import ale_py

    from ldm_core.envs.spaces import resize_image

    gym.register_envs(ale_py)
    venv = make_vec_env("ALE/Pong-v5", n_envs=2, seed=0, env_kwargs={"frameskip": 4})
    rec = TransitionRecorder(venv, chunk_steps=8)
    model = PPO("CnnPolicy", rec, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu")
    frames = [rec.reset()]
    for _ in range(20):
        action, _ = model.predict(frames[-1])
        rec.step_async(action)
        frames.append(rec.step_wait()[0])
    s = {}
    for i, part in rec.streams(reference_of(model, batch=9)):
        s.setdefault(i, []).append(part)
    for i, parts in s.items():
        images = np.concatenate([p.image for p in parts])
        refs = np.concatenate([p.ref_action for p in parts])[:, 0]
        assert images.shape == (20, 64, 64, 3) and images.dtype == np.uint8
        raw = np.stack([f[i] for f in frames[:20]])
        np.testing.assert_array_equal(images, np.stack([resize_image(f) for f in raw]))
        np.testing.assert_array_equal(refs, model.predict(raw, deterministic=True)[0])
        assert np.concatenate([p.obs for p in parts]).shape == (20, 0)
    rec.close()
