"""Curation rules: improvement test and the "95% of the best" rule, incl. negative returns."""

import pytest
from helpers.manifests import run_manifest

from ldm_core.autorl.curate import build_dataset, curate, keep_threshold, load_dataset, sweep_runs_key
from ldm_core.data.schema import RunStats
from ldm_core.data.shards import manifest_key
from ldm_core.storage import LocalStore


def manifest(run_id, env, first, last, p, library="lib", transitions=100):
    stats = RunStats(episodes=20, first10_mean=first, last10_mean=last, improvement_p=p)
    return run_manifest(run_id, stats, library=library, env_id=env, transitions=transitions)


def verdicts(runs, **kw):
    return {r.run_id: (r.included, r.reason) for r in curate(runs, **kw)}


def test_threshold_positive_and_negative_returns():
    # positive returns from 0: plain 95% of the best
    assert keep_threshold(500.0, 0.0) == pytest.approx(475.0)
    # Pendulum-like negative returns: 5% of the poor→best span below the best (not 0.95 × best = −190 > best)
    assert keep_threshold(-200.0, -1400.0) == pytest.approx(-260.0)
    # nobody learned: fall back to |best|
    assert keep_threshold(-100.0, -100.0) == pytest.approx(-105.0)
    assert keep_threshold(0.0, 0.0) == 0.0


def test_negative_returns_keep_near_best_and_drop_far():
    runs = [
        manifest("best", "pend", -1400, -200, 1e-6),
        manifest("near", "pend", -1400, -250, 1e-6),
        manifest("far", "pend", -1400, -300, 1e-6),
    ]
    v = verdicts(runs)
    assert v["best"] == (True, "") and v["near"] == (True, "")
    assert not v["far"][0] and "below 95% of the best" in v["far"][1]


def test_no_improvement_dropped_even_if_best():
    runs = [
        manifest("flat", "cart", 500, 500, 0.5),
        manifest("learned", "cart", 20, 490, 1e-4),
        manifest("untested", "cart", 20, 495, None),
    ]
    v = verdicts(runs)
    assert not v["flat"][0] and "no significant improvement" in v["flat"][1] and "below" not in v["flat"][1]
    assert v["learned"] == (True, "")
    assert not v["untested"][0]
    # alpha is respected
    assert verdicts(runs, alpha=0.6)["flat"] == (True, "")


def test_rules_are_per_env_and_library():
    runs = [
        manifest("a", "e1", 0, 100, 0.01),
        manifest("b", "e2", 0, 10, 0.01),
        manifest("c", "e1", 0, 100, 0.01, library="other"),
        manifest("d", "e1", 0, 90, 0.01),
    ]
    v = verdicts(runs)
    assert v["a"][0] and v["b"][0] and v["c"][0]  # b is alone on its env; c is another library's e1
    assert not v["d"][0]  # 90 < 100 - 0.05 * 100


def test_build_dataset_from_a_sweep_writes_manifest(tmp_path):
    store = LocalStore(tmp_path)
    for m in [manifest("r1", "e", -50, -10, 0.001, transitions=300), manifest("r2", "e", -50, -45, 0.01)]:
        store.put_json(manifest_key(m.run_id), m.model_dump())
    store.put_json(sweep_runs_key("sw"), ["r1", "r2", "r3-unfinished"])
    ds = build_dataset(store, "mix", sweeps=["sw"])
    assert [r.run_id for r in ds.included] == ["r1"]
    assert ds.rules["unfinished"] == ["r3-unfinished"]
    again = load_dataset(store, "mix")
    assert again.runs == ds.runs and again.included[0].transitions == 300
    # without sweeps or run ids: every complete run in the store
    assert {r.run_id for r in build_dataset(store, "all").runs} == {"r1", "r2"}
    with pytest.raises(ValueError, match="sweep 'nope'"):
        build_dataset(store, "x", sweeps=["nope"])
