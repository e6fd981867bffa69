"""Small datasets for tests, benches and demos, in the real shard format.

`write_rollout_dataset` steps real Gymnasium envs under a fixed, seeded reference policy (a random linear map of
the flattened observation, mostly followed by the behaviour with some ε-random actions) and writes every stream
through `ldm_core.data.shards.write_stream`, the run manifests and a dataset manifest: what curation writes,
at a size a test can afford. The reference action is a deterministic function of the observation, so a model can
learn it. `write_synthetic_dataset` writes schema-valid random streams of a given size fast (loader benches).
"""

from __future__ import annotations

from datetime import UTC, datetime

import gymnasium as gym
import numpy as np

from ldm_core.data.schema import FORMAT_VERSION, DatasetManifest, DatasetRun, RunManifest, RunStats, StreamInfo
from ldm_core.data.shards import StreamArrays, manifest_key, write_stream
from ldm_core.envs.spaces import action_layout, flatten_action, flatten_obs, obs_layout, unflatten_action
from ldm_core.envs.wire import space_to_json
from ldm_core.layout import dataset_key, run_returns_key
from ldm_core.storage import Store
from ldm_core.transition import IMAGE_SHAPE, Layout

DEFAULT_ENVS = ("CartPole-v1", "Pendulum-v1", "FrozenLake-v1")


def _now() -> str:
    return datetime.now(UTC).isoformat()


class LinearReference:
    """A deterministic reference policy: a seeded random linear map from the flattened obs to the action dims."""

    def __init__(self, obs: Layout, act: Layout, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.act = act
        self.obs_sizes = np.array(obs.sizes)
        width = int(sum(s if s > 0 else 1 for s in obs.sizes))
        self.weights = [rng.normal(size=(max(s, 1), width)) for s in act.sizes]

    def _features(self, vec: np.ndarray) -> np.ndarray:
        parts = [np.eye(s)[int(v)] if s > 0 else np.array([np.tanh(v)]) for s, v in zip(self.obs_sizes, vec)]
        return np.concatenate(parts) if parts else np.zeros(0)

    def __call__(self, vec: np.ndarray) -> np.ndarray:
        """The reference action (flattened) for a flattened observation."""
        x = self._features(vec)
        out = []
        for s, w, lo, hi in zip(self.act.sizes, self.weights, self.act.low, self.act.high):
            y = w @ x
            out.append(float(np.argmax(y)) if s > 0 else lo + (hi - lo) * (np.tanh(y[0]) + 1) / 2)
        return np.asarray(out, np.float32)


def _record(env: gym.Env, policy: LinearReference, steps: int, seed: int, epsilon: float) -> StreamArrays:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    cols: dict[str, list] = {k: [] for k in ("obs", "image", "action", "ref", "rew", "term", "trunc", "ep")}
    episode = 0
    for _ in range(steps):
        vec, img = flatten_obs(env.observation_space, obs)
        ref = policy(vec)
        behaviour = flatten_action(env.action_space, env.action_space.sample()) if rng.random() < epsilon else ref
        obs, reward, term, trunc, _ = env.step(unflatten_action(env.action_space, behaviour))
        for k, v in (
            ("obs", vec),
            ("image", img),
            ("action", behaviour),
            ("ref", ref),
            ("rew", reward),
            ("term", term),
            ("trunc", trunc),
            ("ep", episode),
        ):
            cols[k].append(v)
        if term or trunc:
            episode += 1
            obs, _ = env.reset()
    return StreamArrays(
        obs=np.asarray(cols["obs"], np.float32).reshape(steps, -1),
        image=np.asarray(cols["image"], np.uint8) if cols["image"][0] is not None else None,
        action=np.asarray(cols["action"], np.float32),
        ref_action=np.asarray(cols["ref"], np.float32),
        reward=np.asarray(cols["rew"], np.float32),
        terminated=np.asarray(cols["term"], bool),
        truncated=np.asarray(cols["trunc"], bool),
        episode=np.asarray(cols["ep"], np.int32),
    )


def run_manifest(
    run_id: str,
    env_id: str,
    library: str,
    obs: Layout,
    act: Layout,
    streams: list[StreamInfo],
    seed: int,
    obs_space: dict,
    act_space: dict,
    candidate: str = "linear-reference",
    format_version: int = FORMAT_VERSION,
) -> RunManifest:
    """The manifest of a sample or bench run of `streams` (no curation: first/last-10% means 0 and 1)."""
    total = sum(s.transitions for s in streams)
    return RunManifest(
        run_id=run_id,
        library=library,
        env_id=env_id,
        candidate=candidate,
        format_version=format_version,
        seed=seed,
        budget=total,
        num_envs=len(streams),
        observation_space=obs_space,
        action_space=act_space,
        obs_layout=obs.to_json(),
        action_layout=act.to_json(),
        transitions=total,
        streams=streams,
        stats=RunStats(episodes=sum(s.episodes for s in streams), first10_mean=0.0, last10_mean=1.0),
        episode_returns_key=run_returns_key(run_id),
        created=_now(),
    )


def write_dataset_manifest(store: Store, name: str, manifests: list[RunManifest]) -> str:
    """A dataset manifest `name` that includes every one of `manifests` (sample and bench data: no curation);
    returns its URI."""
    runs = [DatasetRun.of(m) for m in manifests]
    key = dataset_key(name)
    store.put_json(key, DatasetManifest(name=name, store=store.uri, runs=runs, created=_now()).model_dump())
    return store.url(key)


def write_rollout_dataset(
    store: Store,
    *,
    envs: tuple[str, ...] = DEFAULT_ENVS,
    streams: int = 2,
    steps: int = 400,
    seed: int = 0,
    epsilon: float = 0.1,
    rows_per_shard: int = 128,
    name: str = "rollouts",
) -> str:
    """Record `streams` streams of `steps` transitions per env and write a dataset; returns the manifest URI."""
    manifests = []
    for e, env_id in enumerate(envs):
        env = gym.make(env_id)
        obs_l, act_l = obs_layout(env.observation_space), action_layout(env.action_space)
        policy = LinearReference(obs_l, act_l, seed + e)
        run_id = f"{env_id.lower().replace('-', '_')}-s{seed}"
        infos = []
        for k in range(streams):
            arrays = _record(env, policy, steps, seed * 1000 + e * 100 + k, epsilon)
            infos.append(write_stream(store, run_id, k, arrays, obs_l.dims, act_l.dims, rows_per_shard=rows_per_shard))
        env.close()
        m = run_manifest(
            run_id,
            env_id,
            "gymnasium",
            obs_l,
            act_l,
            infos,
            seed,
            space_to_json(env.observation_space),
            space_to_json(env.action_space),
        )
        store.put_json(manifest_key(run_id), m.model_dump())
        manifests.append(m)
    return write_dataset_manifest(store, name, manifests)


def synthetic_stream(rng: np.random.Generator, rows: int, obs_dims: int, act_dims: int, image: bool) -> StreamArrays:
    """`rows` schema-valid random steps: continuous obs and actions, episodes of 1000 steps."""
    t = np.arange(rows)
    return StreamArrays(
        obs=rng.standard_normal((rows, obs_dims), np.float32),
        image=rng.integers(0, 256, (rows, *IMAGE_SHAPE), np.uint8) if image else None,
        action=rng.uniform(-1, 1, (rows, act_dims)).astype(np.float32),
        ref_action=rng.uniform(-1, 1, (rows, act_dims)).astype(np.float32),
        reward=rng.standard_normal(rows, np.float32),
        terminated=(t % 1000) == 999,
        truncated=np.zeros(rows, bool),
        episode=(t // 1000).astype(np.int32),
    )


def write_synthetic_dataset(
    store: Store,
    *,
    runs: int = 4,
    streams: int = 2,
    steps: int = 100_000,
    obs_dims: int = 17,
    act_dims: int = 6,
    image: bool = False,
    seed: int = 0,
    name: str = "synthetic",
) -> str:
    """Schema-valid random streams (continuous obs and actions, episodes of 1000 steps); returns the manifest URI."""
    rng = np.random.default_rng(seed)
    obs_l = Layout(sizes=[0] * obs_dims, low=[-10.0] * obs_dims, high=[10.0] * obs_dims, image=image)
    act_l = Layout(sizes=[0] * act_dims, low=[-1.0] * act_dims, high=[1.0] * act_dims)
    manifests = []
    for r in range(runs):
        run_id = f"synthetic-{r}"
        infos = []
        for k in range(streams):
            arrays = synthetic_stream(rng, steps, obs_dims, act_dims, image)
            infos.append(write_stream(store, run_id, k, arrays, obs_dims, act_dims))
        m = run_manifest(run_id, f"Synthetic{r}-v0", "synthetic", obs_l, act_l, infos, seed, {}, {})
        store.put_json(manifest_key(run_id), m.model_dump())
        manifests.append(m)
    return write_dataset_manifest(store, name, manifests)
