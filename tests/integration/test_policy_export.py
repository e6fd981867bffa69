"""`ldmctl policy export`: a real reference run's policy in the rl-zoo3 / huggingface_sb3 layout loads with
`PPO.load` and through rl-zoo3 (its `load_from_hub` folder layout, then `rl_zoo3.enjoy` in a subprocess); the card
parses with huggingface_sb3's metadata; `ldmctl sweep show -o zoo` prints rl-zoo3 hyperparameter YAML."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from huggingface_hub import ModelCard
from typer.testing import CliRunner

from ldm_core.autorl.refrun import run_reference
from ldm_core.cli import app
from ldm_core.layout import sweep_result_key, sweep_runs_key, trial_key
from ldm_core.specs.refpolicy import RefPolicyRunSpec
from ldm_core.storage import LocalStore


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    """A real reference run: PPO (C8) on CartPole-v1, one update."""
    root = tmp_path_factory.mktemp("store")
    spec = RefPolicyRunSpec(library="classic-control", envId="CartPole-v1", candidate="C8", budget=2048, numEnvs=1)
    return LocalStore(root), run_reference(spec, LocalStore(root))


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    store, manifest = run
    out = tmp_path_factory.mktemp("zoo")
    res = CliRunner().invoke(app, ["policy", "export", manifest.run_id, str(out), "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    return out


def test_the_files_huggingface_sb3_publishes_and_ppo_load(run, exported: Path) -> None:
    from stable_baselines3 import PPO

    store, manifest = run
    assert {p.name for p in exported.iterdir()} == {
        "ppo-CartPole-v1.zip",
        "config.yml",
        "args.yml",
        "env_kwargs.yml",
        "results.json",
        "train_eval_metrics.zip",
        "README.md",
    }
    model = PPO.load(exported / "ppo-CartPole-v1.zip", device="cpu")
    obs = np.random.default_rng(0).uniform(-0.05, 0.05, (16, 4)).astype(np.float32)
    teacher = PPO.load(store.root / manifest.policy_key, device="cpu")
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], teacher.predict(obs, deterministic=True)[0]
    )
    config = yaml.safe_load((exported / "config.yml").read_text())
    assert config == {"n_envs": 1, "n_timesteps": 2048, "policy": "MlpPolicy"}  # C8: PPO's defaults
    results = json.loads((exported / "results.json").read_text())
    assert results["mean_reward"] == pytest.approx(manifest.final_policy.mean)
    assert results["n_eval_episodes"] == sum(len(r) for r in manifest.final_policy.returns)


def test_the_card_carries_huggingface_sb3s_metadata_and_the_run(run, exported: Path) -> None:
    _, manifest = run
    card = ModelCard.load(str(exported / "README.md"))
    assert card.data.library_name == "stable-baselines3"
    assert {"CartPole-v1", "reinforcement-learning", "stable-baselines3"} <= set(card.data.tags)
    (result,) = card.data.eval_results
    assert result.metric_type == "mean_reward" and result.dataset_type == "CartPole-v1"
    assert str(result.metric_value).startswith(f"{manifest.final_policy.mean:.2f} +/- ")
    assert f"| stable-baselines3 | {manifest.versions['stable-baselines3']} |" in card.text
    assert "candidate C8 (PPO)" in card.text


def test_rl_zoo3_downloads_and_enjoys_it(exported: Path, tmp_path: Path, monkeypatch) -> None:
    """rl-zoo3's own download code lays the files out (the Hub replaced by the export folder: a missing file is
    the Hub's 404), then `python -m rl_zoo3.enjoy` loads the policy and plays CartPole with it."""
    load_from_hub = pytest.importorskip("rl_zoo3.load_from_hub")
    from requests.exceptions import HTTPError

    def from_folder(repo_id: str, filename: str) -> str:
        assert repo_id == "ldm/ppo-CartPole-v1"
        if not (exported / filename).exists():
            raise HTTPError(f"404: {filename}")
        return str(exported / filename)

    monkeypatch.setattr(load_from_hub, "load_from_hub", from_folder)
    load_from_hub.download_from_hub(
        "ppo", load_from_hub.EnvironmentName("CartPole-v1"), 1, str(tmp_path / "logs"), "ldm"
    )
    assert (tmp_path / "logs" / "ppo" / "CartPole-v1_1" / "CartPole-v1.zip").exists()
    enjoy = [
        sys.executable,
        "-m",
        "rl_zoo3.enjoy",
        "--algo",
        "ppo",
        "--env",
        "CartPole-v1",
        "-f",
        str(tmp_path / "logs"),
    ]
    proc = subprocess.run(
        [*enjoy, "--exp-id", "1", "--no-render", "-n", "300", "--deterministic"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Loading" in proc.stdout and "Episode Reward" in proc.stdout


def test_sweep_show_zoo_prints_rl_zoo3_hyperparameters(run) -> None:
    """The selected candidates of a sweep result as rl-zoo3's hyperparams/<algo>.yml: from the reference run
    where it is done, else from the trial (the policy alias from the probe catalog)."""
    store, manifest = run
    trial = {"id": "t1", "library": "classic-control", "env_id": "Acrobot-v1", "candidate": "C9", "seed": 0}
    store.put_json(trial_key("s", "t1"), trial | {"budget": 5000, "num_envs": 2, "returns": [], "last10": []})
    store.put_json(
        "catalogs/classic-control.json",
        {"envs": [{"id": "Acrobot-v1", "observation_space": manifest.observation_space}]},
    )
    store.put_json(
        sweep_result_key("s"),
        {"sweep": "s", "library": "classic-control", "selection": ["C8", "C9"], "trials": [trial], "failed": []},
    )
    store.put_json(sweep_runs_key("s"), [manifest.run_id])
    res = CliRunner().invoke(app, ["sweep", "show", "s", "-o", "zoo", "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    ppo_c8, ppo_c9 = list(yaml.safe_load_all(res.stdout))
    assert ppo_c8 == {"CartPole-v1": {"n_envs": 1, "n_timesteps": 2048, "policy": "MlpPolicy"}}
    assert ppo_c9["Acrobot-v1"] == {
        "batch_size": 512,
        "ent_coef": 0.01,
        "gae_lambda": 0.97,
        "n_envs": 2,
        "n_epochs": 4,
        "n_steps": 4000,
        "n_timesteps": 5000,
        "policy": "MlpPolicy",
    }
    assert "# rl-zoo3 hyperparams/ppo.yml — sweep s, candidate C9 (rank 2)" in res.stdout


def test_a_run_without_a_manifest_is_named(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["policy", "export", "nope", str(tmp_path / "x"), "--store", str(tmp_path)])
    assert res.exit_code == 2 and "run 'nope' has no manifest" in res.output
