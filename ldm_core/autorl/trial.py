"""Train one candidate on one env for a transition budget, with every transition going through the recorder.

The env is reached through the Environments API (`ldm_core.envs.launch.make_sb3_vec_env`). The budget is
SB3's `total_timesteps` (transitions summed over sub-envs); SB3 finishes its current rollout, so a run may
record slightly more. Score of a trial = mean return of the last 10% of its training episodes. A library's
learner wrappers (`ldm_core.autorl.learner`) go above the recorder: the algorithm trains on their view, the
recorder records the env's own transitions.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ldm_core.autorl.candidates import get_candidate, incompatibility, policy_class
from ldm_core.autorl.learner import LearnerVecEnv
from ldm_core.autorl.ranking import last_fraction
from ldm_core.autorl.recorder import TransitionRecorder
from ldm_core.autorl.tblogs import sb3_tensorboard
from ldm_core.envs.libraries import get_library
from ldm_core.errors import PermanentError
from ldm_core.storage import Store


class IncompatibleCandidate(PermanentError, ValueError):
    """The candidate cannot run on the env's spaces."""


def limit_torch_threads() -> None:
    """SB3 on CPU with small networks is fastest single-threaded (and workers share the cores)."""
    import torch

    torch.set_num_threads(1)


def library_name(library: Any) -> str:
    """The name of a library given by name or as a resolved `EnvLibrary`."""
    return library if isinstance(library, str) else library.metadata.name


def train(
    library: Any,
    env_id: str,
    candidate_id: str,
    seed: int,
    budget: int,
    num_envs: int,
    *,
    keep: bool = False,
    tensorboard_to: Store | None = None,
) -> tuple[Any, TransitionRecorder]:
    """Train `candidate_id` on `env_id` of `library` (a name or a resolved `EnvLibrary`) → (the SB3 model,
    its recorder); `tensorboard_to`: where SB3's TensorBoard logs go (`ldm_core.autorl.tblogs`). The fields come
    in one order everywhere: library, env, candidate, seed, budget, sub-envs (`ldm_core.layout.ref_run_id`)."""
    from ldm_core.envs.launch import make_sb3_vec_env

    limit_torch_threads()
    candidate = get_candidate(candidate_id)
    venv = make_sb3_vec_env(library, env_id, num_envs, seed=seed)
    try:
        reason = incompatibility(candidate, venv.observation_space, venv.action_space)
        if reason:
            raise IncompatibleCandidate(f"{candidate_id} on {library_name(library)}/{env_id}: {reason}")
        wrappers = get_library(library).spec.learnerWrappers
        recorder = TransitionRecorder(
            venv, keep=keep, learner_wrappers=wrappers, name=f"{library_name(library)}/{env_id}"
        )
        env = LearnerVecEnv(recorder, wrappers) if wrappers else recorder  # the view the algorithm trains on
        reason = incompatibility(candidate, env.observation_space, env.action_space) if wrappers else None
        if reason:
            raise IncompatibleCandidate(f"{candidate_id} on {library_name(library)}/{env_id} (learner view): {reason}")
        with sb3_tensorboard(tensorboard_to) as tb:
            model = candidate.algorithm_class()(
                policy_class(env.observation_space), env, seed=seed, device="cpu", verbose=0, **tb, **candidate.kwargs
            )
            model.learn(total_timesteps=budget)
    except BaseException:
        venv.close()
        raise
    return model, recorder


@dataclass
class TrialResult:
    """What a trial stores: its per-episode returns, last-10% sample and score."""

    id: str
    library: str
    env_id: str
    candidate: str
    seed: int
    budget: int
    num_envs: int
    returns: list[float] = field(default_factory=list)
    last10: list[float] = field(default_factory=list)
    score: float | None = None
    transitions: int = 0
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """JSON-able form (`sweeps/<name>/trials/<id>.json`)."""
        return asdict(self)


def run_trial(
    library: Any,
    env_id: str,
    candidate: str,
    seed: int,
    budget: int,
    num_envs: int,
    *,
    trial_id: str,
    tensorboard_to: Store | None = None,
) -> TrialResult:
    """Train the candidate (recording returns only; SB3's TensorBoard logs to `tensorboard_to`) and score it."""
    start = time.perf_counter()
    _, recorder = train(library, env_id, candidate, seed, budget, num_envs, keep=False, tensorboard_to=tensorboard_to)
    recorder.close()
    returns = recorder.episode_returns
    last = last_fraction(returns)
    score = float(np.mean(last)) if last else None
    return TrialResult(
        id=trial_id,
        library=library_name(library),
        env_id=env_id,
        candidate=candidate,
        seed=seed,
        budget=budget,
        num_envs=num_envs,
        returns=returns,
        last10=last,
        score=None if score is None or math.isnan(score) else score,
        transitions=recorder.transitions,
        wall_s=time.perf_counter() - start,
    )
