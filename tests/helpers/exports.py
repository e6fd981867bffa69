"""A small rollout dataset exported with `ldmctl dataset export` (the Minari and the `datasets` export tests)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.storage import LocalStore
from ldm_core.testing.sample_data import write_rollout_dataset


def exported_rollouts(tmp_path_factory: pytest.TempPathFactory, fmt: str) -> tuple[LocalStore, Path]:
    """Dataset `mini` (CartPole-v1 and Pendulum-v1, two streams of 300 steps each) written to a fresh store and
    exported in format `fmt`; returns the store and the export folder."""
    root = tmp_path_factory.mktemp("store")
    store = LocalStore(root)
    write_rollout_dataset(store, envs=("CartPole-v1", "Pendulum-v1"), streams=2, steps=300, name="mini")
    out_dir = tmp_path_factory.mktemp(fmt)
    result = CliRunner().invoke(app, ["dataset", "export", "mini", str(out_dir), "--format", fmt, "--store", str(root)])
    assert result.exit_code == 0, result.output
    return store, out_dir
