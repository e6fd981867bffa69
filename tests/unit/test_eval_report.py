"""The report files (Markdown, HTML, PNG, CSV, summary) and `ldmctl report` / `--compare` on a stored evaluation."""

from __future__ import annotations

import csv
import io
import json

import pytest
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.evaluate.report import compare, write_report
from ldm_core.evaluate.result import EnvResult, EvaluationResult, evaluation_key, report_prefix
from ldm_core.storage import open_store


def _result(name: str = "m1", shift: float = 0.0) -> EvaluationResult:
    envs = [
        EnvResult(
            library="classic-control",
            env_id="CartPole-v1",
            episode_returns=[[500.0] * 3, [480.0] * 3],
            poor=20.0,
            reference=60.0,
            anchor_run="r1",
            anchor_candidate="C8",
        ),
        EnvResult(
            library="classic-control",
            env_id="Pendulum-v1",
            episode_returns=[[-300.0 + shift] * 3, [-250.0 + shift] * 3],
            poor=-1300.0,
            reference=-200.0,
            anchor_run="r2",
            anchor_candidate="C12",
            runs_on_env=2,
        ),
        EnvResult(
            library="toy-text",
            env_id="FrozenLake-v1",
            episode_returns=[[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]],
            poor=0.0,
            reference=0.7,
        ),
        EnvResult(
            library="toy-text", env_id="Blackjack-v1", episode_returns=[[1.0] * 3, [0.0] * 3], poor=-0.2, reference=-0.2
        ),
        EnvResult(
            library="minigrid",
            env_id="MiniGrid-Empty-5x5-v0",
            episode_returns=[],
            poor=0.2,
            reference=0.9,
            error="EnvServerError: server died",
        ),
    ]
    return EvaluationResult(
        name=name,
        model=f"/models/{name}/model",
        dataset="/datasets/d/manifest.json",
        rollouts=2,
        episodes=3,
        seed=1000,
        envs=envs,
        wall_s=3.0,
        created="2026-01-01T00:00:00",
    )


def test_scores_of_the_record():
    r = _result()
    s = dict(zip([e.key for e in r.envs], r.scores))
    assert s["classic-control/CartPole-v1"] == pytest.approx((490 - 20) / 40)
    assert s["classic-control/Pendulum-v1"] == pytest.approx((-275 + 1300) / 1100)
    assert s["toy-text/FrozenLake-v1"] == pytest.approx(0.5 / 0.7)
    assert s["toy-text/Blackjack-v1"] is None  # reference == poor
    assert s["minigrid/MiniGrid-Empty-5x5-v0"] is None  # failed


def test_write_report_has_every_section(tmp_path):
    store = open_store(str(tmp_path))
    files = write_report(store, _result())
    prefix = report_prefix("m1")
    md = store.get_bytes(prefix + "report.md").decode()
    for section in (
        "## Headline",
        "## Performance-threshold curve",
        "## Per library",
        "## Per environment",
        "## Notes",
        "≥ 80%",
        "≥ 100%",
        "IQM",
        "95% CI",
        "reference == poor",
        "toy-text/Blackjack-v1",
        "server died",
        "![threshold curve](threshold.png)",
    ):
        assert section in md, section
    assert "Envs at ≥ 80% of reference: **2** of 5" in md  # CartPole (1175%), Pendulum (93%); FrozenLake 71%
    assert store.get_bytes(prefix + "threshold.png")[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.reader(io.StringIO(store.get_bytes(prefix + "threshold.csv").decode())))
    assert rows[0] == ["threshold_pct", "m1"] and len(rows) == 152
    assert rows[1] == ["0", "3"] and rows[81] == ["80", "2"] and rows[101] == ["100", "1"]
    html = store.get_bytes(prefix + "report.html").decode()
    assert "data:image/png;base64," in html and "<table>" in html and "<strong>2</strong>" in html
    summary = store.get_json(prefix + "summary.json")
    assert summary["at_least_80pct"] == 2 and summary["not_scored"] == 2 and len(summary["iqm_ci95"]) == 2
    per_env = list(csv.DictReader(io.StringIO(store.get_bytes(prefix + "scores.csv").decode())))
    assert {r["env_id"] for r in per_env} == {e.env_id for e in _result().envs}
    assert set(files) == {"threshold.png", "threshold.csv", "scores.csv", "report.md", "report.html", "summary.json"}


def test_compare_overlays_curves(tmp_path):
    store = open_store(str(tmp_path))
    files = compare(store, [_result("small", shift=-400.0), _result("large")], name="sizes")
    rows = list(csv.reader(io.StringIO(store.get_bytes("compare/sizes.csv").decode())))
    assert rows[0] == ["threshold_pct", "small", "large"]
    assert rows[81] == ["80", "1", "2"]  # the small model's Pendulum drops below 80%
    assert store.get_bytes("compare/sizes.png")[:4] == b"\x89PNG"
    assert "| small |" in store.get_bytes("compare/sizes.md").decode()
    assert set(files) == {"sizes.md", "sizes.png", "sizes.csv"}
    with pytest.raises(ValueError):
        compare(store, [_result()])


def _stored_model(root, name: str, result: EvaluationResult) -> str:
    out = open_store(str(root / name))
    out.put_json("model/config.json", {"format": "ldm-model/v1"})  # marks a PretrainJob output
    out.put_json(evaluation_key(result.name), result.model_dump(mode="json"))
    return str(root / name)


def test_cli_report_and_compare(tmp_path):
    m1 = _stored_model(tmp_path, "a", _result("a"))
    m2 = _stored_model(tmp_path, "b", _result("b", shift=-400.0))
    runner = CliRunner()
    res = runner.invoke(app, ["report", m1, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["at_least_80pct"] == 2 and summary["report"].endswith("eval/a/report/report.md")
    assert (tmp_path / "a" / "eval" / "a" / "report" / "report.html").is_file()
    res = runner.invoke(app, ["report", "--compare", m1, m2, "--out", str(tmp_path / "cmp"), "--json"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "cmp" / "compare" / "compare.png").is_file()
    res = runner.invoke(app, ["report", str(tmp_path / "nothing-here")])
    assert res.exit_code != 0 and "no model" in res.output


def test_a_score_anchored_outside_the_pipeline_flags_a_weak_reference(tmp_path):
    """Issue 27 item 4: (LDM − random) / (threshold − random), beside the paper's and the teacher's scores; an env at
    ≥ 100% of its reference but < 50% of its threshold 'beats a weak reference'."""
    weak = EnvResult(
        library="classic-control",
        env_id="CartPole-v1",
        episode_returns=[[60.0, 60.0]],
        poor=10.0,
        reference=50.0,
        reward_threshold=475.0,
        random_return=22.0,
    )
    assert weak.score == pytest.approx(1.25) and weak.threshold_score == pytest.approx(38 / 453)
    assert weak.beats_weak_reference
    no_threshold = weak.model_copy(update={"reward_threshold": None})
    solved_by_random = weak.model_copy(update={"random_return": 500.0})
    assert no_threshold.threshold_score is None and solved_by_random.threshold_score is None
    assert not no_threshold.beats_weak_reference
    result = _result()
    result = result.model_copy(update={"envs": [*result.envs, weak]})
    store = open_store(str(tmp_path))
    write_report(store, result)
    prefix = report_prefix(result.name)
    md = store.get_bytes(prefix + "report.md").decode()
    assert "vs threshold" in md and "beats a weak reference" in md and "IQM of threshold-normalised scores" in md
    summary = store.get_json(prefix + "summary.json")
    assert summary["beats_weak_reference"] == ["classic-control/CartPole-v1"] and summary["threshold_scored"] == 1
    row = next(
        r for r in csv.DictReader(io.StringIO(store.get_bytes(prefix + "scores.csv").decode())) if r["reward_threshold"]
    )
    assert float(row["threshold_normalized"]) == pytest.approx(38 / 453)
