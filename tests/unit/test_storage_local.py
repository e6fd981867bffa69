"""LocalStore: atomic writes, listing, key safety, errors that name the key, file modes."""

import errno
import os
import stat

import pytest

from ldm_core.storage import LocalStore, ObjectNotFound, StorageError


def test_local_store_write_is_atomic(tmp_path, monkeypatch):
    store = LocalStore(tmp_path)
    store.put_bytes("k/obj", b"old")

    def boom(*_):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("os.fsync", boom)
    with pytest.raises(StorageError, match=r"cannot write .*k/obj .*No space left on device \(ENOSPC\)"):
        store.put_bytes("k/obj", b"new-but-failing")
    assert store.get_bytes("k/obj") == b"old"
    assert store.list("k/") == ["k/obj"] and len(list((tmp_path / "k").iterdir())) == 1


def test_keys_cannot_escape_and_missing_is_named(tmp_path):
    store = LocalStore(tmp_path / "root")
    with pytest.raises(StorageError, match="escapes"):
        store.put_bytes("../evil", b"x")
    with pytest.raises(ObjectNotFound, match="nope"):
        store.get_bytes("nope")


def test_objects_get_the_umask_mode(tmp_path):
    old = os.umask(0o027)
    try:
        LocalStore(tmp_path).put_bytes("a/b", b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a" / "b").stat().st_mode) == 0o640  # not mkstemp's 0600
    LocalStore(tmp_path).put_bytes("a/c", b"x")
    assert stat.S_IMODE((tmp_path / "a" / "c").stat().st_mode) == 0o666 & ~old


def test_full_disk_names_the_key_and_leaves_nothing(tiny_disk):
    store = LocalStore(tiny_disk)
    store.put_bytes("runs/r/small.json", b"{}")
    with pytest.raises(StorageError) as info:
        store.put_bytes("runs/r/stream-0/shard-0.parquet", os.urandom(256 * 1024))
    msg = str(info.value)
    assert "runs/r/stream-0/shard-0.parquet" in msg and "ENOSPC" in msg and ".tmp" not in msg
    assert store.list() == ["runs/r/small.json"]
    files = sorted(p.name for p in tiny_disk.rglob("*") if p.is_file())
    assert files == ["small.json"]  # no temporary file left behind
