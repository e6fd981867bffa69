"""Probe a library: enumerate its envs through its own server, check what `reset` and a few steps of each return
against its spaces and run Gymnasium's `check_env` on it through the remote client, record spaces, modality and
model layouts, and write the catalog JSON to storage.

The catalog lives at ``catalogs/<library>.json`` in the library's store (``spec.storage.uri``, a local directory
by default). A library that cannot even start (its venv fails to install, its server dies) gets a catalog with
``error`` set, so the failure is reported and recorded while other libraries carry on.
"""

from __future__ import annotations

import re
import time
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldm_core.envs import wire
from ldm_core.envs.launch import list_request, make_env, open_connection
from ldm_core.envs.libraries import get_library
from ldm_core.envs.spaces import (
    ObservationMismatch,
    UnsupportedSpace,
    action_layout,
    is_image_space,
    leaf_spaces,
    obs_layout,
    obs_mismatch,
)
from ldm_core.errors import PermanentError, TemporaryError, is_permanent
from ldm_core.layout import catalog_key
from ldm_core.specs import EnvLibrary
from ldm_core.storage import Store, open_store

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
PROBE_STEPS = 5  # random steps whose returns are checked against the spaces (beyond check_env's own)


def modality(space: spaces.Space) -> str:
    """One word for a space: image, vector, discrete, multi-discrete, multi-binary, or mixed (Dict/Tuple)."""
    kinds = set()
    for leaf in leaf_spaces(space):
        if is_image_space(leaf):
            kinds.add("image")
        elif isinstance(leaf, spaces.Box):
            kinds.add("vector")
        elif isinstance(leaf, spaces.Discrete):
            kinds.add("discrete")
        elif isinstance(leaf, spaces.MultiDiscrete):
            kinds.add("multi-discrete")
        elif isinstance(leaf, spaces.MultiBinary):
            kinds.add("multi-binary")
    if len(kinds) == 1:
        return kinds.pop()
    return "mixed:" + "+".join(sorted(kinds)) if kinds else "none"


def action_kind(space: spaces.Space) -> str:
    """Kind of an action space: discrete, continuous, multi-discrete, multi-binary or mixed."""
    word = modality(space)
    return "continuous" if word == "vector" else word


def check_one(library: str | EnvLibrary, env_id: str, isolation: str | None = None) -> dict[str, Any]:
    """Check one env through the remote client; returns its catalog record (``ok`` false with ``error``)."""
    lib = get_library(library)
    record: dict[str, Any] = {"id": env_id, "ok": False}
    start = time.perf_counter()
    try:
        env = make_env(lib, env_id, seed=0, isolation=isolation)
    except Exception as exc:
        record["error"] = f"{type(exc).__name__}: {exc}"
        return record
    try:
        problem = returns_mismatch(env)
        if problem:  # check_env only warns about a step's observation (and trips over a NaN naming nothing)
            raise ObservationMismatch(problem)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        record["warnings"] = sorted({_ANSI.sub("", str(w.message)).strip() for w in caught})
        record.update(_describe(env))
        record["ok"] = True
    except Exception as exc:
        record["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        env.close()
        record["seconds"] = round(time.perf_counter() - start, 2)
    return record


def returns_mismatch(env: Any) -> str | None:
    """Why what `reset` and PROBE_STEPS random steps of `env` return does not fit its observation space, or a
    step's reward is not a finite number (`ldm_core.envs.spaces.obs_mismatch` names the offending key); None when
    all fits. Seeded, so a probe is reproducible."""
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    problem = obs_mismatch(env.observation_space, obs, "reset: obs")
    for i in range(1, PROBE_STEPS + 1):
        if problem:
            return problem
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        problem = obs_mismatch(env.observation_space, obs, f"step {i}: obs")
        if not problem and not np.isfinite(np.asarray(reward, dtype=np.float64)).all():
            problem = f"step {i}: reward {reward!r} is not a finite number"
        if not problem and (terminated or truncated):
            obs, _ = env.reset()
            problem = obs_mismatch(env.observation_space, obs, f"reset after step {i}: obs")
    return problem


def time_limit_source(remote_spec: dict[str, Any]) -> str | None:
    """Where an env's episode limit comes from: "env" (registered with a TimeLimit), "library default" (the
    EnvLibrary's `defaultMaxEpisodeSteps`, for an env registered without one), or None (no limit: an episode may
    never end, so a reference run can finish without one episode — give the library a defaultMaxEpisodeSteps)."""
    if remote_spec.get("time_limit_default"):
        return "library default"
    return "env" if remote_spec.get("max_episode_steps") else None


def _describe(env: Any) -> dict[str, Any]:
    out: dict[str, Any] = {
        "observation_space": wire.space_to_json(env.observation_space),
        "action_space": wire.space_to_json(env.action_space),
        "modality": modality(env.observation_space),
        "action_kind": action_kind(env.action_space),
        "max_episode_steps": env.spec.max_episode_steps if env.spec else None,
        "time_limit": time_limit_source(getattr(env, "remote_spec", {}) or {}),
        "usable": True,
    }
    try:
        out["obs_layout"] = obs_layout(env.observation_space).to_json()
        out["action_layout"] = action_layout(env.action_space).to_json()
    except UnsupportedSpace as exc:  # a valid env the model cannot represent: recorded, marked unusable
        out["usable"] = False
        out["unusable_reason"] = str(exc)
    return out


def probe_library(
    library: str | EnvLibrary,
    store_uri: str | None = None,
    max_envs: int | None = None,
    isolation: str | None = None,
    progress: bool = True,
    store: Store | None = None,
) -> dict[str, Any]:
    """Enumerate and check every env of `library`; write and return its catalog.

    The catalog goes to `store` if given, else to the store `store_uri` names, else to the library's own
    `spec.storage` (endpoint and region from there).
    """
    lib = get_library(library)
    name = lib.metadata.name
    catalog: dict[str, Any] = {
        "library": name,
        "spec": lib.spec.model_dump(mode="json"),
        "envs": [],
        "error": None,
        "probed_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    console = Console(stderr=True)
    try:
        conn = open_connection(lib, isolation)
        try:
            catalog["server"] = conn.server_info
            ids = conn.call("list", list_request(lib, max_envs))
        finally:
            conn.close()
    except Exception as exc:  # install failure, server death, bad selection: reported in the catalog
        catalog["error"] = f"{type(exc).__name__}: {exc}"
        catalog["error_permanent"] = is_permanent(exc)  # the same selection fails the same way (ldm_core.errors)
        ids = []
    with Progress(
        TextColumn(f"[bold]probe {name}[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
        disable=not progress or not ids,
    ) as bar:
        task = bar.add_task("", total=len(ids))
        for env_id in ids:
            bar.update(task, description=env_id)
            catalog["envs"].append(check_one(lib, env_id, isolation))
            bar.advance(task)
    catalog["ok"] = sum(r["ok"] for r in catalog["envs"])
    catalog["no_time_limit"] = [r["id"] for r in catalog["envs"] if r["ok"] and r.get("time_limit") is None]
    catalog["failed"] = len(catalog["envs"]) - catalog["ok"]
    if store is None:
        store = open_store(
            store_uri or lib.spec.storage.uri, endpoint=lib.spec.storage.endpoint, region=lib.spec.storage.region
        )
    store.put_json(catalog_key(name), catalog)
    catalog["catalog_url"] = store.url(catalog_key(name))
    return catalog


class ProbeFailed(TemporaryError, RuntimeError):
    """A library did not start (its venv failed to install, its server died): probing again may pass."""


class ProbeRefused(PermanentError, RuntimeError):
    """A library's server refused its env selection for good (an env id it does not register, a malformed one)."""


def raise_for_error(catalog: dict[str, Any]) -> None:
    """Raise the error of a catalog whose library failed (ProbeRefused when probing again fails the same way)."""
    if catalog["error"]:
        name = catalog["library"]
        if catalog.get("error_permanent"):
            raise ProbeRefused(f"library {name} refused its env selection: {catalog['error']}")
        raise ProbeFailed(f"library {name} failed to start: {catalog['error']}")


def summarize(catalog: dict[str, Any]) -> dict[str, Any]:
    """The short form of a catalog (what `apply` and the CLI print)."""
    return {
        "library": catalog["library"],
        "envs": len(catalog["envs"]),
        "ok": catalog["ok"],
        "failed": catalog["failed"],
        "error": catalog["error"],
        "catalog": catalog.get("catalog_url"),
        "failures": {r["id"]: r["error"] for r in catalog["envs"] if not r["ok"]},
        "no_time_limit": catalog.get("no_time_limit", []),
    }
