"""Shard writing / reading through a Store: schema, shard cuts, checksums, image-only streams."""

import numpy as np
import pytest

from ldm_core.data.schema import shard_schema
from ldm_core.data.shards import (
    ShardError,
    StreamArrays,
    StreamWriter,
    read_shard,
    read_stream,
    to_arrays,
    to_table,
    write_stream,
)
from ldm_core.storage import LocalStore


def arrays(n, obs_dims=3, act_dims=2, image=False, seed=0):
    rng = np.random.default_rng(seed)
    return StreamArrays(
        obs=rng.normal(size=(n, obs_dims)).astype(np.float32),
        action=rng.normal(size=(n, act_dims)).astype(np.float32),
        ref_action=rng.normal(size=(n, act_dims)).astype(np.float32),
        reward=rng.normal(size=n).astype(np.float32),
        terminated=rng.random(n) < 0.05,
        truncated=rng.random(n) < 0.02,
        episode=(np.arange(n) // 40).astype(np.int32),
        image=rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8) if image else None,
    )


@pytest.mark.parametrize("obs_dims,image", [(3, False), (0, True), (5, True)])
def test_roundtrip(tmp_path, obs_dims, image):
    store = LocalStore(tmp_path)
    a = arrays(250, obs_dims, image=image)
    info = write_stream(store, "run", 2, a, obs_dims, 2, rows_per_shard=100)
    assert info.index == 2 and info.transitions == 250 and info.episodes == 7
    assert [s.rows for s in info.shards] == [100, 100, 50]
    assert info.shards[1].key == "runs/run/stream-2/shard-1.parquet"
    schema = shard_schema(obs_dims, 2, image)
    table = read_stream(store, info, schema)
    assert table.schema == schema
    b = to_arrays(table)
    np.testing.assert_array_equal(b.t, np.arange(250))
    for f in ("obs", "action", "ref_action", "reward", "terminated", "truncated", "episode"):
        np.testing.assert_array_equal(getattr(b, f), getattr(a, f))
    if image:
        np.testing.assert_array_equal(b.image, a.image)


def test_incremental_writer_continues_t(tmp_path):
    store = LocalStore(tmp_path)
    w = StreamWriter(store, "r", 0, 3, 2, rows_per_shard=64)
    whole = arrays(200)
    for start in range(0, 200, 30):
        part = StreamArrays(
            **{
                f: (None if getattr(whole, f) is None else getattr(whole, f)[start : start + 30])
                for f in ("obs", "action", "ref_action", "reward", "terminated", "truncated", "episode", "image")
            }
        )
        w.append(part)
    info = w.close()
    assert [s.rows for s in info.shards] == [64, 64, 64, 8]
    b = to_arrays(read_stream(store, info))
    np.testing.assert_array_equal(b.t, np.arange(200))
    np.testing.assert_array_equal(b.obs, whole.obs)


def test_corrupt_and_missing_shards_are_named(tmp_path):
    store = LocalStore(tmp_path)
    info = write_stream(store, "run", 0, arrays(120), 3, 2, rows_per_shard=50)
    data = bytearray(store.get_bytes(info.shards[0].key))
    data[len(data) // 2] ^= 0xFF
    store.put_bytes(info.shards[0].key, bytes(data))
    with pytest.raises(ShardError, match=r"runs/run/stream-0/shard-0.parquet is corrupt"):
        read_shard(store, info.shards[0])
    store.delete(info.shards[1].key)
    with pytest.raises(ShardError, match=r"shard-1.parquet is missing"):
        read_shard(store, info.shards[1])


def test_shape_errors_name_the_column():
    a = arrays(10)
    with pytest.raises(ValueError, match="'obs'"):
        to_table(a, 4, 2)
