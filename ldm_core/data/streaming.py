"""The streaming window loader: bounded memory whatever the dataset's size, disjoint shards per rank, exact resume.

Units. A *unit* is one shard of one stream plus the first `context − 1` rows after it (read from the next
shard(s) of the same stream), so that every window start of the stream belongs to exactly one unit and windows
still run across shard boundaries: the set of windows is the in-memory loader's (`windows.WindowDataset`).

Epochs. An epoch draws `E = max(⌈reuse · transitions / context⌉, units)` windows over all ranks (`reuse` = 1:
each transition is seen about once per epoch under `transitions` sampling; more: a unit read once yields more
windows, trading decode work for repetition inside the buffer). Unit u gets a quota of
`⌊mass_u · E + U⌋` windows (stochastic rounding, U uniform), where `mass_u` = its stream's sampling weight (the
spec's `sampling`: runs / transitions / temperature, as in memory) × the unit's share of the stream's window
starts. Units with quota 0 are not read this epoch. The units are permuted from (seed, epoch) and dealt to the
ranks in that order, each to the rank with the smallest quota so far: ranks read **disjoint** units per epoch,
with balanced window counts. Each rank then walks its list, epoch after epoch.

Buffer. A rank holds the units it has admitted: the next unit of its list is admitted while the decoded bytes
of the resident units stay within `buffer_bytes` (at least one is always resident) and fewer units are resident
than the rank's list of the epoch holds. Each window draws a
resident unit with probability ∝ its remaining quota and a start uniformly among the unit's starts; a unit
whose quota is spent is released. Image columns are not decoded with the unit: a window decodes only the
Parquet row groups it covers (kept in an LRU of `image_cache_bytes`).

Determinism and resume. The draws are a pure function of (seed, rank, world size, buffer size, dataset) — never
of timing: the n-th draw of a rank uses a counter-based generator keyed by (seed, rank, world) at counter n, and the
admission order is fixed by the epoch plans. A background thread reads the next units in that order ahead of
use (`prefetch`) and another assembles batches ahead; neither changes what is drawn. The state after a batch —
(epoch, position in the rank's list, resident units with remaining quotas, draws) — is a few hundred integers,
saved in the trainer's checkpoint per rank; restoring it reloads the resident units and continues with exactly
the batches an uninterrupted run would have drawn.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import queue
import threading
from collections import OrderedDict
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ldm_core.data.batch import Batch
from ldm_core.data.cache import ShardSource
from ldm_core.data.schema import IMAGE_BYTES, RunManifest, StreamInfo
from ldm_core.data.shards import StreamArrays, fixed_values, to_arrays, with_empty_obs
from ldm_core.data.windows import (
    BatchBuffers,
    DatasetError,
    RunLayout,
    RunTables,
    Sampling,
    assemble_windows,
    stream_weights,
)
from ldm_core.storage import StorageError
from ldm_core.transition import IMAGE_SHAPE

VECTOR_COLUMNS = ("t", "episode", "obs", "action", "ref_action", "reward", "terminated", "truncated")
_EMPTY_EPOCHS = 64  # consecutive epochs without a unit for a rank before giving up
_STATS_LOCK = threading.Lock()  # units are read by several prefetch threads


def row_bytes(obs_dims: int, act_dims: int) -> int:
    """Decoded bytes of one transition's vector columns (obs, action, ref_action, reward, flags, episode, t)."""
    return 4 * obs_dims + 8 * act_dims + 4 + 2 + 4 + 8


def decoded_bytes(manifest: RunManifest) -> int:
    """Bytes a run takes decoded in memory, images included (what the in-memory loader would hold)."""
    obs_dims, act_dims = len(manifest.obs_layout["sizes"]), len(manifest.action_layout["sizes"])
    per_row = row_bytes(obs_dims, act_dims) + (IMAGE_BYTES if manifest.obs_layout.get("image") else 0)
    return manifest.transitions * per_row


@dataclass(frozen=True)
class Unit:
    """One shard of one stream and the rows after it that its windows need."""

    stream: int  # index into Catalog.streams
    shard: int  # index of the shard in its stream
    first_row: int  # row of the stream where the unit starts (the shard's first row)
    starts: int  # window starts in the unit: first_row … first_row + starts − 1
    rows: int  # rows read: starts − 1 + context, capped by the stream's end
    nbytes: int  # decoded bytes of its vector columns


@dataclass
class CatalogStream:
    """A stream of an included run, with what reading it needs."""

    run: int
    info: StreamInfo
    offsets: np.ndarray  # first row of each shard
    obs_dims: int
    act_dims: int
    image: bool


class Catalog:
    """Every unit of a dataset's included streams and its sampling mass, from the manifests alone (no I/O)."""

    def __init__(
        self,
        manifests: list[RunManifest],
        runs: list[RunLayout],
        context: int,
        sampling: Sampling,
        temperature: float = 1.0,
        reuse: float = 1.0,
    ) -> None:
        self.runs, self.context = runs, context
        self.envs = sorted({r.name for r in runs})
        self.tables = RunTables(runs)
        self.streams: list[CatalogStream] = []
        for i, rm in enumerate(manifests):
            obs_dims, act_dims = len(rm.obs_layout["sizes"]), len(rm.action_layout["sizes"])
            for s in rm.streams:
                if s.transitions > 0:
                    offsets = np.concatenate([[0], np.cumsum([sh.rows for sh in s.shards])[:-1]]).astype(np.int64)
                    self.streams.append(
                        CatalogStream(i, s, offsets, obs_dims, act_dims, bool(rm.obs_layout.get("image")))
                    )
        if not self.streams:
            raise DatasetError("the dataset has no included runs with transitions")
        lengths = np.array([s.info.transitions for s in self.streams], dtype=np.int64)
        w = stream_weights(lengths, np.array([s.run for s in self.streams]), len(runs), sampling, temperature)
        units, mass = [], []
        for k, stream in enumerate(self.streams):
            length = stream.info.transitions
            last_start = max(length - context, 0)  # the stream's window starts are 0 … last_start
            for j, sh in enumerate(stream.info.shards):
                lo = int(stream.offsets[j])
                starts = min(lo + sh.rows, last_start + 1) - lo
                if starts <= 0:
                    continue
                rows = min(length, lo + starts - 1 + context) - lo
                units.append(Unit(k, j, lo, starts, rows, rows * row_bytes(stream.obs_dims, stream.act_dims)))
                mass.append(w[k] * starts / (last_start + 1))
        self.units = units
        self.mass = np.asarray(mass, dtype=np.float64)
        self.transitions = int(lengths.sum())
        self.windows_per_epoch = max(math.ceil(reuse * self.transitions / context), len(units))


def _key(*parts: Any) -> int:
    """A 64-bit Philox key from (seed, purpose, …)."""
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:8], "little")


_M64 = (1 << 64) - 1


def _splitmix(key: int, i: int) -> float:
    """Uniform in [0, 1) from SplitMix64 at position i of the sequence keyed by `key`."""
    z = (key + (i + 1) * 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return ((z ^ (z >> 31)) >> 11) * 2.0**-53


def epoch_plan(catalog: Catalog, seed: int, epoch: int, world: int) -> list[list[tuple[int, int]]]:
    """Per rank, the (unit, quota) pairs it reads in `epoch`, in order (disjoint across ranks)."""
    rng = np.random.Generator(np.random.Philox(key=[_key(seed, "epoch"), epoch]))
    quota = np.floor(catalog.mass * catalog.windows_per_epoch + rng.random(len(catalog.units))).astype(np.int64)
    order = rng.permutation(len(catalog.units))
    lists: list[list[tuple[int, int]]] = [[] for _ in range(world)]
    heap = [(0, r) for r in range(world)]
    for u in order[quota[order] > 0].tolist():
        load, r = heapq.heappop(heap)
        lists[r].append((u, int(quota[u])))
        heapq.heappush(heap, (load + int(quota[u]), r))
    return lists


class RowGroupCache:
    """Decoded image row groups, least recently used evicted beyond `cap_bytes` (one thread uses it)."""

    def __init__(self, cap_bytes: int) -> None:
        self.cap = cap_bytes
        self.bytes = 0
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self.decoded = 0

    def get(self, pf: pq.ParquetFile, name: str, group: int) -> np.ndarray:
        """Row group `group` of the image column of `pf` as (rows, 64, 64, 3) uint8."""
        key = (name, group)
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            return hit
        col = pf.read_row_group(group, columns=["image"]).column("image").combine_chunks()
        arr = fixed_values(col, np.uint8, IMAGE_SHAPE)
        self.decoded += len(arr)
        self._items[key] = arr
        self.bytes += arr.nbytes
        while self.bytes > self.cap and len(self._items) > 1:
            _, old = self._items.popitem(last=False)
            self.bytes -= old.nbytes
        return arr


class LazyImages:
    """The image column of a unit, decoded on slicing: `images[a:e]` decodes only the row groups it covers."""

    def __init__(
        self, pieces: list[tuple[pq.ParquetFile, str, int, int]], cache: RowGroupCache, offset: int = 0
    ) -> None:
        # piece: (file, cache name, first row of the piece in the unit, rows used); a piece starts at file row 0
        self.pieces, self.cache, self.offset = pieces, cache, offset  # row i here = row offset + i of the unit
        self.groups = []
        for pf, _, _, _ in pieces:
            sizes = [pf.metadata.row_group(g).num_rows for g in range(pf.metadata.num_row_groups)]
            self.groups.append(np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))

    def __getitem__(self, sl: slice) -> np.ndarray:
        a, e = sl.start + self.offset, sl.stop + self.offset
        out = np.empty((e - a, *IMAGE_SHAPE), np.uint8)
        for (pf, name, base, used), bounds in zip(self.pieces, self.groups, strict=True):
            lo, hi = max(a, base), min(e, base + used)
            if lo >= hi:
                continue
            for g in range(int(np.searchsorted(bounds, lo - base, side="right")) - 1, len(bounds) - 1):
                g_lo, g_hi = base + int(bounds[g]), base + int(bounds[g + 1])
                if g_lo >= hi:
                    break
                rows = self.cache.get(pf, name, g)
                s_lo, s_hi = max(lo, g_lo), min(hi, g_hi)
                out[s_lo - a : s_hi - a] = rows[s_lo - g_lo : s_hi - g_lo]
        return out


@dataclass
class UnitData:
    """A loaded unit: its vector columns decoded, its image column (if any) lazy, its open files.

    `arrays` is the unit's own shard, viewing the decoded Arrow buffers (no copy); `tail`, when the unit reads
    rows of the next shard(s), is rows [tail_start, end) of the unit — the shard's last context − 1 rows and the
    rows after it — so a window crossing the shard boundary is a slice of `tail`, and the unit's columns are never
    concatenated whole (a copy of every row for the ~3% of windows that cross).
    """

    arrays: StreamArrays
    files: list[Any]
    tail: StreamArrays | None = None
    tail_start: int = 0

    def window(self, start: int, context: int) -> tuple[StreamArrays, int]:
        """The arrays holding the window of `context` rows at unit row `start`, and its start in them."""
        if self.tail is None or start + context <= len(self.arrays):
            return self.arrays, start
        return self.tail, start - self.tail_start

    def close(self) -> None:
        """Close the unit's files (a cache may then evict them)."""
        for fh in self.files:
            fh.close()


def _read_head(pf: pq.ParquetFile, rows: int, columns: list[str]) -> pa.Table:
    """The first `rows` rows of some columns (decodes only the pages they need)."""
    batches, got = [], 0
    for batch in pf.iter_batches(batch_size=rows, columns=columns):
        batches.append(batch.slice(0, rows - got))
        got += batches[-1].num_rows
        if got >= rows:
            break
    return pa.Table.from_batches(batches)


def load_unit(catalog: Catalog, unit: Unit, source: ShardSource, images: RowGroupCache) -> UnitData:
    """Read and decode one unit (its shard and the head of the next ones); raises DatasetError naming it."""
    s = catalog.streams[unit.stream]
    end = unit.first_row + unit.rows
    tables, pieces, files = [], [], []
    try:
        for j in range(unit.shard, len(s.info.shards)):
            lo = int(s.offsets[j])
            if lo >= end:
                break
            sh = s.info.shards[j]
            path = source.path(sh)
            fh = pa.OSFile(str(path))  # native reads; kept open while the unit is resident (lazy images)
            files.append(fh)
            pf = pq.ParquetFile(fh)
            if pf.metadata.num_rows != sh.rows:
                raise DatasetError(f"shard {sh.key} has {pf.metadata.num_rows} rows, manifest says {sh.rows}")
            cols = [c for c in VECTOR_COLUMNS if c in pf.schema_arrow.names]
            used = min(end, lo + sh.rows) - lo
            with _STATS_LOCK:
                source.stats.read_bytes += path.stat().st_size * used // sh.rows
            tables.append(with_empty_obs(pf.read(columns=cols) if used == sh.rows else _read_head(pf, used, cols)))
            if s.image:
                pieces.append((pf, str(Path(path).name), lo - unit.first_row, used))
            else:
                fh.close()
                files.pop()
        arrays = to_arrays(tables[0])  # the unit's own shard: read whole (see Catalog)
        tail_start = max(0, tables[0].num_rows - catalog.context + 1)
        tail = to_arrays(pa.concat_tables([tables[0].slice(tail_start), *tables[1:]])) if len(tables) > 1 else None
    except (StorageError, OSError, pa.ArrowException, ValueError) as exc:
        for fh in files:
            fh.close()
        run = catalog.runs[s.run]
        raise DatasetError(f"{run.name} stream {s.info.index} shard {unit.shard}: {exc}") from exc
    if s.image:
        arrays.image = LazyImages(pieces, images)  # type: ignore[assignment]
        if tail is not None:
            tail.image = LazyImages(pieces, images, tail_start)  # type: ignore[assignment]
    return UnitData(arrays, files, tail, tail_start)


class StreamingWindows:
    """One rank's window stream over a `Catalog`: micro-batches of `micro` windows, state for exact resume."""

    def __init__(
        self,
        catalog: Catalog,
        source: ShardSource,
        *,
        micro_batch: int,
        seed: int,
        rank: int = 0,
        world: int = 1,
        buffer_bytes: int = 2 * 2**30,
        image_cache_bytes: int = 512 * 2**20,
        prefetch: int = 2,
        state: dict[str, Any] | None = None,
    ) -> None:
        self.catalog, self.source = catalog, source
        self.micro, self.seed, self.rank, self.world = micro_batch, seed, rank, world
        self.buffer_bytes, self.prefetch = buffer_bytes, prefetch
        self.images = RowGroupCache(image_cache_bytes)
        self.buffers = BatchBuffers()
        self._draw_key = _key(seed, "draw", rank, world)
        self._plans: OrderedDict[int, list[tuple[int, int]]] = OrderedDict()
        self._pool = ThreadPoolExecutor(max_workers=max(1, prefetch), thread_name_prefix="ldm-unit")
        self._loads: dict[tuple[int, int], Future] = {}
        self._data: dict[tuple[int, int], UnitData] = {}
        self._spent: list[UnitData] = []
        self.units_read: list[int] = []  # unit ids in the order this rank read them (tests, benches)
        self.last_windows: list[tuple[int, int]] = []  # (catalog stream, start row) of the last batch's windows
        self.epoch, self.pos, self.draws = 0, 0, 0
        self.resident: list[list[int]] = []  # [epoch, pos, remaining quota]
        self._resident_bytes = 0
        if state is not None:
            self.restore(state)

    # ----------------------------------------------------------------------------- plan and admission
    def plan(self, epoch: int) -> list[tuple[int, int]]:
        """This rank's (unit, quota) list of `epoch` (the last few are memoised)."""
        if epoch not in self._plans:
            self._plans[epoch] = epoch_plan(self.catalog, self.seed, epoch, self.world)[self.rank]
            while len(self._plans) > 3:
                self._plans.popitem(last=False)
        return self._plans[epoch]

    def _next_position(self, epoch: int, pos: int) -> tuple[int, int]:
        """The first (epoch, pos) at or after the given one that names a unit of this rank."""
        empty = 0
        while pos >= len(self.plan(epoch)):
            epoch, pos = epoch + 1, 0
            if not self.plan(epoch):
                empty += 1
                if empty > _EMPTY_EPOCHS:
                    raise DatasetError(
                        f"rank {self.rank} of {self.world} gets no shard: the dataset has "
                        f"{len(self.catalog.units)} units; it is small enough to load whole "
                        "(raise loaderBufferMB)"
                    )
        return epoch, pos

    def _unit(self, epoch: int, pos: int) -> Unit:
        return self.catalog.units[self.plan(epoch)[pos][0]]

    def _submit(self, epoch: int, pos: int) -> None:
        if (epoch, pos) not in self._loads and (epoch, pos) not in self._data:
            unit = self._unit(epoch, pos)
            self._loads[(epoch, pos)] = self._pool.submit(load_unit, self.catalog, unit, self.source, self.images)

    def _prefetch_ahead(self) -> None:
        epoch, pos = self.epoch, self.pos
        for _ in range(self.prefetch):
            epoch, pos = self._next_position(epoch, pos)
            self._submit(epoch, pos)
            pos += 1

    def _admit(self) -> None:
        while True:
            self.epoch, self.pos = self._next_position(self.epoch, self.pos)
            unit = self._unit(self.epoch, self.pos)
            if self.resident and (
                self._resident_bytes + unit.nbytes > self.buffer_bytes
                or len(self.resident) >= len(self.plan(self.epoch))
            ):
                break  # full; or it holds a whole epoch's share already (a small dataset is not read twice ahead)
            self.resident.append([self.epoch, self.pos, self.plan(self.epoch)[self.pos][1]])
            self._resident_bytes += unit.nbytes
            self._submit(self.epoch, self.pos)
            self.units_read.append(self.plan(self.epoch)[self.pos][0])
            self.pos += 1
        self._prefetch_ahead()

    def _get(self, epoch: int, pos: int) -> UnitData:
        data = self._data.get((epoch, pos))
        if data is None:
            self._submit(epoch, pos)
            data = self._data[(epoch, pos)] = self._loads.pop((epoch, pos)).result()
        return data

    # ----------------------------------------------------------------------------------------- draws
    def _uniforms(self, n: int) -> tuple[float, float]:
        """Two uniforms of draw `n`: SplitMix64 of (the rank's key, n) — a counter-based generator, so draw n does
        not depend on what was drawn before (a numpy Generator per draw would cost an os.urandom call each)."""
        return _splitmix(self._draw_key, 2 * n), _splitmix(self._draw_key, 2 * n + 1)

    def _draw(self) -> tuple[StreamArrays, int, int, int]:
        """One window: (arrays holding it, unit id, start inside the unit, start inside the arrays); a spent unit
        leaves the buffer."""
        self._admit()
        u = self._uniforms(self.draws)
        cdf = np.cumsum([r[2] for r in self.resident], dtype=np.float64)
        i = min(int(np.searchsorted(cdf / cdf[-1], u[0], side="right")), len(self.resident) - 1)
        epoch, pos = self.resident[i][0], self.resident[i][1]
        uid = self.plan(epoch)[pos][0]
        unit = self.catalog.units[uid]
        start = min(int(u[1] * unit.starts), unit.starts - 1)
        arrays, local = self._get(epoch, pos).window(start, self.catalog.context)
        self.resident[i][2] -= 1
        self.draws += 1
        if self.resident[i][2] <= 0:  # spent: leaves the buffer; its files close once the batch is assembled
            del self.resident[i]
            self._resident_bytes -= unit.nbytes
            self._spent.append(self._data.pop((epoch, pos)))
        return arrays, uid, start, local

    def next_batch(self) -> Batch:
        """This rank's next micro-batch of `micro` windows."""
        picks = [self._draw() for _ in range(self.micro)]
        units = [self.catalog.units[u] for _, u, _, _ in picks]
        self.last_windows = [(u.stream, u.first_row + start) for u, (_, _, start, _) in zip(units, picks, strict=True)]
        run = np.array([self.catalog.streams[u.stream].run for u in units], np.int64)
        batch = assemble_windows(
            [a for a, _, _, _ in picks],
            run,
            np.array([s for _, _, _, s in picks], np.int64),
            self.catalog.context,
            self.catalog.tables,
            self.buffers,
        )
        for data in self._spent:
            data.close()
        self._spent.clear()
        return batch

    # ----------------------------------------------------------------------------------------- state
    def state(self) -> dict[str, Any]:
        """The position after the last batch: enough to continue exactly (plain ints and lists)."""
        return {
            "epoch": self.epoch,
            "pos": self.pos,
            "draws": self.draws,
            "resident": [list(r) for r in self.resident],
            "rank": self.rank,
            "world": self.world,
            "buffer_bytes": self.buffer_bytes,
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from `state` (from `state()` of the same rank, world size and buffer size)."""
        for k in ("rank", "world", "buffer_bytes"):
            if int(state[k]) != getattr(self, k):
                raise ValueError(f"loader state is for {k}={state[k]}, this loader has {k}={getattr(self, k)}")
        for data in self._data.values():
            data.close()
        self._data.clear()
        self.epoch, self.pos, self.draws = int(state["epoch"]), int(state["pos"]), int(state["draws"])
        self.resident = [[int(e), int(p), int(q)] for e, p, q in state["resident"]]
        self._resident_bytes = sum(self._unit(e, p).nbytes for e, p, _ in self.resident)
        for e, p, _ in self.resident:
            self._submit(e, p)

    def close(self) -> None:
        """Stop the prefetch threads and close every open file."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        for fut in self._loads.values():
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                fut.result().close()
        self._loads.clear()
        for data in self._data.values():
            data.close()
        self._data.clear()


class BatchPrefetcher:
    """Assembles `(step, micro, batch, state)` ahead in a background thread (bounded queue, in order)."""

    def __init__(
        self, windows: StreamingWindows, accum: int, start_step: int, stop_step: int | None, depth: int = 2
    ) -> None:
        self.windows, self.accum = windows, accum
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(start_step, stop_step), daemon=True, name="ldm-batches")
        self._thread.start()

    def _run(self, start: int, stop: int | None) -> None:
        item = start * self.accum
        try:
            while not self._stop.is_set() and (stop is None or item < stop * self.accum):
                step, micro = divmod(item, self.accum)
                batch = self.windows.next_batch()
                self._put((step, micro, batch, self.windows.state()))
                item += 1
            self._put(None)
        except BaseException as exc:
            self._put(exc)

    def _put(self, value: Any) -> None:
        while not self._stop.is_set():
            try:
                self._queue.put(value, timeout=0.1)
                return
            except queue.Full:
                continue

    def __iter__(self) -> Iterator[tuple[int, int, Batch, dict[str, Any]]]:
        return self

    def __next__(self) -> tuple[int, int, Batch, dict[str, Any]]:
        value = self._queue.get()
        if value is None:
            raise StopIteration
        if isinstance(value, BaseException):
            raise value
        return value

    def close(self) -> None:
        """Stop the thread (the window stream's state stays at the last batch it produced)."""
        self._stop.set()
        self._thread.join()
