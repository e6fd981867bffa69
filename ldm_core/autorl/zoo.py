"""Reference policies and selected candidates in the layouts the RL Baselines3 Zoo and `huggingface_sb3` use.

`export_policy` writes one reference run as the files of an rl-zoo3 / huggingface_sb3 model repository:

    <algo>-<env name>.zip      the SB3 model (the run's `policy.zip`, unchanged), named as `huggingface_sb3.ModelName`
    config.yml                 the hyperparameters as rl-zoo3 saves them (n_envs, n_timesteps, policy, the candidate's)
    args.yml, env_kwargs.yml   what `rl_zoo3.enjoy` reads beside config.yml (algo, env, seed; no env kwargs)
    results.json               the final-policy protocol result, in huggingface_sb3's fields (mean/std reward, …)
    train_eval_metrics.zip     the run's training episode returns (rl-zoo3 downloads and extracts this file)
    README.md                  the model card: huggingface_sb3's metadata (library stable-baselines3, tags, the
                               mean_reward model-index) and the run: candidate, hyperparameters, library versions

`zoo_hyperparams` gives the selected candidates of a sweep as rl-zoo3 hyperparameter files (`hyperparams/<algo>.yml`:
env id → hyperparameters), one per candidate in rank order (`ldmctl sweep show NAME -o zoo`).
"""

from __future__ import annotations

import io
import json
import statistics
import zipfile
from pathlib import Path
from typing import Any

import yaml

from ldm_core.autorl.candidates import get_candidate, policy_class
from ldm_core.data.schema import RunManifest
from ldm_core.layout import run_policy_key
from ldm_core.storage import ObjectNotFound, Store


class PolicyExportError(ValueError):
    """A run that cannot be exported; the message names what is missing."""


def zoo_algo(candidate_id: str) -> str:
    """rl-zoo3's algorithm key of a candidate (its SB3 class name in lower case: ppo, sac, qrdqn, …)."""
    return get_candidate(candidate_id).cls.split(":")[1].lower()


def env_name(env_id: str) -> str:
    """The env part of a huggingface_sb3 model name (its `EnvironmentName` rule: '/' → '-', 'module:Env' → 'Env')."""
    return env_id.replace("/", "-").split(":")[-1]


def model_name(candidate_id: str, env_id: str) -> str:
    """`<algo>-<env name>`: the repository and file name huggingface_sb3 and rl-zoo3 use."""
    return f"{zoo_algo(candidate_id)}-{env_name(env_id)}"


def hyperparams(candidate_id: str, observation_space: dict | None, n_envs: int, n_timesteps: int) -> dict[str, Any]:
    """One env's entry of an rl-zoo3 hyperparameter file: n_envs, n_timesteps, the policy alias SB3 was given
    (from the observation space; omitted when it is not known) and the candidate's non-default kwargs."""
    entry: dict[str, Any] = {"n_envs": n_envs, "n_timesteps": n_timesteps}
    if observation_space is not None:
        entry["policy"] = policy_class(observation_space)
    entry.update(get_candidate(candidate_id).kwargs)
    return dict(sorted(entry.items()))


def _yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


def results(run: RunManifest) -> dict[str, Any]:
    """huggingface_sb3's results.json of the run's final-policy protocol evaluation."""
    final = run.final_policy
    if final is None:
        raise PolicyExportError(f"run {run.run_id} has no final-policy evaluation (written before it existed)")
    flat = [r for rollout in final.returns for r in rollout]
    return {
        "mean_reward": final.mean,
        "std_reward": statistics.pstdev(flat) if flat else 0.0,
        "is_deterministic": True,
        "n_eval_episodes": len(flat),
        "eval_datetime": run.created,
    }


def model_card(run: RunManifest, config: dict[str, Any], result: dict[str, Any]) -> str:
    """The card: huggingface_sb3's metadata (same library, tags and model-index) and the run's provenance."""
    from huggingface_hub import ModelCard, ModelCardData, metadata_eval_result

    name, algo_key = model_name(run.candidate, run.env_id), zoo_algo(run.candidate)
    algo = get_candidate(run.candidate).algorithm
    module, cls = get_candidate(run.candidate).cls.split(":")
    score = f"{result['mean_reward']:.2f} +/- {result['std_reward']:.2f}"
    data = ModelCardData(
        library_name="stable-baselines3",
        tags=[run.env_id, "deep-reinforcement-learning", "reinforcement-learning", "stable-baselines3", "ldm"],
        **metadata_eval_result(
            model_pretty_name=name,
            task_pretty_name="reinforcement-learning",
            task_id="reinforcement-learning",
            metrics_pretty_name="mean_reward",
            metrics_id="mean_reward",
            metrics_value=score,
            dataset_pretty_name=run.env_id,
            dataset_id=run.env_id,
        ),
    )
    versions = "\n".join(f"| {k} | {v} |" for k, v in sorted(run.versions.items())) or "| (not recorded) | |"
    wrappers = ", ".join(w.get("type", str(w)) for w in run.learner_wrappers or []) or "none"
    body = "\n\n".join(
        [
            f"# {algo} agent playing {run.env_id}",
            f"A reference policy trained by LDM's AutoRL: candidate {run.candidate} ({algo}), seed {run.seed}, "
            f"{run.budget:,} transitions over {run.num_envs} sub-env(s) of library `{run.library}`; "
            f"run `{run.run_id}`.",
            f"Evaluation (LDM's final-policy protocol: {result['n_eval_episodes']} episodes, deterministic): "
            f"mean reward **{score}**. Training return, first → last 10% of episodes: "
            f"{run.stats.first10_mean:.4g} → {run.stats.last10_mean:.4g}. Learner wrappers: {wrappers}.",
            "## Usage (with SB3 RL Zoo)",
            f"```\npython -m rl_zoo3.load_from_hub --algo {algo_key} --env {run.env_id} -orga USER -f logs/"
            f"\npython -m rl_zoo3.enjoy --algo {algo_key} --env {run.env_id} -f logs/\n```",
            f"Or directly: `from {module} import {cls}; {cls}.load('{name}.zip')`.",
            "## Hyperparameters (config.yml)",
            f"```yaml\n{_yaml(config)}```",
            "## Library versions",
            "| package | version |\n|---|---|\n" + versions,
        ]
    )
    return str(ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}\n"))


def export_policy(store: Store, run: RunManifest, directory: str | Path) -> Path:
    """Write the run's policy and its card in the rl-zoo3 / huggingface_sb3 layout into `directory`; returns
    the model zip's path."""
    try:
        policy = store.get_bytes(run.policy_key or run_policy_key(run.run_id))
    except ObjectNotFound:
        raise PolicyExportError(
            f"run {run.run_id} has no saved policy ({store.url(run_policy_key(run.run_id))})"
        ) from None
    try:
        returns = store.get_bytes(run.episode_returns_key)
    except ObjectNotFound:
        returns = json.dumps({"returns": []}).encode()
    config = hyperparams(run.candidate, run.observation_space, run.num_envs, run.budget)
    result = results(run)
    args = {"algo": zoo_algo(run.candidate), "env": run.env_id, "env_kwargs": None, "seed": run.seed}
    metrics = io.BytesIO()
    with zipfile.ZipFile(metrics, "w") as z:
        z.writestr("episode_returns.json", returns)
    dest = Path(directory)
    dest.mkdir(parents=True, exist_ok=True)
    zip_path = dest / f"{model_name(run.candidate, run.env_id)}.zip"
    files: dict[Path, bytes] = {
        zip_path: policy,
        dest / "config.yml": _yaml(config).encode(),
        dest / "args.yml": _yaml(args).encode(),
        dest / "env_kwargs.yml": _yaml({}).encode(),
        dest / "results.json": json.dumps(result).encode(),
        dest / "train_eval_metrics.zip": metrics.getvalue(),
        dest / "README.md": model_card(run, config, result).encode(),
    }
    for path, data in files.items():
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    return zip_path


def zoo_hyperparams(
    result: dict[str, Any], trials: list[dict[str, Any]], runs: list[RunManifest], catalog: dict[str, Any] | None
) -> str:
    """The selected candidates of a sweep `result` as rl-zoo3 hyperparameter files, one YAML document per
    candidate in rank order, each `env id → hyperparameters`: from the candidate's reference `runs` where they
    are done (their budget and sub-envs), else from its `trials` (TrialResult records: the sweep's budget; the
    policy alias from the probe `catalog`'s observation spaces)."""
    spaces = {r["id"]: r.get("observation_space") for r in (catalog or {}).get("envs", [])}
    docs = []
    for rank, cid in enumerate(result["selection"], 1):
        envs = {
            t["env_id"]: hyperparams(cid, spaces.get(t["env_id"]), t["num_envs"], t["budget"])
            for t in trials
            if t["candidate"] == cid
        }
        envs |= {
            r.env_id: hyperparams(cid, r.observation_space, r.num_envs, r.budget) for r in runs if r.candidate == cid
        }
        head = f"# rl-zoo3 hyperparams/{zoo_algo(cid)}.yml — sweep {result['sweep']}, candidate {cid} (rank {rank})\n"
        docs.append(head + _yaml(dict(sorted(envs.items()))))
    return "---\n".join(docs)
