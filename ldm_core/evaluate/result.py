"""The stored record of one evaluation: per-env returns, anchors and scores (what the report is built from).

Key layout (relative to the model's output store, see `evaluation_key`):

    eval/<name>/evaluation.json    EvaluationResult (written last: an evaluation exists once this exists)
    eval/<name>/report/…          report.md, report.html, threshold.png, threshold.csv, scores.csv, summary.json
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from ldm_core.evaluate.scores import Anchors, normalized_score

EVAL_PREFIX = "eval"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class EnvResult(_Model):
    """One env's evaluation: the episode returns of each rollout and its normalisation."""

    library: str
    env_id: str
    episode_returns: list[list[float]] = Field(description="per rollout, the return of each episode")
    episode_lengths: list[list[int]] = Field(default_factory=list)
    poor: float
    reference: float
    anchor_run: str = ""
    anchor_candidate: str = ""
    runs_on_env: int = 1
    error: str | None = Field(default=None, description="why the env could not be evaluated")

    @property
    def key(self) -> str:
        """'library/env_id'."""
        return f"{self.library}/{self.env_id}"

    @property
    def anchors(self) -> Anchors:
        """Normalisation anchors."""
        return Anchors(self.poor, self.reference, self.anchor_run, self.anchor_candidate)

    @property
    def mean_return(self) -> float | None:
        """Mean episode return over all rollouts (None when the env failed)."""
        flat = [r for ro in self.episode_returns for r in ro]
        return sum(flat) / len(flat) if flat and self.error is None else None

    @property
    def score(self) -> float | None:
        """Normalised score; None when the env failed or its anchors are degenerate."""
        m = self.mean_return
        return None if m is None else normalized_score(m, self.anchors)


class EvaluationResult(_Model):
    """Everything measured in one evaluation of one model."""

    name: str = Field(description="evaluation name (defaults to the model's name)")
    model: str = Field(description="URI of the evaluated model checkpoint")
    dataset: str = Field(description="URI of the dataset manifest the anchors come from")
    rollouts: int
    episodes: int
    seed: int
    max_steps_per_episode: int | None = None
    envs: list[EnvResult]
    wall_s: float = 0.0
    created: str

    @property
    def scores(self) -> list[float | None]:
        """Normalised score per env, in `envs` order."""
        return [e.score for e in self.envs]


def evaluation_key(name: str) -> str:
    """Key of the evaluation record `name`."""
    return f"{EVAL_PREFIX}/{name}/evaluation.json"


def report_prefix(name: str) -> str:
    """Key prefix of the report of evaluation `name`."""
    return f"{EVAL_PREFIX}/{name}/report/"
