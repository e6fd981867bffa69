"""`ldmctl` as a user meets its errors: one `error:` line naming what failed, the traceback behind --debug."""

from __future__ import annotations

import pytest

from ldm_core.cli import app
from ldm_core.cli.common import run_cli, settings
from ldm_core.train.distributed import free_port


@pytest.fixture
def s3_env(monkeypatch):
    for k, v in {
        "AWS_ACCESS_KEY_ID": "x",
        "AWS_SECRET_ACCESS_KEY": "x",
        "LDM_S3_RETRY_WINDOW": "0",
        "LDM_S3_MAX_ATTEMPTS": "1",
        "COLUMNS": "200",
    }.items():
        monkeypatch.setenv(k, v)
    yield
    settings.debug = False


def test_runtime_error_is_one_line_and_debug_shows_the_traceback(s3_env, capsys):
    store = ["--store", "s3://bucket/p", "--endpoint", f"http://127.0.0.1:{free_port()}"]  # nothing listens
    assert run_cli(app, ["sweep", "show", "s1", *store]) == 1
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "StorageError" in errors[0] and "s3://bucket/p/sweeps/s1/result.json" in errors[0]
    assert "Traceback" not in err and "--debug" in err
    assert run_cli(app, ["--debug", "sweep", "show", "s1", *store]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "s3://bucket/p/sweeps/s1/result.json" in err


def test_usage_errors_and_help_keep_their_exit_status(capsys):
    assert run_cli(app, ["apply"]) == 2
    assert run_cli(app, ["--help"]) == 0
    assert run_cli(app, ["dataset", "show", "nope", "--store", "/nonexistent-store"]) == 1
    assert "error: no object /nonexistent-store/datasets/nope/manifest.json" in capsys.readouterr().err
