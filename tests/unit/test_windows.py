"""The window loader: windows are contiguous slices of one stream, shifted prev_* fields, masks, sampling, errors."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
import torch

from ldm_core.data.batch import Batch
from ldm_core.data.schema import DatasetManifest, RunManifest
from ldm_core.data.shards import StreamArrays, read_stream, stream_schema, to_arrays
from ldm_core.data.windows import (
    BatchBuffers,
    DatasetError,
    RunLayout,
    RunTables,
    WindowDataset,
    WindowSampler,
    assemble_windows,
    iterate_batches,
    open_manifest,
)
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset, write_synthetic_dataset
from ldm_core.transition import IMAGE_SHAPE, MAX_ACT_DIMS, MAX_OBS_DIMS


@pytest.fixture(scope="module")
def dataset_uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    store = open_store(str(tmp_path_factory.mktemp("store")))
    return write_rollout_dataset(store, streams=2, steps=300)


def _streams(uri: str) -> dict[str, list]:
    """Reference copy of every stream, read independently of the loader: env name → list of StreamArrays."""
    manifest = open_manifest(uri)
    store = open_store(manifest.store)
    out: dict[str, list] = {}
    for entry in manifest.included:
        rm = RunManifest.model_validate(store.get_json(entry.manifest_key))
        out[f"{rm.library}/{rm.env_id}"] = [to_arrays(read_stream(store, s, stream_schema(rm))) for s in rm.streams]
    return out


def test_windows_are_slices_of_one_stream_with_shifted_prev(dataset_uri: str) -> None:
    ds = WindowDataset.load(dataset_uri, context=64)
    ref = _streams(dataset_uri)
    sampler = WindowSampler(ds, batch_size=24, micro_batch=24, seed=3)
    crossed = 0
    for step in range(3):
        b = sampler.batch(step, 0)
        assert b.shape == (24, 64) and b.image is None and not b.has_image.any()
        assert b.first[:, 0].all() and not b.first[:, 1:].any()
        assert b.valid.all()
        for i in range(24):
            env = ds.envs[int(b.env_index[i])]
            d = int((b.obs_sizes[i] >= 0).sum())
            na = int((b.act_sizes[i] >= 0).sum())
            assert (b.obs_sizes[i, d:] == -1).all() and (b.act_sizes[i, na:] == -1).all()
            assert (b.obs[i, :, d:] == 0).all() and (b.target[i, :, na:] == 0).all()
            # the window must be found, contiguous, in exactly one stream of its own env
            hits = []
            for s in ref[env]:
                for a in range(len(s) - 64 + 1):
                    if np.array_equal(s.obs[a : a + 64], b.obs[i, :, :d].numpy()):
                        hits.append((s, a))
            assert len(hits) == 1, env
            s, a = hits[0]
            np.testing.assert_array_equal(b.target[i, :, :na].numpy(), s.ref_action[a : a + 64])
            np.testing.assert_array_equal(b.prev_action[i, 1:, :na].numpy(), s.action[a : a + 63])
            np.testing.assert_array_equal(b.prev_reward[i, 1:].numpy(), s.reward[a : a + 63])
            np.testing.assert_array_equal(b.prev_terminated[i, 1:].numpy(), s.terminated[a : a + 63])
            np.testing.assert_array_equal(b.prev_truncated[i, 1:].numpy(), s.truncated[a : a + 63])
            assert b.prev_action[i, 0].abs().sum() == 0 and b.prev_reward[i, 0] == 0 and not b.prev_terminated[i, 0]
            crossed += int(b.prev_terminated[i, 1:].any() or b.prev_truncated[i, 1:].any())
    assert crossed > 0, "windows should run across episode boundaries"


def test_layouts_come_from_run_manifest(dataset_uri: str) -> None:
    ds = WindowDataset.load(dataset_uri, context=16)
    by_env = {r.name: r for r in ds.runs}
    cart = by_env["gymnasium/CartPole-v1"]
    assert cart.obs_sizes[:5].tolist() == [0, 0, 0, 0, -1] and cart.act_sizes[:2].tolist() == [2, -1]
    lake = by_env["gymnasium/FrozenLake-v1"]
    assert lake.obs_sizes[:2].tolist() == [16, -1] and lake.act_sizes[:2].tolist() == [4, -1]
    pend = by_env["gymnasium/Pendulum-v1"]
    assert pend.act_sizes[:2].tolist() == [0, -1]
    assert pend.act_low[0] == pytest.approx(-2.0) and pend.act_high[0] == pytest.approx(2.0)


def test_short_streams_are_padded_not_mixed(dataset_uri: str) -> None:
    ds = WindowDataset.load(dataset_uri, context=400)  # streams have 300 transitions
    b = WindowSampler(ds, batch_size=6, micro_batch=6, seed=0).batch(0, 0)
    assert b.valid[:, :300].all() and not b.valid[:, 300:].any()
    assert (b.obs[:, 300:] == 0).all() and (b.target[:, 300:] == 0).all()


def test_sampler_is_pure_function_of_seed_and_step_and_slices_by_rank(dataset_uri: str) -> None:
    ds = WindowDataset.load(dataset_uri, context=32)
    one = WindowSampler(ds, batch_size=8, micro_batch=2, seed=7)
    assert one.accum == 4
    again = WindowSampler(ds, batch_size=8, micro_batch=2, seed=7)
    other = WindowSampler(ds, batch_size=8, micro_batch=2, seed=8)
    k, s = one.global_windows(5)
    k2, s2 = again.global_windows(5)
    assert np.array_equal(k, k2) and np.array_equal(s, s2)
    assert not np.array_equal(np.stack(other.global_windows(5)), np.stack([k, s]))
    ranks = [WindowSampler(ds, batch_size=8, micro_batch=2, seed=7, rank=r, world=2) for r in range(2)]
    assert ranks[0].accum == 2
    pieces = [np.stack(r.micro_windows(5, m)) for r in ranks for m in range(2)]
    np.testing.assert_array_equal(np.concatenate(pieces, axis=1), np.stack([k, s]))
    with pytest.raises(ValueError, match="multiple"):
        WindowSampler(ds, batch_size=6, micro_batch=4, seed=0)


@pytest.mark.parametrize("workers", [0, 2])
def test_iteration_order_and_resume_position(dataset_uri: str, workers: int) -> None:
    ds = WindowDataset.load(dataset_uri, context=16)
    sampler = WindowSampler(ds, batch_size=4, micro_batch=2, seed=1)
    got = list(iterate_batches(sampler, start_step=3, stop_step=6, workers=workers))
    assert [(s, m) for s, m, _ in got] == [(s, m) for s in range(3, 6) for m in range(2)]
    for s, m, b in got:
        torch.testing.assert_close(b.obs, sampler.batch(s, m).obs, rtol=0, atol=0)


def test_sampling_weights(tmp_path) -> None:
    store = open_store(str(tmp_path))
    uri = write_rollout_dataset(store, envs=("CartPole-v1", "Pendulum-v1"), streams=1, steps=100)
    # make the Pendulum run 3x larger: a second dataset with more streams for it
    uri_big = write_rollout_dataset(store, envs=("Pendulum-v1",), streams=3, steps=100, seed=1, name="big")
    a, b = open_manifest(uri), open_manifest(uri_big)
    merged = DatasetManifest(name="m", store=a.store, runs=[a.runs[0], b.runs[0]], created=a.created)
    ds = WindowDataset(*_load_parts(merged), context=16)
    np.testing.assert_allclose(ds.stream_weights("runs"), [0.5, 1 / 6, 1 / 6, 1 / 6])
    np.testing.assert_allclose(ds.stream_weights("transitions"), [0.25, 0.25, 0.25, 0.25])
    t2 = ds.stream_weights("temperature", 2.0)
    w_cart = 1 / (1 + np.sqrt(3))
    np.testing.assert_allclose(t2, [w_cart] + [(1 - w_cart) / 3] * 3)
    with pytest.raises(ValueError, match="sampling"):
        ds.stream_weights("uniform")  # type: ignore[arg-type]


def _load_parts(manifest: DatasetManifest) -> tuple:
    ds = WindowDataset.load(manifest, context=16)
    return ds.runs, ds.streams, ds.stream_run.tolist()


def test_missing_and_corrupt_shards_fail_naming_the_object(tmp_path) -> None:
    store = open_store(str(tmp_path))
    uri = write_rollout_dataset(store, envs=("CartPole-v1",), streams=2, steps=300)
    keys = [k for k in store.list("runs/") if k.endswith(".parquet")]
    victim = keys[1]
    data = store.get_bytes(victim)
    store.put_bytes(victim, data[:-20] + b"\0" * 20)
    with pytest.raises(DatasetError, match=f"{victim}.*corrupt"):
        WindowDataset.load(uri, context=16)
    store.delete(victim)
    with pytest.raises(DatasetError, match=f"{victim}.*missing"):
        WindowDataset.load(uri, context=16)
    store.delete("runs/cartpole_v1-s0/manifest.json")
    with pytest.raises(DatasetError, match="cartpole_v1-s0"):
        WindowDataset.load(uri, context=16)
    with pytest.raises(DatasetError, match="nowhere"):
        WindowDataset.load(str(tmp_path / "nowhere" / "manifest.json"), context=16)


def test_image_and_vector_envs_mix_in_one_batch(tmp_path) -> None:
    store = open_store(str(tmp_path))
    vec = open_manifest(write_rollout_dataset(store, envs=("CartPole-v1",), streams=1, steps=64))
    img = open_manifest(
        write_synthetic_dataset(store, runs=1, streams=1, steps=64, obs_dims=0, act_dims=2, image=True, name="img")
    )
    merged = DatasetManifest(name="m", store=store.uri, runs=vec.runs + img.runs, created=vec.created)
    ds = WindowDataset.load(merged, context=16)
    ref = _streams(store.url("datasets/img/manifest.json"))["synthetic/Synthetic0-v0"][0]
    k, starts = np.array([0, 1]), np.array([3, 5])
    assert ds.runs[int(ds.stream_run[1])].image
    b = ds.assemble(k, starts)
    assert b.image is not None and b.image.shape == (2, 16, 64, 64, 3) and b.image.dtype == torch.uint8
    assert b.has_image.tolist() == [False, True]
    assert (b.image[0] == 0).all()
    np.testing.assert_array_equal(b.image[1].numpy(), ref.image[5:21])
    assert (b.obs_sizes[1] == -1).all() and b.act_sizes[1, :3].tolist() == [0, 0, -1]


def _stream(rng: np.random.Generator, rows: int, obs_dims: int, act_dims: int, image: bool) -> StreamArrays:
    t = np.arange(rows)
    return StreamArrays(
        obs=rng.standard_normal((rows, obs_dims), np.float32),
        action=rng.standard_normal((rows, act_dims), np.float32),
        ref_action=rng.standard_normal((rows, act_dims), np.float32),
        reward=rng.standard_normal(rows, np.float32),
        terminated=rng.random(rows) < 0.1,
        truncated=rng.random(rows) < 0.1,
        episode=np.zeros(rows, np.int32),
        t=t,
        image=rng.integers(0, 256, (rows, *IMAGE_SHAPE), np.uint8) if image else None,
    )


def test_refilled_batch_buffers_give_the_values_of_fresh_arrays_and_spare_held_batches() -> None:
    # streams of different obs / action widths and lengths (shorter than the context: padding), one with images
    rng = np.random.default_rng(0)
    shapes = [(40, 7, 4, False), (9, 3, 1, False), (40, 0, 2, True), (25, 11, 6, False), (3, 1, 1, False)]
    streams = [_stream(rng, *s) for s in shapes]
    layouts = [
        RunLayout(
            name=f"r/{k}",
            env_index=k,
            transitions=s[0],
            obs_sizes=np.array([0] * s[1] + [-1] * (MAX_OBS_DIMS - s[1])),
            act_sizes=np.array([0] * s[2] + [-1] * (MAX_ACT_DIMS - s[2])),
            act_low=np.full(MAX_ACT_DIMS, -1, np.float32),
            act_high=np.ones(MAX_ACT_DIMS, np.float32),
            image=s[3],
        )
        for k, s in enumerate(shapes)
    ]
    tables = RunTables(layouts)
    buffers = BatchBuffers(keep=3)
    held: list[tuple[Batch, Batch]] = []
    for step in range(60):
        k = rng.integers(0, len(streams), 4)
        if step % 7 == 0:
            k[:] = 2 if step % 14 else 4  # all-image batches, and batches of one short stream
        starts = np.array([rng.integers(0, max(len(streams[j]) - 16, 0) + 1) for j in k])
        args = ([streams[j] for j in k], k, starts, 16, tables)
        got, fresh = assemble_windows(*args, buffers=buffers), assemble_windows(*args)
        for f in fields(Batch):
            a, b = getattr(got, f.name), getattr(fresh, f.name)
            assert (a is None) == (b is None), f.name
            if a is not None:
                assert a.dtype == b.dtype and torch.equal(a, b), (step, f.name)
        if step % 5 == 0:  # a batch the consumer keeps (a view of it is enough) must never be refilled
            held.append((got, fresh))
    assert len(buffers._sets) == 3
    for got, fresh in held:
        for f in fields(Batch):
            a = getattr(got, f.name)
            assert a is None or torch.equal(a, getattr(fresh, f.name)), f.name
    # a set is refilled once its batch is dropped, and not while any view of it is alive
    buffers = BatchBuffers(keep=2)
    args = ([streams[0]] * 2, np.array([0, 0]), np.array([0, 5]), 16, tables)
    first = assemble_windows(*args, buffers=buffers)
    ptr, view = first.obs.data_ptr(), first.obs[:, 1:]
    del first
    assert assemble_windows(*args, buffers=buffers).obs.data_ptr() != ptr
    del view
    assert assemble_windows(*args, buffers=buffers).obs.data_ptr() == ptr
