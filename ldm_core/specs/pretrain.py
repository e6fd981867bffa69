"""`PretrainJob`: pretrain one LDM on a curated dataset, then (optionally) evaluate it."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ldm_core.specs.common import GROUP_VERSION, Metadata, Scheduling, Status, StorageRef, Strict


class EvaluationSpec(Strict):
    """The paper's evaluation protocol: fresh rollouts per env, context kept across a rollout's episodes."""

    rollouts: int = Field(default=2, ge=1)
    episodes: int = Field(default=10, ge=1, description="episodes per rollout")
    envs: list[str] = Field(default_factory=list, description="'library/env_id'; empty: every env of the dataset")
    maxStepsPerEpisode: int | None = Field(default=None, ge=1)
    seed: int = 1000


class PretrainJobSpec(Strict):
    """Model, data, optimisation and placement of one pretraining job."""

    dataset: str = Field(description="URI of the dataset manifest written by `ldmctl dataset build`")
    output: str = Field(default="./ldm-store/models/ldm", description="URI for checkpoints and metrics")
    preset: Literal["tiny", "32M", "70M", "308M", "736M"] = "308M"
    context: int | None = Field(default=None, ge=2, description="override of the preset's context length")
    steps: int = Field(default=100_000, ge=1)
    batchSize: int = Field(default=1024, ge=1, description="global batch in sequences")
    microBatchSize: int | None = Field(default=None, ge=1, description="per-process batch; accumulation fills the rest")
    lr: float = Field(default=2.5e-4, gt=0)
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = Field(default=1e-8, gt=0)
    weightDecay: float = Field(default=0.0, ge=0)
    warmupSteps: int = Field(default=0, ge=0)
    gradClip: float | None = Field(default=1.0, gt=0)
    sampling: Literal["runs", "transitions", "temperature"] = Field(
        default="runs", description="run weights: uniform over runs, ∝ transitions, or ∝ transitions^(1/temperature)")
    temperature: float = Field(default=1.0, gt=0, description="with sampling=temperature: 1 = transitions, ∞ = runs")
    seed: int = 0
    checkpointEvery: int = Field(default=1000, ge=1, description="optimiser steps between checkpoints")
    keepCheckpoints: int = Field(default=3, ge=1, description="checkpoints kept (the newest)")
    loaderWorkers: int = Field(default=0, ge=0, description="window-assembly worker processes per rank (0: inline)")
    compile: bool = False
    nodes: int = Field(default=1, ge=1)
    gpusPerNode: int = Field(default=0, ge=0, description="0: CPU (gloo)")
    image: str | None = None
    evaluation: EvaluationSpec | None = None
    storage: StorageRef = Field(default_factory=StorageRef)
    scheduling: Scheduling = Field(default_factory=Scheduling)


class PretrainJob(Strict):
    """The `PretrainJob` custom resource."""

    apiVersion: Literal[GROUP_VERSION] = GROUP_VERSION
    kind: Literal["PretrainJob"] = "PretrainJob"
    metadata: Metadata
    spec: PretrainJobSpec
    status: Status = Field(default_factory=Status)
