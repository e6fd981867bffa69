"""`ldmctl bench loader --formats`: the streaming loader on the same transitions stored with the vector columns
as Arrow `fixed_size_list<float32>` (shard format 1, what Hugging Face `datasets` reads as float sequences)
against `fixed_size_binary` (format 2, today's), in paired rounds.

The synthetic dataset of `ldm_core.bench.loader` is written twice from the same templates — once per format,
same rows, same values — and each round measures both sides in fresh child processes (the same
`_measure_streaming`: `BatchPrefetcher`, steady state after one buffer turnover), the list side first in even
rounds and second in odd ones. Beside the loader's transitions/s it gives the CPU seconds per million
transitions and the decode alone (`read_shard` + `to_arrays` of one shard, in this process, paired likewise).
The headline, ``list_vs_binary``, is the median of the paired loader ratios (list / binary): at 0.95 or more the
list layout would be cheap enough to become the shard format (`decision`: "format 3"), below it the datasets
export (`ldmctl dataset export --format hf`) is the way to hand the data to `datasets` users.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ldm_core.bench.loader import GB, _child, _measure_streaming, _shard_bytes, write_bench_dataset
from ldm_core.bench.paired import load_average, paired_rounds
from ldm_core.data.schema import RunManifest
from ldm_core.data.shards import read_shard, stream_schema, to_arrays
from ldm_core.layout import dataset_key
from ldm_core.storage import Store, open_store

WITHIN = 0.05  # the list layout becomes the shard format if the loader keeps at least 1 - WITHIN of its speed
FORMATS = {"list": 1, "binary": 2}


def _decode_ms(store: Store, manifest: RunManifest, repeats: int = 5) -> float:
    """Median milliseconds to read, check and decode one shard of `manifest` into numpy arrays."""
    shard, schema = manifest.streams[0].shards[0], stream_schema(manifest)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        to_arrays(read_shard(store, shard, schema))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def bench_formats(
    dataset_gb: float = 1.0,
    pairs: int = 5,
    seconds: float = 5.0,
    buffer_mb: float = 256,
    quick: bool = False,
    workdir: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Write the bench dataset in both formats, measure the loader on each in paired rounds, clean up."""
    context, batch = (256, 8) if quick else (2048, 16)
    rows = 4096 if quick else 65_536
    tmp = Path(tempfile.mkdtemp(prefix="ldm-bench-formats-", dir=workdir))
    try:
        stores, manifests, uris = {}, {}, {}
        for side, version in FORMATS.items():
            stores[side] = open_store(str(tmp / side))
            manifests[side] = write_bench_dataset(
                stores[side], int(dataset_gb * GB), rows_per_shard=rows, distinct=False, version=version
            )
            uris[side] = stores[side].url(dataset_key("bench"))
        on_disk = {side: sum(_shard_bytes(manifests[side], stores[side])) for side in FORMATS}
        figures: dict[str, list[dict[str, Any]]] = {side: [] for side in FORMATS}

        def measure(side: str) -> Callable[[], float]:
            def run() -> float:
                fig = _child(_measure_streaming, (uris[side], None, context, batch, seconds, None, 0, buffer_mb, False))
                figures[side].append(fig)
                return fig["transitions_per_s"]

            return run

        loader = paired_rounds(measure("list"), measure("binary"), pairs, log, "loader list/binary")
        decode = paired_rounds(
            lambda: _decode_ms(stores["list"], manifests["list"][0]),
            lambda: _decode_ms(stores["binary"], manifests["binary"][0]),
            pairs,
            log,
            "decode ms list/binary",
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    cpu = {side: statistics.median(f["cpu_s_per_million"] for f in figures[side]) for side in FORMATS}
    rate = {side: statistics.median(f["transitions_per_s"] for f in figures[side]) for side in FORMATS}
    ratio = loader.median
    return {
        "list_vs_binary": round(ratio, 4),
        "list_vs_binary_paired": loader.summary(),
        "decision": "format 3" if ratio >= 1 - WITHIN else "export --format hf",
        "list_transitions_per_s": round(rate["list"]),
        "binary_transitions_per_s": round(rate["binary"]),
        "list_cpu_s_per_million": round(cpu["list"], 3),
        "binary_cpu_s_per_million": round(cpu["binary"], 3),
        "cpu_list_vs_binary": round(cpu["list"] / cpu["binary"], 4),
        "decode_ms_list_vs_binary_paired": decode.summary(),
        "shard_rows": rows,
        "dataset_gb": {side: round(b / GB, 3) for side, b in on_disk.items()},
        "context": context,
        "batch": batch,
        "buffer_mb": buffer_mb,
        "seconds": seconds,
        "load_average": [loader.load_before, load_average()],
        "cpus": os.cpu_count(),
    }
