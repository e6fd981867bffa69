"""Two processes running the same real trial unit at once (as two `ldmctl apply` of one spec, or a local worker
and a Job's pod would): the lease lets one train, the other waits and takes its result."""

from __future__ import annotations

import multiprocessing as mp

from ldm_core.envs.libraries import builtin_libraries
from ldm_core.pipeline.units import TrialArgs, trial_unit
from ldm_core.specs import StorageRef
from ldm_core.storage import LocalStore


def _run(unit_doc: dict, out, start) -> None:
    from ldm_core.pipeline.worker import run_unit

    start.wait()  # both call run_unit together, whatever their start-up took
    out.put(run_unit(unit_doc))


def test_one_trial_unit_run_by_two_processes_trains_once(tmp_path):
    trial = TrialArgs(
        sweep="sw",
        library=builtin_libraries()["classic-control"],
        env_id="CartPole-v1",
        candidate="C1",
        seed=0,
        budget=256,
        num_envs=1,
        storage=StorageRef(uri=str(tmp_path)),
    )
    unit = trial_unit(trial)
    ctx = mp.get_context("spawn")
    out, start = ctx.Queue(), ctx.Barrier(2)
    procs = [ctx.Process(target=_run, args=(unit.to_json(), out, start)) for _ in range(2)]
    for p in procs:
        p.start()
    summaries = [out.get(timeout=300) for _ in procs]
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    trained = [s for s in summaries if "score" in s]
    waited = [s for s in summaries if "skipped" in s]
    assert len(trained) == 1 and len(waited) == 1, summaries
    assert waited[0]["skipped"].startswith("done by another run")
    store = LocalStore(tmp_path)
    assert store.exists(unit.done_key) and store.list("leases/") == []
