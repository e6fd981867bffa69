"""`ldmctl dataset export --format hf`: the real `datasets` package reads the export — observations and actions
as float sequences equal to the shards', image frames as images — both from the Parquet files and through the
dataset card's configs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers.exports import exported_rollouts
from typer.testing import CliRunner

from ldm_core.bench.loader import write_bench_dataset
from ldm_core.cli import app
from ldm_core.data.shards import load_manifest, read_stream, stream_schema, to_arrays
from ldm_core.storage import LocalStore

datasets = pytest.importorskip("datasets")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[LocalStore, Path]:
    return exported_rollouts(tmp_path_factory, "hf")


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_datasets_reads_float_sequences_equal_to_the_shards(exported: tuple[LocalStore, Path], env_id: str) -> None:
    store, out_dir = exported
    files = sorted(str(p) for p in (out_dir / "data" / f"gymnasium--{env_id}").glob("*.parquet"))
    ds = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(out_dir / ".cache"))
    run = load_manifest(store, ds[0]["run_id"])
    dims = len(run.obs_layout["sizes"]), len(run.action_layout["sizes"])
    assert ds.features["observation"] == datasets.List(datasets.Value("float32"), length=dims[0])
    assert ds.features["action"] == datasets.List(datasets.Value("float32"), length=dims[1])
    assert len(ds) == run.transitions and set(ds["env_id"]) == {env_id}
    table = ds.with_format("numpy")
    for stream in run.streams:
        want = to_arrays(read_stream(store, stream, stream_schema(run)))
        rows = np.flatnonzero(np.asarray(ds["stream"]) == stream.index)
        got = table[rows]
        np.testing.assert_array_equal(np.stack(got["observation"]), want.obs)
        np.testing.assert_array_equal(np.stack(got["action"]), want.action)
        np.testing.assert_array_equal(np.stack(got["ref_action"]), want.ref_action)
        np.testing.assert_array_equal(got["reward"], want.reward)
        np.testing.assert_array_equal(got["terminated"], want.terminated)
        np.testing.assert_array_equal(got["t"], want.steps())


def test_the_card_lists_one_config_per_env(exported: tuple[LocalStore, Path]) -> None:
    from huggingface_hub import DatasetCard

    _, out_dir = exported
    card = DatasetCard.load(str(out_dir / "README.md"))
    configs = {c["config_name"]: c["data_files"][0]["path"] for c in card.data.configs}
    assert configs == {
        "gymnasium--CartPole-v1": "data/gymnasium--CartPole-v1/*.parquet",
        "gymnasium--Pendulum-v1": "data/gymnasium--Pendulum-v1/*.parquet",
    }
    assert card.data.task_categories == ["reinforcement-learning"]
    assert "| gymnasium--Pendulum-v1 | gymnasium | Pendulum-v1 | 1 | 600 |" in card.text
    by_config = datasets.load_dataset(
        str(out_dir), "gymnasium--Pendulum-v1", split="train", cache_dir=str(out_dir / ".cache")
    )
    assert len(by_config) == 600 and set(by_config["env_id"]) == {"Pendulum-v1"}


def test_image_frames_come_back_as_images(tmp_path: Path) -> None:
    store = LocalStore(tmp_path / "store")
    (run,) = write_bench_dataset(store, 1, runs=1, streams=1, rows_per_shard=64, image=True, name="img")
    result = CliRunner().invoke(
        app, ["dataset", "export", "img", str(tmp_path / "hf"), "--format", "hf", "--store", str(tmp_path / "store")]
    )
    assert result.exit_code == 0, result.output
    ds = datasets.load_dataset(
        "parquet", data_files=str(tmp_path / "hf" / "data" / "*" / "*.parquet"), split="train", cache_dir=str(tmp_path)
    )
    assert isinstance(ds.features["image"], datasets.Image) and len(ds) == 64
    want = to_arrays(read_stream(store, run.streams[0], stream_schema(run)))
    np.testing.assert_array_equal(np.asarray(ds[5]["image"]), want.image[5])
    assert ds[5]["observation"] == []
