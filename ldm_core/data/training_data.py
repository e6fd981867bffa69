"""What the trainer reads: the whole dataset in memory when it fits the loader buffer, else the streaming loader.

`open_training_data` decides from the manifests alone: if the dataset decoded (images included) fits in
`loaderBufferMB`, it is loaded whole (`windows.WindowDataset`, sampled by `WindowSampler`, position = the step,
exactly today's behaviour); otherwise each rank streams its own shards (`streaming.StreamingWindows`). Both
give `(step, micro, batch)` in order and a per-rank loader state for the checkpoint.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any, Protocol

from ldm_core.data.batch import Batch
from ldm_core.data.cache import shard_source
from ldm_core.data.streaming import BatchPrefetcher, Catalog, StreamingWindows, decoded_bytes
from ldm_core.data.windows import DatasetError, WindowDataset, WindowSampler, iterate_batches, open_manifest, read_runs
from ldm_core.errors import PermanentError
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import open_store

MB = 2**20


class LoaderStateMismatch(PermanentError, ValueError):
    """A checkpoint's loader state cannot continue this loader (other world size or buffer); names the field."""


class TrainingData(Protocol):
    """The batches of one training process."""

    envs: list[str]
    accum: int
    streaming: bool

    def batches(self, start_step: int, stop_step: int | None) -> Generator[tuple[int, int, Batch], None, None]:
        """(step, micro, batch) of this rank from `start_step` on, in order."""

    def state(self) -> dict[str, Any]:
        """This rank's loader position after the last batch taken from `batches`."""

    def restore(self, state: dict[str, Any] | None) -> None:
        """Continue from a saved `state()` of this rank (None: start)."""

    def close(self) -> None:
        """Release threads and files."""


def _accum(spec: PretrainJobSpec, micro: int, world: int) -> int:
    if spec.batch % (world * micro):
        raise ValueError(f"batchSize {spec.batch} must be a multiple of processes ({world}) × microBatchSize ({micro})")
    return spec.batch // (world * micro)


class InMemoryData:
    """The whole dataset decoded in memory; the sampler is a pure function of (seed, step)."""

    streaming = False

    def __init__(self, dataset: WindowDataset, spec: PretrainJobSpec, micro: int, rank: int, world: int) -> None:
        self.dataset = dataset
        self.sampler = WindowSampler(
            dataset,
            batch_size=spec.batch,
            micro_batch=micro,
            seed=spec.seed,
            rank=rank,
            world=world,
            sampling=spec.sampling,
            temperature=spec.temperature,
        )
        self.envs, self.accum, self.workers = dataset.envs, self.sampler.accum, spec.loaderWorkers
        self._step = 0

    def batches(self, start_step: int, stop_step: int | None) -> Generator[tuple[int, int, Batch], None, None]:
        """The sampler's micro-batches (in `loaderWorkers` forked processes when > 0)."""
        for step, micro, batch in iterate_batches(self.sampler, start_step, stop_step, workers=self.workers):
            self._step = step + (micro + 1) // self.accum
            yield step, micro, batch

    def state(self) -> dict[str, Any]:
        """The position is the step."""
        return {"step": self._step}

    def restore(self, state: dict[str, Any] | None) -> None:
        """Nothing to restore: the sampler continues at the trainer's step."""

    def close(self) -> None:
        """Nothing held."""


class StreamingData:
    """This rank's shards streamed through a bounded buffer (see `ldm_core.data.streaming`)."""

    streaming = True

    def __init__(self, windows: StreamingWindows, accum: int) -> None:
        self.windows, self.accum = windows, accum
        self.envs = windows.catalog.envs
        self._state = windows.state()
        self._prefetcher: BatchPrefetcher | None = None

    def batches(self, start_step: int, stop_step: int | None) -> Generator[tuple[int, int, Batch], None, None]:
        """Micro-batches assembled ahead by a background thread; the state follows the batches taken."""
        self._prefetcher = BatchPrefetcher(self.windows, self.accum, start_step, stop_step)
        try:
            for step, micro, batch, state in self._prefetcher:
                self._state = state
                yield step, micro, batch
        finally:
            self._prefetcher.close()
            if self.windows.state() != self._state:  # batches were assembled ahead: rewind to the last one taken
                self.windows.restore(self._state)

    def state(self) -> dict[str, Any]:
        """Position after the last batch the trainer took (not the ones assembled ahead)."""
        return self._state

    def restore(self, state: dict[str, Any] | None) -> None:
        """Continue from a saved state of this rank."""
        if state is None:
            return
        try:
            self.windows.restore(state)
        except (KeyError, ValueError) as exc:
            raise LoaderStateMismatch(str(exc)) from exc
        self._state = self.windows.state()

    def close(self) -> None:
        """Stop the threads, close the files."""
        if self._prefetcher is not None:
            self._prefetcher.close()
        self.windows.close()


def open_training_data(
    spec: PretrainJobSpec, context: int, rank: int = 0, world: int = 1, *, force_streaming: bool = False
) -> TrainingData:
    """The in-memory dataset when it fits `spec.loaderBufferMB`, else this rank's streaming loader."""
    micro = spec.microBatchSize or max(1, spec.batch // world)
    accum = _accum(spec, micro, world)
    endpoint, region = spec.storage.endpoint, spec.storage.region
    manifest = open_manifest(spec.dataset_uri, endpoint=endpoint, region=region)
    store = open_store(manifest.store, endpoint=endpoint, region=region)
    manifests, runs = read_runs(manifest, store)
    if not runs:
        raise DatasetError("the dataset has no included runs with transitions")
    budget = int(spec.loaderBufferMB * MB)
    if not force_streaming and sum(decoded_bytes(m) for m in manifests) <= budget:
        return InMemoryData(
            WindowDataset.load(manifest, context, endpoint=endpoint, region=region, runs_read=(manifests, runs)),
            spec,
            micro,
            rank,
            world,
        )
    catalog = Catalog(manifests, runs, context, spec.sampling, spec.temperature)
    source = shard_source(store, spec.cacheDir, spec.cacheGB)
    # 3/4 of the budget for resident units' vector columns, 1/4 for decoded image row groups
    windows = StreamingWindows(
        catalog,
        source,
        micro_batch=micro,
        seed=spec.seed,
        rank=rank,
        world=world,
        buffer_bytes=budget * 3 // 4,
        image_cache_bytes=budget // 4,
    )
    return StreamingData(windows, accum)
