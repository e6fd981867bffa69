"""The stored record of one evaluation: per-env returns, anchors and scores (what the report is built from).

Key layout (relative to the model's output store, see `evaluation_key`):

    eval/<name>/evaluation.json    EvaluationResult (written last: an evaluation exists once this exists)
    eval/<name>/report/…          report.md, report.html, threshold.png, threshold.csv, scores.csv, summary.json
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from ldm_core.evaluate.scores import Anchors, normalized_score
from ldm_core.layout import EVALUATIONS, evaluation_key, report_prefix  # noqa: F401  (re-exported)

EVAL_PREFIX = EVALUATIONS


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Diagnosis(_Model):
    """Why an env scores what it scores: the teacher against the model (`ldm_core.evaluate.diagnosis`).

    Agreement = fraction of steps where the model's action equals the teacher's (categorical dims exactly,
    continuous dims within `diagnosis.AGREE_TOL` of the dim's range). "Teacher states": the model fed the
    teacher's own protocol rollouts (held out: never recorded in the dataset); "model states": the model's own
    rollouts, the teacher queried on every state the model visits.
    """

    teacher_return: float | None = Field(default=None, description="mean return of the teacher, same protocol")
    teacher_source: str = Field(default="", description="'run manifest' or 're-run under this protocol'")
    teacher_returns: list[list[float]] = Field(default_factory=list)
    agreement_teacher_states: float | None = None
    agreement_model_states: float | None = None
    steps_teacher_states: int = 0
    steps_model_states: int = 0
    model_edge_fraction: float | None = Field(default=None, description="continuous dims at a bound (edge bins)")
    model_top_class_fraction: float | None = Field(default=None, description="share of the most frequent class")
    teacher_top_class_fraction: float | None = Field(default=None, description="same, teacher on its own states")
    teacher_edge_fraction: float | None = None
    hint: str = Field(default="", description="a short reading of the numbers above")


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
    diagnosis: Diagnosis | None = Field(default=None, description="teacher vs model (absent: no saved teacher)")
    reward_threshold: float | None = Field(
        default=None, description="the env's registered reward_threshold (Gymnasium's: the return that 'solves' it)"
    )
    random_return: float | None = Field(
        default=None, description="mean return of a uniformly random policy, same protocol and seeds"
    )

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

    @property
    def teacher_score(self) -> float | None:
        """Teacher-normalised score (LDM − poor) / (teacher − poor), the teacher being the anchor run's final
        deterministic policy under the same protocol (JAT's "fraction of expert"); None without a teacher return,
        when the env failed, or when the teacher does no better than poor (the ratio's sign would flip: a model
        worse than such a teacher would score above 100%)."""
        m, d = self.mean_return, self.diagnosis
        if m is None or d is None or d.teacher_return is None or d.teacher_return <= self.poor:
            return None
        return normalized_score(m, Anchors(self.poor, d.teacher_return))

    @property
    def threshold_score(self) -> float | None:
        """Threshold-normalised score (LDM − random) / (threshold − random): anchored outside the pipeline, by the
        env's registered reward threshold and a random policy measured here; None without a threshold or a random
        return, when the env failed, or when random already reaches the threshold."""
        m, t, r = self.mean_return, self.reward_threshold, self.random_return
        if m is None or t is None or r is None or t <= r:
            return None
        return normalized_score(m, Anchors(r, t))

    @property
    def beats_weak_reference(self) -> bool:
        """The paper's score says the env is learned (≥ 100%) while the threshold score is below 50%: the
        reference it is normalised by is itself weak."""
        s, t = self.score, self.threshold_score
        return s is not None and t is not None and s >= 1.0 and t < 0.5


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

    @property
    def teacher_scores(self) -> list[float | None]:
        """Teacher-normalised score per env, in `envs` order."""
        return [e.teacher_score for e in self.envs]

    @property
    def threshold_scores(self) -> list[float | None]:
        """Threshold-normalised score per env, in `envs` order."""
        return [e.threshold_score for e in self.envs]
