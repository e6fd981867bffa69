"""Runtime settings of `ldmctl` and its workers: the `LDM_*` variables of retries, leases, S3 and caches, read
once per process (`runtime()`), each with one default.

The cluster side's settings are `ldm_core.kube.settings.ClusterSettings` (read the same way); a variable both read
(`LDM_MAX_RETRIES`, `LDM_RETRY_BACKOFF_S`) takes its default from here, so it has one default wherever it is
read (the Helm chart sets its own value for the operator). Every `LDM_*` variable, of either model and of the env
server (standard library only, so it reads its own), is in the one table of docs/settings.md;
tests/unit/test_settings.py holds the table to the code.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from ldm_core.errors import PermanentError

ENV_PREFIX = "LDM_"


class SettingsError(PermanentError, ValueError):
    """An `LDM_*` variable whose value is not one its setting takes."""


class RuntimeSettings(BaseSettings):
    """What a local run and a work unit read from the environment (`LDM_<FIELD IN UPPER CASE>`)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, frozen=True, extra="ignore", env_ignore_empty=True)

    max_retries: int = Field(default=2, ge=0, description="retries of a unit whose failure may pass")
    retry_backoff_s: float = Field(default=1.0, ge=0, description="seconds before the first retry, doubling")
    lease_ttl: float = Field(default=60.0, gt=0, description="seconds a unit's lease lasts without renewal")
    s3_retry_window: float = Field(default=300.0, ge=0, description="seconds a transient S3 failure is retried")
    s3_max_attempts: int = Field(default=5, ge=1, description="botocore's attempts per S3 request")
    s3_retry_mode: Literal["standard", "adaptive", "legacy"] = Field(
        default="standard", description="botocore's retry mode"
    )
    spool_dir: Path = Field(
        default_factory=lambda: Path.home() / ".cache" / "ldm" / "spool",
        description="where S3 writes that failed for good wait to be published",
    )
    cache_dir: Path = Field(
        default_factory=lambda: Path(tempfile.gettempdir()) / "ldm-shard-cache",
        description="the node-local cache of streamed shards",
    )
    store: str = Field(default="", description="the CLI's store without --store ('': the specs' default)")
    venv_cache: Path = Field(
        default_factory=lambda: Path.home() / ".cache" / "ldm" / "venvs",
        description="where library virtual environments are built",
    )
    pip_timeout: float = Field(default=900.0, gt=0, description="seconds a library's pip install may take")
    env_timeout: float = Field(default=60.0, gt=0, description="seconds an env client waits for a reply")
    env_startup_timeout: float = Field(
        default=300.0, gt=0, description="seconds an env client waits for its server to start"
    )


@functools.cache
def runtime() -> RuntimeSettings:
    """The settings of this process, read from its environment once (SettingsError names a bad variable)."""
    try:
        return RuntimeSettings()
    except ValidationError as exc:
        first = exc.errors()[0]
        name = ENV_PREFIX + str(first["loc"][0]).upper()
        raise SettingsError(f"{name}={first.get('input')!r}: {first['msg']}") from None
