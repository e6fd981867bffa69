"""A one-env evaluation record (CartPole-v1) for tests that need a stored evaluation, not a real one."""

from __future__ import annotations

from ldm_core.evaluate.result import EnvResult, EvaluationResult


def cartpole_evaluation(
    name: str, dataset: str, returns: list[list[float]], *, poor: float = 20.0, reference: float = 460.0, anchor_run=""
) -> EvaluationResult:
    """An EvaluationResult `name` over CartPole-v1 with the episode `returns` (one list per rollout)."""
    env = EnvResult(
        library="classic-control",
        env_id="CartPole-v1",
        episode_returns=returns,
        poor=poor,
        reference=reference,
        anchor_run=anchor_run,
        anchor_candidate="C8" if anchor_run else "",
    )
    return EvaluationResult(
        name=name,
        model=f"{name}/model",
        dataset=dataset,
        rollouts=len(returns),
        episodes=len(returns[0]),
        seed=1000,
        envs=[env],
        created="2026-01-01T00:00:00",
    )
