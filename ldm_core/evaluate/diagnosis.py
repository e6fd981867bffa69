"""Why an env scores what it scores: the model beside its teacher (the anchor run's final SB3 policy).

Two passes of the evaluation protocol (`rollout.run_rollouts`), both through a `ShadowPolicy` that feeds every
step to two policies and acts with one of them:

* **model states** — the LDM drives (these are the evaluation's returns), the teacher is queried on every state
  the model visits: does the model still agree with its teacher off the teacher's own states (compounding
  errors)?
* **teacher states** — the teacher drives (its return under the same protocol), the LDM is fed the teacher's
  trajectory as its context and its argmax compared: does the model imitate the teacher on states it was taught
  on? These rollouts are never recorded in the dataset, so they are held out.

Per pass: agreement (categorical dims equal; continuous dims within `AGREE_TOL` of the dim's range, or of
max(1, |teacher|) for an unbounded dim), and how degenerate the actions are: the share of continuous dims at a
bound (within `EDGE_TOL` of the range: the edge bins) and the share of the most frequent class of categorical
dims (a policy stuck on one action).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

from ldm_core.envs import spaces as sp

AGREE_TOL = 0.05
EDGE_TOL = 0.01


@dataclass
class Tally:
    """Steps of one env in one pass: agreement and the driver's / shadow's flattened actions."""

    steps: int = 0
    agree: int = 0
    driver: list[np.ndarray] = field(default_factory=list)
    shadow: list[np.ndarray] = field(default_factory=list)

    @property
    def agreement(self) -> float | None:
        """Fraction of steps on which the two policies agree."""
        return self.agree / self.steps if self.steps else None


def actions_agree(space: spaces.Space, a: np.ndarray, b: np.ndarray, tol: float = AGREE_TOL) -> bool:
    """Flattened actions `a` (model) and `b` (teacher) agree (see the module docstring)."""
    layout = sp.action_layout(space)
    sizes, low, high = np.asarray(layout.sizes), np.asarray(layout.low, float), np.asarray(layout.high, float)
    cat = sizes > 0
    if not np.array_equal(a[cat], b[cat]):
        return False
    width = np.where(np.isfinite(high - low), high - low, np.maximum(1.0, np.abs(b)))
    return bool(np.all(np.abs(a - b)[~cat] <= tol * width[~cat]))


def action_shape_stats(space: spaces.Space, actions: Sequence[np.ndarray]) -> tuple[float | None, float | None]:
    """(edge fraction of the bounded continuous dims, mean top-class share of the categorical dims); None where
    the space has no such dims or no actions were taken."""
    if not actions:
        return None, None
    layout = sp.action_layout(space)
    x = np.stack(actions)
    sizes, low, high = np.asarray(layout.sizes), np.asarray(layout.low, float), np.asarray(layout.high, float)
    cont = (sizes == 0) & np.isfinite(low) & np.isfinite(high)
    edge = None
    if cont.any():
        span = (high - low)[cont]
        v = x[:, cont]
        edge = float(np.mean((v - low[cont] <= EDGE_TOL * span) | (high[cont] - v <= EDGE_TOL * span)))
    top = None
    cat = np.flatnonzero(sizes > 0)
    if cat.size:
        top = float(np.mean([np.unique(x[:, d], return_counts=True)[1].max() / len(x) for d in cat]))
    return edge, top


class ShadowPolicy:
    """Feeds each step to `driver` and `shadow` (same inputs), acts with `driver`, tallies per env
    (`model_drives`: the driver is the LDM and the shadow the teacher, else the other way round).

    `shadow` may cover only some envs (it returns None for the others): those steps are not tallied. A shadow
    that raises is switched off (its error kept in `shadow_error`), so the driver's rollouts always finish.
    """

    def __init__(self, driver: Any, shadow: Any, model_drives: bool) -> None:
        self.driver, self.shadow, self.model_drives = driver, shadow, model_drives
        self.keys: list[str] = []
        self.specs: list[tuple[spaces.Space, spaces.Space]] = []
        self.tallies: dict[str, Tally] = {}
        self.shadow_error: str | None = None

    def bind(self, keys: Sequence[str]) -> None:
        """Slot i is env `keys[i]` (passed on to the parts that need it)."""
        self.keys = list(keys)
        for part in (self.driver, self.shadow):
            if hasattr(part, "bind"):
                part.bind(keys)

    def reset(self, env_specs: Sequence[tuple[spaces.Space, spaces.Space]]) -> None:
        """Reset both policies."""
        self.specs = list(env_specs)
        self.driver.reset(env_specs)
        self.shadow.reset(env_specs)

    def act(
        self,
        obs: Sequence[Any],
        prev_action: Sequence[Any] | None,
        prev_reward: Sequence[float],
        prev_terminated: Sequence[bool],
        prev_truncated: Sequence[bool],
    ) -> list[Any]:
        """The driver's actions; the shadow's are compared with them."""
        actions = self.driver.act(obs, prev_action, prev_reward, prev_terminated, prev_truncated)
        if self.shadow_error is not None:
            return actions
        try:
            other = self.shadow.act(obs, prev_action, prev_reward, prev_terminated, prev_truncated)
        except Exception as exc:  # the diagnosis must never cost the evaluation
            self.shadow_error = f"{type(exc).__name__}: {exc}"
            return actions
        for i, o in enumerate(obs):
            if o is None or other[i] is None:
                continue
            space = self.specs[i][1]
            a, b = sp.flatten_action(space, actions[i]), sp.flatten_action(space, other[i])
            t = self.tallies.setdefault(self.keys[i], Tally())
            t.steps += 1
            model, teacher = (a, b) if self.model_drives else (b, a)
            t.agree += actions_agree(space, model, teacher)
            t.driver.append(a)
            t.shadow.append(b)
        return actions


def hint(
    teacher_return: float | None,
    last10: float,
    first10: float,
    agree_teacher: float | None,
    agree_model: float | None,
    model_top: float | None,
    model_edge: float | None,
) -> str:
    """A one-line reading of an env's diagnosis (which part most likely fails)."""
    parts = []
    span = abs(last10 - first10) or abs(last10) or 1.0
    if teacher_return is not None and teacher_return < last10 - 0.25 * span:
        parts.append("teacher: its deterministic policy falls short of its training returns")
    if agree_teacher is not None and agree_teacher < 0.8:
        parts.append("imitation: the model disagrees with the teacher on the teacher's own states")
    elif agree_teacher is not None and agree_model is not None and agree_model < agree_teacher - 0.15:
        parts.append("compounding errors: agreement drops on the states the model itself visits")
    if model_top is not None and model_top >= 0.95:
        parts.append("degenerate actions: one class almost always")
    if model_edge is not None and model_edge >= 0.5:
        parts.append("edge bins: most continuous actions at a bound")
    return "; ".join(parts)


@dataclass
class TeacherRun:
    """The teacher of one env: the anchor run's manifest and its loaded final SB3 policy."""

    manifest: Any
    model: Any


def load_teachers(store: Any, anchor_runs: dict[str, str]) -> tuple[dict[str, TeacherRun], dict[str, str]]:
    """'library/env_id' → its anchor run's teacher, for every env whose run kept its policy; and why the others
    have none (run written before policies were kept, or the policy cannot be loaded)."""
    from ldm_core.autorl.teacher import load_run_policy
    from ldm_core.data.shards import load_manifest

    teachers, missing = {}, {}
    for key, run_id in anchor_runs.items():
        try:
            manifest = load_manifest(store, run_id)
            if manifest.policy_key is None:
                missing[key] = "the anchor run kept no policy (it predates runs/<id>/policy.zip)"
                continue
            teachers[key] = TeacherRun(manifest, load_run_policy(store, manifest))
        except Exception as exc:  # no diagnosis for that env, the evaluation goes on
            missing[key] = f"teacher not loadable: {type(exc).__name__}: {exc}"
    return teachers, missing


def same_protocol(final: Any, rollouts: int, episodes: int, seed: int, max_steps: int | None) -> bool:
    """Whether a run's stored final-policy evaluation is what this protocol would measure: same rollouts,
    episodes and seed, and the same step cap — or it ran uncapped and no episode reached `max_steps` (a cap
    that never bites changes nothing: every episode, and so the env's RNG after it, is the same)."""
    if final is None or (final.rollouts, final.episodes, final.seed) != (rollouts, episodes, seed):
        return False
    if final.max_steps == max_steps:
        return True
    lengths = [n for ro in final.lengths for n in ro]
    return final.max_steps is None and max_steps is not None and bool(lengths) and max(lengths) <= max_steps


def load_traces(store: Any, teachers: dict[str, TeacherRun], rollouts: int, *protocol: Any) -> dict[str, list]:
    """'library/env_id' → the recorded steps of its teacher's final-policy evaluation (one `SlotTrace` per
    rollout), for the envs whose stored evaluation is this protocol's (`same_protocol`) and kept its trace."""
    from ldm_core.evaluate.trace import from_bytes

    out = {}
    for key, t in teachers.items():
        final = t.manifest.final_policy
        if not same_protocol(final, rollouts, *protocol) or final.trace_key is None:
            continue
        try:
            traces = from_bytes(store.get_bytes(final.trace_key))
        except Exception:  # an unreadable trace: the teacher is re-run instead
            continue
        if [tr.rollout for tr in traces] == list(range(rollouts)):
            out[key] = traces
    return out


def evaluate_with_teachers(
    policy: Any,
    envs: Sequence[tuple[str, str]],
    teachers: dict[str, TeacherRun],
    rollouts: int,
    episodes: int,
    seed: int,
    max_steps: int | None,
    traces: dict[str, list] | None = None,
    **rollout_kw: Any,
) -> tuple[list[Any], dict[str, Any]]:
    """The evaluation's LDM rollouts (teacher shadowing) and the teacher-driven pass → (the LDM's `EnvReturns`,
    'library/env_id' → `Diagnosis` for the envs with a teacher).

    The teacher-driven pass replays `traces` (`load_traces`: the teacher's stored steps under this protocol)
    where an env has one, and runs the teacher through the env for the others."""
    from ldm_core.autorl.teacher import TeacherPolicy, run_learner_wrappers
    from ldm_core.evaluate.result import Diagnosis
    from ldm_core.evaluate.rollout import run_rollouts
    from ldm_core.evaluate.trace import replay

    traces = traces or {}
    models = {k: t.model for k, t in teachers.items()}
    wrappers = {k: run_learner_wrappers(t.manifest) for k, t in teachers.items()}
    with_teacher = [e for e in envs if f"{e[0]}/{e[1]}" in teachers]
    replayed = [e for e in with_teacher if f"{e[0]}/{e[1]}" in traces]
    rerun = [e for e in with_teacher if e not in replayed]
    slots = [tr for lib, env in replayed for tr in traces[f"{lib}/{env}"]]
    specs = [_spaces(teachers[tr.key].manifest) for tr in slots]
    # the replay needs no env and nothing of the model's rollouts: it runs in a thread beside them, on a
    # deployment state of its own over the same weights (`Policy.fork`), and gives the same numbers
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="teacher-replay") as background:
        replaying = (
            background.submit(
                replay, lambda driver: ShadowPolicy(driver, policy.fork(), model_drives=False), slots, specs
            )
            if slots
            else None
        )
        model_pass = ShadowPolicy(policy, TeacherPolicy(models, wrappers), model_drives=True)
        returns = run_rollouts(
            model_pass, envs, rollouts, episodes, seed, max_steps, on_slots=model_pass.bind, **rollout_kw
        )
        teacher_pass = ShadowPolicy(TeacherPolicy(models, wrappers), policy, model_drives=False)
        teacher_returns = (
            {
                f"{r.library}/{r.env_id}": r
                for r in run_rollouts(
                    teacher_pass, rerun, rollouts, episodes, seed, max_steps, on_slots=teacher_pass.bind, **rollout_kw
                )
            }
            if rerun
            else {}
        )
        replayed_pass = replaying.result() if replaying is not None else None
    tallies = dict(teacher_pass.tallies)
    if replayed_pass is not None:
        tallies.update(replayed_pass.tallies)
        on_episode = rollout_kw.get("on_episode")
        for lib, env in replayed:  # the progress bar counts the replayed episodes too
            final = teachers[f"{lib}/{env}"].manifest.final_policy
            for r, ro in enumerate(final.returns):
                for e, ret in enumerate(ro):
                    if on_episode is not None:
                        on_episode(f"{lib}/{env}", r, e + 1, ret)
    out = {}
    for key, t in teachers.items():
        if key not in teacher_returns and key not in traces:
            continue
        m, tr = t.manifest, teacher_returns.get(key)
        mine, theirs = model_pass.tallies.get(key, Tally()), tallies.get(key, Tally())
        space = _action_space(m)
        if same_protocol(m.final_policy, rollouts, episodes, seed, max_steps):
            t_return, source, t_returns = m.final_policy.mean, "run manifest", m.final_policy.returns
        elif tr is not None and tr.error is None and any(tr.returns):
            flat = [x for ro in tr.returns for x in ro]
            t_return, source, t_returns = float(np.mean(flat)), "re-run under this protocol", tr.returns
        else:
            t_return, source, t_returns = None, f"teacher rollouts failed: {tr and tr.error}", []
        m_edge, m_top = action_shape_stats(space, mine.driver)
        t_edge, t_top = action_shape_stats(space, theirs.driver)
        d = Diagnosis(
            teacher_return=t_return,
            teacher_source=source,
            teacher_returns=t_returns,
            agreement_teacher_states=theirs.agreement,
            agreement_model_states=mine.agreement,
            steps_teacher_states=theirs.steps,
            steps_model_states=mine.steps,
            model_edge_fraction=m_edge,
            model_top_class_fraction=m_top,
            teacher_edge_fraction=t_edge,
            teacher_top_class_fraction=t_top,
        )
        d.hint = hint(
            t_return,
            m.stats.last10_mean,
            m.stats.first10_mean,
            d.agreement_teacher_states,
            d.agreement_model_states,
            m_top,
            m_edge,
        )
        out[key] = d
    return returns, out


def _action_space(manifest: Any) -> spaces.Space:
    from ldm_core.envs.wire import space_from_json

    return space_from_json(manifest.action_space)


def _spaces(manifest: Any) -> tuple[spaces.Space, spaces.Space]:
    from ldm_core.envs.wire import space_from_json

    return space_from_json(manifest.observation_space), _action_space(manifest)
