"""One URI-addressed object store for every artefact: a local directory by default, or S3-compatible storage.

Keys are '/'-separated relative paths. Every write is atomic: a reader sees the whole object or nothing
(local: temporary name then rename; S3: a single PUT or a completed multipart upload).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import tempfile
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from ldm_core.errors import TemporaryError


class StorageError(TemporaryError, RuntimeError):
    """A storage operation failed for good (after retries); the message names the object."""


class ObjectNotFound(StorageError, KeyError):
    """The object does not exist."""

    def __str__(self) -> str:  # the message, not KeyError's repr of it
        return str(self.args[0]) if self.args else ""


FILE_MODE = 0o666  # what open() would create; the process umask takes its share off


def current_umask() -> int:
    """The process umask, read without changing it (Linux: /proc; elsewhere set-and-restore)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _reason(exc: OSError) -> str:
    """An OSError as a short reason without the temporary file name ("No space left on device (ENOSPC)")."""
    if exc.errno is None:
        return str(exc)
    return f"{exc.strerror or exc} ({errno.errorcode.get(exc.errno, exc.errno)})"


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

    def get_versioned(self, key: str) -> tuple[bytes, str]:
        """The object at `key` and its version tag (for `put_if`); raises ObjectNotFound."""
        raise StorageError(f"{type(self).__name__} has no conditional writes")

    def put_if(self, key: str, data: bytes, version: str | None) -> bool:
        """Write `data` at `key` only if the object is absent (`version` None) or still at `version` (from
        `get_versioned`) → whether it was written. Atomic against every other `put_if` on the key."""
        raise StorageError(f"{type(self).__name__} has no conditional writes")

    def delete_if(self, key: str, version: str) -> bool:
        """Delete the object at `key` only if it is still at `version` → whether it was deleted."""
        try:
            if self.get_versioned(key)[1] != version:
                return False
        except ObjectNotFound:
            return False
        self.delete(key)  # S3 has no conditional delete: a tiny window, taken only by a holder still at `version`
        return True

    def clear(self, prefix: str) -> None:
        """Delete every object under `prefix` and whatever a killed writer left there (a local store's
        temporary files); only the holder of the prefix's lease calls it (`ldm_core.leases`)."""
        for key in self.list(prefix):
            self.delete(key)

    def url(self, key: str) -> str:
        """Full URI of `key`."""
        return f"{self.uri.rstrip('/')}/{key}"

    def put_json(self, key: str, obj: Any) -> None:
        """Write `obj` as indented JSON."""
        self.put_bytes(key, json.dumps(obj, indent=2, sort_keys=True, default=str).encode())

    def get_json(self, key: str) -> Any:
        """Read a JSON object."""
        return json.loads(self.get_bytes(key))

    def sub(self, prefix: str) -> Store:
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
        tmp: str | None = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "wb") as fh:
                os.fchmod(fh.fileno(), FILE_MODE & ~current_umask())  # mkstemp makes 0600
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException as exc:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise StorageError(f"cannot write {self.url(key)} ({len(data):,} bytes): {_reason(exc)}") from exc
            raise

    def get_bytes(self, key: str) -> bytes:
        try:
            return self._file(key).read_bytes()
        except FileNotFoundError:
            raise ObjectNotFound(f"no object {self.url(key)}") from None
        except OSError as exc:
            raise StorageError(f"cannot read {self.url(key)}: {_reason(exc)}") from exc

    def exists(self, key: str) -> bool:
        return self._file(key).is_file()

    def list(self, prefix: str = "") -> list[str]:
        folder = self._file(prefix.rpartition("/")[0])  # walk only the prefix's folder, not the whole store
        if not folder.is_dir():
            return []
        keys: list[str] = []
        for dirpath, _, files in os.walk(folder):
            rel = Path(dirpath).relative_to(self.root).as_posix()
            base = "" if rel == "." else rel + "/"
            keys.extend(k for k in (base + f for f in files if not f.endswith(".tmp")) if k.startswith(prefix))
        return sorted(keys)

    def delete(self, key: str) -> None:
        try:
            self._file(key).unlink(missing_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot delete {self.url(key)}: {_reason(exc)}") from exc

    def clear(self, prefix: str) -> None:
        super().clear(prefix)
        folder = self._file(prefix.rpartition("/")[0])
        for path in folder.rglob("*.tmp") if folder.is_dir() else ():
            key = path.relative_to(self.root).as_posix()
            if key.startswith(prefix) and not path.name.endswith(".lock.tmp"):  # a lock file may be held now
                path.unlink(missing_ok=True)

    def _locked(self, key: str) -> _FileLock:
        path = self._file(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        return _FileLock(path.parent / f".{path.name}.lock.tmp")  # '.tmp': never listed as an object

    def get_versioned(self, key: str) -> tuple[bytes, str]:
        data = self.get_bytes(key)
        return data, hashlib.sha256(data).hexdigest()

    def put_if(self, key: str, data: bytes, version: str | None) -> bool:
        with self._locked(key):
            try:
                current: str | None = self.get_versioned(key)[1]
            except ObjectNotFound:
                current = None
            if current != version:
                return False
            self.put_bytes(key, data)
            return True

    def delete_if(self, key: str, version: str) -> bool:
        with self._locked(key):
            try:
                if self.get_versioned(key)[1] != version:
                    return False
            except ObjectNotFound:
                return False
            self.delete(key)
            return True

    def local_path(self, key: str) -> Path:
        """The file backing `key` (local stores only)."""
        return self._file(key)


class _FileLock:
    """An exclusive `flock` on a lock file, held for a `with` block (serialises conditional writes)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd = -1

    def __enter__(self) -> _FileLock:
        import fcntl

        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, FILE_MODE & ~current_umask())
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *_: object) -> None:
        os.close(self.fd)  # closing releases the lock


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

    def clear(self, prefix: str) -> None:
        self.base.clear(self.prefix + prefix)

    def get_versioned(self, key: str) -> tuple[bytes, str]:
        return self.base.get_versioned(self.prefix + key)

    def put_if(self, key: str, data: bytes, version: str | None) -> bool:
        return self.base.put_if(self.prefix + key, data, version)

    def delete_if(self, key: str, version: str) -> bool:
        return self.base.delete_if(self.prefix + key, version)


def unsupported_store_uri(uri: str) -> str | None:
    """Why `uri` names no store LDM can open (None when it does: a path, `file://…`, `s3://bucket[/prefix]`)."""
    parsed = urlparse(uri)
    if parsed.scheme in ("", "file") or (parsed.scheme == "s3" and parsed.netloc):
        return None
    return f"unsupported storage URI {uri!r}: use a path, file://… or s3://bucket/prefix"


def open_store(uri: str, *, endpoint: str | None = None, region: str | None = None) -> Store:
    """Open the store a URI names: a path or `file://…` → LocalStore, `s3://bucket/prefix` → S3Store."""
    problem = unsupported_store_uri(uri)
    if problem:
        raise StorageError(problem)
    parsed = urlparse(uri)
    if parsed.scheme in ("", "file"):
        return LocalStore(parsed.path if parsed.scheme == "file" else uri)
    from ldm_core.storage_s3 import S3Store

    return S3Store(parsed.netloc, parsed.path.strip("/"), endpoint=endpoint, region=region)
