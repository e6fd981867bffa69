"""End to end on real envs: a tiny CandidateSweep (CartPole-v1 discrete + Pendulum-v1 continuous) → trials,
ranking, reference runs with shards, curated dataset; then a re-run that skips everything."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ldm_core import layout
from ldm_core.autorl.curate import load_dataset
from ldm_core.autorl.ranking import rank
from ldm_core.data.shards import load_manifest, read_stream, stream_schema, to_arrays
from ldm_core.pipeline.local import run_sweep
from ldm_core.specs import parse_document
from ldm_core.storage import LocalStore


def sweep_doc(store_dir):
    return {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "CandidateSweep",
        "metadata": {"name": "tiny"},
        "spec": {
            "library": "classic-control",
            "envs": ["CartPole-v1", "Pendulum-v1"],
            "candidates": ["C1", "C3", "C7"],
            "budget": 1500,
            "numEnvs": 2,
            "seeds": [0],
            "topN": 2,
            "refBudget": 1200,
            "refEnvs": ["CartPole-v1", "Pendulum-v1"],
            "parallelism": 2,
            "storage": {"uri": str(store_dir)},
        },
    }


def test_tiny_sweep_end_to_end(tmp_path):
    sweep = parse_document(sweep_doc(tmp_path / "store"))
    summary = run_sweep(sweep)
    store = LocalStore(tmp_path / "store")

    # trials: C7 (DQN) only on the discrete env, C1 and C3 on both
    result = store.get_json(layout.sweep_result_key("tiny"))
    pairs = {(t["env_id"], t["candidate"]) for t in result["trials"]}
    assert pairs == {
        ("CartPole-v1", "C1"),
        ("CartPole-v1", "C3"),
        ("CartPole-v1", "C7"),
        ("Pendulum-v1", "C1"),
        ("Pendulum-v1", "C3"),
    }
    assert {"env": "Pendulum-v1", "candidate": "C7"} in [
        {k: p[k] for k in ("env", "candidate")} for p in result["incompatible"]
    ]
    assert summary["trials_failed"] == {} and result["failed"] == []

    # the stored ranking is the ranking of the stored last-10% samples
    samples: dict = {}
    for key in store.list("sweeps/tiny/trials/"):
        t = store.get_json(key)
        assert t["score"] == pytest.approx(np.mean(t["last10"]))
        samples.setdefault(t["env_id"], {})[t["candidate"]] = t["last10"]
    expected = rank(samples, 0.05)
    assert result["ranking"]["order"] == expected.order and result["selection"] == expected.order[:2]

    # reference runs: one per (env, selected candidate compatible with it), each with shards + manifest
    run_ids = store.get_json("sweeps/tiny/refruns.json")
    assert run_ids and summary["reference_runs"] == len(run_ids) and summary["runs_failed"] == {}
    for rid in run_ids:
        m = load_manifest(store, rid)
        obs_dims, act_dims = {"CartPole-v1": (4, 1), "Pendulum-v1": (3, 1)}[m.env_id]
        assert len(m.obs_layout["sizes"]) == obs_dims and len(m.action_layout["sizes"]) == act_dims
        assert len(m.streams) == 2 and m.transitions == sum(s.transitions for s in m.streams) >= 1200
        returns = store.get_json(m.episode_returns_key)["returns"]
        assert m.stats.episodes == len(returns) > 0
        for s in m.streams:
            a = to_arrays(read_stream(store, s, stream_schema(m)))
            assert len(a) == s.transitions and a.obs.shape == (s.transitions, obs_dims)
            np.testing.assert_array_equal(a.t, np.arange(s.transitions))
            ends = np.flatnonzero(a.terminated | a.truncated)
            assert s.episodes == a.episode[-1] + 1 and np.all(np.diff(a.episode)[ends[ends < len(a) - 1]] == 1)
            if m.env_id == "Pendulum-v1":
                assert np.all(np.abs(a.action) <= 2.0) and np.all(np.abs(a.ref_action) <= 2.0)
                assert a.truncated.sum() >= 1 and not a.terminated.any()  # 200-step time limit only
            else:
                assert set(np.unique(a.action)) <= {0.0, 1.0} and a.terminated.any()
    ds = load_dataset(store, "tiny")
    assert {r.run_id for r in ds.runs} == set(run_ids)
    assert all(r.included == (r.reason == "") for r in ds.runs)

    # re-running skips every trial and run already in storage (objects untouched)
    before = {
        k: (tmp_path / "store" / k).stat().st_mtime_ns
        for k in store.list("")
        if "/datasets/" not in k and not k.startswith("datasets/") and not k.endswith(("result.json", "refruns.json"))
    }
    again = run_sweep(sweep)
    after = {k: (tmp_path / "store" / k).stat().st_mtime_ns for k in before}
    assert before == after and again["selection"] == summary["selection"]
    assert json.loads(json.dumps(again))["reference_runs"] == len(run_ids)
