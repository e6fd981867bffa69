"""Training windows over a curated dataset: contiguous runs of `context` transitions from ONE recorded stream.

A window is what the model sees at deployment: the context starts empty (`first` at its first step) and then
runs across episode boundaries of the same stream (the previous step's `terminated`/`truncated` flags tell the
model an episode ended). Targets are the reference actions. Padding (`valid=False`) only appears when a whole
stream is shorter than the context.

Data path (see docs/pretraining.md):

* `WindowDataset.load` reads the dataset manifest, then every stream of every included run once through
  `ldm_core.data.shards.read_stream` (local disk or S3, sha256-checked, a thread pool for the I/O), and decodes it
  into contiguous numpy arrays held in memory. A window is then a handful of slice copies.
* `WindowSampler` is a pure function of (seed, step): it draws the global batch of one optimiser step; rank r and
  micro-batch m take their slice of it. So the loader's position *is* the step counter, a 2-process run sees the
  same sequences as a 1-process run with gradient accumulation, and resuming at step s continues exactly.
* `iterate_batches` yields `Batch`es in step order, in this process or in `workers` DataLoader processes
  (forked after loading, so the arrays are shared copy-on-write).

Sampling weights of runs (spec field `sampling`): `runs` uniform over runs; `transitions` proportional to a run's
transitions; `temperature` proportional to transitions ** (1 / temperature) (1 → `transitions`, large → `runs`).
Inside a run a stream is drawn proportionally to its length, and a window start uniformly over the stream.
"""

from __future__ import annotations

import posixpath
import sys
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pyarrow as pa
import torch

from ldm_core.data.batch import Batch
from ldm_core.data.schema import DatasetManifest, RunManifest, StreamInfo
from ldm_core.data.shards import StreamArrays, read_stream, stream_schema, to_arrays
from ldm_core.data.verify import dataset_store_uri, run_manifest_problems
from ldm_core.errors import PermanentError
from ldm_core.storage import StorageError, Store, open_store
from ldm_core.transition import IMAGE_SHAPE, MAX_ACT_DIMS, MAX_OBS_DIMS, Layout

Sampling = Literal["runs", "transitions", "temperature"]


class DatasetError(PermanentError, RuntimeError):
    """The dataset cannot be read (missing or corrupt object, inconsistent manifest); the message names it."""


@dataclass
class RunLayout:
    """Per-run constants of every window drawn from it, padded to the model's fixed sizes."""

    name: str  # "library/env_id" (the env this run trained on)
    env_index: int
    transitions: int
    obs_sizes: np.ndarray  # int64 (MAX_OBS_DIMS,), -1 absent
    act_sizes: np.ndarray  # int64 (MAX_ACT_DIMS,), -1 absent
    act_low: np.ndarray  # float32 (MAX_ACT_DIMS,)
    act_high: np.ndarray  # float32 (MAX_ACT_DIMS,)
    image: bool


def _padded(values: Sequence[float], width: int, fill: float, dtype: type) -> np.ndarray:
    out: np.ndarray = np.full(width, fill, dtype=dtype)
    out[: len(values)] = values
    return out


def run_layout(manifest: RunManifest, env_index: int) -> RunLayout:
    """The padded obs/action layout of a run, from its manifest."""
    obs = Layout.from_json(manifest.obs_layout)
    act = Layout.from_json(manifest.action_layout)
    return RunLayout(
        name=f"{manifest.library}/{manifest.env_id}",
        env_index=env_index,
        transitions=manifest.transitions,
        obs_sizes=_padded(obs.sizes, MAX_OBS_DIMS, -1, np.int64),
        act_sizes=_padded(act.sizes, MAX_ACT_DIMS, -1, np.int64),
        act_low=_padded(act.low, MAX_ACT_DIMS, 0.0, np.float32),
        act_high=_padded(act.high, MAX_ACT_DIMS, 0.0, np.float32),
        image=obs.image,
    )


def open_manifest(uri: str, *, endpoint: str | None = None, region: str | None = None) -> DatasetManifest:
    """Read a dataset manifest from a URI (the `manifest.json` itself, or the dataset folder holding it)."""
    if not uri.rstrip("/").endswith(".json"):
        uri = uri.rstrip("/") + "/manifest.json"
    folder, key = posixpath.split(uri)
    try:
        manifest = DatasetManifest.model_validate(
            open_store(folder or ".", endpoint=endpoint, region=region).get_json(key)
        )
        # runs are read from the store holding this manifest, not the one it was built in (ldm_core.data.verify)
        manifest.store = dataset_store_uri(uri, manifest.store)
        return manifest
    except StorageError as exc:
        raise DatasetError(f"dataset manifest {uri}: {exc}") from exc
    except ValueError as exc:
        raise DatasetError(f"dataset manifest {uri} is invalid: {exc}") from exc


def read_runs(manifest: DatasetManifest, store: Store) -> tuple[list[RunManifest], list[RunLayout]]:
    """The run manifests of a dataset's included runs and their padded layouts; errors name the object, also a
    run manifest that does not add up (`ldm_core.data.verify.run_manifest_problems`, as `dataset verify`)."""
    manifests: list[RunManifest] = []
    for entry in manifest.included:
        try:
            run = RunManifest.model_validate(store.get_json(entry.manifest_key))
        except StorageError as exc:
            raise DatasetError(f"run {entry.run_id}: {exc}") from exc
        except ValueError as exc:
            raise DatasetError(f"run manifest {store.url(entry.manifest_key)} is invalid: {exc}") from exc
        problems = run_manifest_problems(entry, run)
        if problems:
            raise DatasetError(
                f"{store.url(entry.manifest_key)}: {'; '.join(problems)} (ldmctl dataset verify names every bad object)"
            )
        manifests.append(run)
    env_names = sorted({f"{rm.library}/{rm.env_id}" for rm in manifests})
    return manifests, [run_layout(rm, env_names.index(f"{rm.library}/{rm.env_id}")) for rm in manifests]


def stream_weights(
    stream_len: np.ndarray, stream_run: np.ndarray, n_runs: int, sampling: Sampling, temperature: float = 1.0
) -> np.ndarray:
    """Probability of drawing each stream: its run's weight (see the module docstring) × its share of the run."""
    run_trans = np.bincount(stream_run, weights=stream_len, minlength=n_runs)
    run_w: np.ndarray
    if sampling == "runs":
        run_w = (run_trans > 0).astype(np.float64)
    elif sampling == "transitions":
        run_w = run_trans
    elif sampling == "temperature":
        run_w = run_trans ** (1.0 / temperature)
    else:
        raise ValueError(f"sampling must be runs, transitions or temperature, not {sampling!r}")
    run_w = run_w / run_w.sum()
    share = stream_len / run_trans[stream_run]
    w = run_w[stream_run] * share
    return w / w.sum()


class RunTables:
    """The per-run layout constants of a dataset stacked into arrays, indexed by run (what a batch gathers)."""

    def __init__(self, runs: list[RunLayout]) -> None:
        self.obs_sizes = np.stack([r.obs_sizes for r in runs])
        self.act_sizes = np.stack([r.act_sizes for r in runs])
        self.act_low = np.stack([r.act_low for r in runs])
        self.act_high = np.stack([r.act_high for r in runs])
        self.env_index = np.array([r.env_index for r in runs], dtype=np.int64)
        self.has_image = np.array([r.image for r in runs], dtype=bool)


class BatchBuffers:
    """Batch arrays that `assemble_windows` refills instead of allocating (for one assembling thread).

    A fresh zeroed batch costs a page fault and a zeroed page for every 4 KiB of it (24 MiB at context 2048 ×
    batch 16, mostly the padding of `MAX_OBS_DIMS` / `MAX_ACT_DIMS`). A set of arrays here is refilled once nothing
    else references it — the tensors of a `Batch`, and every view of them, hold their array (`torch.from_numpy`),
    so a batch the trainer still holds keeps its set busy and another set is used — and refilling writes the
    windows' rows and zeroes only the cells the set's previous batch wrote that this one does not. Consumers must
    not write into batch tensors (nothing does: the model reads them). At most `keep` sets are kept; beyond that a
    batch gets arrays of its own. A set taken stays reserved until its batch's tensors hold it (`release`), so two
    threads assembling at once never share one.
    """

    def __init__(self, keep: int = 6) -> None:
        self.keep = keep
        self._sets: list[_BatchArrays] = []
        self._lock = threading.Lock()

    def take(self, b: int, t: int) -> _BatchArrays:
        """A free set of arrays for `b` windows of `t` steps, reserved until `release`."""
        with self._lock:
            for s in self._sets:
                if not s.reserved and s.shape == (b, t) and s.free():
                    s.reserved = True
                    return s
            s = _BatchArrays(b, t)
            s.reserved = True
            if len(self._sets) < self.keep:
                self._sets.append(s)
            return s

    def release(self, arrays: _BatchArrays) -> None:
        """The batch built from `arrays` exists (its tensors now keep the set busy while anyone holds them)."""
        with self._lock:
            arrays.reserved = False


_BATCH_ARRAYS = ("obs", "prev_action", "target", "prev_reward", "prev_term", "prev_trunc", "valid", "first", "image")


class _BatchArrays:
    """The arrays of one batch, and per window what its last fill wrote (valid rows, obs dims, action dims)."""

    def __init__(self, b: int, t: int) -> None:
        self.shape = (b, t)
        self.obs = np.zeros((b, t, MAX_OBS_DIMS), np.float32)
        self.prev_action = np.zeros((b, t, MAX_ACT_DIMS), np.float32)
        self.target = np.zeros((b, t, MAX_ACT_DIMS), np.float32)
        self.prev_reward = np.zeros((b, t), np.float32)
        self.prev_term = np.zeros((b, t), bool)
        self.prev_trunc = np.zeros((b, t), bool)
        self.valid = np.zeros((b, t), bool)
        self.first = np.zeros((b, t), bool)
        self.first[:, 0] = True
        self.image: np.ndarray | None = None  # allocated on the first batch with images; every fill writes it all
        self.reserved = False
        self.rows, self.obs_w, self.act_w = [0] * b, [0] * b, [0] * b

    def free(self) -> bool:
        """Nothing outside this set references its arrays (2 = the attribute + getrefcount's argument)."""
        return all(
            sys.getrefcount(getattr(self, name)) <= 2 for name in _BATCH_ARRAYS if getattr(self, name) is not None
        )

    def clear_stale(self, i: int, n: int, d: int, na: int) -> None:
        """Zero the cells of window i that the last fill wrote (rows < rows[i], dims < obs_w/act_w[i]) and the
        next one (rows < n, dims < d / na) will not."""
        pn, pd, pa = self.rows[i], self.obs_w[i], self.act_w[i]
        both = min(n, pn)
        if pd > d:
            self.obs[i, :both, d:pd] = 0
        if pa > na:
            self.target[i, :both, na:pa] = 0
            self.prev_action[i, :both, na:pa] = 0
        if pn > n:
            self.obs[i, n:pn, :pd] = 0
            self.target[i, n:pn, :pa] = 0
            self.prev_action[i, n:pn, :pa] = 0
            for flags in (self.prev_reward, self.prev_term, self.prev_trunc, self.valid):
                flags[i, n:pn] = 0
        self.rows[i], self.obs_w[i], self.act_w[i] = n, d, na


def assemble_windows(
    streams: Sequence[StreamArrays],
    run: np.ndarray,
    starts: np.ndarray,
    context: int,
    tables: RunTables,
    buffers: BatchBuffers | None = None,
) -> Batch:
    """Window i = rows [starts[i], starts[i] + context) of `streams[i]` (a stream of run `run[i]`), as a `Batch`.

    `streams[i].image` only needs `[a:e]` slicing, so a lazily decoded image column works as well as an array.
    With `buffers`, the batch's arrays are refilled ones (`BatchBuffers`); the values are the same.
    """
    b, t = len(streams), context
    out = buffers.take(b, t) if buffers is not None else _BatchArrays(b, t)
    any_image = bool(tables.has_image[run].any())
    if any_image and out.image is None:
        # uninitialised: every image row is either copied or zeroed below (saves a pass over the largest array)
        out.image = np.empty((b, t, *IMAGE_SHAPE), np.uint8)
    image = out.image if any_image else None
    for i, (s, a) in enumerate(zip(streams, starts.tolist(), strict=True)):
        e = min(a + t, len(s))
        n = e - a
        d = s.obs.shape[1]
        na = s.action.shape[1]
        out.clear_stale(i, n, d, na)
        out.obs[i, :n, :d] = s.obs[a:e]
        if image is not None:
            if s.image is not None:
                image[i, :n] = s.image[a:e]
                image[i, n:] = 0
            else:
                image[i] = 0
        out.target[i, :n, :na] = s.ref_action[a:e]
        out.prev_action[i, 1:n, :na] = s.action[a : e - 1]
        out.prev_reward[i, 1:n] = s.reward[a : e - 1]
        out.prev_term[i, 1:n] = s.terminated[a : e - 1]
        out.prev_trunc[i, 1:n] = s.truncated[a : e - 1]
        out.valid[i, :n] = True
    batch = Batch(
        obs=torch.from_numpy(out.obs),
        obs_sizes=torch.from_numpy(tables.obs_sizes[run]),
        image=torch.from_numpy(image) if image is not None else None,
        has_image=torch.from_numpy(tables.has_image[run]),
        prev_action=torch.from_numpy(out.prev_action),
        prev_reward=torch.from_numpy(out.prev_reward),
        prev_terminated=torch.from_numpy(out.prev_term),
        prev_truncated=torch.from_numpy(out.prev_trunc),
        first=torch.from_numpy(out.first),
        act_sizes=torch.from_numpy(tables.act_sizes[run]),
        act_low=torch.from_numpy(tables.act_low[run]),
        act_high=torch.from_numpy(tables.act_high[run]),
        target=torch.from_numpy(out.target),
        valid=torch.from_numpy(out.valid),
        env_index=torch.from_numpy(tables.env_index[run]),
    )
    if buffers is not None:
        buffers.release(out)
    return batch


class WindowDataset:
    """Every included stream of a dataset, decoded in memory, and the assembly of windows into a `Batch`."""

    def __init__(self, runs: list[RunLayout], streams: list[StreamArrays], stream_run: list[int], context: int) -> None:
        if not streams:
            raise DatasetError("the dataset has no included runs with transitions")
        self.runs = runs
        self.streams = streams
        self.context = context
        self.envs = sorted({r.name for r in runs})
        self.tables = RunTables(runs)
        self.stream_run = np.array(stream_run, dtype=np.int64)
        self.stream_len = np.array([len(s) for s in streams], dtype=np.int64)
        self.buffers = BatchBuffers()

    @classmethod
    def load(
        cls,
        manifest: DatasetManifest | str,
        context: int,
        *,
        endpoint: str | None = None,
        region: str | None = None,
        threads: int = 8,
        runs_read: tuple[list[RunManifest], list[RunLayout]] | None = None,
    ) -> WindowDataset:
        """Read and decode every stream of the dataset's included runs (errors name the object); `runs_read`:
        what `read_runs` returned for this manifest, when the caller has it (its run manifests are not read again)."""
        if isinstance(manifest, str):
            manifest = open_manifest(manifest, endpoint=endpoint, region=region)
        store = open_store(manifest.store, endpoint=endpoint, region=region)
        manifests, runs = runs_read if runs_read is not None else read_runs(manifest, store)
        jobs = [(i, rm, s) for i, rm in enumerate(manifests) for s in rm.streams if s.transitions > 0]

        def read(job: tuple[int, RunManifest, StreamInfo]) -> StreamArrays:
            _, rm, info = job
            where = f"run {rm.run_id} stream {info.index}"
            try:
                table = read_stream(store, info, stream_schema(rm))
            except (StorageError, pa.ArrowException, ValueError) as exc:
                raise DatasetError(f"{where}: {exc}") from exc
            if table.num_rows != info.transitions:
                raise DatasetError(f"{where}: {table.num_rows} rows, manifest says {info.transitions}")
            return to_arrays(table)

        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
            streams = list(pool.map(read, jobs))
        return cls(runs, streams, [run for run, _, _ in jobs], context)

    @property
    def transitions(self) -> int:
        """Total transitions held."""
        return int(self.stream_len.sum())

    def stream_weights(self, sampling: Sampling, temperature: float = 1.0) -> np.ndarray:
        """Probability of drawing each stream (see the module docstring)."""
        return stream_weights(self.stream_len, self.stream_run, len(self.runs), sampling, temperature)

    def assemble(self, stream_idx: np.ndarray, starts: np.ndarray) -> Batch:
        """The windows [start, start + context) of the given streams, as one `Batch`."""
        return assemble_windows(
            [self.streams[k] for k in stream_idx.tolist()],
            self.stream_run[stream_idx],
            starts,
            self.context,
            self.tables,
            self.buffers,
        )


class WindowSampler:
    """Which windows make up each optimiser step: a pure function of (seed, step), sliced by rank and micro-batch.

    The global batch of `batch_size` sequences of step s is drawn from a generator seeded by (seed, s). Rank r of
    `world` gets sequences [r * per_rank, (r + 1) * per_rank), cut into `accum` micro-batches of `micro` each.
    """

    def __init__(
        self,
        dataset: WindowDataset,
        *,
        batch_size: int,
        micro_batch: int,
        seed: int,
        rank: int = 0,
        world: int = 1,
        sampling: Sampling = "runs",
        temperature: float = 1.0,
    ) -> None:
        if batch_size % (world * micro_batch):
            raise ValueError(
                f"batchSize {batch_size} must be a multiple of processes ({world}) × microBatchSize ({micro_batch})"
            )
        self.dataset = dataset
        self.batch_size = batch_size
        self.micro = micro_batch
        self.accum = batch_size // (world * micro_batch)
        self.seed = seed
        self.rank = rank
        self.world = world
        self._cdf = np.cumsum(dataset.stream_weights(sampling, temperature))
        self._cdf[-1] = 1.0

    def global_windows(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(stream index, start) of every sequence of step `step`'s global batch."""
        rng = np.random.Generator(np.random.Philox(key=[self.seed & 0xFFFFFFFFFFFFFFFF, step]))
        u = rng.random((2, self.batch_size))
        k = np.searchsorted(self._cdf, u[0], side="right")
        span = np.maximum(self.dataset.stream_len[k] - self.dataset.context + 1, 1)
        starts = np.minimum((u[1] * span).astype(np.int64), span - 1)
        return k, starts

    def micro_windows(self, step: int, micro: int) -> tuple[np.ndarray, np.ndarray]:
        """(stream index, start) of this rank's micro-batch `micro` of step `step`."""
        k, starts = self.global_windows(step)
        lo = self.rank * self.micro * self.accum + micro * self.micro
        return k[lo : lo + self.micro], starts[lo : lo + self.micro]

    def batch(self, step: int, micro: int) -> Batch:
        """This rank's micro-batch `micro` of step `step`."""
        return self.dataset.assemble(*self.micro_windows(step, micro))


class _StepStream(torch.utils.data.IterableDataset):
    """Micro-batches from `start_step` on, split round-robin over DataLoader workers (which keep the order)."""

    def __init__(self, sampler: WindowSampler, start_step: int, stop_step: int | None) -> None:
        self.sampler = sampler
        self.start = start_step
        self.stop = stop_step

    def __iter__(self) -> Iterator[tuple[int, int, Batch]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        accum = self.sampler.accum
        item = self.start * accum + wid
        while self.stop is None or item < self.stop * accum:
            step, micro = divmod(item, accum)
            yield step, micro, self.sampler.batch(step, micro)
            item += nw


def iterate_batches(
    sampler: WindowSampler, start_step: int = 0, stop_step: int | None = None, workers: int = 0
) -> Iterator[tuple[int, int, Batch]]:
    """(step, micro, batch) for every micro-batch of this rank from `start_step` (to `stop_step`), in order."""
    source = _StepStream(sampler, start_step, stop_step)
    if workers <= 0:
        return iter(source)
    loader = torch.utils.data.DataLoader(
        source,
        batch_size=None,
        num_workers=workers,
        prefetch_factor=4,
        persistent_workers=False,
        multiprocessing_context="fork",
    )
    return iter(loader)
