"""`CandidateSweep`: rank the AutoRL candidates on up to five envs of one library, then plan reference runs."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ldm_core.specs.common import GROUP_VERSION, GroupVersion, Metadata, Scheduling, Status, StorageRef, Strict
from ldm_core.specs.fields import DnsLabel


class Curation(Strict):
    """How the sweep's reference runs are curated into its dataset (`ldm_core.autorl.curate`)."""

    finalPolicyCheck: bool = Field(
        default=True,
        description="beyond the paper: drop a run whose final deterministic policy (the teacher that "
        "relabels) returns less than its own last-10% training return by more than finalPolicyTolerance of its "
        "poor→reference span, and backfill the env from the ranking; false: the paper's rules alone",
    )
    finalPolicyTolerance: float = Field(default=0.25, ge=0.0, description="fraction of the run's poor→reference span")


class CandidateSweepSpec(Strict):
    """Which library, envs, candidates and budgets a sweep uses."""

    library: DnsLabel = Field(description="name of the EnvLibrary (built-in catalog or applied)")
    envs: list[str] = Field(default_factory=list, description="sweep envs; empty: picked reproducibly")
    maxEnvs: int = Field(default=5, ge=1, le=50, description="how many envs the sweep trains on")
    candidates: list[str] = Field(
        default_factory=list, description="candidate ids (C1..C19); empty: every compatible one"
    )
    budget: int = Field(default=3_000_000, ge=1, description="transitions per trial")
    numEnvs: int = Field(default=4, ge=1, le=256, description="parallel sub-envs per trial")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    alpha: float = Field(default=0.05, gt=0.0, lt=1.0, description="one-tailed Welch t-test level")
    topN: int = Field(default=3, ge=1, description="candidates kept after ranking")
    refBudget: int | None = Field(default=None, ge=1, description="transitions per reference run (default: budget)")
    refEnvs: list[str] = Field(default_factory=list, description="reference-run envs; empty: all library envs")
    maxRefEnvs: int = Field(default=250, ge=1, description="cap on reference-run envs per library")
    dataset: DnsLabel | None = Field(
        default=None,
        description="curated dataset built from the sweep's reference runs (default: the sweep's name)",
    )
    parallelism: int | None = Field(
        default=None,
        ge=1,
        description="work units running at once (default: locally one per core, on a cluster the chart's "
        "workUnits.parallelism)",
    )
    curation: Curation = Field(default_factory=Curation)
    tensorboard: bool = Field(
        default=False,
        description="write SB3's TensorBoard logs (tensorboard_log) of every trial and reference run to the store "
        "beside its results (sweeps/<sweep>/tensorboard/<trial>/, runs/<run>/tensorboard/)",
    )
    storage: StorageRef = Field(default_factory=StorageRef)
    scheduling: Scheduling = Field(default_factory=Scheduling)


class CandidateSweep(Strict):
    """The `CandidateSweep` custom resource."""

    apiVersion: GroupVersion = GROUP_VERSION
    kind: Literal["CandidateSweep"] = "CandidateSweep"
    metadata: Metadata
    spec: CandidateSweepSpec
    status: Status = Field(default_factory=Status)
