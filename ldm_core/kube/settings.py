"""Cluster-side settings of the operator and `ldmctl`: images, default storage, resources, retries, timeouts.

The Helm chart sets them as `LDM_*` environment variables of the operator Deployment; pydantic-settings reads
them (`LDM_<FIELD_IN_UPPER_CASE>`, JSON for the lists and dicts; empty values keep the default, except for the
fields of EMPTY_IS_A_VALUE, where "" means something of its own).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, EnvSettingsSource, PydanticBaseSettingsSource, SettingsConfigDict

from ldm_core.settings import RuntimeSettings

ENV_PREFIX = "LDM_"
# Fields whose empty variable is a value, not "unset": envlib_registry "" = local env-library images, named without
# a registry prefix (`ldm_core.images.envlib_image_ref`). The chart always sets the variable, so without this an
# empty images.envlibRegistry would silently mean the default registry.
EMPTY_IS_A_VALUE = frozenset({"envlib_registry"})


class ClusterSettings(BaseSettings):
    """Everything the manifest builders need that is a property of the cluster, not of one resource."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, frozen=True, extra="ignore")  # empties: _EnvSource

    trainer_image: str = "ghcr.io/ldm-project/ldm-trainer:0.1.0"
    pretrain_image: str = "ghcr.io/ldm-project/ldm-pretrain:0.1.0"
    # Registry of the generated env-library images (`ldm_core.images.envlib_image_ref`), used when an
    # EnvLibrary names no image of its own; "" = local images, no registry prefix (EMPTY_IS_A_VALUE).
    envlib_registry: str = "ghcr.io/ldm-project"
    image_pull_policy: str = "IfNotPresent"
    image_pull_secrets: list[str] = Field(default_factory=list)  # passed to every work-unit pod
    service_account_name: str = ""  # work units' ServiceAccount (IRSA / Workload Identity); "" = the default
    storage_uri: str = ""  # replaces a spec's local default store (e.g. s3://ldm/store)
    s3_endpoint: str = ""
    s3_region: str = ""
    s3_secret: str = ""  # Secret with AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY
    queue_name: str = ""  # default Kueue LocalQueue
    env_server_port: int = 5555  # the env server's protocol, on the pod's loopback only
    env_server_health_port: int = 5556  # its probe port on the pod address, which speaks nothing
    env_read_only_root: bool = True
    trainer_resources: dict[str, Any] = Field(
        default_factory=lambda: {
            "requests": {"cpu": "1", "memory": "2Gi", "ephemeral-storage": "1Gi"},
            "limits": {"memory": "4Gi"},
        }
    )
    envlib_resources: dict[str, Any] = Field(
        default_factory=lambda: {"requests": {"cpu": "500m", "memory": "1Gi"}, "limits": {"memory": "2Gi"}}
    )
    pretrain_resources: dict[str, Any] = Field(default_factory=lambda: {"requests": {"cpu": "8", "memory": "64Gi"}})
    tmp_size_limit: str = "10Gi"  # sizeLimit of every work-unit pod's /tmp emptyDir (logs, scratch)
    shm_size_limit: str = "16Gi"  # sizeLimit of a training pod's memory-backed /dev/shm (counts as its memory)
    # The training pods' shard cache (spec.cacheGB of it): a volume source (e.g. a generic ephemeral volume of a
    # local-SSD StorageClass, or a persistentVolumeClaim); empty: an emptyDir with a sizeLimit of the cache's size.
    pretrain_cache_volume: dict[str, Any] = Field(default_factory=dict)
    # The distributed-training backend of PretrainJobs (chart value pretrain.backend): Kubeflow Trainer v2's TrainJob,
    # the legacy training operator's PyTorchJob, or "auto": the operator picks from the installed CRDs (TrainJob
    # when its API is served or neither is; ldm_operator.kube.pretrain_backend).
    pretrain_backend: Literal["auto", "trainjob", "pytorchjob"] = "auto"
    # one default with the local executor's (ldm_core.settings); the chart sets the operator's own (30 s)
    max_retries: int = RuntimeSettings.model_fields["max_retries"].default
    retry_backoff_s: float = RuntimeSettings.model_fields["retry_backoff_s"].default
    # Pods run as this uid; None leaves it to the image / the platform (OpenShift assigns one per namespace).
    run_as_user: int | None = None
    unit_deadline_s: int = 0  # activeDeadlineSeconds of every work-unit Job; 0 = none
    # units of one sweep in flight at once when its spec.parallelism is unset (chart: workUnits.parallelism); 0 = no cap
    default_parallelism: int = Field(default=0, ge=0)
    pretrain_deadline_s: int = 0  # activeDeadlineSeconds of a training job (runPolicy of a PyTorchJob); 0 = none
    # "events": passes triggered by watch events (ldm_operator.watch); "poll": one timer per resource every
    # operator_interval, LISTing its children each pass (the old design, kept as `ldmctl bench operator`'s baseline)
    operator_mode: Literal["events", "poll"] = "events"
    operator_interval: float = 10.0  # poll mode: seconds between two reconcile passes of one resource
    operator_resync_s: float = 600.0  # events mode: a safety-net pass of every unfinished resource this often
    operator_workers: int = Field(default=4, ge=1)  # events mode: passes running at once (distinct resources)
    api_timeout_s: float = 30.0  # every Kubernetes API call the operator and ldmctl make
    stuck_after_s: float = 60.0  # a child unready this long has its pods checked for a waiting reason
    # The operator's watches (ldm_operator.handlers): a watch request is renewed after watch_timeout s; a stream
    # silent (no event, no bookmark) past watch_inactivity_s is dead and reconnected (Kopf's issues #1276, #996);
    # lists come in pages of list_chunk objects.
    watch_timeout: int = 300
    watch_inactivity_s: float = 70.0
    list_chunk: int = Field(default=500, ge=1)
    liveness: str = "http://0.0.0.0:8080/healthz"  # the operator's liveness endpoint
    verbose: bool = False  # Kopf's verbose logging
    namespace: str = ""  # the one namespace the operator watches (and its uninstall hook releases); "" = all

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Keyword arguments, then the process environment (no .env file, no secrets directory)."""
        return init_settings, _EnvSource(settings_cls)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> ClusterSettings:
        """Settings from `environ` (default: the process environment) with the same parsing as the operator."""
        if environ is None:
            return cls()
        return cls(**_EnvSource(cls, environ)())


class _EnvSource(EnvSettingsSource):
    """pydantic-settings' environment source over `environ` (default: the process environment), where an empty
    variable is left out (its field keeps the default) unless its field is one of EMPTY_IS_A_VALUE."""

    def __init__(self, settings_cls: type[BaseSettings], environ: Mapping[str, str] | None = None) -> None:
        keep = {f"{ENV_PREFIX}{name}".lower() for name in EMPTY_IS_A_VALUE}
        given = os.environ if environ is None else environ
        self._environ = {k.lower(): v for k, v in given.items() if v != "" or k.lower() in keep}
        super().__init__(settings_cls)

    def _load_env_vars(self) -> Mapping[str, str | None]:
        return self._environ
