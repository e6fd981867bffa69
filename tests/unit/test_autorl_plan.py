"""Pure sweep planning: env pick, trials × compatibility, aggregation, reference-run planning."""

import numpy as np
import pytest
from gymnasium import spaces

from ldm_core.autorl.ranking import sweep_result
from ldm_core.envs.libraries import builtin_libraries
from ldm_core.layout import ref_run_id
from ldm_core.pipeline import plan, units
from ldm_core.specs import parse_document
from ldm_core.storage import LocalStore

DISC = (spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2))
CONT = (spaces.Box(-1, 1, (3,), np.float32), spaces.Box(-2, 2, (1,), np.float32))


def sweep(**spec):
    base = {
        "library": "lib",
        "candidates": ["C1", "C7", "C12"],
        "budget": 100,
        "numEnvs": 2,
        "seeds": [0, 1],
        "topN": 2,
    }
    return parse_document(
        {"apiVersion": "ldm.dev/v1alpha1", "kind": "CandidateSweep", "metadata": {"name": "sw"}, "spec": base | spec}
    )


def trials(sw, env_spaces):
    """The sweep's trial units, as the planner builds them."""
    return units.trial_units(sw, builtin_libraries()["classic-control"], plan.compatible_pairs(sw, env_spaces))


def test_pick_envs_reproducible_and_validated():
    envs = [f"E{i}" for i in range(20)]
    a = plan.pick_envs([], envs, 5, "lib")
    assert a == plan.pick_envs([], list(reversed(envs)), 5, "lib") and len(a) == 5 and a == sorted(a)
    assert plan.pick_envs([], envs, 5, "other") != a
    assert plan.pick_envs([], envs[:3], 5, "lib") == envs[:3]
    assert plan.pick_envs(["E3", "E1"], envs, 5, "lib") == ["E3", "E1"]
    with pytest.raises(ValueError, match="nope"):
        plan.pick_envs(["nope"], envs, 5, "lib")


def test_plan_trials_only_compatible_pairs():
    sw = sweep()
    planned = trials(sw, {"disc": DISC, "cont": CONT})
    args = [u.parsed() for u in planned]
    pairs = sorted({(a.env_id, a.candidate) for a in args})
    assert pairs == [("cont", "C1"), ("cont", "C12"), ("disc", "C1"), ("disc", "C7")]
    assert len(planned) == 8 and {a.seed for a in args} == {0, 1} and [a.id for a in args] == [u.id for u in planned]
    assert len({u.id for u in planned}) == 8 and all(u.done_key.startswith("sweeps/sw/trials/") for u in planned)
    skipped = plan.incompatible_pairs(sw, {"disc": DISC, "cont": CONT})
    assert {(p["env"], p["candidate"]) for p in skipped} == {("disc", "C12"), ("cont", "C7")}
    # ids are stable, and a different budget is a different trial
    assert [u.id for u in trials(sw, {"disc": DISC, "cont": CONT})] == [u.id for u in planned]
    first = trials(sweep(), {"disc": DISC})[0]
    assert trials(sweep(budget=200), {"disc": DISC})[0].id != first.id


def test_unknown_candidate_is_an_error():
    with pytest.raises(KeyError, match="C99"):
        plan.compatible_pairs(sweep(candidates=["C99"]), {"disc": DISC})


def test_aggregate_and_ref_runs(tmp_path):
    store = LocalStore(tmp_path)
    sw = sweep(seeds=[0])
    planned = trials(sw, {"disc": DISC, "cont": CONT})
    good = {"C1": [10.0, 11.0, 12.0], "C7": [1.0, 2.0, 1.5], "C12": [-100.0, -90.0, -95.0]}
    for u in planned:
        a = u.parsed()
        if (a.env_id, a.candidate) == ("cont", "C1"):
            store.put_json(u.failure_key, {"error": "RuntimeError: boom"})
            continue
        last = good[a.candidate]
        store.put_json(
            u.done_key,
            {
                "id": u.id,
                "env_id": a.env_id,
                "candidate": a.candidate,
                "seed": a.seed,
                "score": float(np.mean(last)),
                "transitions": 100,
                "wall_s": 1.0,
                "returns": last,
                "last10": last,
            },
        )
    result = sweep_result(sw, units.rank_plan(planned, [], {})["trials"], store)  # what the rank unit writes
    assert not result["complete"] and result["failed"] == [{"error": "RuntimeError: boom"}]
    # C1 beats C7 on disc; C12 is alone on cont (C1 failed there) and wins the tie with C7 by normalised score
    assert result["ranking"]["pairwise"]["C1"]["C7"] == 1 and result["ranking"]["points"]["C12"] == 0
    assert result["selection"] == ["C1", "C12"]

    runs = plan.plan_ref_runs(sw, result, {"disc": DISC, "cont": CONT})
    # C12 (SAC) cannot run on the discrete env: the next-ranked C7 backfills it (top-N per env); C1 runs on both
    assert sorted((r.spec.envId, r.spec.candidate) for r in runs) == [
        ("cont", "C1"),
        ("cont", "C12"),
        ("disc", "C1"),
        ("disc", "C7"),
    ]
    r = runs[0]
    assert r.metadata.name == r.spec.run_id == ref_run_id("lib", r.spec.envId, r.spec.candidate, 0, 100, 2)
    assert r.spec.sweep == "sw" and r.metadata.labels["ldm.dev/sweep"] == "sw"


def test_ref_run_id_is_deterministic_and_a_dns_label():
    lib, env = "very-long-library-name", "ALE/SomeVeryLongEnvironmentName-v5"
    rid = ref_run_id(lib, env, "C19", 123456, 3_000_000, 8)
    assert rid == ref_run_id(lib, env, "C19", 123456, 3_000_000, 8)
    assert len(rid) <= 63 and rid.replace("-", "").isalnum() and rid == rid.lower()
    assert rid != ref_run_id(lib, env, "C19", 123456, 1, 8)
    assert rid != ref_run_id(lib, env, "C19", 123456, 3_000_000, 4)  # another sub-env count is another run
