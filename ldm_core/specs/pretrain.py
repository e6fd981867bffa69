"""`PretrainJob`: pretrain one LDM on a curated dataset, then (optionally) evaluate it."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from ldm_core.errors import PermanentError
from ldm_core.specs.common import GROUP_VERSION, GroupVersion, Metadata, Scheduling, Status, StorageRef, Strict
from ldm_core.specs.fields import DnsLabel, StoreUri

# The paper's global batch (l.364): 1024 sequences for every model size except 736M, which used 384 (GPU memory).
DEFAULT_BATCH = 1024
PRESET_BATCH = {"736M": 384}


class EvaluationSpec(Strict):
    """The paper's evaluation protocol: fresh rollouts per env, context kept across a rollout's episodes."""

    rollouts: int = Field(default=2, ge=1)
    episodes: int = Field(default=10, ge=1, description="episodes per rollout")
    envs: list[str] = Field(default_factory=list, description="'library/env_id'; empty: every env of the dataset")
    maxStepsPerEpisode: int | None = Field(default=None, ge=1)
    seed: int = 1000
    scheduling: Scheduling | None = Field(
        default=None,
        description="placement of the evaluation and progress Jobs on a cluster; default: the chart's CPU trainer "
        "resources and queue, none of the job's GPU node selectors, tolerations or training resources",
    )


class PretrainJobSpec(Strict):
    """Model, data, optimisation and placement of one pretraining job."""

    dataset: StoreUri | None = Field(
        default=None,
        description="URI of the dataset manifest written by `ldmctl dataset build`; unset: the newest curated "
        "dataset in `storage`, resolved when the job starts and recorded in status.dataset",
    )
    sweeps: list[DnsLabel] = Field(
        default_factory=list,
        description="CandidateSweeps whose reference runs are curated into `dataset` "
        "(<storage.uri>/datasets/<name>/manifest.json) once they succeeded; empty: `dataset` must exist",
    )
    output: StoreUri = Field(default="./ldm-store/models/ldm", description="URI for checkpoints and metrics")
    preset: Literal["tiny", "32M", "70M", "308M", "736M"] = Field(default="308M", description="model preset")
    context: int | None = Field(default=None, ge=2, description="override of the preset's context length")
    actionEncoding: Literal["mu-law", "linear"] = Field(
        default="mu-law",
        description="continuous-action code: the paper's fixed μ-law grid with the bins outside "
        "the Box masked, or linear bins inside the Box (docs/pretraining.md)",
    )
    steps: int = Field(default=100_000, ge=1, description="optimiser steps")
    batchSize: int | None = Field(
        default=None,
        ge=1,
        description="global batch in sequences; default: the preset's (1024; 384 for 736M, as in the paper)",
    )
    microBatchSize: int | None = Field(default=None, ge=1, description="per-process batch; accumulation fills the rest")
    lr: float = Field(default=2.5e-4, gt=0, description="peak learning rate")
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = Field(default=1e-8, gt=0)
    weightDecay: float = Field(
        default=0.01,
        ge=0,
        description="AdamW decay of the matmul weights (torch's default; "
        "norms, biases and lookup tables: none; docs/choices.md)",
    )
    warmupSteps: int = Field(default=0, ge=0, description="linear warm-up steps")
    gradClip: float | None = Field(default=1.0, gt=0)
    sampling: Literal["runs", "transitions", "temperature"] = Field(
        default="runs", description="run weights: uniform over runs, ∝ transitions, or ∝ transitions^(1/temperature)"
    )
    temperature: float = Field(default=1.0, gt=0, description="with sampling=temperature: 1 = transitions, ∞ = runs")
    seed: int = Field(default=0, description="seed of the initialisation and the sampling")
    checkpointEvery: int = Field(default=1000, ge=1, description="optimiser steps between checkpoints")
    keepCheckpoints: int = Field(default=3, ge=1, description="checkpoints kept (the newest)")
    loaderWorkers: int = Field(default=0, ge=0, description="window-assembly worker processes per rank (0: inline)")
    loaderBufferMB: float = Field(
        default=2048,
        gt=0,
        description="memory per rank for decoded data: a dataset that fits is loaded whole, "
        "a larger one is streamed through a buffer of this size (docs/pretraining.md)",
    )
    cacheDir: str | None = Field(
        default=None,
        description="node-local shard cache shared by a node's ranks "
        "(streaming from S3); default $LDM_CACHE_DIR or <tmp>/ldm-shard-cache",
    )
    cacheGB: float = Field(default=100, gt=0, description="size cap of the node-local shard cache")
    evaluateEvery: int | None = Field(
        default=None,
        ge=1,
        description="optimiser steps between evaluations of intermediate checkpoints by "
        "`evaluation` (in a separate process; training goes on); None: only the final model",
    )
    evaluateParallelism: int = Field(
        default=2,
        ge=1,
        description="on a cluster, the most evaluations of intermediate checkpoints (one Job each) running at once",
    )
    compile: bool = Field(default=False, description="torch.compile the model")
    nodes: int = Field(default=1, ge=1, description="nodes of the training job")
    gpusPerNode: int = Field(default=0, ge=0, description="GPUs per node; 0: CPU (gloo)")
    image: str | None = Field(default=None, description="container image of the training pods (a cluster)")
    evaluation: EvaluationSpec | None = None
    storage: StorageRef = Field(default_factory=StorageRef)
    scheduling: Scheduling = Field(default_factory=Scheduling)

    @model_validator(mode="after")
    def _preset_batch(self) -> PretrainJobSpec:
        # no API-server default for batchSize (None is not rendered into the CRD), so the preset decides here
        if self.batchSize is None:
            self.batchSize = PRESET_BATCH.get(self.preset, DEFAULT_BATCH)
        return self

    @model_validator(mode="after")
    def _sweeps_name_the_dataset(self) -> PretrainJobSpec:
        if self.sweeps and self.dataset is None:
            raise ValueError("spec.dataset: required with spec.sweeps (the dataset their runs are curated into)")
        return self

    @property
    def dataset_uri(self) -> str:
        """`dataset`, which every unit's job has (the planner resolves an unset one before it plans a unit)."""
        if self.dataset is None:
            raise PermanentError(
                "spec.dataset: not resolved (the newest curated dataset of spec.storage is chosen first)"
            )
        return self.dataset

    @property
    def batch(self) -> int:
        """`batchSize` as validated (the preset's default filled in)."""
        assert self.batchSize is not None  # set by `_preset_batch`
        return self.batchSize


class PretrainJob(Strict):
    """The `PretrainJob` custom resource."""

    apiVersion: GroupVersion = GROUP_VERSION
    kind: Literal["PretrainJob"] = "PretrainJob"
    metadata: Metadata
    spec: PretrainJobSpec
    status: Status = Field(default_factory=Status)
