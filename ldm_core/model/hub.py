"""The model in the Hugging Face layout: `LDMHub` loads a saved model through `huggingface_hub`'s own mixin,
`write_model_card` writes its README.md (YAML metadata + evaluation table), `export_model` copies a trained
model out of a PretrainJob's output, `push_model` uploads such a folder to the Hub.

A model folder written by `ldm_core.model.checkpoint.save_model` (``config.json`` with the `LDMConfig` fields
at the top level, ``model.safetensors``) is what `PyTorchModelHubMixin.from_pretrained` reads: it builds the
dataclass from ``config.json`` (ignoring our extra keys) and loads the safetensors weights itself, so a user
needs `huggingface_hub` and this class, not our loader::

    from ldm_core.model.hub import LDMHub
    model = LDMHub.from_pretrained("exported/")        # or "user/repo" on the Hub

No ``from __future__ import annotations`` here: the mixin reads the ``config`` annotation at class creation
and must see the dataclass itself, not its name.
"""

from pathlib import Path
from typing import Any

from huggingface_hub import EvalResult, ModelCard, ModelCardData, PyTorchModelHubMixin

from ldm_core.errors import PermanentError, TemporaryError
from ldm_core.model.checkpoint import CONFIG, WEIGHTS
from ldm_core.model.ldm import LDM, LDMConfig
from ldm_core.storage import Store, open_store

CARD = "README.md"
LIBRARY = "ldm"
TAGS = ["reinforcement-learning", "offline-reinforcement-learning", "generalist-agent", "transformer", "ldm"]


class LDMHub(LDM, PyTorchModelHubMixin, library_name=LIBRARY, tags=TAGS):
    """An `LDM` that `huggingface_hub` saves and loads (`from_pretrained` / `save_pretrained` / `push_to_hub`)."""

    def __init__(self, config: LDMConfig) -> None:
        super().__init__(config)


class HubError(PermanentError, ValueError):
    """An export or push that cannot be done; the message names what is missing."""


class PushFailed(TemporaryError, RuntimeError):
    """The Hub refused an upload or could not be reached; the message is the client's error in one line."""


def _eval_results(evaluation: Any) -> list[EvalResult]:
    """The model-index entries of one evaluation: per env, the mean return and the normalised score."""
    results = []
    for env in sorted(evaluation.envs, key=lambda e: e.key):
        metrics = [("mean_reward", env.mean_return), ("normalized_score", env.score)]
        for metric, value in metrics:
            if value is None:
                continue
            results.append(
                EvalResult(
                    task_type="reinforcement-learning",
                    task_name="reinforcement-learning",
                    dataset_type=env.env_id,
                    dataset_name=env.key,
                    metric_type=metric,
                    metric_name=metric.replace("_", " "),
                    metric_value=round(float(value), 4),
                    metric_config=evaluation.name,
                )
            )
    return results


def model_card(model_name: str, config: dict, dataset: str, evaluations: list[Any]) -> ModelCard:
    """The card of a model trained on `dataset`: YAML metadata (library, tags, datasets, model-index of the
    `evaluations`) and a body with the architecture and each evaluation's per-env table."""
    from ldm_core.evaluate.report import env_table
    from ldm_core.evaluate.scores import summarize

    data = ModelCardData(
        library_name=LIBRARY,
        tags=TAGS,
        datasets=[dataset] if dataset else None,
        model_name=model_name,
        eval_results=[r for ev in evaluations for r in _eval_results(ev)] or None,
    )
    arch = (
        f"{config['n_layer']} layers × {config['n_head']} heads × {config['dim']} hidden, "
        f"context {config['context']} transitions, {config.get('params', {}).get('total', 0) / 1e6:.1f}M parameters"
    )
    parts = [
        f"# {model_name}",
        "A Large Decision Model (LDM): one decoder-only Llama transformer policy, one token per transition, "
        "pretrained offline on trajectories of many RL environment libraries.",
        f"Architecture: {arch}. Trained on dataset `{dataset}`.",
        "## Load it",
        "```python\nfrom ldm_core.model.hub import LDMHub\n\n"
        f'model = LDMHub.from_pretrained("{model_name}")  # huggingface_hub.PyTorchModelHubMixin\n```',
        "Deploy it with `ldm_core.model.policy.Policy` (KV cache, action-space mask, argmax).",
    ]
    for ev in evaluations:
        s = summarize(ev.scores)
        parts += [
            f"## Evaluation `{ev.name}`",
            f"{ev.rollouts} rollouts × {ev.episodes} episodes per env; envs at ≥ 80% of reference: "
            f"{s.counts[80]} of {s.envs}, ≥ 100%: {s.counts[100]}.",
            env_table(ev).markdown(),
        ]
    if not evaluations:
        parts.append("Not evaluated yet (`ldmctl evaluate`, then `ldmctl model export` again).")
    return ModelCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n\n".join(parts) + "\n")


def write_model_card(model_dir: Store, model_name: str, dataset: str, evaluations: list[Any] | None = None) -> None:
    """Write the model card README.md beside the config and weights saved in `model_dir`."""
    config = model_dir.get_json(CONFIG)
    model_dir.put_bytes(CARD, str(model_card(model_name, config, dataset, evaluations or [])).encode())


def refresh_model_card(output: Store, dataset: str) -> None:
    """Write the card of the final model in a PretrainJob output (`model/`), named after the output and carrying
    every evaluation stored there: at the trainer's final save and after each evaluation."""
    from ldm_core.layout import MODEL

    name = output.uri.rstrip("/").rsplit("/", 1)[-1]
    write_model_card(output.sub(MODEL), name, dataset, evaluations_of(output))


def evaluations_of(output: Store, names: list[str] | None = None) -> list[Any]:
    """The evaluations stored in a PretrainJob output (`names`: only those; each must exist)."""
    from ldm_core.evaluate.result import EVAL_PREFIX, EvaluationResult, evaluation_key

    stored = sorted(k.split("/")[1] for k in output.list(f"{EVAL_PREFIX}/") if k.endswith("/evaluation.json"))
    missing = [n for n in names or [] if n not in stored]
    if missing:
        raise HubError(f"--evaluation: no evaluation named {missing[0]!r} (have: {', '.join(stored) or 'none'})")
    return [EvaluationResult.model_validate(output.get_json(evaluation_key(n))) for n in names or stored]


def export_model(
    model_dir: Store, directory: str | Path, model_name: str, dataset: str, evaluations: list[Any]
) -> Path:
    """Copy the model saved in `model_dir` into the local `directory` with a fresh model card; returns it."""
    dest = Path(directory)
    dest.mkdir(parents=True, exist_ok=True)
    for name in (WEIGHTS, CONFIG):
        tmp = dest / f".{name}.tmp"
        tmp.write_bytes(model_dir.get_bytes(name))
        tmp.replace(dest / name)
    write_model_card(open_store(str(dest)), model_name, dataset, evaluations)
    return dest


def push_model(directory: str | Path, repo: str, token: str | None = None) -> str:
    """Upload an exported model folder to the Hub repo `repo` (created if absent); returns the commit URL.
    Needs a token (`token`, else HF_TOKEN or a saved `hf auth login`) and a network."""
    from huggingface_hub import HfApi, get_token

    token = token or get_token()
    if not token:
        raise HubError("--push: no Hugging Face token (set HF_TOKEN or run `hf auth login`)")
    api = HfApi(token=token)
    try:
        api.create_repo(repo, exist_ok=True)
        info = api.upload_folder(folder_path=str(directory), repo_id=repo, commit_message="LDM model export")
    except Exception as exc:  # the hub client raises requests/httpx/HfHubHTTPError alike: one line each
        first = (str(exc).splitlines() or [""])[0]
        raise PushFailed(f"--push {repo}: {type(exc).__name__}: {first}") from None
    return str(info)
