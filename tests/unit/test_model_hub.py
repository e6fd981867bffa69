"""The model in the Hugging Face layout: `ldmctl model export` → huggingface_hub's own mixin loads the same
model (same logits), the card parses with `huggingface_hub.ModelCard`, `--push` fails cleanly offline."""

from __future__ import annotations

import json

import pytest
import torch
from helpers.evaluations import cartpole_evaluation
from huggingface_hub import ModelCard, PyTorchModelHubMixin
from test_model_rollouts import make_batch, rollout
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.evaluate.result import evaluation_key
from ldm_core.model.checkpoint import load_model, save_model
from ldm_core.model.hub import LDMHub, refresh_model_card
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset
from ldm_core.storage import open_store


@pytest.fixture()
def job(tmp_path):
    """A PretrainJob output: a tiny trained-from-scratch model saved as the trainer saves it, its summary, and
    one stored evaluation."""
    torch.manual_seed(0)
    model = LDM(get_preset("tiny")).eval()
    out = open_store(str(tmp_path / "job"))
    save_model(model, out.sub("model"))
    refresh_model_card(out, "store/datasets/d/manifest.json")  # as the trainer's final save: no evaluation yet
    out.put_json("summary.json", {"dataset": "store/datasets/d/manifest.json", "step": 1})
    evaluation = cartpole_evaluation("main", "store/datasets/d/manifest.json", [[480.0, 500.0], [490.0, 470.0]])
    out.put_json(evaluation_key("main"), evaluation.model_dump(mode="json"))
    return tmp_path / "job", model


def test_export_loads_back_through_the_hub_mixin_with_identical_logits(job, tmp_path) -> None:
    path, model = job
    batch = make_batch([rollout("CartPole-v1", 9, seed=1), rollout("Pendulum-v1", 7, seed=2)])
    res = CliRunner().invoke(app, ["model", "export", str(path), str(tmp_path / "hf")])
    assert res.exit_code == 0, res.output
    assert {p.name for p in (tmp_path / "hf").iterdir()} == {"config.json", "model.safetensors", "README.md"}
    loaded = LDMHub.from_pretrained(str(tmp_path / "hf"))  # huggingface_hub reads config.json and the weights
    assert isinstance(loaded, PyTorchModelHubMixin) and isinstance(loaded, LDM)
    assert loaded.cfg == model.cfg and not loaded.training
    with torch.no_grad():
        torch.testing.assert_close(loaded.logits(loaded(batch)), model.logits(model(batch)), rtol=0, atol=0)
    # our own loader reads the same folder
    torch.testing.assert_close(load_model(tmp_path / "hf")(batch), model(batch), rtol=0, atol=0)


def test_the_card_parses_with_its_metadata_and_evaluation(job, tmp_path) -> None:
    path, _ = job
    trained = ModelCard.load(str(path / "model" / "README.md"))  # the trainer's final save: no evaluation yet
    assert trained.data.library_name == "ldm" and trained.data.eval_results is None
    assert CliRunner().invoke(app, ["model", "export", str(path), str(tmp_path / "hf")]).exit_code == 0
    card = ModelCard.load(str(tmp_path / "hf" / "README.md"))
    assert card.data.library_name == "ldm"
    assert "reinforcement-learning" in card.data.tags
    assert card.data.datasets == ["store/datasets/d/manifest.json"]
    metrics = {(r.dataset_name, r.metric_type): r.metric_value for r in card.data.eval_results}
    assert metrics[("classic-control/CartPole-v1", "mean_reward")] == 485.0
    assert metrics[("classic-control/CartPole-v1", "normalized_score")] == pytest.approx((485 - 20) / 440, abs=1e-4)
    assert "| classic-control | CartPole-v1 | 485.00 |" in card.text
    refresh_model_card(open_store(str(path)), "store/datasets/d/manifest.json")  # as after an evaluation
    assert ModelCard.load(str(path / "model" / "README.md")).data.eval_results == card.data.eval_results


def test_export_errors_name_what_is_missing(job, tmp_path, monkeypatch) -> None:
    path, _ = job
    runner = CliRunner()
    res = runner.invoke(app, ["model", "export", str(path), str(tmp_path / "x"), "--evaluation", "nope"])
    assert res.exit_code == 2 and "no evaluation named 'nope' (have: main)" in res.output
    res = runner.invoke(app, ["model", "export", str(tmp_path / "none"), str(tmp_path / "x")])
    assert res.exit_code == 2 and "no model at" in res.output
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))  # no saved login
    res = runner.invoke(app, ["model", "export", str(path), str(tmp_path / "x"), "--push", "me/ldm"])
    assert res.exit_code == 2 and "--push: no Hugging Face token" in res.output
    assert json.loads((tmp_path / "x" / "config.json").read_text())["format"] == "ldm-model/v2"  # exported anyway
    # a token but no network: the Hub client's error, in one line naming the repo
    monkeypatch.setenv("HF_TOKEN", "hf_offline")
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    res = runner.invoke(app, ["model", "export", str(path), str(tmp_path / "x"), "--push", "me/ldm"])
    assert res.exit_code == 1 and "--push me/ldm:" in res.output
