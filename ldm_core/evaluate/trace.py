"""What an actor saw and did in a protocol run, kept so another policy can be fed the same steps without the env.

A reference run's final-policy evaluation (`ldm_core.autorl.teacher.evaluate_final_policy`) records its teacher
with `Recording`; the trace is stored beside the run (`layout.run_final_trace_key`). The evaluation's
teacher-states pass (`ldm_core.evaluate.diagnosis`) then replays it (`replay`) instead of running the teacher
through the env again: on the same protocol and seeds the teacher takes the very same steps, so the model is fed
exactly what the re-run would feed it, in the same batch order, and nothing about the numbers changes.

Per slot (one rollout) and step: the observation flattened as the LDM reads it (`spaces.flatten_obs`: the
vector and the 64x64x3 image, if any), the previous step's reward and terminated/truncated flags (as
`run_rollouts` passes them), and the action the actor returned (`spaces.flatten_action`). Stored as one `.npz`
(numeric arrays only, read with ``allow_pickle=False``).
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from ldm_core.envs import spaces as sp

if TYPE_CHECKING:
    from gymnasium import spaces

from ldm_core.evaluate.rollout import Actor

A = TypeVar("A", bound=Actor)


@dataclass(frozen=True)
class FlatObs:
    """An observation already flattened by `spaces.flatten_obs` (what `Policy.act` accepts in its place)."""

    vec: np.ndarray
    image: np.ndarray | None


@dataclass
class SlotTrace:
    """The steps of one rollout: inputs the actor was given and the action it returned, one row per step."""

    key: str  # 'library/env_id'
    rollout: int
    vec: list[np.ndarray] = field(default_factory=list)
    image: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    prev_reward: list[float] = field(default_factory=list)
    prev_terminated: list[bool] = field(default_factory=list)
    prev_truncated: list[bool] = field(default_factory=list)

    @property
    def steps(self) -> int:
        """Number of recorded steps."""
        return len(self.action)


class Recording:
    """An `Actor` that acts with `inner` and records every slot's inputs and actions (`traces`, one per slot).

    `bind(keys)` (the rollout's `on_slots` hook) names the slots, and is passed on to `inner`."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.keys: list[str] = []
        self.specs: list[tuple[spaces.Space, spaces.Space]] = []
        self.traces: list[SlotTrace] = []

    def bind(self, keys: Sequence[str]) -> None:
        """Slot i is env `keys[i]`; rollout indices count per env in slot order (as `run_rollouts` makes them)."""
        self.keys = list(keys)
        seen: dict[str, int] = {}
        self.traces = []
        for k in self.keys:
            self.traces.append(SlotTrace(k, seen.get(k, 0)))
            seen[k] = seen.get(k, 0) + 1
        if hasattr(self.inner, "bind"):
            self.inner.bind(keys)

    def reset(self, env_specs: Sequence[tuple[spaces.Space, spaces.Space]]) -> None:
        """Reset `inner`."""
        self.specs = list(env_specs)
        self.inner.reset(env_specs)

    def act(
        self,
        obs: Sequence[Any],
        prev_action: Sequence[Any] | None,
        prev_reward: Sequence[float],
        prev_terminated: Sequence[bool],
        prev_truncated: Sequence[bool],
    ) -> list[Any]:
        """`inner`'s actions; each acting slot's step is recorded."""
        actions = self.inner.act(obs, prev_action, prev_reward, prev_terminated, prev_truncated)
        for i, o in enumerate(obs):
            if o is None:
                continue
            obs_space, act_space = self.specs[i]
            vec, img = sp.flatten_obs(obs_space, o)
            t = self.traces[i]
            t.vec.append(vec)
            if img is not None:
                t.image.append(img)
            t.action.append(sp.flatten_action(act_space, actions[i]))
            t.prev_reward.append(float(prev_reward[i]))
            t.prev_terminated.append(bool(prev_terminated[i]))
            t.prev_truncated.append(bool(prev_truncated[i]))
        return actions


def to_bytes(traces: Sequence[SlotTrace]) -> bytes:
    """The traces as one compressed `.npz` (slot i's arrays named `<field>_<i>`, its env key and rollout in
    `keys` / `rollouts`)."""
    arrays: dict[str, np.ndarray] = {
        "keys": np.asarray([t.key for t in traces], dtype=np.str_),
        "rollouts": np.asarray([t.rollout for t in traces], dtype=np.int64),
    }
    for i, t in enumerate(traces):
        arrays[f"vec_{i}"] = np.stack(t.vec) if t.vec else np.zeros((0, 0), np.float32)
        if t.image:
            arrays[f"image_{i}"] = np.stack(t.image)
        arrays[f"action_{i}"] = np.stack(t.action) if t.action else np.zeros((0, 0), np.float32)
        arrays[f"prev_reward_{i}"] = np.asarray(t.prev_reward, dtype=np.float64)
        arrays[f"prev_terminated_{i}"] = np.asarray(t.prev_terminated, dtype=np.bool_)
        arrays[f"prev_truncated_{i}"] = np.asarray(t.prev_truncated, dtype=np.bool_)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def from_bytes(blob: bytes) -> list[SlotTrace]:
    """Inverse of `to_bytes` (never unpickles)."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        out = []
        for i, (key, rollout) in enumerate(zip(z["keys"].tolist(), z["rollouts"].tolist())):
            out.append(
                SlotTrace(
                    str(key),
                    int(rollout),
                    vec=list(z[f"vec_{i}"]),
                    image=list(z[f"image_{i}"]) if f"image_{i}" in z else [],
                    action=list(z[f"action_{i}"]),
                    prev_reward=z[f"prev_reward_{i}"].tolist(),
                    prev_terminated=z[f"prev_terminated_{i}"].tolist(),
                    prev_truncated=z[f"prev_truncated_{i}"].tolist(),
                )
            )
    return out


class _Recorded:
    """The driver of a replay: slot i returns its trace's action of the current step."""

    def __init__(self, traces: Sequence[SlotTrace], specs: Sequence[tuple[spaces.Space, spaces.Space]]) -> None:
        self.traces, self.specs, self.t = list(traces), list(specs), 0

    def reset(self, env_specs: Sequence[tuple[spaces.Space, spaces.Space]]) -> None:
        """Nothing to reset (the step index is advanced by `replay`)."""

    def act(self, obs: Sequence[Any], *_: Any) -> list[Any]:
        """The recorded actions of step `t` (None where the slot has no observation)."""
        return [
            None if o is None else sp.unflatten_action(self.specs[i][1], self.traces[i].action[self.t])
            for i, o in enumerate(obs)
        ]


def replay(
    make_actor: Callable[[Any], A], traces: Sequence[SlotTrace], specs: Sequence[tuple[spaces.Space, spaces.Space]]
) -> A:
    """Feed the recorded steps of `traces` (slot i on spaces `specs[i]`) to the actor `make_actor(driver)` builds
    around the recorded driver (e.g. a `ShadowPolicy` with the LDM as its shadow), tick by tick as `run_rollouts`
    would: a slot with no step left passes None. Returns that actor (its tallies)."""
    driver = _Recorded(traces, specs)
    actor = make_actor(driver)
    if hasattr(actor, "bind"):
        actor.bind([t.key for t in traces])
    actor.reset(list(specs))
    for t in range(max((tr.steps for tr in traces), default=0)):
        driver.t = t
        live = [t < tr.steps for tr in traces]
        obs = [FlatObs(tr.vec[t], tr.image[t] if tr.image else None) if ok else None for tr, ok in zip(traces, live)]
        prev_action = [
            sp.unflatten_action(specs[i][1], tr.action[t - 1]) if ok and t > 0 else None
            for i, (tr, ok) in enumerate(zip(traces, live))
        ]
        actor.act(
            obs,
            prev_action,
            [tr.prev_reward[t] if ok else 0.0 for tr, ok in zip(traces, live)],
            [tr.prev_terminated[t] if ok else False for tr, ok in zip(traces, live)],
            [tr.prev_truncated[t] if ok else False for tr, ok in zip(traces, live)],
        )
    return actor
