"""The dataset contract: Arrow schema of a shard and the per-run / per-dataset manifests.

Storage layout (keys relative to a store root; see docs/dataset-format.md):

    runs/<run_id>/manifest.json            RunManifest (written last: a run exists once this exists)
    runs/<run_id>/stream-<k>/shard-<i>.parquet   transitions of sub-env k, in order, across episodes
    datasets/<name>/manifest.json          DatasetManifest (what pretraining reads)
"""

from __future__ import annotations

from typing import Any

import pyarrow as pa
from pydantic import BaseModel, ConfigDict, Field

from ldm_core.envs.spaces import IMAGE_SHAPE

FORMAT_VERSION = 1
IMAGE_BYTES = IMAGE_SHAPE[0] * IMAGE_SHAPE[1] * IMAGE_SHAPE[2]


def shard_schema(obs_dims: int, act_dims: int, image: bool) -> pa.Schema:
    """Arrow schema of one shard for a run with the given flattened sizes.

    One row per transition: the observation *before* the step, the behaviour action taken, the reference
    action (final policy's deterministic action on that observation), the reward, and the flags of the step.
    """
    fields = [
        pa.field("t", pa.int64(), nullable=False),
        pa.field("episode", pa.int32(), nullable=False),
        pa.field("obs", pa.list_(pa.float32(), obs_dims), nullable=False),
    ]
    if image:
        fields.append(pa.field("image", pa.binary(IMAGE_BYTES), nullable=False))
    fields += [
        pa.field("action", pa.list_(pa.float32(), act_dims), nullable=False),
        pa.field("ref_action", pa.list_(pa.float32(), act_dims), nullable=False),
        pa.field("reward", pa.float32(), nullable=False),
        pa.field("terminated", pa.bool_(), nullable=False),
        pa.field("truncated", pa.bool_(), nullable=False),
    ]
    return pa.schema(fields, metadata={"ldm_format_version": str(FORMAT_VERSION)})


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ShardInfo(_Model):
    """One shard object of a stream."""

    key: str
    rows: int
    sha256: str


class StreamInfo(_Model):
    """The transitions of one sub-env of a run, in order."""

    index: int
    transitions: int
    episodes: int
    shards: list[ShardInfo]


class RunStats(_Model):
    """Normalisation anchors and the improvement test of a run."""

    episodes: int
    first10_mean: float = Field(description="mean return of the first 10% of training episodes ('poor')")
    last10_mean: float = Field(description="mean return of the last 10% of training episodes ('reference')")
    improvement_t: float | None = None
    improvement_p: float | None = Field(default=None, description="one-tailed Welch p-value, last > first")


class RunManifest(_Model):
    """Everything a reader needs about one reference-policy run."""

    format_version: int = FORMAT_VERSION
    run_id: str
    library: str
    env_id: str
    candidate: str
    seed: int
    budget: int
    num_envs: int
    observation_space: dict[str, Any]
    action_space: dict[str, Any]
    obs_layout: dict[str, Any]
    action_layout: dict[str, Any]
    transitions: int
    streams: list[StreamInfo]
    stats: RunStats
    episode_returns_key: str = Field(description="key of the JSON list of per-episode training returns")
    created: str


class DatasetRun(_Model):
    """A run as seen by a dataset: included or dropped, and why."""

    run_id: str
    manifest_key: str
    library: str
    env_id: str
    candidate: str
    transitions: int
    included: bool
    reason: str = ""
    first10_mean: float
    last10_mean: float


class DatasetManifest(_Model):
    """The curated dataset pretraining reads."""

    format_version: int = FORMAT_VERSION
    name: str
    store: str = Field(description="URI of the store holding the runs")
    sweeps: list[str] = Field(default_factory=list)
    runs: list[DatasetRun]
    rules: dict[str, Any] = Field(default_factory=dict)
    created: str

    @property
    def included(self) -> list[DatasetRun]:
        """The runs kept by curation."""
        return [r for r in self.runs if r.included]
