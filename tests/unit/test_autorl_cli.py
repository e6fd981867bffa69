"""`ldmctl candidates list`, `sweep show`, `dataset build/show` on stored results."""

import json

from helpers.manifests import run_manifest
from typer.testing import CliRunner

from ldm_core.autorl.curate import sweep_runs_key
from ldm_core.cli import app
from ldm_core.data.schema import RunStats
from ldm_core.data.shards import manifest_key
from ldm_core.layout import sweep_result_key
from ldm_core.storage import LocalStore

runner = CliRunner()


def test_candidates_list_json():
    res = runner.invoke(app, ["candidates", "list", "-o", "json"])
    assert res.exit_code == 0
    rows = json.loads(res.stdout.strip().splitlines()[-1])
    assert [r["id"] for r in rows] == [f"C{i}" for i in range(1, 20)]
    assert rows[4]["kwargs"] == {"learning_starts": 10000, "batch_size": 100, "train_freq": 50, "gradient_steps": -1}


def test_sweep_show_and_missing(tmp_path):
    store = LocalStore(tmp_path)
    result = {
        "trials": [{"id": "t1", "env_id": "E", "candidate": "C1", "seed": 0, "episodes": 9, "score": 1.5}],
        "failed": [{"id": "t2", "error": "RuntimeError: boom"}],
        "topN": 1,
        "selection": ["C1"],
        "ranking": {
            "order": ["C1", "C8"],
            "points": {"C1": 1, "C8": 0},
            "pairwise": {"C1": {"C8": 1}, "C8": {"C1": 0}},
        },
    }
    store.put_json(sweep_result_key("sw"), result)
    res = runner.invoke(app, ["sweep", "show", "sw", "--store", str(tmp_path)])
    assert res.exit_code == 0 and "selection (top 1): C1" in res.stdout and "boom" in res.stdout
    res = runner.invoke(app, ["sweep", "show", "sw", "--store", str(tmp_path), "-o", "json"])
    assert json.loads(res.stdout.strip().splitlines()[-1]) == result
    res = runner.invoke(app, ["sweep", "show", "nope", "--store", str(tmp_path)])
    assert res.exit_code == 1


def test_dataset_build_and_show(tmp_path):
    store = LocalStore(tmp_path)
    for rid, last, p in (("good", -10.0, 0.001), ("flat", -50.0, 0.4)):
        m = run_manifest(
            rid,
            RunStats(episodes=10, first10_mean=-60.0, last10_mean=last, improvement_p=p),
            env_id="Pend",
            candidate="C12",
            budget=1,
            action_layout={"sizes": [0]},
            transitions=1234,
        )
        store.put_json(manifest_key(rid), m.model_dump())
    store.put_json(sweep_runs_key("sw"), ["good", "flat"])
    res = runner.invoke(app, ["dataset", "build", "ds", "--sweep", "sw", "--store", str(tmp_path)], terminal_width=200)
    assert res.exit_code == 0, res.stdout
    assert "1,234" in res.stdout and "dropped flat" in res.stdout and "no significant improvement" in res.stdout
    res = runner.invoke(app, ["dataset", "show", "ds", "--store", str(tmp_path), "-o", "json"])
    shown = json.loads(res.stdout.strip().splitlines()[-1])
    assert [r["run_id"] for r in shown["runs"] if r["included"]] == ["good"]
    res = runner.invoke(app, ["dataset", "build", "x", "--sweep", "none", "--store", str(tmp_path)])
    assert res.exit_code == 2  # a sweep that planned no runs: permanent (ldm_core.errors)


def test_dataset_show_reports_the_final_policy_check_apart_and_sweep_show_the_versions(tmp_path):
    from ldm_core.data.schema import FinalPolicyEval

    store = LocalStore(tmp_path)
    for rid, final in (("good", 480.0), ("degenerate", 9.4)):
        m = run_manifest(
            rid,
            RunStats(episodes=20, first10_mean=20.0, last10_mean=400.0, improvement_p=1e-6),
            obs_layout={},
            action_layout={},
            transitions=10,
            versions={"stable-baselines3": "2.9.2"},
            final_policy=FinalPolicyEval(rollouts=1, episodes=1, seed=0, returns=[[final]], mean=final),
        )
        store.put_json(manifest_key(rid), m.model_dump())
    store.put_json(sweep_runs_key("sw"), ["good", "degenerate"])
    store.put_json(
        sweep_result_key("sw"),
        {
            "trials": [],
            "failed": [],
            "topN": 1,
            "selection": ["C8"],
            "ranking": {"order": ["C8"], "points": {"C8": 0}, "pairwise": {"C8": {}}},
        },
    )
    res = runner.invoke(
        app, ["dataset", "build", "d", "--sweep", "sw", "--store", str(tmp_path)], env={"COLUMNS": "200"}
    )
    assert res.exit_code == 0, res.output
    assert "final-policy check" in res.output and "9.4" in res.output and "400" in res.output
    assert "final policy below its training" in res.output
    res = runner.invoke(
        app,
        ["dataset", "build", "p", "--sweep", "sw", "--store", str(tmp_path), "--paper-rules-only"],
        env={"COLUMNS": "200"},
    )
    assert res.exit_code == 0 and "final-policy check: off" in res.output and "below its training" not in res.output
    res = runner.invoke(app, ["sweep", "show", "sw", "--store", str(tmp_path)], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "stable-baselines3 2.9.2" in res.output
