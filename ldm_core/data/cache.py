"""Where the streaming loader reads shard files from: in place (local store) or a node-local cache (S3).

`ShardCache` keeps whole shard files in one directory per node, shared by the ranks of that node:

* files are named by the shard's sha256 (from the run manifest), so a cache is valid for any dataset and a
  file's name says what it must contain; the bytes are checked once, when they are fetched;
* a fetch takes an exclusive `flock` on `<sha>.lock`, so two ranks never fetch the same shard twice: the second
  waits, then finds the file; the file is published atomically (temporary name, `os.replace`);
* after each fetch the cache evicts least-recently-used files (by mtime, refreshed on every use) until it is
  under `cap_bytes`, under a directory-wide lock. A reader holds an open file descriptor, so evicting a file in
  use only unlinks its name (POSIX keeps the data until it is closed); a shard bigger than the cap is still
  served, then evicted by the next fetch.

`InPlaceShards` reads the files of a local store where they are (a local directory is its own cache) and
checks each shard's sha256 once per process.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from ldm_core.data.schema import ShardInfo
from ldm_core.data.shards import ShardError, check_digest, check_sha256
from ldm_core.settings import runtime
from ldm_core.storage import LocalStore, ObjectNotFound, Store

DEFAULT_CACHE_GB = 100.0


def default_cache_dir() -> Path:
    """`$LDM_CACHE_DIR`, or `<tmp>/ldm-shard-cache` (node-local on a Kubernetes node: an emptyDir / hostPath)."""
    return runtime().cache_dir


@dataclass
class CacheStats:
    """Counters of one process: shard opens served from the cache (hits) or fetched (misses), bytes fetched."""

    hits: int = 0
    misses: int = 0
    fetched_bytes: int = 0
    evicted: int = 0
    read_bytes: int = 0  # bytes of shard files the loader read (whole files, or the used share of a head read)

    @property
    def hit_rate(self) -> float | None:
        """hits ÷ opens (None before the first open)."""
        total = self.hits + self.misses
        return self.hits / total if total else None


class ShardSource(Protocol):
    """Gives a local file holding a shard's bytes."""

    stats: CacheStats

    def path(self, shard: ShardInfo) -> Path:
        """A local file with the shard's verified bytes (valid to open right after the call)."""


@contextmanager
def _flock(path: Path, exclusive: bool = True) -> Iterator[None]:
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


class ShardCache:
    """A node-local, size-capped, content-addressed cache of shard files fetched from a `Store`."""

    def __init__(
        self, store: Store, directory: str | Path | None = None, cap_bytes: int = int(DEFAULT_CACHE_GB * 2**30)
    ) -> None:
        if cap_bytes <= 0:
            raise ValueError(f"cacheGB must be > 0, got {cap_bytes / 2**30}")
        self.store = store
        self.dir = Path(directory) if directory else default_cache_dir()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cap = cap_bytes
        self.stats = CacheStats()
        self._lock = threading.Lock()  # stats are updated from the prefetch threads

    def _file(self, shard: ShardInfo) -> Path:
        return self.dir / f"{shard.sha256}.parquet"

    def path(self, shard: ShardInfo) -> Path:
        """The cached file of `shard`, fetched (once per node) and checked if it is not there yet."""
        target = self._file(shard)
        if self._touch(target):
            self._count(hit=True)
            return target
        with _flock(self.dir / f"{shard.sha256}.lock"):
            if self._touch(target):  # another rank fetched it while we waited
                self._count(hit=True)
                return target
            try:
                data = self.store.get_bytes(shard.key)
            except ObjectNotFound:
                raise ShardError(f"shard {self.store.url(shard.key)} is missing") from None
            check_digest(self.store, shard, data)
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=self.dir)
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                os.replace(tmp, target)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            self._count(hit=False, fetched=len(data))
        self._evict(keep=target)
        return target

    @staticmethod
    def _touch(path: Path) -> bool:
        try:
            os.utime(path)  # mtime = last use: the LRU order
            return True
        except FileNotFoundError:
            return False

    def _count(self, hit: bool, fetched: int = 0) -> None:
        with self._lock:
            if hit:
                self.stats.hits += 1
            else:
                self.stats.misses += 1
                self.stats.fetched_bytes += fetched

    def usage(self) -> int:
        """Bytes of shard files in the cache now."""
        return sum(e.stat().st_size for e in os.scandir(self.dir) if e.name.endswith(".parquet"))

    def _evict(self, keep: Path) -> None:
        with _flock(self.dir / ".evict.lock"):
            entries = []
            for e in os.scandir(self.dir):
                if e.name.endswith(".parquet"):
                    try:
                        st = e.stat()
                    except FileNotFoundError:
                        continue
                    entries.append((st.st_mtime_ns, st.st_size, e.path))
            total = sum(size for _, size, _ in entries)
            for _, size, path in sorted(entries):
                if total <= self.cap:
                    break
                if path == str(keep):
                    continue
                Path(path).unlink(missing_ok=True)
                total -= size
                with self._lock:
                    self.stats.evicted += 1


class InPlaceShards:
    """The files of a local store, read where they are; each shard's sha256 is checked once per process."""

    def __init__(self, store: LocalStore) -> None:
        self.store = store
        self.stats = CacheStats()
        self._checked: dict[str, Path] = {}  # key → its file, once checked (resolving a key costs a realpath)
        self._lock = threading.Lock()

    def path(self, shard: ShardInfo) -> Path:
        """The store's own file of `shard` (checked on first use)."""
        with self._lock:
            path = self._checked.get(shard.key)
            self.stats.hits += 1
        if path is not None:
            return path
        path = self.store.local_path(shard.key)
        try:
            with path.open("rb") as fh:  # hashed in chunks: a 65,536-row image shard is ~800 MB
                digest = hashlib.file_digest(fh, "sha256").hexdigest()
                size = fh.tell()
        except FileNotFoundError:
            raise ShardError(f"shard {self.store.url(shard.key)} is missing") from None
        check_sha256(self.store, shard, digest)
        with self._lock:
            self._checked[shard.key] = path
            self.stats.read_bytes += size
        return path


def shard_source(
    store: Store,
    cache_dir: str | Path | None = None,
    cache_gb: float = DEFAULT_CACHE_GB,
    use_cache_for_local: bool = False,
) -> ShardSource:
    """In place for a local store (unless `use_cache_for_local`), else a node-local `ShardCache`."""
    if isinstance(store, LocalStore) and not use_cache_for_local:
        return InPlaceShards(store)
    return ShardCache(store, cache_dir, int(cache_gb * 2**30))
