"""Checking a dataset end to end, and finding the store a dataset manifest lives in.

`verify_dataset` reads every object a dataset depends on — its manifest, each run's manifest, every shard — and
checks each against what names it (sha256 and row count from the run manifest, transitions per stream, the
shard schema), reporting each bad object by its key instead of stopping at the first.

`dataset_store_uri`: a dataset manifest at `<root>/datasets/<name>/manifest.json` refers to its runs by keys
relative to `<root>`, the store that holds it — never by the absolute URI it was built in — so a copied or
moved store reads itself.
"""

from __future__ import annotations

import hashlib
import posixpath
from collections.abc import Callable
from dataclasses import dataclass, field

from ldm_core import layout
from ldm_core.data.schema import DatasetManifest, DatasetRun, RunManifest
from ldm_core.storage import ObjectNotFound, StorageError, Store


def dataset_store_uri(manifest_uri: str, recorded: str) -> str:
    """The root of the store holding the dataset manifest at `manifest_uri` (`…/datasets/<name>/manifest.json`);
    `recorded` (the URI written at build time) where the manifest lies outside that layout."""
    folder = posixpath.dirname(manifest_uri.rstrip("/"))
    parent, _ = posixpath.split(folder)
    root, datasets = posixpath.split(parent)
    if datasets + "/" == layout.DATASETS and root:
        return root
    return recorded


@dataclass
class Problem:
    """One bad object: its URI and what is wrong with it."""

    url: str
    reason: str


@dataclass
class Verification:
    """What `verify_dataset` checked and what it found."""

    dataset: str
    runs: int = 0
    shards: int = 0
    transitions: int = 0
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether every object passed."""
        return not self.problems


def _read_dataset(store: Store, name: str, report: Verification) -> DatasetManifest | None:
    key = layout.dataset_key(name)
    try:
        return DatasetManifest.model_validate(store.get_json(key))
    except ObjectNotFound:
        report.problems.append(Problem(store.url(key), "missing"))
    except StorageError as exc:
        report.problems.append(Problem(store.url(key), f"unreadable: {exc}"))
    except ValueError as exc:
        report.problems.append(Problem(store.url(key), f"invalid dataset manifest: {_first_line(exc)}"))
    return None


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _check_shard(data: bytes, rows: int, sha256: str, schema, report: Verification, url: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    digest = hashlib.sha256(data).hexdigest()
    if digest != sha256:
        report.problems.append(Problem(url, f"corrupt: sha256 {digest[:16]}… != manifest {sha256[:16]}…"))
        return
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowException, ValueError) as exc:
        report.problems.append(Problem(url, f"does not parse as Parquet: {_first_line(exc)}"))
        return
    if table.num_rows != rows:
        report.problems.append(Problem(url, f"{table.num_rows} rows, manifest says {rows}"))
    missing = [f.name for f in schema if f.name not in table.column_names and f.name != "obs"]
    if missing:
        report.problems.append(Problem(url, f"columns missing: {', '.join(missing)}"))


def run_manifest_problems(entry: DatasetRun, run: RunManifest) -> list[str]:
    """What does not add up between a dataset's entry for a run and the run's manifest: the run it holds, its
    transitions against its streams' and the dataset's, each stream's shard rows against its transitions (what
    `verify` and the trainer check before reading a shard)."""
    problems = []
    if run.run_id != entry.run_id:
        problems.append(f"holds run {run.run_id!r}, the dataset lists {entry.run_id!r}")
    total = sum(s.transitions for s in run.streams)
    if total != run.transitions or entry.transitions != run.transitions:
        problems.append(f"transitions: manifest {run.transitions}, streams {total}, dataset {entry.transitions}")
    for stream in run.streams:
        if sum(s.rows for s in stream.shards) != stream.transitions:
            problems.append(f"stream {stream.index}: shard rows do not add up to its {stream.transitions} transitions")
    return problems


def verify_dataset(
    store: Store,
    name: str,
    *,
    deep: bool = True,
    included_only: bool = False,
    on_object: Callable[[str], None] | None = None,
) -> Verification:
    """Check dataset `name` in `store`: its manifest, every run manifest it lists (or only the included runs) and
    every shard (`deep`: its bytes — sha256, rows, columns; else only that it exists, one listing per run) → a
    Verification naming each bad object. `on_object(url)` is called for each object read (a progress bar)."""
    from ldm_core.data.shards import stream_schema

    report = Verification(name)
    ds = _read_dataset(store, name, report)
    if ds is None:
        return report
    for entry in ds.runs:
        if included_only and not entry.included:
            continue
        report.runs += 1
        url = store.url(entry.manifest_key)
        try:
            run = RunManifest.model_validate(store.get_json(entry.manifest_key))
        except ObjectNotFound:
            report.problems.append(Problem(url, f"run manifest of {entry.run_id} is missing"))
            continue
        except StorageError as exc:
            report.problems.append(Problem(url, f"unreadable: {exc}"))
            continue
        except ValueError as exc:
            report.problems.append(Problem(url, f"invalid run manifest: {_first_line(exc)}"))
            continue
        if on_object is not None:
            on_object(url)
        report.problems += [Problem(url, reason) for reason in run_manifest_problems(entry, run)]
        schema = stream_schema(run)
        present = None if deep else set(store.list(layout.run_prefix(run.run_id)))
        for stream in run.streams:
            for shard in stream.shards:
                report.shards += 1
                shard_url = store.url(shard.key)
                if present is not None:
                    if shard.key not in present:
                        report.problems.append(Problem(shard_url, "missing"))
                    report.transitions += shard.rows
                    continue
                try:
                    data = store.get_bytes(shard.key)
                except ObjectNotFound:
                    report.problems.append(Problem(shard_url, "missing"))
                    continue
                except StorageError as exc:
                    report.problems.append(Problem(shard_url, f"unreadable: {exc}"))
                    continue
                if on_object is not None:
                    on_object(shard_url)
                _check_shard(data, shard.rows, shard.sha256, schema, report, shard_url)
                report.transitions += shard.rows
    return report
