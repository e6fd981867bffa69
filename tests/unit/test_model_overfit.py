"""A tiny LDM memorises a small dataset of mixed real envs, and the deployed Policy replays the reference actions."""

from __future__ import annotations

import numpy as np
import torch
from test_model_rollouts import make_batch, rollout

from ldm_core.envs.spaces import flatten_action
from ldm_core.evaluate.policy import Policy
from ldm_core.model import tokenizer as tok
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset

NAMES = ["CartPole-v1", "Pendulum-v1", "FrozenLake-v1", "MultiDiscreteEcho", "MiniGrid-Dict-Image"]
STEPS = 40


def test_tiny_model_overfits_mixed_envs_and_policy_replays_it() -> None:
    torch.manual_seed(0)
    rollouts = [rollout(name, STEPS, seed=seed) for name in NAMES for seed in (0, 1)]
    batch = make_batch(rollouts)
    model = LDM(get_preset("tiny"))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    first_loss = None
    for step in range(300):
        loss, metrics = model.loss(batch)
        first_loss = loss.item() if first_loss is None else first_loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 10 == 9 and float(metrics["acc_action"]) == 1.0:
            break
    model.eval()
    with torch.no_grad():
        loss, metrics = model.loss(batch)
    assert float(loss) < 0.1 * first_loss
    assert float(metrics["acc_action"]) >= 0.99, metrics
    per_env = metrics["seq_correct"] / metrics["seq_targets"]
    assert (per_env >= 0.9).all(), per_env

    policy = Policy(model)  # context 128 > STEPS: no slide
    policy.reset([(r.obs_space, r.act_space) for r in rollouts])
    agree = []
    for t in range(STEPS):
        actions = policy.act(
            [r.obs[t] for r in rollouts],
            [r.action[t - 1] if t else None for r in rollouts],
            [r.reward[t - 1] if t else 0.0 for r in rollouts],
            [r.terminated[t - 1] if t else False for r in rollouts],
            [r.truncated[t - 1] if t else False for r in rollouts],
        )
        for r, a in zip(rollouts, actions):
            got, ref = flatten_action(r.act_space, a), flatten_action(r.act_space, r.ref_action[t])
            if r.name == "Pendulum-v1":  # continuous: the reference's class, decoded (the action code's round trip)
                low, high = (torch.tensor(b, dtype=torch.float32) for b in (r.act_space.low, r.act_space.high))
                cfg = model.cfg.tokenizer
                ref = tok.decode_action(tok.encode_action(torch.tensor(ref), low, high, cfg), low, high, cfg).numpy()
            agree.append(bool(np.all(np.abs(got - ref) <= 1e-5)))
    assert np.mean(agree) >= 0.99
