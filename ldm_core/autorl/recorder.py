"""Record every transition of every sub-env of an SB3 VecEnv, cheaply, as SB3 trains on it.

`TransitionRecorder` wraps the VecEnv the algorithm trains on (below the library's learner wrappers, if it
declares any: `ldm_core.autorl.learner`). Per vector step it copies into
preallocated chunk buffers (one chunk = `chunk_steps` vector steps):

* the observation *before* the step, raw as SB3 sees it (so the final policy can relabel it exactly; for
  images this is the original resolution — the 64x64x3 resize happens when streams are produced);
* the behaviour action: the array the algorithm passed to `step_async`, i.e. what the env really received —
  after SB3's clipping (on-policy) or unscaling (off-policy) of Box actions, so it is always in env units;
* reward, terminated, truncated (SB3's `dones` split by `infos[i]["TimeLimit.truncated"]`) and the 0-based
  episode index of the sub-env.

Autoreset: after a done, SB3 VecEnvs return the *reset* observation of that sub-env (the terminal one is in
`infos[i]["terminal_observation"]`), so the observation recorded before the next step is the reset
observation — never the terminal one. An explicit `reset()` in mid-episode (e.g. ARS's evaluations) cuts the
running episodes: their last recorded transition is marked truncated, the episode index advances, and the
cut episode's return is not listed (only completed episodes have returns).

Full chunks are kept in memory until `spill_bytes` are held, then written to a temporary directory as
`.npy` files (never pickled) and read back by `streams()`.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.util import dict_to_obs, obs_space_info

from ldm_core.autorl.learner import LearnerView
from ldm_core.data.shards import StreamArrays
from ldm_core.envs.spaces import ObservationMismatch, action_layout, flatten_action, flatten_obs, obs_layout
from ldm_core.transition import IMAGE_SHAPE

DEFAULT_CHUNK_STEPS = 1024
DEFAULT_SPILL_BYTES = 1 << 30

Reference = Callable[[Any], np.ndarray]


@dataclass
class _Chunk:
    obs: dict[Any, np.ndarray]
    action: np.ndarray
    reward: np.ndarray
    done: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        named = {f"obs_{i}": v for i, v in enumerate(self.obs.values())}
        return {
            **named,
            "action": self.action,
            "reward": self.reward,
            "done": self.done,
            "truncated": self.truncated,
            "episode": self.episode,
        }

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays().values())


def _is_flat_box(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and not obs_layout(space).image


def flatten_obs_batch(space: spaces.Space, batch: Any, m: int) -> tuple[np.ndarray, np.ndarray | None]:
    """A batch of m raw SB3 observations → ((m, obs_dims) float32, (m, 64, 64, 3) uint8 | None)."""
    if _is_flat_box(space):
        return np.asarray(batch, dtype=np.float32).reshape(m, -1), None
    layout = obs_layout(space)
    vec = np.empty((m, layout.dims), np.float32)
    image = np.empty((m, *IMAGE_SHAPE), np.uint8) if layout.image else None
    for j in range(m):
        row = {k: v[j] for k, v in batch.items()} if isinstance(batch, dict) else batch[j]
        v, img = flatten_obs(space, row)
        vec[j] = v
        if image is not None and img is not None:  # both or neither: the layout has an image
            image[j] = img
    return vec, image


def flatten_action_batch(space: spaces.Space, batch: np.ndarray, m: int) -> np.ndarray:
    """A batch of m SB3 actions → (m, act_dims) float32."""
    if isinstance(space, spaces.Box):
        return np.asarray(batch, dtype=np.float32).reshape(m, -1)
    out = np.empty((m, action_layout(space).dims), np.float32)
    for j in range(m):
        out[j] = flatten_action(space, batch[j])
    return out


class TransitionRecorder(VecEnvWrapper):
    """VecEnv wrapper recording every transition (see the module docstring); `keep=False` keeps returns only."""

    def __init__(
        self,
        venv: VecEnv,
        *,
        keep: bool = True,
        chunk_steps: int = DEFAULT_CHUNK_STEPS,
        spill_bytes: int = DEFAULT_SPILL_BYTES,
        learner_wrappers: Sequence[Any] = (),
        name: str = "env",
    ) -> None:
        super().__init__(venv)
        self.name = name  # `library/env_id`, for errors
        # the learner's view, for relabelling (the live one is `LearnerVecEnv` above this recorder)
        self.learner_view = (
            LearnerView(learner_wrappers, venv.observation_space, venv.num_envs) if learner_wrappers else None
        )
        self.keep = keep
        self.chunk_steps = chunk_steps
        self.spill_bytes = spill_bytes
        self._keys, self._obs_shapes, self._obs_dtypes = obs_space_info(venv.observation_space)
        act = venv.action_space
        self._act_shape = () if isinstance(act, spaces.Discrete) else cast(tuple[int, ...], act.shape)
        self._act_dtype = np.int64 if isinstance(act, spaces.Discrete) else act.dtype
        n = self.num_envs
        self._episode = np.zeros(n, np.int32)
        self._ep_return = np.zeros(n, np.float64)
        self._last_dones = np.ones(n, bool)  # "no episode running" until the first step after a reset
        self._single = self._keys == [None]
        self.episode_returns: list[float] = []
        self.episode_envs: list[int] = []
        self._sealed: list[_Chunk | Path] = []
        self._held_bytes = 0
        self._spill_dir: Path | None = None
        self._cuts: list[tuple[int, int]] = []
        self._resets: list[int] = []  # vector steps that followed a reset() (a learner view restarts there)
        self._chunk = self._new_chunk() if keep else None
        self._row = 0
        self._steps = 0
        self._actions: np.ndarray | None = None

    # --- VecEnv interface -------------------------------------------------------------------------------
    def reset(self) -> Any:
        """Reset every sub-env; episodes cut short are marked truncated at their last transition."""
        obs = self.venv.reset()
        self._check_obs(obs, "reset")
        for i in np.flatnonzero(~self._last_dones):
            if self.keep:
                self._cuts.append((self._steps - 1, int(i)))
            self._episode[i] += 1
        self._ep_return[:] = 0.0
        self._last_dones = np.ones(self.num_envs, bool)
        if self.keep:
            self._resets.append(self._steps)
            self._store_obs(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the behaviour action (what the env receives) and forward it."""
        self._actions = actions
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        """Step, record the transition of every sub-env, forward the result unchanged."""
        # the hot path: a handful of numpy row copies per vector step, Python work only for finished episodes
        obs, rewards, dones, infos = self.venv.step_wait()
        self._check_obs(obs, "step")
        self._steps += 1
        self._ep_return += rewards
        keep = self.keep
        c, r = self._chunk, self._row
        if keep:
            assert c is not None  # a chunk is open whenever `keep`
            try:
                c.action[r] = self._actions
            except ValueError:  # e.g. Discrete actions given as (n, 1)
                c.action[r] = np.asarray(self._actions).reshape(c.action.shape[1:])
            c.reward[r] = rewards
            c.done[r] = dones
            c.episode[r] = self._episode
        if dones.any():
            for i in np.flatnonzero(dones):
                if keep and c is not None and infos[i].get("TimeLimit.truncated", False):
                    c.truncated[r, i] = True
                self.episode_returns.append(float(self._ep_return[i]))
                self.episode_envs.append(int(i))
                self._ep_return[i] = 0.0
                self._episode[i] += 1
        self._last_dones = dones
        if keep:
            self._row += 1
            if self._row == self.chunk_steps:
                self._seal()
            self._store_obs(obs)
        return obs, rewards, dones, infos

    def close(self) -> None:
        """Close the env and drop spilled chunks."""
        self.discard()
        self.venv.close()

    # --- recorded data -----------------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Vector steps taken through the recorder."""
        return self._steps

    @property
    def transitions(self) -> int:
        """Transitions recorded (vector steps × sub-envs)."""
        return self.steps * self.num_envs

    def streams(self, reference: Reference | None = None, view_rows: int = 128) -> Iterator[tuple[int, StreamArrays]]:
        """Yield (sub-env index, next transitions of its stream) chunk by chunk, in order.

        `reference(obs_batch) -> actions` (see `ldm_core.autorl.relabel`) is called on each chunk's raw
        observations to fill `ref_action`; without it `ref_action` is a copy of the behaviour action. With
        learner wrappers (`learner_view`, `ldm_core.autorl.learner`) the reference is queried on the learner's
        view instead, rebuilt from the recorded observations `view_rows` vector steps at a time.
        """
        if not self.keep:
            raise RuntimeError("this recorder was created with keep=False and holds no transitions")
        view = self.learner_view
        if view is not None:
            view.restart()
        resets, prev_done = set(self._resets), None
        n = self.num_envs
        obs_space, act_space = self.venv.observation_space, self.venv.action_space
        for ci, chunk in enumerate(self._chunks()):
            rows = self._row if ci == len(self._sealed) else self.chunk_steps
            if rows == 0:
                continue
            m = rows * n
            raw = {k: v[:rows].reshape(m, *v.shape[2:]) for k, v in chunk.obs.items()}
            raw_obs = dict_to_obs(obs_space, raw)
            vec, image = flatten_obs_batch(obs_space, raw_obs, m)
            actions = chunk.action[:rows].reshape(m, *self._act_shape)
            act = flatten_action_batch(act_space, actions, m)
            if reference is None:
                ref = act
            elif view is None:
                ref = flatten_action_batch(act_space, reference(raw_obs), m)
            else:
                ref, prev_done = self._reference_on_view(reference, view, chunk, ci, rows, resets, prev_done, view_rows)
            truncated = chunk.truncated[:rows].copy()
            terminated = chunk.done[:rows] & ~truncated
            for step, i in self._cuts:
                if ci * self.chunk_steps <= step < ci * self.chunk_steps + rows:
                    truncated[step - ci * self.chunk_steps, i] = True
            shape2 = (rows, n)
            vec, act, ref = (a.reshape(*shape2, -1) for a in (vec, act, ref))
            image = None if image is None else image.reshape(*shape2, *IMAGE_SHAPE)
            for i in range(n):
                yield (
                    i,
                    StreamArrays(
                        obs=vec[:, i],
                        action=act[:, i],
                        ref_action=ref[:, i],
                        reward=chunk.reward[:rows, i],
                        terminated=terminated[:, i],
                        truncated=truncated[:, i],
                        episode=chunk.episode[:rows, i],
                        image=None if image is None else image[:, i],
                    ),
                )

    def _reference_on_view(
        self,
        reference: Reference,
        view: LearnerView,
        chunk: _Chunk,
        ci: int,
        rows: int,
        resets: set[int],
        prev_done: np.ndarray | None,
        block: int,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Reference actions (rows·n, act_dims) of a chunk queried on the learner view, replayed step by step."""
        if not self._single:
            raise ValueError("learner wrappers apply to a single image observation, not to Dict/Tuple ones")
        obs, act_space, out = chunk.obs[None], self.venv.action_space, []
        for s in range(0, rows, block):
            views = []
            for r in range(s, min(s + block, rows)):
                step = ci * self.chunk_steps + r
                views.append(view.replay_step(obs[r], None if step in resets or prev_done is None else prev_done))
                prev_done = chunk.done[r]
            batch = np.concatenate(views)
            out.append(flatten_action_batch(act_space, reference(batch), len(batch)))
        return np.concatenate(out), prev_done

    def discard(self) -> None:
        """Drop every recorded chunk (and the spill directory)."""
        self._sealed.clear()
        if self._spill_dir is not None:
            shutil.rmtree(self._spill_dir, ignore_errors=True)
            self._spill_dir = None

    # --- internals ----------------------------------------------------------------------------------------
    def _new_chunk(self) -> _Chunk:
        c, n = self.chunk_steps, self.num_envs
        return _Chunk(
            obs={k: np.empty((c, n, *self._obs_shapes[k]), self._obs_dtypes[k]) for k in self._keys},
            action=np.empty((c, n, *self._act_shape), self._act_dtype),
            reward=np.empty((c, n), np.float32),
            done=np.empty((c, n), bool),
            truncated=np.zeros((c, n), bool),  # set only where an episode hits its time limit
            episode=np.empty((c, n), np.int32),
        )

    def _check_obs(self, obs: Any, where: str) -> None:
        """Raise ObservationMismatch naming the env and the key when a batch of observations has not the declared
        shapes (the store, or the learner's buffer, would fail with a bare numpy broadcast error naming nothing)."""
        arrays: dict[Any, Any] = {None: obs} if self._single else obs if isinstance(obs, dict) else dict(enumerate(obs))
        for k in self._keys:
            got = np.shape(arrays[k]) if k in arrays else ()
            expected = (self.num_envs, *self._obs_shapes[k])
            if got != expected:
                key = "" if k is None else f" key {k!r}:"
                raise ObservationMismatch(
                    f"env {self.name}: {where} returned observations its declared observation space does not hold:"
                    f"{key} shape {got} for {self.num_envs} sub-env(s), expected {expected}"
                )

    def _store_obs(self, obs: Any) -> None:
        chunk = self._chunk
        assert chunk is not None  # only called when `keep`
        if self._single:
            chunk.obs[None][self._row] = obs
            return
        arrays = obs if isinstance(obs, dict) else dict(enumerate(obs))  # Dict or Tuple observations
        for k in self._keys:
            chunk.obs[k][self._row] = arrays[k]

    def _seal(self) -> None:
        chunk = self._chunk
        assert chunk is not None  # only called when `keep`
        if self._held_bytes + chunk.nbytes > self.spill_bytes:
            if self._spill_dir is None:
                self._spill_dir = Path(tempfile.mkdtemp(prefix="ldm-recorder-"))
            path = self._spill_dir / f"chunk-{len(self._sealed)}"
            path.mkdir()
            for name, arr in chunk.arrays().items():
                np.save(path / f"{name}.npy", arr, allow_pickle=False)
            self._sealed.append(path)
        else:
            self._held_bytes += chunk.nbytes
            self._sealed.append(chunk)
        self._chunk = self._new_chunk()
        self._row = 0

    def _load(self, path: Path) -> _Chunk:
        get = lambda name: np.load(path / f"{name}.npy", allow_pickle=False)
        return _Chunk(
            obs={k: get(f"obs_{i}") for i, k in enumerate(self._keys)},
            action=get("action"),
            reward=get("reward"),
            done=get("done"),
            truncated=get("truncated"),
            episode=get("episode"),
        )

    def _chunks(self) -> Iterator[_Chunk]:
        for item in self._sealed:
            yield self._load(item) if isinstance(item, Path) else item
        assert self._chunk is not None  # only called when `keep`
        yield self._chunk
