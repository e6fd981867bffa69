"""Model checkpoints: one directory (local path, or any `Store`) holding everything needed to rebuild an LDM.

Layout: ``model.safetensors`` (weights, no pickle) and ``config.json`` (the `LDMConfig` fields with its
tokenizer settings at the top level, beside ``format`` and the parameter counts). That is also the Hugging Face
layout `huggingface_hub.PyTorchModelHubMixin` loads (`ldm_core.model.hub`), which ignores the extra keys.
Both are written atomically and ``config.json`` last, so a directory with a ``config.json`` is complete.
Loading needs only ``ldm_core.model``, not the training code. Format v1 (the config nested under ``config``)
still loads.
Training state (optimizer, step, loader position) is the trainer's business and lives beside it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ldm_core.errors import PermanentError
from ldm_core.model.ldm import LDM, LDMConfig
from ldm_core.storage import ObjectNotFound, Store, open_store

FORMAT = "ldm-model/v2"
FORMAT_V1 = "ldm-model/v1"  # the LDMConfig nested under "config"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"


class CheckpointError(PermanentError, ValueError):
    """A checkpoint directory that cannot be loaded; the message names it."""


def _store(where: str | Path | Store) -> Store:
    return where if isinstance(where, Store) else open_store(str(where))


def save_model(model: LDM, where: str | Path | Store) -> None:
    """Write `model`'s weights and config to the directory / store `where`."""
    store = _store(where)
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    store.put_bytes(WEIGHTS, st_save(state, metadata={"format": FORMAT}))
    store.put_json(CONFIG, {"format": FORMAT, **model.cfg.to_json(), "params": model.param_breakdown()})


def load_config(where: str | Path | Store) -> LDMConfig:
    """The `LDMConfig` saved in a checkpoint."""
    store = _store(where)
    try:
        meta = store.get_json(CONFIG)
    except ObjectNotFound:
        raise CheckpointError(f"no model checkpoint at {store.url(CONFIG)} (missing {CONFIG})") from None
    if meta.get("format") not in (FORMAT, FORMAT_V1):
        raise CheckpointError(f"{store.url(CONFIG)}: format {meta.get('format')!r}, expected {FORMAT!r}")
    fields = {f.name for f in dataclasses.fields(LDMConfig)}
    config = {k: v for k, v in (meta["config"] if meta["format"] == FORMAT_V1 else meta).items() if k in fields}
    # saved before the continuous-action code was an option: those models were trained on the linear code
    config["tokenizer"] = {"actions": "linear", **config.get("tokenizer", {})}
    return LDMConfig(**config)


def load_model(where: str | Path | Store, device: torch.device | str = "cpu") -> LDM:
    """Rebuild the LDM saved at `where`, on `device`, in eval mode."""
    store = _store(where)
    cfg = load_config(store)
    try:
        state = st_load(store.get_bytes(WEIGHTS))
    except ObjectNotFound:
        raise CheckpointError(f"model checkpoint {store.url(WEIGHTS)} is missing") from None
    model = LDM(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{store.url(WEIGHTS)} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    return model.to(device).eval()
