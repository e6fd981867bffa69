"""The teacher's stored final-policy steps replayed to the LDM give the very diagnosis a re-run of the teacher
gives (real SB3 policies, a real tiny LDM, real envs through the Environments API)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers.manifests import run_manifest

from ldm_core.autorl.teacher import evaluate_and_trace
from ldm_core.data.schema import FinalPolicyEval, RunStats
from ldm_core.envs.wire import space_to_json
from ldm_core.evaluate.diagnosis import TeacherRun, evaluate_with_teachers, load_traces, same_protocol
from ldm_core.evaluate.policy import Policy
from ldm_core.evaluate.trace import from_bytes, to_bytes
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset
from ldm_core.storage import open_store

ENVS = [("classic-control", "CartPole-v1"), ("classic-control", "Pendulum-v1")]  # discrete and Box actions


@pytest.fixture(autouse=True)
def _inprocess_envs(monkeypatch):
    monkeypatch.setenv("LDM_ENV_ISOLATION", "inprocess")


def _teacher(env_id: str):
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", gym.make(env_id), seed=0, device="cpu").policy  # real, untrained


def _run(tmp_path, env_id: str, model, cap: int | None):
    final, traces = evaluate_and_trace(model, "classic-control", env_id, rollouts=2, episodes=2, seed=3, max_steps=cap)
    store = open_store(str(tmp_path / "runs"))
    key = f"runs/{env_id}/final_policy_trace.npz"
    store.put_bytes(key, to_bytes(traces))
    env = gym.make(env_id)
    manifest = run_manifest(
        env_id,
        RunStats(episodes=10, first10_mean=-1000.0, last10_mean=50.0),
        library="classic-control",
        env_id=env_id,
        observation_space=space_to_json(env.observation_space),
        action_space=space_to_json(env.action_space),
        final_policy=final.model_copy(update={"trace_key": key}),
    )
    return store, TeacherRun(manifest, model), traces


def test_trace_round_trips_and_matches_the_returns(tmp_path):
    model = _teacher("Pendulum-v1")
    _, run, traces = _run(tmp_path, "Pendulum-v1", model, 20)
    back = from_bytes(to_bytes(traces))
    assert [(t.key, t.rollout, t.steps) for t in back] == [(t.key, t.rollout, t.steps) for t in traces]
    assert [t.steps for t in back] == [sum(ro) for ro in run.manifest.final_policy.lengths]
    for a, b in zip(back, traces):
        assert np.array_equal(np.stack(a.vec), np.stack(b.vec)) and np.array_equal(np.stack(a.action), b.action)
        assert a.prev_reward == b.prev_reward and a.prev_truncated == b.prev_truncated
    # the rewards a rollout's steps were fed sum (with the last one's, not fed) to its episode returns
    first = back[0]
    assert first.prev_reward[0] == 0.0 and sum(first.prev_reward) < 0.0


def test_replayed_teacher_pass_equals_the_re_run(tmp_path):
    teachers, stores = {}, []
    for lib, env_id in ENVS:
        store, run, _ = _run(tmp_path / env_id, env_id, _teacher(env_id), 25)
        teachers[f"{lib}/{env_id}"], stores = run, [*stores, store]
    torch.manual_seed(0)
    policy = Policy(LDM(get_preset("tiny", context=16)))  # context 16: the replay slides the context too
    traces = {}
    for store, (key, run) in zip(stores, teachers.items()):
        traces.update(load_traces(store, {key: run}, 2, 2, 3, 25))
    assert sorted(traces) == sorted(teachers)
    assert load_traces(stores[0], dict(list(teachers.items())[:1]), 2, 2, 3, 24) == {}  # another protocol
    replayed = evaluate_with_teachers(policy, ENVS, teachers, 2, 2, 3, 25, traces=traces)
    rerun = evaluate_with_teachers(policy, ENVS, teachers, 2, 2, 3, 25)
    assert replayed[1] == rerun[1]  # every number of the diagnosis, the teacher-states agreement included
    assert [r.returns for r in replayed[0]] == [r.returns for r in rerun[0]]
    assert all(d.steps_teacher_states > 0 for d in replayed[1].values())


def test_same_protocol_accepts_a_cap_that_never_bites():
    ev = FinalPolicyEval(rollouts=2, episodes=1, seed=3, returns=[[1.0], [2.0]], lengths=[[200], [180]], mean=1.5)
    assert same_protocol(ev, 2, 1, 3, None) and same_protocol(ev, 2, 1, 3, 200)
    assert not same_protocol(ev, 2, 1, 3, 199)  # the cap would have cut an episode
    assert not same_protocol(ev, 2, 1, 4, None) and not same_protocol(ev, 1, 1, 3, None)
    capped = ev.model_copy(update={"max_steps": 200})
    assert same_protocol(capped, 2, 1, 3, 200) and not same_protocol(capped, 2, 1, 3, None)


def test_the_stochastic_final_policy_evaluation_is_seeded():
    model = _teacher("CartPole-v1")
    args = (model, "classic-control", "CartPole-v1", 2, 3, 7, 60)
    sampled, _ = evaluate_and_trace(*args, deterministic=False)
    again, _ = evaluate_and_trace(*args, deterministic=False)
    mode, _ = evaluate_and_trace(*args)
    assert sampled.returns == again.returns and sampled.lengths == again.lengths
    assert sampled.returns != mode.returns  # an untrained policy's samples are not its argmax
