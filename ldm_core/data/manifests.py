"""The run and dataset manifests as pydantic models (the JSON contract of `runs/<id>/manifest.json` and
`datasets/<name>/manifest.json`; docs/dataset-format.md), apart from the Arrow schema of a shard
(`ldm_core.data.schema`, which re-exports every name here).

Light by design: pydantic only (no pyarrow, no gymnasium), so a planner that reads a manifest — the operator's
final-policy check of finished reference runs — stays light.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from ldm_core.layout import manifest_key

FORMAT_VERSION = 2  # what writers write; readers accept every version in FORMAT_VERSIONS
FORMAT_VERSIONS = (1, 2)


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


class FinalPolicyEval(_Model):
    """The run's final deterministic policy (the teacher that relabels) run by the evaluation protocol."""

    rollouts: int
    episodes: int = Field(description="episodes per rollout")
    seed: int
    max_steps: int | None = None
    returns: list[list[float]] = Field(description="per rollout, the return of each episode")
    lengths: list[list[int]] = Field(default_factory=list)
    mean: float = Field(description="mean episode return over all rollouts")
    trace_key: str | None = Field(default=None, description="its recorded steps (`ldm_core.evaluate.trace`)")


class RunManifest(_Model):
    """Everything a reader needs about one reference-policy run."""

    format_version: int = Field(default=FORMAT_VERSION, description="shard format of its streams (1 or 2)")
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
    final_policy: FinalPolicyEval | None = Field(default=None, description="the teacher's own evaluation")
    final_policy_stochastic: FinalPolicyEval | None = Field(
        default=None, description="the same, its actions sampled from the policy's distribution"
    )
    policy_key: str | None = Field(default=None, description="key of the final SB3 policy (SB3 zip)")
    versions: dict[str, str] = Field(default_factory=dict, description="versions of the packages that trained it")
    learner_wrappers: list[dict[str, Any]] | None = Field(
        default=None,
        description="the library's learner wrappers its policy trained behind (ldm_core.autorl.learner); "
        "None: written before they were recorded (the built-in catalog's apply)",
    )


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
    final_policy_mean: float | None = Field(default=None, description="the teacher's own protocol return")
    final_policy_dropped: bool = Field(default=False, description="dropped by the final-policy check")

    @classmethod
    def of(cls, run: RunManifest, reasons: Sequence[str] = (), final_policy_dropped: bool = False) -> DatasetRun:
        """The dataset's row of `run`: included unless there are `reasons` to drop it (joined into `reason`)."""
        return cls(
            run_id=run.run_id,
            manifest_key=manifest_key(run.run_id),
            library=run.library,
            env_id=run.env_id,
            candidate=run.candidate,
            transitions=run.transitions,
            included=not reasons,
            reason="; ".join(reasons),
            first10_mean=run.stats.first10_mean,
            last10_mean=run.stats.last10_mean,
            final_policy_mean=run.final_policy.mean if run.final_policy else None,
            final_policy_dropped=final_policy_dropped,
        )


class DatasetManifest(_Model):
    """The curated dataset pretraining reads."""

    format_version: int = FORMAT_VERSION
    name: str
    store: str = Field(
        description="URI of the store it was built in (informational: readers use the store "
        "holding the manifest, so a copied or moved store reads itself)"
    )
    sweeps: list[str] = Field(default_factory=list)
    runs: list[DatasetRun]
    rules: dict[str, Any] = Field(default_factory=dict)
    created: str

    @property
    def included(self) -> list[DatasetRun]:
        """The runs kept by curation."""
        return [r for r in self.runs if r.included]
