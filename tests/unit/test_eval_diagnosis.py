"""Diagnosis beside the score: the teacher's return under the protocol and the model's agreement with it, with a
real tiny LDM and a real SB3 policy as the teacher, through the Environments API."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from helpers.manifests import run_manifest

from ldm_core.autorl.teacher import TeacherPolicy
from ldm_core.data.schema import FinalPolicyEval, RunManifest, RunStats
from ldm_core.envs.wire import space_to_json
from ldm_core.evaluate.diagnosis import (
    ShadowPolicy,
    TeacherRun,
    action_shape_stats,
    actions_agree,
    evaluate_with_teachers,
    hint,
)
from ldm_core.evaluate.policy import Policy
from ldm_core.evaluate.result import Diagnosis, EnvResult
from ldm_core.evaluate.rollout import run_rollouts
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset

KEY = "classic-control/CartPole-v1"
ENVS = [("classic-control", "CartPole-v1")]


@pytest.fixture(autouse=True)
def _inprocess_envs(monkeypatch):
    monkeypatch.setenv("LDM_ENV_ISOLATION", "inprocess")


@pytest.fixture(scope="module")
def teacher():
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", gym.make("CartPole-v1"), seed=0, device="cpu").policy  # a real, untrained SB3 policy


def _manifest(final: FinalPolicyEval | None = None) -> RunManifest:
    return run_manifest(
        "r",
        RunStats(episodes=10, first10_mean=20.0, last10_mean=200.0),
        library="classic-control",
        env_id="CartPole-v1",
        budget=1,
        action_space=space_to_json(spaces.Discrete(2)),
        obs_layout={},
        action_layout={},
        transitions=0,
        final_policy=final,
    )


def test_agreement_and_action_shape_stats():
    box = spaces.Box(-2.0, 2.0, (2,), np.float32)
    assert actions_agree(box, np.array([1.0, -1.0]), np.array([1.15, -1.0]))  # within 5% of the range 4
    assert not actions_agree(box, np.array([1.0, -1.0]), np.array([1.3, -1.0]))
    disc = spaces.Discrete(3)
    assert actions_agree(disc, np.array([2.0]), np.array([2.0])) and not actions_agree(
        disc, np.array([1.0]), np.array([2.0])
    )
    edge, top = action_shape_stats(box, [np.array([2.0, 0.0]), np.array([-1.99, 1.0])])
    assert edge == pytest.approx(0.5) and top is None
    edge, top = action_shape_stats(disc, [np.array([1.0])] * 3 + [np.array([0.0])])
    assert edge is None and top == pytest.approx(0.75)
    assert "teacher" in hint(50.0, 200.0, 20.0, 0.99, 0.99, 0.5, None)
    assert "compounding" in hint(210.0, 200.0, 20.0, 0.95, 0.5, 0.5, None)
    assert "degenerate" in hint(None, 200.0, 20.0, None, None, 0.99, None)


def test_shadow_of_itself_agrees_everywhere(teacher):
    shadow = ShadowPolicy(TeacherPolicy({KEY: teacher}), TeacherPolicy({KEY: teacher}), model_drives=False)
    (res,) = run_rollouts(shadow, ENVS, 2, 2, 0, 40, on_slots=shadow.bind)
    tally = shadow.tallies[KEY]
    assert tally.steps == sum(sum(ro) for ro in res.lengths) and tally.agreement == 1.0


def test_evaluate_with_teachers_diagnoses_both_passes(teacher):
    torch.manual_seed(0)
    policy = Policy(LDM(get_preset("tiny", context=64)))
    returns, diag = evaluate_with_teachers(policy, ENVS, {KEY: TeacherRun(_manifest(), teacher)}, 2, 2, 0, 40)
    (res,) = returns
    d = diag[KEY]
    assert d.steps_model_states == sum(sum(ro) for ro in res.lengths)  # every state the model visited
    assert d.teacher_source == "re-run under this protocol" and len(d.teacher_returns) == 2
    assert d.steps_teacher_states == sum(len(ro) and sum(ro) for ro in d.teacher_returns)  # CartPole: 1 per step
    assert 0.0 <= d.agreement_model_states <= 1.0 and 0.0 <= d.agreement_teacher_states <= 1.0
    assert 0.5 <= d.model_top_class_fraction <= 1.0 and d.model_edge_fraction is None
    # the model's returns are those of the plain protocol: the shadowing teacher does not act
    torch.manual_seed(0)
    (plain,) = run_rollouts(Policy(LDM(get_preset("tiny", context=64))), ENVS, 2, 2, 0, 40)
    assert plain.returns == res.returns
    # the same protocol as the run's stored teacher evaluation: that one is used
    stored = FinalPolicyEval(rollouts=2, episodes=2, seed=0, max_steps=40, returns=[[7.0, 9.0], [8.0, 8.0]], mean=8.0)
    _, diag = evaluate_with_teachers(policy, ENVS, {KEY: TeacherRun(_manifest(stored), teacher)}, 2, 2, 0, 40)
    assert diag[KEY].teacher_source == "run manifest" and diag[KEY].teacher_return == 8.0


def test_teacher_normalised_score():
    e = EnvResult(
        library="l",
        env_id="e",
        episode_returns=[[150.0, 250.0]],
        poor=0.0,
        reference=100.0,
        diagnosis=Diagnosis(teacher_return=400.0),
    )
    assert e.score == pytest.approx(2.0) and e.teacher_score == pytest.approx(0.5)
    assert EnvResult(library="l", env_id="e", episode_returns=[[1.0]], poor=0.0, reference=1.0).teacher_score is None


@pytest.mark.parametrize("teacher", [-309.3, -179.8])
def test_no_teacher_normalised_score_when_the_teacher_is_no_better_than_poor(teacher: float):
    # Acrobot's dropped A2C run (docs/curation.md): poor -179.8, teacher -309.3; a model at -396 would "score" 167%
    e = EnvResult(
        library="l",
        env_id="e",
        episode_returns=[[-396.3]],
        poor=-179.8,
        reference=-135.2,
        diagnosis=Diagnosis(teacher_return=teacher),
    )
    assert e.score is not None and e.score < 0 and e.teacher_score is None
