"""LocalStore: atomic writes, listing, key safety."""

import pytest

from ldm_core.storage import LocalStore, ObjectNotFound, StorageError


def test_local_store_write_is_atomic(tmp_path, monkeypatch):
    store = LocalStore(tmp_path)
    store.put_bytes("k/obj", b"old")

    def boom(*_):
        raise OSError("disk full")

    monkeypatch.setattr("os.fsync", boom)
    with pytest.raises(OSError):
        store.put_bytes("k/obj", b"new-but-failing")
    assert store.get_bytes("k/obj") == b"old"
    assert store.list("k/") == ["k/obj"] and len(list((tmp_path / "k").iterdir())) == 1


def test_keys_cannot_escape_and_missing_is_named(tmp_path):
    store = LocalStore(tmp_path / "root")
    with pytest.raises(StorageError, match="escapes"):
        store.put_bytes("../evil", b"x")
    with pytest.raises(ObjectNotFound, match="nope"):
        store.get_bytes("nope")
