"""Shard format versions: v1 (fixed_size_list) and v2 (fixed_size_binary) read identically; v1 runs convert."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from ldm_core.autorl.curate import build_dataset
from ldm_core.cli import app
from ldm_core.data.schema import FORMAT_VERSION, shard_schema
from ldm_core.data.shards import (
    StreamArrays,
    convert_run,
    load_manifest,
    read_stream,
    stream_schema,
    to_arrays,
    write_stream,
)
from ldm_core.data.verify import verify_dataset
from ldm_core.storage import LocalStore
from ldm_core.testing.sample_data import write_synthetic_dataset

FIELDS = ("t", "obs", "action", "ref_action", "reward", "terminated", "truncated", "episode", "image")


def arrays(n: int, obs_dims: int, image: bool) -> StreamArrays:
    rng = np.random.default_rng(1)
    return StreamArrays(
        obs=rng.normal(size=(n, obs_dims)).astype(np.float32),
        action=rng.normal(size=(n, 2)).astype(np.float32),
        ref_action=rng.normal(size=(n, 2)).astype(np.float32),
        reward=rng.normal(size=n).astype(np.float32),
        terminated=rng.random(n) < 0.05,
        truncated=rng.random(n) < 0.02,
        episode=(np.arange(n) // 40).astype(np.int32),
        image=rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8) if image else None,
    )


def same(a: StreamArrays, b: StreamArrays) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=f)
            assert x.dtype == y.dtype, f


@pytest.mark.parametrize("obs_dims,image", [(3, False), (0, True), (5, True)])
def test_v1_and_v2_round_trip_identically(tmp_path, obs_dims, image):
    store = LocalStore(tmp_path)
    a = arrays(130, obs_dims, image)
    a.t = np.arange(130, dtype=np.int64)
    back = {}
    for version in (1, 2):
        info = write_stream(store, f"run{version}", 0, a, obs_dims, 2, rows_per_shard=50, version=version)
        schema = shard_schema(obs_dims, 2, image, version)
        table = read_stream(store, info, schema)
        assert table.schema == schema and table.schema.metadata[b"ldm_format_version"] == str(version).encode()
        back[version] = to_arrays(table)
    assert pa.types.is_fixed_size_list(shard_schema(3, 2, False, 1).field("action").type)
    assert shard_schema(3, 2, False, 2).field("action").type == pa.binary(8)
    same(back[1], a)
    same(back[2], a)


def test_unknown_version_is_a_clear_error():
    with pytest.raises(ValueError, match="format_version 3"):
        shard_schema(3, 2, False, 3)


def _runs(store: LocalStore) -> list:
    return [load_manifest(store, rid) for rid in ("synthetic-0", "synthetic-1")]


def _stream_arrays(store: LocalStore) -> list[StreamArrays]:
    return [to_arrays(read_stream(store, s, stream_schema(m))) for m in _runs(store) for s in m.streams]


@pytest.mark.parametrize("image", [False, True])
def test_a_converted_v1_store_gives_identical_arrays(tmp_path, image):
    store = LocalStore(tmp_path / "store")
    write_synthetic_dataset(
        store, runs=2, streams=2, steps=150, obs_dims=0 if image else 3, act_dims=2, image=image, name="ds"
    )
    for m in _runs(store):
        convert_run(store, m, version=1)  # an old store: the v1 writer, v1 manifests
    assert all(m.format_version == 1 for m in _runs(store))
    before = _stream_arrays(store)
    assert verify_dataset(store, "ds").ok
    old_keys = {sh.key for m in _runs(store) for s in m.streams for sh in s.shards}

    ds = build_dataset(store, "ds", convert=True)
    assert sorted(ds.rules["converted"]) == ["synthetic-0", "synthetic-1"]
    runs = _runs(store)
    assert all(m.format_version == FORMAT_VERSION == 2 for m in runs)
    keys = [sh.key for m in runs for s in m.streams for sh in s.shards]
    assert all(k.endswith(".v2.parquet") for k in keys) and not any(store.exists(k) for k in old_keys)
    for got, want in zip(_stream_arrays(store), before, strict=True):
        same(got, want)
    assert verify_dataset(store, "ds").ok  # checksums in the new manifests match the new objects
    assert build_dataset(store, "ds", convert=True).rules["converted"] == []  # already current: nothing to do


def test_dataset_build_convert_cli(tmp_path):
    store = LocalStore(tmp_path / "store")
    write_synthetic_dataset(store, runs=2, streams=1, steps=100, obs_dims=3, act_dims=2, name="ds")
    for m in _runs(store):
        convert_run(store, m, version=1)
    res = CliRunner().invoke(app, ["dataset", "build", "ds", "--store", store.uri, "--convert"])
    assert res.exit_code == 0, res.output
    assert "converted 2 run(s) to shard format 2" in " ".join(res.output.split())
    assert all(m.format_version == 2 for m in _runs(store))
