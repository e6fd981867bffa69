"""The whole pipeline on one machine at tiny budgets: onboard → sweep → reference runs → curation →
pretraining → evaluation → report, then a second run that reuses everything from storage.

Real parts throughout: envs behind the Environments API (server subprocesses), SB3 training with every
transition recorded, shards on local disk, the real trainer and model, the real evaluation protocol.
"""

from __future__ import annotations

import hashlib
import json
import time

import pytest
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.pipeline import quickstart as qs
from ldm_core.storage import open_store

# Minutes on 2 cores: the default suite covers each stage on its own and the planner's parity test covers the
# stages together; run this with `python -m pytest -m slow`.
pytestmark = pytest.mark.slow

# A2C learns CartPole measurably within 4k transitions (significant first→last improvement, so curation keeps
# it); MiniGrid brings a second library and image observations (curation may drop it at this budget).
TINY_SUITE = (
    qs.SuiteLibrary(
        "classic-control",
        ("CartPole-v1",),
        ("CartPole-v1",),
        ("C1",),
        budget=1000,
        ref_budget=4000,
        num_envs=4,
        top_n=1,
    ),
    qs.SuiteLibrary(
        "minigrid",
        ("MiniGrid-Empty-5x5-v0",),
        ("MiniGrid-Empty-5x5-v0",),
        ("C1",),
        budget=500,
        ref_budget=2000,
        num_envs=4,
        top_n=1,
    ),
)


def _resources(store: str):
    resources = qs.build_resources(store, name="e2e", suite=TINY_SUITE)
    job = resources[-1]
    job.spec.steps, job.spec.batchSize, job.spec.context, job.spec.checkpointEvery = 40, 8, 32, 20
    job.spec.evaluation = job.spec.evaluation.model_copy(update={"episodes": 2, "maxStepsPerEpisode": 200})
    return resources


def test_whole_pipeline_tiny(tmp_path):
    uri = str(tmp_path / "store")
    summary = qs.run_pipeline(_resources(uri))
    assert list(summary["timings_s"]) == ["onboard", "sweeps", "dataset", "pretrain", "evaluate", "total"]
    st = summary["stages"]
    assert st["dataset"]["included"] >= 1 and st["dataset"]["transitions"] >= 4000
    assert st["pretrain"]["step"] == 40

    store = open_store(uri)
    ev = st["evaluate"]
    assert ev["envs"] == st["dataset"]["envs"] and "classic-control/CartPole-v1" in ev["scores"]
    report_dir = "models/e2e/eval/e2e/report/"
    md = store.get_bytes(report_dir + "report.md").decode()
    for section in (
        "## Headline",
        "## Performance-threshold curve",
        "## Per library",
        "## Per environment",
        "## Notes",
        "≥ 80%",
        "≥ 100%",
        "IQM",
        "CartPole-v1",
    ):
        assert section in md, section
    assert store.get_bytes(report_dir + "threshold.png")[:4] == b"\x89PNG"
    assert store.get_bytes(report_dir + "threshold.csv").decode().count("\n") == 152
    record_envs = store.get_json("models/e2e/eval/e2e/evaluation.json")["envs"]
    for env in record_envs:
        assert len(env["episode_returns"]) == 2 and all(len(r) == 2 for r in env["episode_returns"])
    times = json.loads(json.dumps(store.get_json("quickstart/e2e/timings.json")))
    assert times["wall_s"]["total"] > 0 and times["cpu_s"]["total"] > 0
    assert sorted(times["stages"]) == sorted(qs.STAGES)  # the store writes keys sorted
    kinds = {u["kind"] for u in times["units"]}
    assert {"probe", "trial", "refrun", "curate", "pretrain", "evaluate"} <= kinds
    assert all(u["wall_s"] > 0 and u["exit_code"] == 0 for u in times["units"])
    assert all(u["cpu_s"] is None or u["cpu_s"] > 0 for u in times["units"])  # None: reaped unmeasured (rare)
    # a unit's CPU time is its worker's and its children's: the stage's total holds every unit of it
    pretrain = times["stages"]["pretrain"]
    assert 0 < pretrain["units"]["pretrain"]["cpu_s"] <= pretrain["cpu_s"] + 0.5

    # second run: every stage is found in storage; nothing is trained or evaluated again
    def record() -> dict:
        out = {k: store.local_path(k).stat().st_mtime_ns for k in store.list("runs/") if k.endswith("manifest.json")}
        out["eval"] = store.local_path("models/e2e/eval/e2e/evaluation.json").stat().st_mtime_ns
        out["checkpoints"] = store.list("models/e2e/checkpoints/")
        out["weights"] = hashlib.sha256(store.get_bytes("models/e2e/model/model.safetensors")).hexdigest()
        return out

    before = record()
    t0 = time.perf_counter()
    again = qs.run_pipeline(_resources(uri))
    assert again["stages"]["evaluate"]["scores"] == ev["scores"]
    assert record() == before
    assert time.perf_counter() - t0 < summary["timings_s"]["total"]

    # the CLI evaluates a PretrainJob output on the dataset it was trained on, without being told which
    res = CliRunner().invoke(
        app,
        [
            "evaluate",
            str(tmp_path / "store" / "models" / "e2e"),
            "--name",
            "cli",
            "--rollouts",
            "1",
            "--episodes",
            "1",
            "--max-steps",
            "50",
        ],
    )
    assert res.exit_code == 0, res.output
    cli_record = store.get_json("models/e2e/eval/cli/evaluation.json")
    assert [e["env_id"] for e in cli_record["envs"]] == [e["env_id"] for e in record_envs]
    assert all(len(e["episode_returns"]) == 1 for e in cli_record["envs"])
