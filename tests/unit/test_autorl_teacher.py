"""The teacher of a reference run (issue 19 / 16): final-policy check, per-env top-N backfill, the saved SB3
policy (loaded without unpickling), its protocol evaluation, versions, and the library's default time limit."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces
from helpers.manifests import run_manifest

from ldm_core.autorl.curate import build_dataset, curate, final_policy_threshold
from ldm_core.autorl.selection import final_policy_rejection, per_env_candidates
from ldm_core.data.schema import FinalPolicyEval, RunStats
from ldm_core.layout import manifest_key, ref_run_id, sweep_runs_key
from ldm_core.pipeline import plan
from ldm_core.specs import parse_document
from ldm_core.storage import LocalStore


def manifest(run_id, first, last, final, env="cart", p=1e-6, candidate="C8"):
    fp = (
        None
        if final is None
        else FinalPolicyEval(rollouts=1, episodes=2, seed=1000, returns=[[final, final]], mean=final)
    )
    stats = RunStats(episodes=20, first10_mean=first, last10_mean=last, improvement_p=p)
    return run_manifest(run_id, stats, env_id=env, candidate=candidate, transitions=10, final_policy=fp)


def test_final_policy_threshold_is_relative_to_the_runs_span():
    assert final_policy_threshold(20.0, 420.0) == pytest.approx(320.0)  # 25% of the 400 span
    assert final_policy_threshold(-1400.0, -200.0, 0.5) == pytest.approx(-800.0)  # negative returns
    assert final_policy_threshold(-50.0, -50.0) == pytest.approx(-62.5)  # flat: |last10|


def test_final_policy_rule_drops_with_both_numbers_and_paper_only_keeps():
    runs = [manifest("good", 20, 400, 500), manifest("degenerate", 20, 420, 9.4), manifest("old", 20, 410, None)]
    out = {r.run_id: r for r in curate(runs)}
    assert out["good"].included and not out["good"].final_policy_dropped and out["good"].final_policy_mean == 500
    bad = out["degenerate"]
    assert not bad.included and bad.final_policy_dropped
    assert "final policy below its training" in bad.reason and "9.4" in bad.reason and "420" in bad.reason
    assert out["old"].included and out["old"].final_policy_mean is None  # no evaluation: not judged
    # the near-best bar comes from runs that pass the check (without it, 'good' would be within 5% of 420 anyway)
    paper = {r.run_id: r for r in curate(runs, final_policy_check=False)}
    assert all(r.included for r in paper.values()) and not paper["degenerate"].final_policy_dropped


def test_near_best_ignores_a_best_run_whose_teacher_fails():
    runs = [manifest("flawed-best", 0, 1000, 10), manifest("honest", 0, 800, 790)]
    out = {r.run_id: r for r in curate(runs)}
    assert out["honest"].included  # 800 is far below 1000, but 1000's teacher is not a bar
    paper = {r.run_id: r for r in curate(runs, final_policy_check=False)}
    assert not paper["honest"].included and "below 95% of the best" in paper["honest"].reason


def test_build_dataset_records_the_rule(tmp_path):
    store = LocalStore(tmp_path)
    for m in (manifest("a", 20, 400, 500), manifest("b", 20, 420, 9.0)):
        store.put_json(manifest_key(m.run_id), m.model_dump())
    store.put_json(sweep_runs_key("sw"), ["a", "b"])
    ds = build_dataset(store, "d", sweeps=["sw"])
    assert [r.run_id for r in ds.included] == ["a"] and ds.rules["final_policy_check"] is True
    assert len(build_dataset(store, "d2", sweeps=["sw"], final_policy_check=False).included) == 2


def test_per_env_candidates_backfills_and_replaces_rejected():
    order = ["C12", "C1", "C7", "C8", "C3"]
    discrete = lambda c: c != "C12"  # SAC cannot act in a discrete space
    assert per_env_candidates(order, 2, discrete) == ["C1", "C7"]  # C12 incompatible → C7 backfills
    assert per_env_candidates(order, 2, lambda c: True) == ["C12", "C1"]
    # C1's run failed the final-policy check: it stays planned (listed, dropped) and C8 takes its place
    assert per_env_candidates(order, 2, discrete, lambda c: c == "C1") == ["C1", "C7", "C8"]
    assert per_env_candidates(order, 9, discrete) == ["C1", "C7", "C8", "C3"]  # fewer than N compatible


DISC = (spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2))


def test_plan_ref_runs_replaces_a_run_failing_the_check(tmp_path):
    store = LocalStore(tmp_path)
    sw = parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "CandidateSweep",
            "metadata": {"name": "sw"},
            "spec": {"library": "lib", "budget": 100, "topN": 1, "seeds": [0], "numEnvs": 1},
        }
    )
    result = {"ranking": {"order": ["C8", "C1", "C7"]}, "selection": ["C8"]}
    names = lambda runs: [(r.spec.envId, r.spec.candidate) for r in runs]
    assert names(plan.plan_ref_runs(sw, result, {"disc": DISC}, store)) == [("disc", "C8")]
    rid = ref_run_id("lib", "disc", "C8", 0, 100, 1)
    store.put_json(manifest_key(rid), manifest(rid, 20, 400, 9.0, env="disc").model_dump())
    assert final_policy_rejection(store, 0.25)(rid)
    assert names(plan.plan_ref_runs(sw, result, {"disc": DISC}, store)) == [("disc", "C8"), ("disc", "C1")]
    off = sw.model_copy(deep=True)
    off.spec.curation.finalPolicyCheck = False
    assert names(plan.plan_ref_runs(off, result, {"disc": DISC}, store)) == [("disc", "C8")]


def test_curation_spec_field_validated():
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "CandidateSweep",
        "metadata": {"name": "sw"},
        "spec": {"library": "lib", "curation": {"finalPolicyCheck": False, "finalPolicyTolerance": 0.5}},
    }
    assert parse_document(doc).spec.curation.finalPolicyCheck is False
    doc["spec"]["curation"] = {"finalPolicyChek": False}
    with pytest.raises(Exception, match="finalPolicyChek"):
        parse_document(doc)


@pytest.fixture(scope="module")
def degenerate_dqn():
    """C7 (DQN) trained for a handful of updates on CartPole: its greedy policy is near-constant."""
    from ldm_core.autorl.trial import train

    model, recorder = train("classic-control", "CartPole-v1", "C7", 0, 300, 1)
    recorder.close()
    return model


def test_saved_policy_loads_without_unpickling_and_predicts_the_same(tmp_path, monkeypatch, degenerate_dqn):
    import cloudpickle

    from ldm_core.autorl.teacher import load_policy, save_policy
    from ldm_core.layout import run_policy_key

    store = LocalStore(tmp_path)
    assert save_policy(degenerate_dqn, store, "r1") == run_policy_key("r1")

    def refuse(*_a, **_k):
        raise AssertionError("load_policy unpickled something")

    monkeypatch.setattr(cloudpickle, "loads", refuse)
    obs_space, act_space = degenerate_dqn.observation_space, degenerate_dqn.action_space
    loaded = load_policy(store, "r1", "C7", obs_space, act_space)
    x = np.random.default_rng(0).uniform(-0.2, 0.2, (64, 4)).astype(np.float32)
    assert np.array_equal(loaded.predict(x, deterministic=True)[0], degenerate_dqn.predict(x, deterministic=True)[0])


def test_final_policy_evaluation_follows_the_protocol(degenerate_dqn):
    from ldm_core.autorl.teacher import evaluate_final_policy

    ev = evaluate_final_policy(
        degenerate_dqn, "classic-control", "CartPole-v1", rollouts=2, episodes=2, seed=5, max_steps=50
    )
    assert [len(r) for r in ev.returns] == [2, 2] and (ev.rollouts, ev.episodes, ev.seed) == (2, 2, 5)
    assert all(length <= 50 for ro in ev.lengths for length in ro)
    assert ev.mean == pytest.approx(np.mean([x for ro in ev.returns for x in ro]))
    again = evaluate_final_policy(degenerate_dqn, "classic-control", "CartPole-v1", 2, 2, 5, 50)
    assert again.returns == ev.returns  # deterministic policy, seeded resets


def test_versions_name_learner_and_library_packages():
    from ldm_core.autorl.versions import requirement_name, run_versions

    v = run_versions("toy-text")
    for name in ("stable-baselines3", "sb3-contrib", "gymnasium", "torch", "library:gymnasium"):
        assert v[name] and v[name] != "not installed", name
    assert requirement_name("gymnasium[toy-text]>=1.0") == "gymnasium"


def test_envs_without_time_limit_reported_and_library_default_applies():
    from ldm_core.envs.launch import make_env
    from ldm_core.envs.libraries import get_library
    from ldm_core.envs.probe import check_one

    lib = get_library("toy-text")
    assert lib.spec.defaultMaxEpisodeSteps == 200
    bare = lib.model_copy(update={"spec": lib.spec.model_copy(update={"defaultMaxEpisodeSteps": None})})
    assert check_one(bare, "CliffWalking-v1")["time_limit"] is None
    rec = check_one(lib, "CliffWalking-v1")
    assert rec["time_limit"] == "library default" and rec["max_episode_steps"] == 200
    assert check_one(lib, "Taxi-v4")["time_limit"] == "env"  # its own 200 stays
    env = make_env(lib, "CliffWalking-v1", seed=0)
    try:
        env.reset(seed=0)
        steps, truncated = 0, False
        while not truncated:  # action 0 (up) from the start never reaches the goal
            _, _, terminated, truncated, _ = env.step(0)
            steps += 1
            assert not terminated
        assert steps == 200
    finally:
        env.close()


@pytest.mark.slow
# ~18k env round trips (training, relabelling, two protocol evaluations): 27 s at load 4.7 and 89 s at load 7 on 2
# cores, but past the suite's 900 s at load 25-33, where each round trip waits for the env server to be scheduled
@pytest.mark.timeout(2400)
def test_real_run_with_a_degenerate_final_policy_is_dropped_and_the_paper_rules_keep_it(tmp_path, degenerate_dqn):
    """A real reference run (PPO on CartPole, learning: its improvement test passes) whose final policy is made
    degenerate — replaced by a candidate trained for a handful of updates — is dropped by the final-policy check
    with both numbers; the paper's rules alone keep it."""
    from ldm_core.autorl.refrun import run_reference
    from ldm_core.autorl.teacher import PROTOCOL_EPISODES, PROTOCOL_ROLLOUTS, evaluate_final_policy
    from ldm_core.specs.refpolicy import RefPolicyRunSpec

    store = LocalStore(tmp_path)
    m = run_reference(
        RefPolicyRunSpec(library="classic-control", envId="CartPole-v1", candidate="C8", budget=8192, numEnvs=1), store
    )
    assert m.stats.improvement_p < 0.05 and store.exists(m.policy_key)
    assert (m.final_policy.rollouts, m.final_policy.episodes) == (PROTOCOL_ROLLOUTS, PROTOCOL_EPISODES)
    assert m.versions["stable-baselines3"] and m.versions["library:gymnasium"]
    degenerate = evaluate_final_policy(degenerate_dqn, "classic-control", "CartPole-v1")
    bad = m.model_copy(update={"run_id": "degenerate", "final_policy": degenerate})
    store.put_json(manifest_key("degenerate"), bad.model_dump())
    runs = {r.run_id: r for r in build_dataset(store, "d", run_ids=[m.run_id, "degenerate"]).runs}
    assert runs[m.run_id].included, runs[m.run_id].reason
    dropped = runs["degenerate"]
    assert not dropped.included and dropped.final_policy_dropped and "final policy below its training" in dropped.reason
    assert f"{degenerate.mean:.4g}" in dropped.reason and f"{m.stats.last10_mean:.4g}" in dropped.reason
    paper = build_dataset(store, "p", run_ids=[m.run_id, "degenerate"], final_policy_check=False)
    assert len(paper.included) == 2


@pytest.fixture(scope="module")
def pong_a2c():
    """C1 (A2C) trained a few updates on ALE Pong behind the atari library's learner wrappers (84x84 grey, 4
    stacked): its policy saw (4, 84, 84) observations, while the run records the env's (210, 160, 3)."""
    from ldm_core.autorl.trial import train

    model, recorder = train("atari", "ALE/Pong-v5", "C1", 0, 16, 1)
    recorder.close()
    return model, recorder.observation_space, recorder.action_space


def _pong_manifest(obs_space, act_space, wrappers):
    from ldm_core.envs.wire import space_to_json

    m = manifest("pong", 0, 0, None, env="ALE/Pong-v5", candidate="C1")
    return m.model_copy(
        update={
            "library": "atari",
            "observation_space": space_to_json(obs_space),
            "action_space": space_to_json(act_space),
            "policy_key": "runs/pong/policy.zip",
            "learner_wrappers": wrappers,
        }
    )


def test_ale_policy_with_learner_wrappers_loads_on_the_learner_view(tmp_path, pong_a2c):
    """The run manifest records the env's own space; `load_run_policy` rebuilds the policy on the view it trained
    on (the recorded learner wrappers, or the catalog's for a manifest written before they were recorded) and
    predicts what the trained model predicts on the learner's view of real Pong frames."""
    from ldm_core.autorl.learner import LearnerView
    from ldm_core.autorl.teacher import load_policy, load_run_policy, save_policy
    from ldm_core.envs.launch import make_env
    from ldm_core.envs.libraries import get_library
    from ldm_core.evaluate.diagnosis import load_teachers

    model, obs_space, act_space = pong_a2c
    assert obs_space.shape == (210, 160, 3) and model.observation_space.shape == (4, 84, 84)
    store = LocalStore(tmp_path)
    save_policy(model, store, "pong")
    wrappers = [w.model_dump() for w in get_library("atari").spec.learnerWrappers]
    view = LearnerView(wrappers, obs_space, 1)
    env = make_env("atari", "ALE/Pong-v5", seed=0)
    try:
        obs, _ = env.reset(seed=0)
        frames = [view.replay_step(obs[None], None)[0]]
        for t in range(40):
            obs, *_ = env.step(int(act_space.sample()) if t % 3 else 2)
            frames.append(view.replay_step(obs[None], np.zeros(1, bool))[0])
    finally:
        env.close()
    batch = np.stack(frames)
    assert batch.shape == (41, 84, 84, 4)
    expected = model.predict(batch, deterministic=True)[0]
    for recorded in (wrappers, None):  # None: a manifest from before learner wrappers were recorded
        m = _pong_manifest(obs_space, act_space, recorded)
        loaded = load_run_policy(store, m)
        assert loaded.observation_space.shape == (4, 84, 84)
        assert np.array_equal(loaded.predict(batch, deterministic=True)[0], expected)
    # without the wrappers the rebuilt policy would not fit its weights: a clear error naming both shapes
    with pytest.raises(ValueError, match=r"trained on observations of shape \(4, 84, 84\).*\(3, 210, 160\)"):
        load_policy(store, "pong", "C1", obs_space, act_space)
    # the evaluation's consumer: the anchor run's teacher loads
    store.put_json(manifest_key("pong"), _pong_manifest(obs_space, act_space, wrappers).model_dump())
    teachers, missing = load_teachers(store, {"atari/ALE/Pong-v5": "pong"})
    assert not missing and teachers["atari/ALE/Pong-v5"].model.observation_space.shape == (4, 84, 84)


def test_ale_final_policy_evaluation_acts_on_the_learner_view(pong_a2c):
    """The protocol's rollouts feed the teacher the learner's view (a frame stack restarted per episode)."""
    from ldm_core.autorl.teacher import evaluate_final_policy

    model, _, _ = pong_a2c
    ev = evaluate_final_policy(model, "atari", "ALE/Pong-v5", rollouts=1, episodes=2, seed=3, max_steps=30)
    assert [len(r) for r in ev.returns] == [2] and all(n == 30 for ro in ev.lengths for n in ro)
