"""The evaluation protocol with the real Policy (a tiny untrained LDM) through the Environments API."""

from __future__ import annotations

import pytest
import torch

from ldm_core.evaluate.policy import Policy
from ldm_core.evaluate.rollout import run_rollouts
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset

ENVS = [("classic-control", "CartPole-v1"), ("classic-control", "Pendulum-v1"), ("toy-text", "FrozenLake-v1")]


@pytest.fixture(autouse=True)
def _inprocess_envs(monkeypatch):
    monkeypatch.setenv("LDM_ENV_ISOLATION", "inprocess")


class RecordingPolicy(Policy):
    """The real Policy, recording what each act() call received and each slot's context length after it."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = []

    def act(self, obs, prev_action, prev_reward, prev_terminated, prev_truncated, first=None):
        before = self.length.clone()
        actions = super().act(obs, prev_action, prev_reward, prev_terminated, prev_truncated, first)
        self.calls.append(
            dict(
                stepped=[o is not None for o in obs],
                before=before,
                after=self.length.clone(),
                term=list(prev_terminated),
                trunc=list(prev_truncated),
                actions=actions,
            )
        )
        return actions


def _policy(context: int = 512) -> RecordingPolicy:
    torch.manual_seed(0)
    return RecordingPolicy(LDM(get_preset("tiny", context=context)))


def test_episode_counts_and_context_across_episodes_reset_between_rollouts():
    policy = _policy()
    res = run_rollouts(policy, ENVS, rollouts=2, episodes=3, seed=5, max_steps=25)
    assert [r.error for r in res] == [None, None, None]
    for r in res:
        assert len(r.returns) == 2 and all(len(ro) == 3 for ro in r.returns)
        assert all(1 <= n <= 25 for ro in r.lengths for n in ro)
    # slots are (env, rollout) in order; each slot's context holds exactly its own rollout's steps:
    # nothing was dropped at its episode boundaries, nothing leaked in from the other rollout of the same env
    final = policy.calls[-1]["after"]
    for k, (r, ro) in enumerate((r, ro) for r in res for ro in range(2)):
        assert int(final[k]) == sum(r.lengths[ro])
    # a slot's context is empty only at its first step, and grows by one per step it is stepped
    for k in range(len(final)):
        stepped = [c for c in policy.calls if c["stepped"][k]]
        assert int(stepped[0]["before"][k]) == 0
        assert all(int(c["after"][k]) == int(c["before"][k]) + 1 for c in stepped)
        assert all(int(c["before"][k]) > 0 for c in stepped[1:])
    # the first token of episode 2 carries the end-of-episode flag of episode 1 (same context)
    cart = [c for c in policy.calls if c["stepped"][0]]
    boundary = cart[res[0].lengths[0][0]]
    assert boundary["term"][0] or boundary["trunc"][0]


def test_deterministic_and_seeded():
    a = run_rollouts(_policy(), ENVS[:2], rollouts=2, episodes=2, seed=11, max_steps=30)
    b = run_rollouts(_policy(), ENVS[:2], rollouts=2, episodes=2, seed=11, max_steps=30)
    assert [r.returns for r in a] == [r.returns for r in b]


def test_masked_argmax_gives_valid_actions_even_when_invalid_classes_dominate():
    policy = _policy()
    with torch.no_grad():  # push every logit beyond the valid classes of a Discrete(2)/Discrete(4) space up
        n_bins = policy.model.cfg.tokenizer.n_bins
        w = policy.model.decoder.weight.view(-1, n_bins, policy.model.cfg.dim)
        w[:, 4:, :] += 5.0
    run_rollouts(policy, ENVS, rollouts=1, episodes=2, seed=3, max_steps=20)
    spaces = [s[1] for s in policy.specs]
    for c in policy.calls:
        for space, stepped, action in zip(spaces, c["stepped"], c["actions"]):
            assert (action is not None) == stepped
            if stepped:
                assert space.contains(action), (space, action)


def test_failing_env_fails_alone():
    res = run_rollouts(
        _policy(), [("classic-control", "NoSuchEnv-v9"), ENVS[0]], rollouts=1, episodes=1, seed=0, max_steps=10
    )
    assert res[0].error and "NoSuchEnv-v9" in res[0].error and res[0].returns == []
    assert res[1].error is None and len(res[1].returns[0]) == 1


def test_the_random_baseline_is_seeded_and_reads_the_registered_threshold():
    """The threshold score's anchors (issue 27 item 4): a uniformly random policy under the protocol, the same
    returns on a re-run, and Gymnasium's registered reward_threshold (CartPole-v1: 475)."""
    from ldm_core.evaluate.job import random_baseline
    from ldm_core.specs.pretrain import EvaluationSpec

    spec = EvaluationSpec(rollouts=2, episodes=3, seed=7)
    envs = [("classic-control", "CartPole-v1"), ("toy-text", "FrozenLake-v1")]
    thresholds, returns = random_baseline(envs, spec)
    assert thresholds["classic-control/CartPole-v1"] == 475.0 and thresholds["toy-text/FrozenLake-v1"] == 0.7
    assert 8.0 <= returns["classic-control/CartPole-v1"] <= 60.0  # random CartPole: ~22 steps
    assert random_baseline(envs, spec)[1] == returns
