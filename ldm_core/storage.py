"""One URI-addressed object store for every artefact: a local directory by default, or S3-compatible storage.

Keys are '/'-separated relative paths. Every write is atomic: a reader sees the whole object or nothing
(local: temporary name then rename; S3: a single PUT or a completed multipart upload).
"""

from __future__ import annotations

import json
import os
import tempfile
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any
from urllib.parse import urlparse


class StorageError(RuntimeError):
    """A storage operation failed for good (after retries); the message names the object."""


class ObjectNotFound(StorageError, KeyError):
    """The object does not exist."""


class Store(ABC):
    """Minimal object-store interface used by every stage."""

    uri: str

    @abstractmethod
    def put_bytes(self, key: str, data: bytes) -> None:
        """Write `data` at `key` atomically."""

    @abstractmethod
    def get_bytes(self, key: str) -> bytes:
        """Read the whole object at `key`; raises ObjectNotFound."""

    @abstractmethod
    def exists(self, key: str) -> bool:
        """Whether an object exists at `key`."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[str]:
        """Keys under `prefix`, sorted."""

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove the object at `key` (no error if absent)."""

    def url(self, key: str) -> str:
        """Full URI of `key`."""
        return f"{self.uri.rstrip('/')}/{key}"

    def put_json(self, key: str, obj: Any) -> None:
        """Write `obj` as indented JSON."""
        self.put_bytes(key, json.dumps(obj, indent=2, sort_keys=True, default=str).encode())

    def get_json(self, key: str) -> Any:
        """Read a JSON object."""
        return json.loads(self.get_bytes(key))

    def sub(self, prefix: str) -> "Store":
        """A view of this store rooted at `prefix`."""
        return PrefixStore(self, prefix)


class LocalStore(Store):
    """A directory on local disk."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).expanduser().resolve()
        self.uri = str(self.root)

    def _file(self, key: str) -> Path:
        path = (self.root / key).resolve()
        if self.root not in path.parents and path != self.root:
            raise StorageError(f"key {key!r} escapes the store root {self.root}")
        return path

    def put_bytes(self, key: str, data: bytes) -> None:
        path = self._file(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def get_bytes(self, key: str) -> bytes:
        try:
            return self._file(key).read_bytes()
        except FileNotFoundError:
            raise ObjectNotFound(f"no object {self.url(key)}") from None

    def exists(self, key: str) -> bool:
        return self._file(key).is_file()

    def list(self, prefix: str = "") -> list[str]:
        if not self.root.exists():
            return []
        keys = []
        for p in self.root.rglob("*"):
            if p.is_file() and not p.name.endswith(".tmp"):
                k = p.relative_to(self.root).as_posix()
                if k.startswith(prefix):
                    keys.append(k)
        return sorted(keys)

    def delete(self, key: str) -> None:
        self._file(key).unlink(missing_ok=True)

    def local_path(self, key: str) -> Path:
        """The file backing `key` (local stores only)."""
        return self._file(key)


class PrefixStore(Store):
    """A store view that prefixes every key."""

    def __init__(self, base: Store, prefix: str) -> None:
        self.base = base
        self.prefix = prefix.strip("/") + "/"
        self.uri = base.url(prefix.strip("/"))

    def put_bytes(self, key: str, data: bytes) -> None:
        self.base.put_bytes(self.prefix + key, data)

    def get_bytes(self, key: str) -> bytes:
        return self.base.get_bytes(self.prefix + key)

    def exists(self, key: str) -> bool:
        return self.base.exists(self.prefix + key)

    def list(self, prefix: str = "") -> list[str]:
        n = len(self.prefix)
        return [k[n:] for k in self.base.list(self.prefix + prefix)]

    def delete(self, key: str) -> None:
        self.base.delete(self.prefix + key)


def open_store(uri: str, *, endpoint: str | None = None, region: str | None = None) -> Store:
    """Open the store a URI names: a path or `file://…` → LocalStore, `s3://bucket/prefix` → S3Store."""
    parsed = urlparse(uri)
    if parsed.scheme in ("", "file"):
        return LocalStore(parsed.path if parsed.scheme == "file" else uri)
    if parsed.scheme == "s3":
        from ldm_core.storage_s3 import S3Store

        return S3Store(parsed.netloc, parsed.path.strip("/"), endpoint=endpoint, region=region)
    raise StorageError(f"unsupported storage URI {uri!r}: use a path, file://… or s3://bucket/prefix")
