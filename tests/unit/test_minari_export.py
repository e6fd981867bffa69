"""`ldmctl dataset export --format minari`: each included run becomes a Minari dataset that
`minari.load_dataset` reads back with the recorded transitions."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from helpers.exports import exported_rollouts
from typer.testing import CliRunner

from ldm_core.autorl.curate import load_dataset
from ldm_core.cli import app
from ldm_core.data.shards import load_manifest, read_stream, stream_schema, to_arrays
from ldm_core.storage import LocalStore

minari = pytest.importorskip("minari")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[LocalStore, Path]:
    return exported_rollouts(tmp_path_factory, "minari")


def _load(out_dir: Path, dataset_id: str):
    os.environ["MINARI_DATASETS_PATH"] = str(out_dir)
    try:
        return minari.load_dataset(dataset_id)
    finally:
        os.environ.pop("MINARI_DATASETS_PATH")


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_minari_episodes_match_the_recorded_streams(exported: tuple[LocalStore, Path], env_id: str) -> None:
    store, out_dir = exported
    entry = next(r for r in load_dataset(store, "mini").included if r.env_id == env_id)
    run = load_manifest(store, entry.run_id)
    ds = _load(out_dir, f"ldm/mini/{run.run_id}-v0")
    assert ds.total_steps == run.transitions
    assert ds.spec.env_spec is not None and ds.spec.env_spec.id == env_id

    arrays = to_arrays(read_stream(store, run.streams[0], stream_schema(run)))
    first = next(ds.iterate_episodes())
    n = int(np.sum(arrays.episode == arrays.episode[0]))
    assert len(first.rewards) == n
    np.testing.assert_allclose(first.observations[:n], arrays.obs[:n])
    np.testing.assert_allclose(np.asarray(first.rewards), arrays.reward[:n])
    np.testing.assert_array_equal(np.asarray(first.terminations), arrays.terminated[:n])
    np.testing.assert_allclose(first.infos["ref_action"][:n], arrays.ref_action[:n])
    behaviour = np.asarray(first.actions, dtype=np.float32).reshape(n, -1)
    if env_id == "Pendulum-v1":
        np.testing.assert_allclose(behaviour, arrays.action[:n])
    else:
        np.testing.assert_array_equal(behaviour[:, 0], arrays.action[:n, 0].astype(np.int64))
    assert ds.action_space == run_action_space(run)


def run_action_space(run):
    from ldm_core.envs.wire import space_from_json

    return space_from_json(run.action_space)


def test_every_episode_ends_and_the_budget_cut_is_a_truncation(exported: tuple[LocalStore, Path]) -> None:
    store, out_dir = exported
    for entry in load_dataset(store, "mini").included:
        ds = _load(out_dir, f"ldm/mini/{entry.run_id}-v0")
        for episode in ds.iterate_episodes():
            assert episode.terminations[-1] or episode.truncations[-1]
            assert len(episode.observations) == len(episode.rewards) + 1


def test_unknown_format_is_named(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app, ["dataset", "export", "x", str(tmp_path), "--format", "d4rl", "--store", str(tmp_path)]
    )
    assert result.exit_code != 0
    assert "--format" in result.output
