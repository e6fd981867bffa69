"""A store on a disk that is full from the start (a real 64 KiB tmpfs, filled): the run reports the write that
failed, not the failure record it could not write either (issue 28 item 9)."""

from __future__ import annotations

import errno
import os

from helpers.specs import apply_library


def fill(disk) -> None:
    """Write one file until the disk has no byte left."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 512)
    except OSError as exc:
        assert exc.errno == errno.ENOSPC
    finally:
        os.close(fd)


def test_a_full_disk_reports_the_write_that_failed(tiny_disk, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("LDM_RETRY_BACKOFF_S", "0.1")
    store = tiny_disk / "store"
    store.mkdir()
    fill(tiny_disk)
    code, err = apply_library(tmp_path / "lib.yaml", capsys, "cc", ["CartPole-v1"], store)
    errors = [line for line in err.split("error: ")[1:]]
    assert code == 1 and len(errors) == 1, err
    first = f"cannot write {store}/leases/catalogs/cc.json.lease.json"  # the probe's first write: its lease
    assert first in errors[0] and "No space left on device (ENOSPC)" in errors[0], errors
    assert "failed.json" not in err, err  # not the failure record it could not write either
