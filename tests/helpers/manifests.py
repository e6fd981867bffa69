"""Run manifests for tests of curation, the teacher and the dataset CLI: what a test does not name is a placeholder
(library "lib", env "E", candidate C8, empty spaces, no streams)."""

from __future__ import annotations

from typing import Any

from ldm_core.data.schema import RunManifest, RunStats


def run_manifest(run_id: str, stats: RunStats, **fields: Any) -> RunManifest:
    """A `RunManifest` of `run_id` with `stats`; `fields` set any other of its fields."""
    base: dict[str, Any] = {
        "library": "lib",
        "env_id": "E",
        "candidate": "C8",
        "seed": 0,
        "budget": 100,
        "num_envs": 1,
        "observation_space": {},
        "action_space": {},
        "obs_layout": {"sizes": [0]},
        "action_layout": {"sizes": [2]},
        "transitions": 100,
        "streams": [],
        "episode_returns_key": "x",
        "created": "now",
    }
    return RunManifest(run_id=run_id, stats=stats, **{**base, **fields})
