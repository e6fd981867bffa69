"""Cluster-side settings of the operator and `ldmctl`: images, default storage, resources, retries.

The Helm chart sets them as `LDM_*` environment variables of the operator Deployment (see `from_env`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, fields
from typing import Any


@dataclass(frozen=True)
class ClusterSettings:
    """Everything the manifest builders need that is a property of the cluster, not of one resource."""

    trainer_image: str = "ghcr.io/ldm-project/ldm-trainer:0.1.0"
    pretrain_image: str = "ghcr.io/ldm-project/ldm-pretrain:0.1.0"
    # `{library}` is replaced by the library name when an EnvLibrary names no image of its own.
    envlib_image: str = "ghcr.io/ldm-project/ldm-envlib-{library}:0.1.0"
    image_pull_policy: str = "IfNotPresent"
    storage_uri: str = ""  # replaces a spec's local default store (e.g. s3://ldm/store)
    s3_endpoint: str = ""
    s3_region: str = ""
    s3_secret: str = ""  # Secret with AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY
    queue_name: str = ""  # default Kueue LocalQueue
    env_server_port: int = 5555
    env_read_only_root: bool = True
    trainer_resources: dict[str, Any] = field(
        default_factory=lambda: {"requests": {"cpu": "1", "memory": "2Gi"}, "limits": {"memory": "4Gi"}})
    envlib_resources: dict[str, Any] = field(
        default_factory=lambda: {"requests": {"cpu": "500m", "memory": "1Gi"}, "limits": {"memory": "2Gi"}})
    pretrain_resources: dict[str, Any] = field(
        default_factory=lambda: {"requests": {"cpu": "8", "memory": "64Gi"}})
    max_retries: int = 2
    retry_backoff_s: float = 30.0
    run_as_user: int = 1000

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> "ClusterSettings":
        """Read `LDM_<FIELD_IN_UPPER_CASE>` variables (JSON for the resource dicts); unset ones keep defaults."""
        env = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for f in fields(cls):
            raw = env.get(f"LDM_{f.name.upper()}")
            if raw is None or raw == "":
                continue
            if f.type in ("int",):
                values[f.name] = int(raw)
            elif f.type in ("float",):
                values[f.name] = float(raw)
            elif f.type in ("bool",):
                values[f.name] = raw.lower() in ("1", "true", "yes")
            elif f.type.startswith("dict"):
                values[f.name] = json.loads(raw)
            else:
                values[f.name] = raw
        return cls(**values)
