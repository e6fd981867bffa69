"""A sweep whose trials were lost to a passing fault ends Failed instead of ranking on the rest (issue 15, item 5);
a trial that fails deterministically is ranked without, and listed."""

from __future__ import annotations

from test_pipeline_machine import observed, probed, sweep

from ldm_core import layout
from ldm_core.pipeline import machine, worker


def finish(store, unit, score: float) -> None:
    returns = [score] * 20
    store.put_json(
        unit.done_key,
        {
            "id": unit.id,
            "env_id": unit.args["env_id"],
            "candidate": unit.args["candidate"],
            "seed": unit.args["seed"],
            "score": score,
            "transitions": 100,
            "wall_s": 1.0,
            "returns": returns,
            "last10": returns[-2:],
        },
    )


def test_trials_lost_to_an_outage_fail_the_sweep_without_a_ranking(tmp_path):
    sw = sweep(tmp_path)
    store = probed(tmp_path, sw)
    trials = [a.unit for a in machine.step(sw, observed()).actions]
    assert len(trials) == 4
    for i, u in enumerate(trials[:3]):
        finish(store, u, float(i))
    lost = trials[3]
    store.put_json(
        lost.failure_key,
        {"error": "StorageError: cannot write s3://b/p/…: still failing after 300 s", "deterministic": False},
    )
    step = machine.step(sw, observed({lost.id: machine.UnitState("exhausted", "failed 3 time(s); last: outage")}))
    assert step.phase == "Failed" and step.reason == "TrialsMissing" and not step.actions
    assert f"1 of 4 trials have no result after their retries (first: {lost.id}" in step.message
    assert "not ranking on a subset" in step.message
    assert not store.exists(layout.sweep_result_key("sw")), "no ranking was written"
    # a deterministic failure is a verdict on the pair: ranked without it, and listed in the result
    store.put_json(lost.failure_key, {"error": "IncompatibleCandidate: no", "deterministic": True})
    step = machine.step(sw, observed())
    (rank,) = [a.unit for a in step.actions if isinstance(a, machine.RunUnit)]
    assert step.reason != "TrialsMissing" and rank.kind == "rank"
    assert rank.done_key == layout.sweep_result_key("sw")
    for action in step.actions:  # the rank plan, written before the rank unit starts (as an executor does)
        if isinstance(action, machine.WriteJSON):
            store.put_json(action.key, action.value)
    worker.run_unit(rank)  # the rank unit (scipy's Welch tests) writes the result, as a worker or a Job would
    result = store.get_json(layout.sweep_result_key("sw"))
    assert [f["error"] for f in result["failed"]] == ["IncompatibleCandidate: no"]
    assert result["complete"] is False
