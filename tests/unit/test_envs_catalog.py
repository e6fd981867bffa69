"""The built-in library catalog and library lookup; the legacy (gym 0.21) adapter of the server."""

from __future__ import annotations

import numpy as np
import pytest

from ldm_core.envs import server
from ldm_core.envs.launch import enumerate_envs, resolve_isolation
from ldm_core.envs.libraries import get_library, list_libraries
from ldm_core.specs import EnvLibrary, SpecError

BUILTIN = ["atari", "box2d", "classic-control", "highway", "legacy-gym26", "minigrid", "mujoco", "toy-text"]


def test_builtin_catalog_has_every_library():
    assert list_libraries() == BUILTIN
    for name in BUILTIN:
        lib = get_library(name)
        assert isinstance(lib, EnvLibrary) and lib.metadata.name == name


def test_library_from_a_yaml_path_and_unknown_names(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(
        "apiVersion: ldm.dev/v1alpha1\nkind: EnvLibrary\nmetadata: {name: mine}\n"
        "spec: {envPrefix: 'Cart', isolation: inprocess}\n"
    )
    lib = get_library(str(path))
    assert lib.metadata.name == "mine" and get_library(lib) is lib
    assert enumerate_envs(lib) == ["CartPole-v0", "CartPole-v1"]
    with pytest.raises(SpecError, match="unknown env library 'nope'"):
        get_library("nope")


def test_enumeration_by_regex_exclude_and_cap():
    ids = enumerate_envs("mujoco", isolation="inprocess")
    assert "Hopper-v5" in ids and "Humanoid-v5" not in ids and all(i.endswith("-v5") for i in ids)
    assert enumerate_envs("mujoco", max_envs=2, isolation="inprocess") == ids[:2]


def test_isolation_resolution(monkeypatch):
    lib = get_library("classic-control")
    assert resolve_isolation(lib, None) == "subprocess"
    monkeypatch.setenv("LDM_ENV_ISOLATION", "inprocess")
    assert resolve_isolation(lib, None) == "inprocess"
    assert resolve_isolation(lib, "venv") == "venv"
    with pytest.raises(ValueError, match="isolation must be one of"):
        resolve_isolation(lib, "docker")


class Gym21Env:
    """The gym 0.21 calling convention: seed(), reset() -> obs, step() -> (obs, reward, done, info)."""

    def __init__(self):
        self.seeded, self.t = None, 0

    def seed(self, seed):
        self.seeded = seed

    def reset(self):
        self.t = 0
        return np.zeros(1)

    def step(self, action):
        self.t += 1
        done = self.t >= 3
        info = {"TimeLimit.truncated": True} if done and action == 1 else {}
        return np.full(1, self.t), 1.0, done, info


@pytest.mark.parametrize("action,terminated,truncated", [(0, True, False), (1, False, True)])
def test_gym21_adapter_splits_done_into_terminated_and_truncated(action, terminated, truncated):
    sub = server.SubEnv(Gym21Env(), "gym21")
    obs, info = sub.reset(seed=5)
    assert sub.env.seeded == 5 and info == {} and obs.shape == (1,)
    for _ in range(3):
        out = sub.step(action)
    assert out[2:4] == (terminated, truncated) and "TimeLimit.truncated" not in out[4]
