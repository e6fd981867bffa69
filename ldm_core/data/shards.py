"""Write and read a run's transition streams as Parquet shards through a `Store`, with sha256 checks.

A stream (one sub-env of a run) is cut into shards of at most `rows_per_shard` transitions; each shard is
serialised to Parquet in memory and written with one atomic `Store.put_bytes`, so no reader ever sees half a
shard. The sha256 of the bytes goes into the `ShardInfo` the run manifest lists; `read_shard` / `read_stream`
verify it and raise `ShardError` naming the object when a shard is missing or corrupt.

The Arrow schema is `ldm_core.data.schema.shard_schema`. Writers write format `FORMAT_VERSION` (2: vector
columns as `fixed_size_binary` of little-endian float32 bytes); readers take the version from the run manifest
(`stream_schema`) and `to_arrays` decodes either from the column type, so v1 stores keep working;
`convert_run` rewrites a v1 run as v2 (`ldmctl dataset build --convert`). One detail of the file format: Parquet cannot
round-trip a fixed-size list of size 0, so for image-only observations (0 scalar obs dims) the `obs` column is
left out of the file and rebuilt (all rows empty) on read; readers always get the full schema.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from ldm_core.data.schema import FORMAT_VERSION, RunManifest, ShardInfo, StreamInfo, shard_schema, vector_type
from ldm_core.layout import manifest_key, run_prefix, shard_key  # noqa: F401  (re-exported)
from ldm_core.storage import ObjectNotFound, StorageError, Store
from ldm_core.transition import IMAGE_SHAPE

DEFAULT_ROWS_PER_SHARD = 65_536
COMPRESSION = "zstd"
IMAGE_ROW_GROUP = 1024  # rows per Parquet row group in shards with an image column


class ShardError(StorageError):
    """A shard is missing, fails its checksum or does not parse; the message names the object."""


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


def _fixed_binary(values: np.ndarray) -> pa.Array:
    """Row i of `values` as the bytes of one `fixed_size_binary` value (a copy: callers may reuse their arrays
    while a writer still holds the table)."""
    width = values.dtype.itemsize * int(np.prod(values.shape[1:]))
    data = np.ascontiguousarray(values).tobytes()
    return pa.Array.from_buffers(pa.binary(width), values.shape[0], [None, pa.py_buffer(data)])


def _vectors(values: np.ndarray, dims: int, version: int) -> pa.Array:
    """A float vector column in format `version` (see `schema.vector_type`)."""
    floats = np.ascontiguousarray(values, dtype="<f4")
    if version != 1:
        return _fixed_binary(floats)
    # FixedSizeListArray.from_arrays divides by the list size: build size-0 lists from buffers instead.
    return pa.Array.from_buffers(vector_type(dims, 1), len(floats), [None], children=[pa.array(floats.reshape(-1))])


def fixed_values(col: pa.Array, dtype: npt.DTypeLike, shape: tuple[int, ...]) -> np.ndarray:
    """A `fixed_size_binary` column as a numpy (rows, *shape) array of `dtype` viewing its bytes (zero-copy)."""
    n, dt = len(col), np.dtype(dtype)
    count = n * int(np.prod(shape))
    if count == 0:
        return np.zeros((n, *shape), dt)
    return np.frombuffer(col.buffers()[1], dtype=dt, offset=col.offset * col.type.byte_width, count=count).reshape(
        n, *shape
    )


def to_table(arrays: StreamArrays, obs_dims: int, act_dims: int, version: int = FORMAT_VERSION) -> pa.Table:
    """Numpy stream arrays → an Arrow table with the shard schema of format `version` (validates shapes, naming
    the column)."""
    n = len(arrays)
    image = arrays.image is not None
    expect: dict[str, tuple[int, ...]] = {"obs": (n, obs_dims), "action": (n, act_dims), "ref_action": (n, act_dims)}
    if image:
        expect["image"] = (n, *IMAGE_SHAPE)
    for name, shape in expect.items():
        got = tuple(np.shape(getattr(arrays, name)))
        if got != shape:
            raise ValueError(f"stream column {name!r} has shape {got}, expected {shape}")
    cols: dict[str, pa.Array] = {
        "t": pa.array(arrays.steps().astype(np.int64)),
        "episode": pa.array(np.asarray(arrays.episode, dtype=np.int32)),
        "obs": _vectors(arrays.obs, obs_dims, version),
    }
    if image:
        cols["image"] = _fixed_binary(np.asarray(arrays.image, dtype=np.uint8))
    cols["action"] = _vectors(arrays.action, act_dims, version)
    cols["ref_action"] = _vectors(arrays.ref_action, act_dims, version)
    cols["reward"] = pa.array(np.asarray(arrays.reward, dtype=np.float32))
    cols["terminated"] = pa.array(np.asarray(arrays.terminated, dtype=bool))
    cols["truncated"] = pa.array(np.asarray(arrays.truncated, dtype=bool))
    schema = shard_schema(obs_dims, act_dims, image, version)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _encode(table: pa.Table) -> bytes:
    if _dims(table.schema.field("obs").type) == 0:
        table = table.drop_columns(["obs"])
    sink = io.BytesIO()
    # Image shards get row groups of IMAGE_ROW_GROUP rows: the streaming loader decodes only the row groups a
    # window covers (~9 ms for 1,024 images vs ~53 ms for 4,096 in one group; a 65,536-row group is 800 MiB).
    rows = IMAGE_ROW_GROUP if "image" in table.column_names else None
    # No dictionary pages: the float and binary columns are high-cardinality, so Parquet tries a dictionary,
    # gives up and falls back to plain, and the reader pays for both (a 65,536-row vector shard: 21.5 → 11.6 ms
    # to read, 7.8 → 7.3 MB with zstd; docs/benchmarks.md, loader).
    pq.write_table(table, sink, compression=COMPRESSION, row_group_size=rows, use_dictionary=False)
    return sink.getvalue()


def with_empty_obs(table: pa.Table, version: int = FORMAT_VERSION) -> pa.Table:
    """Image-only shards have no `obs` column in the file (see above): add the empty one back."""
    if "obs" in table.column_names:
        return table
    empty = _vectors(np.zeros((table.num_rows, 0), np.float32), 0, version)
    return table.add_column(2, pa.field("obs", empty.type, nullable=False), empty)


def _decode(data: bytes, schema: pa.Schema) -> pa.Table:
    version = int((schema.metadata or {}).get(b"ldm_format_version", FORMAT_VERSION))
    table = with_empty_obs(pq.read_table(pa.BufferReader(data)), version)
    return table.cast(schema) if table.schema != schema else table


def _put_shard(store: Store, key: str, table: pa.Table) -> ShardInfo:
    """Encode `table` and write it at `key` (one atomic put) → its `ShardInfo`."""
    data = _encode(table)
    store.put_bytes(key, data)
    return ShardInfo(key=key, rows=table.num_rows, sha256=hashlib.sha256(data).hexdigest())


class StreamWriter:
    """Writes one stream incrementally: rows are buffered and flushed as full shards (each one atomic put)."""

    def __init__(
        self,
        store: Store,
        run_id: str,
        index: int,
        obs_dims: int,
        act_dims: int,
        rows_per_shard: int = DEFAULT_ROWS_PER_SHARD,
        version: int = FORMAT_VERSION,
    ) -> None:
        if rows_per_shard < 1:
            raise ValueError("rows_per_shard must be >= 1")
        self.store, self.run_id, self.index = store, run_id, index
        self.obs_dims, self.act_dims, self.rows_per_shard = obs_dims, act_dims, rows_per_shard
        self.version = version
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
        self._pending.append(to_table(replace(arrays, t=steps), self.obs_dims, self.act_dims, self.version))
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
        self.shards.append(_put_shard(self.store, shard_key(self.run_id, self.index, len(self.shards)), head))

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
    version: int = FORMAT_VERSION,
) -> StreamInfo:
    """Write a whole stream `index` of `run_id` as Parquet shards (format `version`) → its `StreamInfo`."""
    writer = StreamWriter(store, run_id, index, obs_dims, act_dims, rows_per_shard, version)
    writer.append(arrays)
    return writer.close()


def check_digest(store: Store, shard: ShardInfo, data: bytes) -> None:
    """Raise `ShardError` naming the object when `data` does not have the sha256 the manifest lists for it."""
    check_sha256(store, shard, hashlib.sha256(data).hexdigest())


def check_sha256(store: Store, shard: ShardInfo, digest: str) -> None:
    """Raise `ShardError` naming the object when `digest` (hex) is not the sha256 the manifest lists for it."""
    if digest != shard.sha256:
        raise ShardError(f"shard {store.url(shard.key)} is corrupt: sha256 {digest} != manifest {shard.sha256}")


def read_shard(store: Store, shard: ShardInfo, schema: pa.Schema | None = None) -> pa.Table:
    """Read one shard, verifying its sha256 and row count; raises `ShardError` naming the object."""
    try:
        data = store.get_bytes(shard.key)
    except ObjectNotFound:
        raise ShardError(f"shard {store.url(shard.key)} is missing") from None
    check_digest(store, shard, data)
    try:
        table = pq.read_table(pa.BufferReader(data)) if schema is None else _decode(data, schema)
    except (pa.ArrowException, ValueError) as exc:
        raise ShardError(f"shard {store.url(shard.key)} does not parse: {exc}") from exc
    if table.num_rows != shard.rows:
        raise ShardError(f"shard {store.url(shard.key)} has {table.num_rows} rows, manifest says {shard.rows}")
    return table


def stream_schema(manifest: RunManifest) -> pa.Schema:
    """The shard schema of a run, from its manifest's layouts and format version."""
    return shard_schema(
        len(manifest.obs_layout["sizes"]),
        len(manifest.action_layout["sizes"]),
        bool(manifest.obs_layout.get("image")),
        manifest.format_version,
    )


def read_stream(store: Store, stream: StreamInfo, schema: pa.Schema | None = None) -> pa.Table:
    """All shards of a stream, checked and concatenated in order (pass `stream_schema(manifest)` for
    image-only runs, whose empty `obs` column is rebuilt from it)."""
    tables = [read_shard(store, s, schema) for s in stream.shards]
    if schema is None:
        schema = tables[0].schema
    return pa.concat_tables(tables) if tables else schema.empty_table()


def to_arrays(table: pa.Table) -> StreamArrays:
    """An Arrow shard table of either format version → numpy `StreamArrays` (zero-copy where Arrow allows)."""
    n = table.num_rows

    def matrix(name: str) -> np.ndarray:
        col = table.column(name).combine_chunks()
        dims = _dims(col.type)
        if pa.types.is_fixed_size_binary(col.type):  # v2
            return fixed_values(col, "<f4", (dims,))
        return col.flatten().to_numpy(zero_copy_only=False).reshape(n, dims) if dims else np.zeros((n, 0), np.float32)

    image = None
    if "image" in table.column_names:
        image = fixed_values(table.column("image").combine_chunks(), np.uint8, IMAGE_SHAPE)
    return StreamArrays(
        obs=matrix("obs"),
        action=matrix("action"),
        ref_action=matrix("ref_action"),
        reward=table.column("reward").to_numpy(),
        terminated=table.column("terminated").to_numpy(),
        truncated=table.column("truncated").to_numpy(),
        episode=table.column("episode").to_numpy(),
        image=image,
        t=table.column("t").to_numpy(),
    )


def _dims(vector: pa.DataType) -> int:
    """Floats per row of a vector column of either format version."""
    return vector.byte_width // 4 if pa.types.is_fixed_size_binary(vector) else vector.list_size


def convert_run(store: Store, manifest: RunManifest, version: int = FORMAT_VERSION) -> RunManifest:
    """Rewrite a run's shards in format `version` → its new manifest (`manifest` itself when already in it).

    Each shard is read (sha256 checked), re-encoded with the same values and written beside the original
    (`shard_key(..., converted_to=version)`); then the run manifest is replaced — last, so a reader sees the old
    run or the new one, never a mix — and only then are the old shard objects deleted. Interrupted, it leaves
    the run as it was (plus new objects a rerun overwrites)."""
    if manifest.format_version == version:
        return manifest
    old = stream_schema(manifest)
    obs_dims, act_dims = len(manifest.obs_layout["sizes"]), len(manifest.action_layout["sizes"])
    streams = []
    for stream in manifest.streams:
        shards = [
            _put_shard(
                store,
                shard_key(manifest.run_id, stream.index, i, converted_to=version),
                to_table(to_arrays(read_shard(store, sh, old)), obs_dims, act_dims, version),
            )
            for i, sh in enumerate(stream.shards)
        ]
        streams.append(stream.model_copy(update={"shards": shards}))
    converted = manifest.model_copy(update={"format_version": version, "streams": streams})
    store.put_json(manifest_key(manifest.run_id), converted.model_dump(mode="json"))
    for stream in manifest.streams:
        for sh in stream.shards:
            store.delete(sh.key)
    return converted


def load_manifest(store: Store, run_id: str) -> RunManifest:
    """Read and validate a run's manifest; raises ObjectNotFound naming it when the run is not complete."""
    try:
        return RunManifest.model_validate(store.get_json(manifest_key(run_id)))
    except ObjectNotFound:
        raise ObjectNotFound(f"run {run_id!r} has no manifest at {store.url(manifest_key(run_id))}") from None
