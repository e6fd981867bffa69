"""`RefPolicyRun`: train one candidate on one env, record every transition, relabel, write shards."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ldm_core import layout
from ldm_core.specs.common import GROUP_VERSION, GroupVersion, Metadata, Scheduling, Status, StorageRef, Strict
from ldm_core.specs.fields import DnsLabel


class RefPolicyRunSpec(Strict):
    """One reference-policy training run."""

    library: DnsLabel
    envId: str
    candidate: str = Field(pattern=r"^C([1-9]|1[0-9])$")
    budget: int = Field(default=3_000_000, ge=1, description="transitions")
    numEnvs: int = Field(default=4, ge=1, le=256)
    seed: int = 0
    sweep: DnsLabel | None = Field(default=None, description="the CandidateSweep that planned this run")
    tensorboard: bool = Field(
        default=False, description="write SB3's TensorBoard logs (tensorboard_log) to runs/<run>/tensorboard/"
    )
    storage: StorageRef = Field(default_factory=StorageRef)
    scheduling: Scheduling = Field(default_factory=Scheduling)

    @property
    def run_id(self) -> str:
        """The run's id (`ldm_core.layout.ref_run_id`): the name of its records and of its RefPolicyRun."""
        return layout.ref_run_id(self.library, self.envId, self.candidate, self.seed, self.budget, self.numEnvs)


class RefPolicyRun(Strict):
    """The `RefPolicyRun` custom resource."""

    apiVersion: GroupVersion = GROUP_VERSION
    kind: Literal["RefPolicyRun"] = "RefPolicyRun"
    metadata: Metadata
    spec: RefPolicyRunSpec
    status: Status = Field(default_factory=Status)
