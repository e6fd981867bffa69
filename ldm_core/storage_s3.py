"""S3-compatible object storage (AWS, MinIO, moto, …) behind the `Store` interface.

* Transient failures (connection refused/reset, timeouts, HTTP 5xx, throttling) are retried with exponential
  backoff (`retries` attempts in all, `backoff` seconds doubling each time, capped at 10 s; defaults from
  `LDM_S3_RETRIES` / `LDM_S3_BACKOFF`). botocore's own retries are turned off so the two do not multiply.
  A failure that lasts raises `StorageError` naming the object and the attempts made.
* No partial object is ever visible: objects up to `multipart_threshold` bytes are one PUT (atomic in S3);
  larger ones are a multipart upload, which becomes visible only when completed and is aborted on failure.
* Credentials come from the usual AWS variables / config chain; the endpoint from the argument,
  `AWS_ENDPOINT_URL` or `S3_ENDPOINT_URL`.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, TypeVar

from ldm_core.storage import ObjectNotFound, StorageError, Store

T = TypeVar("T")

DEFAULT_MULTIPART_THRESHOLD = 64 * 1024 * 1024
MIN_PART_SIZE = 5 * 1024 * 1024
MAX_BACKOFF_S = 10.0
_RETRYABLE_CODES = {"500", "502", "503", "504", "InternalError", "ServiceUnavailable", "SlowDown", "Throttling",
                    "ThrottlingException", "RequestTimeout", "RequestTimeTooSkewed"}
_MISSING_CODES = {"404", "NoSuchKey", "NotFound"}


def _code(exc: BaseException) -> str | None:
    response = getattr(exc, "response", None)
    return response.get("Error", {}).get("Code") if isinstance(response, dict) else None


def is_transient(exc: BaseException) -> bool:
    """Whether an S3 error is worth retrying (network trouble, server errors, throttling)."""
    from botocore.exceptions import ClientError, ConnectionError as BotoConnectionError, HTTPClientError

    if isinstance(exc, (BotoConnectionError, HTTPClientError)):
        return True
    if isinstance(exc, ClientError):
        return _code(exc) in _RETRYABLE_CODES
    return False


class S3Store(Store):
    """Objects under `s3://bucket/prefix`; endpoint and region from arguments or AWS_* variables."""

    def __init__(self, bucket: str, prefix: str = "", *, endpoint: str | None = None, region: str | None = None,
                 retries: int | None = None, backoff: float | None = None,
                 multipart_threshold: int = DEFAULT_MULTIPART_THRESHOLD) -> None:
        import boto3
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.uri = f"s3://{bucket}/{self.prefix}".rstrip("/")
        self.endpoint = endpoint or os.environ.get("AWS_ENDPOINT_URL") or os.environ.get("S3_ENDPOINT_URL")
        self.region = region or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1"
        self.retries = max(1, retries if retries is not None else int(os.environ.get("LDM_S3_RETRIES", "6")))
        self.backoff = backoff if backoff is not None else float(os.environ.get("LDM_S3_BACKOFF", "0.2"))
        self.multipart_threshold = max(multipart_threshold, MIN_PART_SIZE)
        self.client = boto3.client(
            "s3", endpoint_url=self.endpoint, region_name=self.region,
            config=Config(retries={"total_max_attempts": 1, "mode": "standard"}, connect_timeout=5,
                          read_timeout=30),
        )

    def _key(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def _retry(self, what: str, key: str, call: Callable[[], T]) -> T:
        """Run `call`, retrying transient errors with backoff; a lasting or fatal error → StorageError."""
        delay = self.backoff
        for attempt in range(1, self.retries + 1):
            try:
                return call()
            except Exception as exc:
                if _code(exc) in _MISSING_CODES:
                    raise ObjectNotFound(f"no object {self.url(key)}") from None
                if not is_transient(exc):
                    raise StorageError(f"cannot {what} {self.url(key)}: {exc}") from exc
                if attempt == self.retries:
                    raise StorageError(f"cannot {what} {self.url(key)}: still failing after {attempt} attempts "
                                       f"(endpoint {self.endpoint or 'AWS'}): {exc}") from exc
                time.sleep(delay)
                delay = min(delay * 2, MAX_BACKOFF_S)
        raise AssertionError("unreachable")

    def put_bytes(self, key: str, data: bytes) -> None:
        full = self._key(key)
        if len(data) <= self.multipart_threshold:
            self._retry("write", key, lambda: self.client.put_object(Bucket=self.bucket, Key=full, Body=data))
            return
        self._put_multipart(key, full, data)

    def _put_multipart(self, key: str, full: str, data: bytes) -> None:
        upload = self._retry("start the multipart upload of", key,
                             lambda: self.client.create_multipart_upload(Bucket=self.bucket, Key=full))
        upload_id = upload["UploadId"]
        try:
            parts = []
            size = self.multipart_threshold
            for number, start in enumerate(range(0, len(data), size), start=1):
                body = data[start:start + size]
                res = self._retry(f"upload part {number} of", key, lambda n=number, b=body: self.client.upload_part(
                    Bucket=self.bucket, Key=full, UploadId=upload_id, PartNumber=n, Body=b))
                parts.append({"PartNumber": number, "ETag": res["ETag"]})
            self._retry("complete the multipart upload of", key, lambda: self.client.complete_multipart_upload(
                Bucket=self.bucket, Key=full, UploadId=upload_id, MultipartUpload={"Parts": parts}))
        except BaseException:
            try:  # best effort: an uncompleted upload is never visible as an object either way
                self.client.abort_multipart_upload(Bucket=self.bucket, Key=full, UploadId=upload_id)
            except Exception:
                pass
            raise

    def get_bytes(self, key: str) -> bytes:
        def read() -> bytes:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"].read()

        return self._retry("read", key, read)

    def exists(self, key: str) -> bool:
        try:
            self._retry("stat", key, lambda: self.client.head_object(Bucket=self.bucket, Key=self._key(key)))
            return True
        except ObjectNotFound:
            return False

    def list(self, prefix: str = "") -> list[str]:
        full = self._key(prefix)
        n = len(self.prefix) + 1 if self.prefix else 0

        def listing() -> list[str]:
            keys: list[str] = []
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full):
                keys.extend(obj["Key"][n:] for obj in page.get("Contents", []))
            return keys

        return sorted(self._retry("list", prefix, listing))

    def delete(self, key: str) -> None:
        self._retry("delete", key, lambda: self.client.delete_object(Bucket=self.bucket, Key=self._key(key)))

    def arrow_filesystem(self) -> Any:
        """A `pyarrow.fs.S3FileSystem` for the same endpoint and region (paths are `bucket/key`)."""
        from pyarrow import fs

        scheme = "https"
        override = None
        if self.endpoint:
            scheme, _, override = self.endpoint.partition("://")
        return fs.S3FileSystem(region=self.region, endpoint_override=override, scheme=scheme,
                               retry_strategy=fs.AwsStandardS3RetryStrategy(max_attempts=self.retries))

    def arrow_path(self, key: str) -> str:
        """The `bucket/key` path of `key` for `arrow_filesystem()`."""
        return f"{self.bucket}/{self._key(key)}"
