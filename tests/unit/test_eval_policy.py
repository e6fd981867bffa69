"""Deployment: the KV-cached Policy equals full forwards over its context (across slides), on mixed envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_model_rollouts import ENVS, Rollout, make_batch, rollout

from ldm_core.evaluate.policy import Policy
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset

CONTEXT, SLIDE = 10, 3


def _window_starts(steps: int) -> list[int]:
    """Start (stream index) of the context window at each step, by the Policy's documented slide rule."""
    starts, start, length = [], 0, 0
    for _ in range(steps):
        if length == CONTEXT:
            start, length = start + SLIDE, length - SLIDE
        length += 1
        starts.append(start)
    return starts


def _replay(policy: Policy, rollouts: list[Rollout], steps: int, skip: set[tuple[int, int]] = frozenset()):
    """Feed the recorded streams to the policy; yield (step, logits of the envs that acted, their rows)."""
    n = len(rollouts)
    cursor = [0] * n
    for _ in range(steps):
        rows = [i for i in range(n) if (i, cursor[i]) not in skip]
        obs = [r.obs[cursor[i]] if i in rows else None for i, r in enumerate(rollouts)]
        prev = [r.action[cursor[i] - 1] if cursor[i] else None for i, r in enumerate(rollouts)]
        reward = [r.reward[cursor[i] - 1] if cursor[i] else 0.0 for i, r in enumerate(rollouts)]
        term = [r.terminated[cursor[i] - 1] if cursor[i] else False for i, r in enumerate(rollouts)]
        trunc = [r.truncated[cursor[i] - 1] if cursor[i] else False for i, r in enumerate(rollouts)]
        actions = policy.act(obs, prev, reward, term, trunc)
        for i in range(n):
            if i in rows:
                assert rollouts[i].act_space.contains(actions[i]), (rollouts[i].name, actions[i])
            else:
                assert actions[i] is None
        yield [cursor[i] for i in rows], policy.last_logits, rows
        for i in rows:
            cursor[i] += 1


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = LDM(get_preset("tiny", context=CONTEXT)).eval()
    steps = 3 * CONTEXT + 2
    rollouts = [rollout(name, steps, seed=i, eps=0.5) for i, name in enumerate(ENVS)]
    return model, rollouts, steps


def test_kv_cache_equals_full_forward_across_slides(setup) -> None:
    model, rollouts, steps = setup
    policy = Policy(model, slide=SLIDE)
    policy.reset([(r.obs_space, r.act_space) for r in rollouts])
    starts = _window_starts(steps)
    worst = 0.0
    for cursors, logits, rows in _replay(policy, rollouts, steps):
        step = cursors[0]
        with torch.no_grad():
            full = model.logits(model(make_batch(rollouts, starts[step], step + 1))[:, -1])
        worst = max(worst, float((full[rows, : logits.shape[1]] - logits).abs().max()))
    assert worst < 1e-4, worst
    assert starts[-1] > 2 * SLIDE  # the test went through several slides


def test_envs_step_independently(setup) -> None:
    """Skipping envs (obs None) changes nothing for the others, and each env's result is its own stream's."""
    model, rollouts, steps = setup
    solo = {}
    for i, r in enumerate(rollouts):
        policy = Policy(model, slide=SLIDE)
        policy.reset([(r.obs_space, r.act_space)])
        solo[i] = [lg[0] for _, lg, _ in _replay(policy, [r], 14)]
    policy = Policy(model, slide=SLIDE)
    policy.reset([(r.obs_space, r.act_space) for r in rollouts])
    skip = {(i, c) for i in range(len(rollouts)) for c in range(14) if (i + c) % 3 == 0}
    seen = {i: [] for i in solo}
    for cursors, logits, rows in _replay(policy, rollouts, 20, skip):
        for c, lg, i in zip(cursors, logits, rows):
            if c < 14:
                seen[i].append((c, lg))
    for i, items in seen.items():
        dims = policy.act_dims[i]
        for c, lg in items:
            torch.testing.assert_close(lg[:dims], solo[i][c][:dims], atol=1e-4, rtol=0)


def test_reset_env_empties_one_context(setup) -> None:
    model, rollouts, _ = setup
    policy = Policy(model, slide=SLIDE)
    policy.reset([(r.obs_space, r.act_space) for r in rollouts[:2]])
    list(_replay(policy, rollouts[:2], 4))
    policy.reset_env(1)
    obs = [rollouts[0].obs[4], rollouts[1].obs[0]]
    policy.act(
        obs,
        [rollouts[0].action[3], None],
        [rollouts[0].reward[3], 0.0],
        [rollouts[0].terminated[3], False],
        [rollouts[0].truncated[3], False],
    )
    with torch.no_grad():
        fresh = model.logits(model(make_batch([rollouts[1]], 0, 1))[:, -1])
    width = policy.last_logits.shape[1]
    torch.testing.assert_close(policy.last_logits[1:], fresh[:, :width], atol=1e-4, rtol=0)
    assert policy.length.tolist() == [5, 1]
    # first=True does the same for env 0, and ignores the previous-step values passed with it
    policy.act(
        [rollouts[0].obs[0], rollouts[1].obs[1]],
        [rollouts[0].action[3], rollouts[1].action[0]],
        [9.0, rollouts[1].reward[0]],
        [True, rollouts[1].terminated[0]],
        [False, rollouts[1].truncated[0]],
        first=[True, False],
    )
    with torch.no_grad():
        fresh = model.logits(model(make_batch([rollouts[0]], 0, 1))[:, -1])
    torch.testing.assert_close(policy.last_logits[:1, :1], fresh[:, :1], atol=1e-4, rtol=0)
    assert policy.length.tolist() == [1, 2]


def test_continuous_actions_decode_inside_the_box() -> None:
    torch.manual_seed(0)
    model = LDM(get_preset("tiny"))
    with torch.no_grad():  # push the argmax to the outermost bins
        model.decoder.weight.view(28, 1024, -1)[0, -1] = 50.0 * model.decoder.weight.view(28, 1024, -1)[0, -1]
    env = gym.make("Pendulum-v1")
    policy = Policy(model)
    policy.reset([(env.observation_space, env.action_space)])
    o, _ = env.reset(seed=0)
    a, r, term, trunc = None, 0.0, False, False
    for _ in range(20):
        (a,) = policy.act([o], [a], [r], [term], [trunc])
        assert env.action_space.contains(a) and a.dtype == np.float32
        o, r, term, trunc, _ = env.step(a)


def test_mu_law_mask_keeps_the_argmax_inside_the_box_and_unbounded_actions_work() -> None:
    """Out-of-Box bins dominate the logits: the masked argmax still picks a bin inside the Box; an unbounded
    Box dim may use every bin."""
    from ldm_core.model import tokenizer as tok

    torch.manual_seed(0)
    model = LDM(get_preset("tiny"))
    with torch.no_grad():  # the last bin (value ≈ +M, far outside [-2, 2]) wins every unmasked argmax
        model.decoder.weight.view(28, 1024, -1)[:2, -1] *= 500.0
    boxed = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    free = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    obs = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    policy = Policy(model)
    policy.reset([(obs, boxed), (obs, free)])
    a, b = policy.act([np.zeros(3, np.float32)] * 2, None, [0.0, 0.0], [False, False], [False, False])
    cfg = model.cfg.tokenizer
    first, last = (int(c) for c in tok.action_class_range(torch.tensor([-2.0]), torch.tensor([2.0]), cfg))
    logits = policy.last_logits
    assert int(logits[0, 0].argmax()) == int(logits[1, 0].argmax()) == cfg.n_bins - 1  # unmasked: the edge bin
    best = first + int(logits[0, 0, first : last + 1].argmax())  # the best bin inside the Box
    assert boxed.contains(a)
    value = tok.decode_action(torch.tensor(best), torch.tensor(-2.0), torch.tensor(2.0), cfg)
    assert float(a[0]) == pytest.approx(float(value), abs=1e-5)
    assert float(b[0]) > 200.0  # unbounded: the edge bin's value (≈ M)


def test_act_validates_its_inputs(setup) -> None:
    model, rollouts, _ = setup
    policy = Policy(model)
    policy.reset([(rollouts[0].obs_space, rollouts[0].act_space)])
    with pytest.raises(ValueError, match="1 envs"):
        policy.act([None, None], None, [0.0, 0.0], [False] * 2, [False] * 2)
    policy.act([rollouts[0].obs[0]], None, [0.0], [False], [False])
    with pytest.raises(ValueError, match="prev_action is required"):
        policy.act([rollouts[0].obs[1]], [None], [0.0], [False], [False])
