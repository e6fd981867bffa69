"""The flattening rule of ldm_core.envs.spaces on real Gymnasium spaces."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from ldm_core.envs.spaces import (
    UnsupportedSpace,
    action_layout,
    flatten_action,
    flatten_obs,
    obs_layout,
    resize_image,
    unflatten_action,
)
from ldm_core.transition import IMAGE_SHAPE


def test_dict_with_image_vector_and_discrete() -> None:
    sp = spaces.Dict(
        {
            "pixels": spaces.Box(0, 255, (96, 80, 3), np.uint8),
            "pos": spaces.Box(-1.0, 1.0, (2,), np.float32),
            "dir": spaces.Discrete(4, start=1),
            "text": spaces.Text(5),
        }
    )
    layout = obs_layout(sp)
    assert layout.image and layout.sizes == [4, 0, 0]
    obs = {
        "pixels": np.full((96, 80, 3), 7, np.uint8),
        "pos": np.array([0.5, -0.5], np.float32),
        "dir": 3,
        "text": "hi",
    }
    vec, img = flatten_obs(sp, obs)
    assert img is not None and img.shape == IMAGE_SHAPE and int(img[0, 0, 0]) == 7
    np.testing.assert_allclose(vec, [2.0, 0.5, -0.5])


@pytest.mark.parametrize(
    "space",
    [
        spaces.Discrete(5, start=-2),
        spaces.MultiDiscrete([3, 4]),
        spaces.MultiBinary(3),
        spaces.Box(-2.0, 2.0, (2,), np.float32),
        spaces.Tuple((spaces.Discrete(2), spaces.Box(0.0, 1.0, (1,), np.float32))),
    ],
)
def test_action_round_trip(space: spaces.Space) -> None:
    space.seed(0)
    for _ in range(20):
        a = space.sample()
        vec = flatten_action(space, a)
        assert len(vec) == action_layout(space).dims
        back = unflatten_action(space, vec)
        assert space.contains(back)
        np.testing.assert_allclose(flatten_action(space, back), vec, rtol=1e-6)


def test_categories_are_zero_based_and_bounds_kept() -> None:
    assert flatten_action(spaces.Discrete(5, start=-2), np.int64(-2))[0] == 0.0
    layout = action_layout(spaces.Box(np.array([-1.0, 0.0]), np.array([1.0, 3.0]), dtype=np.float32))
    assert layout.low == [-1.0, 0.0] and layout.high == [1.0, 3.0]
    assert unflatten_action(spaces.Box(-1.0, 1.0, (1,), np.float32), np.array([5.0]))[0] == 1.0


def test_unsupported_spaces_are_rejected_clearly() -> None:
    with pytest.raises(UnsupportedSpace, match="at most 128"):
        obs_layout(spaces.Box(-1, 1, (129,)))
    with pytest.raises(UnsupportedSpace, match="more than one image"):
        obs_layout(spaces.Tuple((spaces.Box(0, 255, (32, 32, 3), np.uint8),) * 2))


def test_unbounded_box_actions_have_a_layout() -> None:
    layout = action_layout(spaces.Box(np.array([-np.inf, 0.0]), np.array([np.inf, np.inf]), dtype=np.float32))
    assert layout.sizes == [0, 0] and layout.low == [-np.inf, 0.0] and layout.high == [np.inf, np.inf]


def test_resize_grey_and_rgba() -> None:
    assert resize_image(np.zeros((210, 160), np.uint8)).shape == IMAGE_SHAPE
    assert resize_image(np.zeros((40, 40, 4), np.uint8)).shape == IMAGE_SHAPE


def test_minigrid_mission_text_is_dropped() -> None:
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the envs)

    env = gym.make("MiniGrid-Empty-5x5-v0")
    # the mission text is dropped; what is left is the 7x7x3 symbolic grid + direction: too many dims
    with pytest.raises(UnsupportedSpace, match="148 dims"):
        obs_layout(env.observation_space)
    sub = gym.spaces.Dict(
        {"direction": env.observation_space["direction"], "mission": env.observation_space["mission"]}
    )
    obs, _ = env.reset(seed=0)
    assert obs_layout(sub).sizes == [4]
    vec, img = flatten_obs(sub, {"direction": obs["direction"], "mission": obs["mission"]})
    assert vec.tolist() == [float(obs["direction"])] and img is None
