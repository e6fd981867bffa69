"""Write and read a run's transition streams as Parquet shards through a `Store`, with sha256 checks.

A stream (one sub-env of a run) is cut into shards of at most `rows_per_shard` transitions; each shard is
serialised to Parquet in memory and written with one atomic `Store.put_bytes`, so no reader ever sees half a
shard. The sha256 of the bytes goes into the `ShardInfo` the run manifest lists; `read_shard` / `read_stream`
verify it and raise `ShardError` naming the object when a shard is missing or corrupt.

The Arrow schema is `ldm_core.data.schema.shard_schema`. One detail of the file format: Parquet cannot
round-trip a fixed-size list of size 0, so for image-only observations (0 scalar obs dims) the `obs` column is
left out of the file and rebuilt (all rows empty) on read; readers always get the full schema.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ldm_core.data.schema import IMAGE_BYTES, RunManifest, ShardInfo, StreamInfo, shard_schema
from ldm_core.envs.spaces import IMAGE_SHAPE
from ldm_core.storage import ObjectNotFound, StorageError, Store

DEFAULT_ROWS_PER_SHARD = 65_536
COMPRESSION = "zstd"


class ShardError(StorageError):
    """A shard is missing, fails its checksum or does not parse; the message names the object."""


def run_prefix(run_id: str) -> str:
    """Key prefix of everything a run writes."""
    return f"runs/{run_id}/"


def manifest_key(run_id: str) -> str:
    """Key of a run's manifest (written last: the run is complete iff it exists)."""
    return f"runs/{run_id}/manifest.json"


def shard_key(run_id: str, stream: int, shard: int) -> str:
    """Key of shard `shard` of stream `stream` of a run."""
    return f"runs/{run_id}/stream-{stream}/shard-{shard}.parquet"


@dataclass
class StreamArrays:
    """The transitions of one stream as numpy arrays (row i = transition i, in order).

    obs: (N, obs_dims) float32 — the observation before the step; image: (N, 64, 64, 3) uint8 or None;
    action / ref_action: (N, act_dims) float32; reward: (N,) float32; terminated / truncated: (N,) bool;
    episode: (N,) int32 — the 0-based episode index within this stream; t: (N,) int64 — the step index.
    """

    obs: np.ndarray
    action: np.ndarray
    ref_action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    image: np.ndarray | None = None
    t: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def steps(self) -> np.ndarray:
        """The `t` column (0..N-1 unless given)."""
        return np.arange(len(self), dtype=np.int64) if self.t is None else self.t


def _fixed_list(values: np.ndarray, dims: int) -> pa.Array:
    n = values.shape[0]
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1))
    # FixedSizeListArray.from_arrays divides by the list size: build size-0 lists from buffers instead.
    return pa.Array.from_buffers(pa.list_(pa.float32(), dims), n, [None], children=[flat])


def to_table(arrays: StreamArrays, obs_dims: int, act_dims: int) -> pa.Table:
    """Numpy stream arrays → an Arrow table with the shard schema (validates shapes, naming the column)."""
    n = len(arrays)
    image = arrays.image is not None
    expect = {"obs": (n, obs_dims), "action": (n, act_dims), "ref_action": (n, act_dims)}
    if image:
        expect["image"] = (n, *IMAGE_SHAPE)
    for name, shape in expect.items():
        got = tuple(np.shape(getattr(arrays, name)))
        if got != shape:
            raise ValueError(f"stream column {name!r} has shape {got}, expected {shape}")
    cols: dict[str, pa.Array] = {
        "t": pa.array(arrays.steps().astype(np.int64)),
        "episode": pa.array(np.asarray(arrays.episode, dtype=np.int32)),
        "obs": _fixed_list(arrays.obs, obs_dims),
    }
    if image:
        buf = pa.py_buffer(np.ascontiguousarray(arrays.image, dtype=np.uint8).tobytes())
        cols["image"] = pa.Array.from_buffers(pa.binary(IMAGE_BYTES), n, [None, buf])
    cols["action"] = _fixed_list(arrays.action, act_dims)
    cols["ref_action"] = _fixed_list(arrays.ref_action, act_dims)
    cols["reward"] = pa.array(np.asarray(arrays.reward, dtype=np.float32))
    cols["terminated"] = pa.array(np.asarray(arrays.terminated, dtype=bool))
    cols["truncated"] = pa.array(np.asarray(arrays.truncated, dtype=bool))
    schema = shard_schema(obs_dims, act_dims, image)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _encode(table: pa.Table) -> bytes:
    if table.schema.field("obs").type.list_size == 0:
        table = table.drop_columns(["obs"])
    sink = io.BytesIO()
    pq.write_table(table, sink, compression=COMPRESSION)
    return sink.getvalue()


def _decode(data: bytes, schema: pa.Schema) -> pa.Table:
    table = pq.read_table(pa.BufferReader(data))
    if "obs" not in table.column_names:
        empty = pa.Array.from_buffers(pa.list_(pa.float32(), 0), table.num_rows, [None],
                                      children=[pa.array([], pa.float32())])
        table = table.add_column(2, pa.field("obs", empty.type, nullable=False), empty)
    return table.cast(schema) if table.schema != schema else table


class StreamWriter:
    """Writes one stream incrementally: rows are buffered and flushed as full shards (each one atomic put)."""

    def __init__(self, store: Store, run_id: str, index: int, obs_dims: int, act_dims: int,
                 rows_per_shard: int = DEFAULT_ROWS_PER_SHARD) -> None:
        if rows_per_shard < 1:
            raise ValueError("rows_per_shard must be >= 1")
        self.store, self.run_id, self.index = store, run_id, index
        self.obs_dims, self.act_dims, self.rows_per_shard = obs_dims, act_dims, rows_per_shard
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._rows = 0
        self._episodes = 0
        self.shards: list[ShardInfo] = []

    def append(self, arrays: StreamArrays) -> None:
        """Append the next transitions of the stream (`t` is assigned here, continuing the stream)."""
        n = len(arrays)
        if n == 0:
            return
        steps = np.arange(self._rows, self._rows + n, dtype=np.int64)
        self._pending.append(to_table(replace(arrays, t=steps), self.obs_dims, self.act_dims))
        self._pending_rows += n
        self._rows += n
        self._episodes = max(self._episodes, int(np.max(arrays.episode)) + 1)
        while self._pending_rows >= self.rows_per_shard:
            self._flush(self.rows_per_shard)

    def _flush(self, rows: int) -> None:
        table = pa.concat_tables(self._pending)
        head, rest = table.slice(0, rows), table.slice(rows)
        self._pending = [rest] if rest.num_rows else []
        self._pending_rows = rest.num_rows
        data = _encode(head)
        key = shard_key(self.run_id, self.index, len(self.shards))
        self.store.put_bytes(key, data)
        self.shards.append(ShardInfo(key=key, rows=head.num_rows, sha256=hashlib.sha256(data).hexdigest()))

    def close(self) -> StreamInfo:
        """Flush the last (partial) shard → the stream's `StreamInfo` (episodes = last episode index + 1)."""
        if self._pending_rows:
            self._flush(self._pending_rows)
        return StreamInfo(index=self.index, transitions=self._rows, episodes=self._episodes, shards=self.shards)


def write_stream(
    store: Store,
    run_id: str,
    index: int,
    arrays: StreamArrays,
    obs_dims: int,
    act_dims: int,
    *,
    rows_per_shard: int = DEFAULT_ROWS_PER_SHARD,
) -> StreamInfo:
    """Write a whole stream `index` of `run_id` as Parquet shards → its `StreamInfo`."""
    writer = StreamWriter(store, run_id, index, obs_dims, act_dims, rows_per_shard)
    writer.append(arrays)
    return writer.close()


def read_shard(store: Store, shard: ShardInfo, schema: pa.Schema | None = None) -> pa.Table:
    """Read one shard, verifying its sha256 and row count; raises `ShardError` naming the object."""
    try:
        data = store.get_bytes(shard.key)
    except ObjectNotFound:
        raise ShardError(f"shard {store.url(shard.key)} is missing") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != shard.sha256:
        raise ShardError(f"shard {store.url(shard.key)} is corrupt: sha256 {digest} != manifest {shard.sha256}")
    try:
        table = pq.read_table(pa.BufferReader(data)) if schema is None else _decode(data, schema)
    except (pa.ArrowException, ValueError) as exc:
        raise ShardError(f"shard {store.url(shard.key)} does not parse: {exc}") from exc
    if table.num_rows != shard.rows:
        raise ShardError(f"shard {store.url(shard.key)} has {table.num_rows} rows, manifest says {shard.rows}")
    return table


def stream_schema(manifest: RunManifest) -> pa.Schema:
    """The shard schema of a run, from its manifest's layouts."""
    return shard_schema(len(manifest.obs_layout["sizes"]), len(manifest.action_layout["sizes"]),
                        bool(manifest.obs_layout.get("image")))


def read_stream(store: Store, stream: StreamInfo, schema: pa.Schema | None = None) -> pa.Table:
    """All shards of a stream, checked and concatenated in order (pass `stream_schema(manifest)` for
    image-only runs, whose empty `obs` column is rebuilt from it)."""
    tables = [read_shard(store, s, schema) for s in stream.shards]
    if schema is None:
        schema = tables[0].schema
    return pa.concat_tables(tables) if tables else schema.empty_table()


def to_arrays(table: pa.Table) -> StreamArrays:
    """An Arrow shard table → numpy `StreamArrays` (zero-copy where Arrow allows)."""
    n = table.num_rows

    def matrix(name: str) -> np.ndarray:
        col = table.column(name).combine_chunks()
        dims = col.type.list_size
        return col.flatten().to_numpy(zero_copy_only=False).reshape(n, dims) if dims else np.zeros((n, 0), np.float32)

    image = None
    if "image" in table.column_names:
        col = table.column("image").combine_chunks()
        raw = np.frombuffer(col.buffers()[1], dtype=np.uint8, offset=col.offset * IMAGE_BYTES,
                            count=n * IMAGE_BYTES)
        image = raw.reshape(n, *IMAGE_SHAPE)
    return StreamArrays(
        obs=matrix("obs"), action=matrix("action"), ref_action=matrix("ref_action"),
        reward=table.column("reward").to_numpy(), terminated=table.column("terminated").to_numpy(),
        truncated=table.column("truncated").to_numpy(), episode=table.column("episode").to_numpy(),
        image=image, t=table.column("t").to_numpy(),
    )


def load_manifest(store: Store, run_id: str) -> RunManifest:
    """Read and validate a run's manifest; raises ObjectNotFound naming it when the run is not complete."""
    try:
        return RunManifest.model_validate(store.get_json(manifest_key(run_id)))
    except ObjectNotFound:
        raise ObjectNotFound(f"run {run_id!r} has no manifest at {store.url(manifest_key(run_id))}") from None
