"""A store on a disk that is full from the start (a real 64 KiB tmpfs, filled): the run reports the write that
failed, not the failure record it could not write either (issue 28 item 9)."""

from __future__ import annotations

import errno
import os

from ldm_core.cli import app
from ldm_core.cli.common import run_cli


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
    spec = tmp_path / "lib.yaml"
    spec.write_text(
        "apiVersion: ldm.dev/v1alpha1\nkind: EnvLibrary\nmetadata: {name: cc}\n"
        f"spec: {{envIds: [CartPole-v1], storage: {{uri: {store}}}}}\n"
    )
    code = run_cli(app, ["apply", "-f", str(spec), "--local"])
    err = " ".join(capsys.readouterr().err.split())
    errors = [line for line in err.split("error: ")[1:]]
    assert code == 1 and len(errors) == 1, err
    first = f"cannot write {store}/leases/catalogs/cc.json.lease.json"  # the probe's first write: its lease
    assert first in errors[0] and "No space left on device (ENOSPC)" in errors[0], errors
    assert "failed.json" not in err, err  # not the failure record it could not write either
