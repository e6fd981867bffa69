"""The candidate pool (paper table C1–C19) and its compatibility table."""

import numpy as np
import pytest
from gymnasium import spaces

from ldm_core.autorl.candidates import CANDIDATES, compatible, get_candidate, incompatibility, policy_class

VEC = spaces.Box(-1, 1, (4,), np.float32)
IMG = spaces.Box(0, 255, (84, 84, 3), np.uint8)
SMALL_IMG = spaces.Box(0, 255, (20, 20, 3), np.uint8)
DICT = spaces.Dict({"pos": spaces.Box(-1, 1, (2,)), "goal": spaces.Discrete(3)})
BOX_ACT = spaces.Box(-2, 2, (2,), np.float32)
DISC = spaces.Discrete(3)
MDISC = spaces.MultiDiscrete([3, 2])
MBIN = spaces.MultiBinary(3)

ON_POLICY = {"C1", "C2", "C8", "C9", "C10", "C17", "C18", "C19"}
OFF_POLICY_BOX = {"C4", "C5", "C6", "C12", "C13", "C14", "C15", "C16"}


def ids(obs, act):
    return {c.id for c in compatible(obs, act)}


def test_pool_is_the_paper_table():
    assert list(CANDIDATES) == [f"C{i}" for i in range(1, 20)]
    algos = [c.algorithm for c in CANDIDATES.values()]
    assert algos == [
        "A2C",
        "A2C",
        "ARS",
        "DDPG",
        "DDPG",
        "DDPG",
        "DQN",
        "PPO",
        "PPO",
        "PPO",
        "QR-DQN",
        "SAC",
        "SAC",
        "TD3",
        "TD3",
        "TQC",
        "TRPO",
        "TRPO",
        "TRPO",
    ]
    assert get_candidate("C6").kwargs == {
        "learning_starts": 2000,
        "batch_size": 64,
        "train_freq": 50,
        "gradient_steps": -1,
        "learning_rate": 1e-4,
        "tau": 0.01,
    }
    assert get_candidate("C19").kwargs == {
        "n_steps": 1024,
        "target_kl": 0.001,
        "cg_max_steps": 10,
        "gae_lambda": 1.0,
        "cg_damping": 0.01,
        "learning_rate": 3e-4,
        "n_critic_updates": 3,
    }
    assert get_candidate("C9").kwargs["n_steps"] == 4000 and get_candidate("C13").kwargs["learning_rate"] == 1e-3
    for cid in ("C1", "C3", "C4", "C7", "C8", "C11", "C12", "C14", "C16", "C17"):
        assert get_candidate(cid).kwargs == {}


@pytest.mark.parametrize("cid", list(CANDIDATES))
def test_kwargs_are_accepted_by_the_algorithm(cid):
    import inspect

    c = get_candidate(cid)
    params = inspect.signature(c.algorithm_class()).parameters
    assert set(c.kwargs) <= set(params), f"{cid}: {set(c.kwargs) - set(params)}"


@pytest.mark.parametrize(
    "obs,act,expected",
    [
        (VEC, DISC, ON_POLICY | {"C3", "C7", "C11"}),
        (VEC, BOX_ACT, ON_POLICY | OFF_POLICY_BOX | {"C3"}),
        (VEC, MDISC, ON_POLICY),
        (VEC, MBIN, ON_POLICY),
        (IMG, DISC, ON_POLICY | {"C7", "C11"}),
        (IMG, BOX_ACT, ON_POLICY | OFF_POLICY_BOX),
        (DICT, DISC, ON_POLICY | {"C7", "C11"}),
        (spaces.Discrete(5), DISC, ON_POLICY | {"C3", "C7", "C11"}),
        (spaces.Tuple((VEC, VEC)), DISC, set()),
        (spaces.Box(-1, 1, (200,)), DISC, set()),  # too many dims for the model's layout
        (VEC, spaces.Box(-np.inf, np.inf, (2,)), set()),  # unbounded continuous actions
    ],
)
def test_compatibility_table(obs, act, expected):
    assert ids(obs, act) == expected


def test_incompatibility_reasons_name_the_problem():
    assert "Discrete" in incompatibility(get_candidate("C7"), VEC, BOX_ACT)
    assert "Box" in incompatibility(get_candidate("C12"), VEC, DISC)
    assert "image" in incompatibility(get_candidate("C3"), IMG, DISC)
    assert incompatibility(get_candidate("C8"), VEC, DISC) is None
    with pytest.raises(KeyError, match="C20"):
        get_candidate("C20")


@pytest.mark.parametrize(
    "obs,policy",
    [
        (VEC, "MlpPolicy"),
        (IMG, "CnnPolicy"),
        (SMALL_IMG, "MlpPolicy"),
        (DICT, "MultiInputPolicy"),
        (spaces.Discrete(4), "MlpPolicy"),
    ],
)
def test_policy_class(obs, policy):
    assert policy_class(obs) == policy
