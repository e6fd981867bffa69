"""S3-compatible object storage (AWS, MinIO, moto, …) behind the `Store` interface.

* Retries are botocore's own (`mode` standard or adaptive, `max_attempts` per request), which classify
  transient failures (connection refused/reset, timeouts, HTTP 5xx, throttling) and back off with jitter.
  Around them sits a **retry window**: a request that still fails transiently is tried again until
  `retry_window` seconds have passed since its first attempt (default 300 s), so an outage of minutes costs
  time, not results. Defaults come from `LDM_S3_RETRY_WINDOW`, `LDM_S3_MAX_ATTEMPTS` and `LDM_S3_RETRY_MODE`.
  A failure that outlasts the window raises `StorageError` naming the object, the time and the attempts.
* A write that fails for good is **kept locally** (the spool, `LDM_SPOOL_DIR`, default
  `~/.cache/ldm/spool`) and published by the next `S3Store` of the same bucket and prefix, only where no
  object has appeared at its key meanwhile (a conditional put), so a finished result is never thrown away.
* No partial object is ever visible: small objects are one PUT (atomic in S3), larger ones go through
  boto3's managed transfer (`upload_fileobj` with a `TransferConfig`): a multipart upload, visible only when
  completed and aborted on failure.
* Conditional writes (`put_if`) use `If-None-Match: *` (create only) and `If-Match: <etag>` (replace only
  what was read): the compare-and-swap the leases of `ldm_core.leases` are built on.
* Credentials come from the usual AWS variables / config chain; the endpoint from the argument,
  `AWS_ENDPOINT_URL` or `S3_ENDPOINT_URL`.
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from ldm_core.layout import is_failure_record
from ldm_core.settings import runtime
from ldm_core.storage import ObjectNotFound, StorageError, Store

T = TypeVar("T")

DEFAULT_MULTIPART_THRESHOLD = 64 * 1024 * 1024
MIN_PART_SIZE = 5 * 1024 * 1024
PAUSE_BETWEEN_ROUNDS_S = 2.0  # between two rounds of botocore's retries inside the window
_RETRYABLE_CODES = {
    "500",
    "502",
    "503",
    "504",
    "InternalError",
    "ServiceUnavailable",
    "SlowDown",
    "Throttling",
    "ThrottlingException",
    "RequestTimeout",
    "RequestTimeTooSkewed",
}
_MISSING_CODES = {"404", "NoSuchKey", "NotFound"}
_CONFLICT_CODES = {"412", "PreconditionFailed", "409", "ConditionalRequestConflict"}


def _code(exc: BaseException) -> str | None:
    response = getattr(exc, "response", None)
    return response.get("Error", {}).get("Code") if isinstance(response, dict) else None


def is_transient(exc: BaseException) -> bool:
    """Whether an S3 error is worth another round of retries (network trouble, server errors, throttling)."""
    from botocore.exceptions import ClientError, HTTPClientError
    from botocore.exceptions import ConnectionError as BotoConnectionError
    from s3transfer.exceptions import RetriesExceededError

    if isinstance(exc, (BotoConnectionError, HTTPClientError, RetriesExceededError)):
        return True
    if isinstance(exc, ClientError):
        return _code(exc) in _RETRYABLE_CODES
    return False


def spool_dir() -> Path:
    """Where writes that failed for good wait to be published (`LDM_SPOOL_DIR`)."""
    return runtime().spool_dir


class S3Store(Store):
    """Objects under `s3://bucket/prefix`; endpoint and region from arguments or AWS_* variables."""

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        *,
        endpoint: str | None = None,
        region: str | None = None,
        retry_window: float | None = None,
        max_attempts: int | None = None,
        retry_mode: str | None = None,
        multipart_threshold: int = DEFAULT_MULTIPART_THRESHOLD,
    ) -> None:
        import boto3
        from boto3.s3.transfer import TransferConfig
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.uri = f"s3://{bucket}/{self.prefix}".rstrip("/")
        self.endpoint = endpoint or os.environ.get("AWS_ENDPOINT_URL") or os.environ.get("S3_ENDPOINT_URL")
        self.region = region or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1"
        settings = runtime()
        self.retry_window = max(0.0, retry_window if retry_window is not None else settings.s3_retry_window)
        self.max_attempts = max(1, max_attempts if max_attempts is not None else settings.s3_max_attempts)
        self.retry_mode = retry_mode or settings.s3_retry_mode
        if self.retry_mode not in ("standard", "adaptive", "legacy"):
            raise StorageError(f"retry mode {self.retry_mode!r}: expected standard, adaptive or legacy")
        self.multipart_threshold = max(multipart_threshold, MIN_PART_SIZE)
        self.transfer = TransferConfig(
            multipart_threshold=self.multipart_threshold,
            multipart_chunksize=self.multipart_threshold,
            max_concurrency=4,
        )
        self.client = boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            region_name=self.region,
            config=Config(
                retries={"total_max_attempts": self.max_attempts, "mode": self.retry_mode},
                connect_timeout=5,
                read_timeout=30,
            ),
        )
        self._spool_checked = False

    def _key(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def _retry(self, what: str, key: str, call: Callable[[], T]) -> T:
        """Run `call` (botocore retries inside it) again after transient failures until the retry window is
        spent; a missing object → ObjectNotFound, a lasting or fatal error → StorageError naming the object."""
        start = time.monotonic()
        rounds = 0
        while True:
            rounds += 1
            try:
                return call()
            except Exception as exc:
                if _code(exc) in _MISSING_CODES:
                    raise ObjectNotFound(f"no object {self.url(key)}") from None
                if not is_transient(exc):
                    raise StorageError(f"cannot {what} {self.url(key)}: {exc}") from exc
                elapsed = time.monotonic() - start
                if elapsed + PAUSE_BETWEEN_ROUNDS_S > self.retry_window:
                    raise StorageError(
                        f"cannot {what} {self.url(key)}: still failing after {elapsed:.0f} s and "
                        f"{rounds * self.max_attempts} attempts (endpoint {self.endpoint or 'AWS'}; retry window "
                        f"{self.retry_window:.0f} s, LDM_S3_RETRY_WINDOW): {exc}"
                    ) from exc
                time.sleep(PAUSE_BETWEEN_ROUNDS_S)

    # --- the spool: writes that failed for good, published later -----------------------------------------
    def _spool(self) -> Path:
        return spool_dir() / hashlib.sha256(self.uri.encode()).hexdigest()[:16]

    def _spool_file(self, key: str) -> Path:
        return self._spool() / hashlib.sha256(key.encode()).hexdigest()

    def _keep_locally(self, key: str, data: bytes) -> Path:
        from ldm_core.storage import LocalStore

        path = self._spool_file(key)
        LocalStore(path.parent).put_bytes(path.name, len(key.encode()).to_bytes(4, "big") + key.encode() + data)
        return path

    def publish_spool(self) -> list[str]:
        """Publish the writes kept locally for this store (each only where its key is still absent) → the keys
        published. Called once per store before its first operation; a failure leaves the spool as it is."""
        self._spool_checked = True
        folder = self._spool()
        if not folder.is_dir():
            return []
        done: list[str] = []
        for path in sorted(p for p in folder.iterdir() if not p.name.endswith(".tmp")):
            raw = path.read_bytes()
            size = int.from_bytes(raw[:4], "big")
            key, data = raw[4 : 4 + size].decode(), raw[4 + size :]
            try:
                self.put_if(key, data, None)
            except StorageError:
                return done
            path.unlink()
            done.append(key)
        return done

    def _ready(self) -> None:
        if not self._spool_checked:
            self.publish_spool()

    # --- the Store interface -------------------------------------------------------------------------------
    def put_bytes(self, key: str, data: bytes) -> None:
        self._ready()
        full = self._key(key)
        if len(data) <= self.multipart_threshold:
            call = lambda: self.client.put_object(Bucket=self.bucket, Key=full, Body=data)
        else:
            call = lambda: self.client.upload_fileobj(io.BytesIO(data), self.bucket, full, Config=self.transfer)
        try:
            self._retry("write", key, call)
        except StorageError as exc:
            if not is_transient(exc.__cause__ or exc) or is_failure_record(key):  # a failure note is not kept:
                raise  # published later, it would outlive the unit's success
            kept = self._keep_locally(key, data)
            raise StorageError(
                f"{exc}; the object is kept at {kept} and written by the next run on this machine"
            ) from exc

    def get_bytes(self, key: str) -> bytes:
        self._ready()
        return self.get_versioned(key)[0]

    def get_versioned(self, key: str) -> tuple[bytes, str]:
        self._ready()

        def read() -> tuple[bytes, str]:
            res = self.client.get_object(Bucket=self.bucket, Key=self._key(key))
            return res["Body"].read(), res["ETag"]

        return self._retry("read", key, read)

    def put_if(self, key: str, data: bytes, version: str | None) -> bool:
        def put() -> bool:
            cond = {"IfNoneMatch": "*"} if version is None else {"IfMatch": version}
            try:
                self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data, **cond)
                return True
            except Exception as exc:
                if _code(exc) in _CONFLICT_CODES or (version is not None and _code(exc) in _MISSING_CODES):
                    return False
                raise

        return self._retry("write", key, put)

    def exists(self, key: str) -> bool:
        self._ready()
        try:
            self._retry("stat", key, lambda: self.client.head_object(Bucket=self.bucket, Key=self._key(key)))
            return True
        except ObjectNotFound:
            return False

    def list(self, prefix: str = "") -> list[str]:
        self._ready()
        full = self._key(prefix)
        n = len(self.prefix) + 1 if self.prefix else 0

        def listing() -> list[str]:
            keys: list[str] = []
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full):
                keys.extend(obj["Key"][n:] for obj in page.get("Contents", []))
            return keys

        return sorted(self._retry("list", prefix, listing))

    def delete(self, key: str) -> None:
        self._ready()
        self._retry("delete", key, lambda: self.client.delete_object(Bucket=self.bucket, Key=self._key(key)))

    def arrow_filesystem(self) -> Any:
        """A `pyarrow.fs.S3FileSystem` for the same endpoint and region (paths are `bucket/key`)."""
        from pyarrow import fs

        scheme = "https"
        override = None
        if self.endpoint:
            scheme, _, override = self.endpoint.partition("://")
        return fs.S3FileSystem(
            region=self.region,
            endpoint_override=override,
            scheme=scheme,
            retry_strategy=fs.AwsStandardS3RetryStrategy(max_attempts=self.max_attempts),
        )

    def arrow_path(self, key: str) -> str:
        """The `bucket/key` path of `key` for `arrow_filesystem()`."""
        return f"{self.bucket}/{self._key(key)}"
