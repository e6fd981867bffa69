"""Checkpoint objects in a store: `latest` written last, rotation, and clear errors for broken state."""

from __future__ import annotations

import pytest
import torch

from ldm_core.storage import StorageError, open_store
from ldm_core.train.checkpoint import LATEST, checkpoint_key, load_latest, save_checkpoint


def test_latest_moves_after_each_whole_checkpoint_and_old_ones_are_pruned(tmp_path) -> None:
    store = open_store(str(tmp_path))
    assert load_latest(store) is None
    for step in (10, 20, 30):
        save_checkpoint(store, step, {"step": step, "w": torch.full((3,), float(step))}, keep=2)
        assert store.get_json(LATEST) == {"step": step, "key": checkpoint_key(step)}
    assert store.list("checkpoints/") == [LATEST, checkpoint_key(20), checkpoint_key(30)]
    state = load_latest(store)
    assert state is not None and state["step"] == 30 and torch.equal(state["w"], torch.full((3,), 30.0))


def test_broken_checkpoints_fail_naming_the_object(tmp_path) -> None:
    store = open_store(str(tmp_path))
    save_checkpoint(store, 5, {"step": 5}, keep=1)
    store.put_bytes(checkpoint_key(5), b"truncated")
    with pytest.raises(StorageError, match="step-00000005.pt cannot be loaded"):
        load_latest(store)
    store.delete(checkpoint_key(5))
    with pytest.raises(StorageError, match="points at checkpoints/step-00000005.pt"):
        load_latest(store)


def test_checkpoints_never_unpickle_arbitrary_objects(tmp_path) -> None:
    store = open_store(str(tmp_path))
    save_checkpoint(store, 1, {"step": 1, "payload": object()}, keep=1)  # not a tensor / plain container
    with pytest.raises(StorageError, match="cannot be loaded"):
        load_latest(store)
