"""The teacher of a reference run: its final SB3 policy, kept with the run, evaluated and queried like relabelling.

* `save_policy` / `load_policy`: the final model is stored as SB3's own zip (`layout.run_policy_key`). SB3
  cloudpickles a few entries of that zip (spaces, schedules, policy class, buffers); `load_policy` never
  unpickles them: it reads only the weights (SB3 uses ``torch.load(weights_only=True)``) and rebuilds the policy
  from what the run manifest and the candidate table already say (spaces, learner wrappers, the candidate's policy
  class alias and policy kwargs). The space it is rebuilt on is the one SB3 built it on (`policy_observation_space`:
  the learner view, images channel-first), checked against the shape SB3 writes in clear beside the pickled space.
  The policy only predicts, so optimiser state and schedules are not needed.
* `TeacherPolicy`: the `ldm_core.evaluate.policy.Policy` interface (`reset` / `act`) over SB3 models, one per env,
  acting with ``predict(obs, deterministic=True)`` on the raw observation — exactly the call that relabels
  (`ldm_core.autorl.relabel`); for a library with learner wrappers, on the learner's view of it
  (`ldm_core.autorl.learner.SlotViews`), as relabelling does. So `ldm_core.evaluate.rollout.run_rollouts` runs
  the teacher under the very protocol the LDM is evaluated by.
* `evaluate_final_policy`: that protocol on one env → `FinalPolicyEval` (stored in the run manifest);
  `evaluate_and_trace` also returns the teacher's recorded steps (`ldm_core.evaluate.trace`), which the run
  stores so the evaluation can feed them to the LDM without running the teacher again.
"""

from __future__ import annotations

import inspect
import io
import json
import zipfile
from collections.abc import Mapping, Sequence
from typing import Any, cast

import numpy as np
from gymnasium import spaces

from ldm_core.data.schema import FinalPolicyEval
from ldm_core.envs import spaces as sp
from ldm_core.layout import run_policy_key
from ldm_core.storage import Store

# The evaluation protocol's defaults (`ldm_core.specs.pretrain.EvaluationSpec`): what a run's teacher is judged by.
PROTOCOL_ROLLOUTS = 2
PROTOCOL_EPISODES = 10
PROTOCOL_SEED = 1000


def save_policy(model: Any, store: Store, run_id: str) -> str:
    """Write the SB3 model as SB3's zip under the run's policy key; returns the key."""
    buf = io.BytesIO()
    model.save(buf)
    key = run_policy_key(run_id)
    store.put_bytes(key, buf.getvalue())
    return key


def _zip_data(blob: bytes) -> dict[str, Any]:
    """The `data` JSON of an SB3 zip (what SB3 writes beside the weights), read as JSON only."""
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        return dict(json.loads(z.read("data").decode()))


def _serialized_keys(data: dict[str, Any]) -> list[str]:
    """The entries of an SB3 zip's `data` JSON that SB3 would unpickle."""
    return [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]


def _constant(value: float = 0.0) -> Any:
    return lambda _progress: value


def policy_observation_space(observation_space: spaces.Space, learner_wrappers: Sequence[Any] = ()) -> spaces.Space:
    """The observation space an SB3 policy trained on an env of `observation_space` was built on: the learner
    view's (`ldm_core.autorl.learner`: e.g. ALE's 84x84 grey frames, 4 stacked) when the library declares learner
    wrappers, with channel-last images made channel-first as SB3 does before the policy (`VecTransposeImage`,
    which the algorithm wraps around such an env; `predict` transposes channel-last input itself)."""
    from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
    from stable_baselines3.common.vec_env import VecTransposeImage

    from ldm_core.autorl.learner import LearnerView

    def channel_last(s: spaces.Space) -> bool:
        return is_image_space(s) and not is_image_space_channels_first(s)  # type: ignore[arg-type]

    space = LearnerView(learner_wrappers, observation_space, 1).space if learner_wrappers else observation_space
    if isinstance(space, spaces.Dict):
        if not any(channel_last(s) for s in space.spaces.values()):
            return space
        return spaces.Dict(
            {
                k: VecTransposeImage.transpose_space(cast(spaces.Box, s), k) if is_image_space(s) else s
                for k, s in space.spaces.items()
            }
        )
    return VecTransposeImage.transpose_space(cast(spaces.Box, space)) if channel_last(space) else space


def _saved_shape(data: dict[str, Any]) -> list[int] | None:
    """The observation shape SB3 wrote beside its pickled space in the zip's `data` JSON (None if absent)."""
    shape = data.get("observation_space", {}).get("_shape")
    return list(shape) if isinstance(shape, list) else None


def load_policy(
    store: Store,
    run_id: str,
    candidate: str,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    learner_wrappers: Sequence[Any] = (),
) -> Any:
    """The run's final SB3 policy (an SB3 `BasePolicy`: `predict(obs, deterministic=True)` as the algorithm's),
    loaded without unpickling anything (see the module docstring).

    `observation_space`: the env's own (as the run manifest records it); `learner_wrappers`: its library's, which
    the policy trained behind (`policy_observation_space`)."""
    from stable_baselines3.common.save_util import load_from_zip_file

    from ldm_core.autorl.candidates import get_candidate, policy_class

    blob = store.get_bytes(run_policy_key(run_id))
    cand = get_candidate(candidate)
    trained_space = policy_observation_space(observation_space, learner_wrappers)
    data = _zip_data(blob)
    saved = _saved_shape(data)
    if saved is not None and trained_space.shape is not None and saved != list(trained_space.shape):
        raise ValueError(
            f"policy of run {run_id}: trained on observations of shape {tuple(saved)}, but the env's "
            f"space {observation_space} with learner wrappers {list(learner_wrappers)} gives "
            f"{trained_space.shape}"
        )
    # every pickled entry of `data` is replaced (by None: the policy is rebuilt from the candidate table below)
    _, params, _ = load_from_zip_file(
        io.BytesIO(blob), device="cpu", custom_objects={k: None for k in _serialized_keys(data)}
    )
    cls = cand.algorithm_class().policy_aliases[policy_class(trained_space)]
    kwargs = dict(cand.kwargs.get("policy_kwargs") or {})
    if "lr_schedule" in inspect.signature(cls).parameters:  # ARS's policy has no optimiser
        kwargs["lr_schedule"] = _constant()
    policy = cls(trained_space, action_space, **kwargs)
    # SB3 annotates `params` as name -> Tensor; each entry is in fact a module's state dict
    policy.load_state_dict(params["policy"])  # type: ignore[arg-type]
    policy.set_training_mode(False)
    return policy


def run_learner_wrappers(manifest: Any) -> list[Any]:
    """The learner wrappers a run's policy trained behind: as its manifest records them, or (a manifest from
    before they were recorded) the built-in catalog's for its library."""
    from ldm_core.autorl.learner import library_wrappers

    if manifest.learner_wrappers is not None:
        return list(manifest.learner_wrappers)
    return library_wrappers(f"{manifest.library}/{manifest.env_id}")


def load_run_policy(store: Store, manifest: Any) -> Any:
    """`load_policy` for a `RunManifest` (spaces, candidate and learner wrappers from the manifest)."""
    from ldm_core.envs.wire import space_from_json

    return load_policy(
        store,
        manifest.run_id,
        manifest.candidate,
        space_from_json(manifest.observation_space),
        space_from_json(manifest.action_space),
        run_learner_wrappers(manifest),
    )


def _stack(obs: Sequence[Any]) -> Any:
    if isinstance(obs[0], dict):
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    if isinstance(obs[0], tuple):
        return tuple(np.stack([o[i] for o in obs]) for i in range(len(obs[0])))
    return np.stack([np.asarray(o) for o in obs])


class TeacherPolicy:
    """`Policy`-like driver: slot i acts with the SB3 model of its env key, deterministically (as relabelling).

    `bind(keys)` (called by `run_rollouts` through its `on_slots` hook) says which env each slot is; slots of
    one env are predicted in one batch.
    """

    def __init__(
        self,
        models: Mapping[str, Any],
        wrappers: Mapping[str, Sequence[Any]] | None = None,
        deterministic: bool = True,
    ) -> None:
        """`models`: env key → SB3 model; `wrappers`: env key → the learner wrappers its model trained behind
        (default, and for keys not in it: the built-in catalog's for the key's library); `deterministic=False`:
        actions sampled from the policy's distribution (torch's RNG) instead of its mode."""
        from ldm_core.autorl.learner import SlotViews, library_wrappers

        self.deterministic = deterministic
        self.models = dict(models)
        self.keys: list[str] = []
        self.specs: list[tuple[spaces.Space, spaces.Space]] = []
        wrappers = wrappers or {}
        # envs whose library trains on a learner view (e.g. ALE's stacked grey frames): the teacher sees that view
        self.views = {
            key: SlotViews(w)
            for key in self.models
            if (w := list(wrappers[key]) if key in wrappers else library_wrappers(key))
        }

    def bind(self, keys: Sequence[str]) -> None:
        """Slot i belongs to env `keys[i]` ('library/env_id')."""
        self.keys = list(keys)

    def reset(self, env_specs: Sequence[tuple[spaces.Space, spaces.Space]]) -> None:
        """Remember the slots' spaces (an SB3 policy has no context to empty)."""
        if len(env_specs) != len(self.keys):
            raise ValueError(f"TeacherPolicy: {len(env_specs)} slots but {len(self.keys)} bound keys")
        self.specs = list(env_specs)

    def act(
        self,
        obs: Sequence[Any],
        prev_action: Sequence[Any] | None = None,
        prev_reward: Any = None,
        prev_terminated: Any = None,
        prev_truncated: Any = None,
        first: Any = None,
    ) -> list[Any]:
        """The deterministic action of each slot's teacher for `obs[i]` (None where `obs[i]` is None or the
        slot's env has no teacher)."""
        out: list[Any] = [None] * len(obs)
        by_key: dict[str, list[int]] = {}
        for i, o in enumerate(obs):
            if o is not None and self.keys[i] in self.models:  # a slot of an env without a teacher: None
                by_key.setdefault(self.keys[i], []).append(i)
        for key, rows in by_key.items():
            seen = [obs[i] for i in rows]
            if key in self.views:
                seen = [
                    self.views[key](
                        i,
                        self.specs[i][0],
                        obs[i],
                        prev_action is None
                        or prev_action[i] is None
                        or bool(prev_terminated[i])
                        or bool(prev_truncated[i]),
                    )
                    for i in rows
                ]
            actions, _ = self.models[key].predict(_stack(seen), deterministic=self.deterministic)
            for j, i in enumerate(rows):
                space = self.specs[i][1]
                out[i] = sp.unflatten_action(space, sp.flatten_action(space, actions[j]))
        return out


def evaluate_final_policy(model: Any, library: Any, env_id: str, *protocol: Any, **named: Any) -> FinalPolicyEval:
    """Run `model` deterministically on the env by the evaluation protocol (`run_rollouts`) → its returns
    (`protocol`: rollouts, episodes, seed, max_steps as `evaluate_and_trace` takes them).

    `library`: a built-in library's name or the resolved `EnvLibrary` (a user library travels resolved)."""
    return evaluate_and_trace(model, library, env_id, *protocol, **named)[0]


def evaluate_and_trace(
    model: Any,
    library: Any,
    env_id: str,
    rollouts: int = PROTOCOL_ROLLOUTS,
    episodes: int = PROTOCOL_EPISODES,
    seed: int = PROTOCOL_SEED,
    max_steps: int | None = None,
    deterministic: bool = True,
) -> tuple[FinalPolicyEval, list[Any]]:
    """`evaluate_final_policy`, and the teacher's recorded steps (`ldm_core.evaluate.trace.SlotTrace`, one per
    rollout) that the evaluation replays to the LDM. `deterministic=False`: the policy samples its actions, from
    torch's RNG seeded with `seed` (so the same seeds give the same numbers)."""
    from ldm_core.envs.launch import make_env
    from ldm_core.envs.libraries import get_library
    from ldm_core.evaluate.rollout import run_rollouts
    from ldm_core.evaluate.trace import Recording

    name = library if isinstance(library, str) else library.metadata.name
    key = f"{name}/{env_id}"
    teacher = Recording(TeacherPolicy({key: model}, {key: get_library(library).spec.learnerWrappers}, deterministic))
    if not deterministic:  # SB3 samples from torch's RNG; DQN's epsilon-greedy from numpy's and the action space's
        import torch

        torch.manual_seed(seed)
        np.random.seed(seed)
        if getattr(model, "action_space", None) is not None:
            model.action_space.seed(seed)
    (res,) = run_rollouts(
        teacher,
        [(name, env_id)],
        rollouts,
        episodes,
        seed,
        max_steps,
        on_slots=teacher.bind,
        make_env=lambda _name, env, env_seed: make_env(library, env, seed=env_seed),
    )
    if res.error is not None:
        raise RuntimeError(f"final-policy evaluation of {key} failed: {res.error}")
    flat = [r for ro in res.returns for r in ro]
    final = FinalPolicyEval(
        rollouts=rollouts,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        returns=res.returns,
        lengths=res.lengths,
        mean=float(np.mean(flat)),
    )
    return final, teacher.traces
