"""Export a curated dataset as Minari datasets (Farama's offline-RL format), one per included run.

What each Minari dataset holds (see docs/dataset-format.md, "Export to Minari"):

* observations: the dataset's own representation of an observation — the flattened vector (`obs`, float32)
  and, for image envs, the 64x64x3 uint8 frame; a `Box` when there is no image, else a `Dict` with keys
  `obs` and `image`. The shards store the observation *before* each step, so the observation after an
  episode's last step is not recorded; Minari wants one more observation than steps, and the export repeats
  the last recorded one there (`infos["final_observation_repeated"]` is True on that entry).
* actions: the behaviour actions in the env's own action space (unflattened);
  `infos["ref_action"]`: the reference action (the final policy's relabel), flattened as in the shards.
* rewards, terminations, truncations as recorded; the episode still running when the run's budget ended is
  exported with `truncations[-1] = True`.
* the env: its Gymnasium spec when the env id is registered in this process, else the id in the description.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from gymnasium import spaces

from ldm_core.data.schema import DatasetManifest, RunManifest
from ldm_core.data.shards import StreamArrays, read_stream, stream_schema, to_arrays
from ldm_core.envs.spaces import unflatten_action
from ldm_core.storage import Store
from ldm_core.transition import IMAGE_SHAPE


@dataclass
class ExportedRun:
    """One Minari dataset written by the export."""

    run_id: str
    dataset_id: str
    episodes: int
    steps: int
    path: Path


def minari_dataset_id(dataset: str, run: RunManifest) -> str:
    """The Minari id of a run's export: `ldm/<dataset>/<run id>-v0` (namespace/name-version)."""
    return f"ldm/{dataset}/{run.run_id}-v0"


def observation_space(run: RunManifest) -> spaces.Space:
    """The space of the exported observations (flattened vector, plus the frame for image envs)."""
    vector = spaces.Box(-np.inf, np.inf, (len(run.obs_layout["sizes"]),), np.float32)
    if not run.obs_layout.get("image"):
        return vector
    return spaces.Dict({"obs": vector, "image": spaces.Box(0, 255, IMAGE_SHAPE, np.uint8)})


def _episode_bounds(arrays: StreamArrays) -> Iterator[tuple[int, int]]:
    """(start, stop) row ranges of the episodes of a stream, in order."""
    if len(arrays) == 0:
        return
    cuts = np.flatnonzero(np.diff(arrays.episode)) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [len(arrays)]])
    yield from zip(starts.tolist(), stops.tolist())


def _observations(arrays: StreamArrays, start: int, stop: int) -> np.ndarray | dict[str, np.ndarray]:
    """Observations of rows start..stop-1, with the last one repeated as the final observation."""
    rows = np.r_[start:stop, stop - 1]
    if arrays.image is None:
        return arrays.obs[rows]
    return {"obs": arrays.obs[rows], "image": arrays.image[rows]}


def run_episodes(store: Store, run: RunManifest, action_space: spaces.Space) -> list:
    """The episodes of every stream of a run as Minari `EpisodeBuffer`s."""
    from minari.data_collector import EpisodeBuffer

    episodes: list[EpisodeBuffer] = []
    schema = stream_schema(run)
    for stream in run.streams:
        arrays = to_arrays(read_stream(store, stream, schema))
        for start, stop in _episode_bounds(arrays):
            truncated = arrays.truncated[start:stop].copy()
            if not (arrays.terminated[stop - 1] or truncated[-1]):
                truncated[-1] = True  # cut by the run's budget
            repeated = np.zeros(stop - start + 1, dtype=bool)
            repeated[-1] = True
            ref = arrays.ref_action[np.r_[start:stop, stop - 1]]
            episodes.append(
                EpisodeBuffer(
                    id=len(episodes),
                    observations=_observations(arrays, start, stop),
                    actions=[unflatten_action(action_space, a) for a in arrays.action[start:stop]],
                    rewards=arrays.reward[start:stop].tolist(),
                    terminations=arrays.terminated[start:stop].tolist(),
                    truncations=truncated.tolist(),
                    # A list, not a 1-D array: Minari's Arrow storage cannot read back 1-D array infos.
                    infos={"ref_action": ref, "final_observation_repeated": repeated.tolist()},
                )
            )
    return episodes


@contextmanager
def _minari_root(directory: Path) -> Iterator[None]:
    """Point Minari's dataset root at `directory` for the duration of the block."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(directory)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _env_spec(env_id: str):
    """The Gymnasium spec of a registered env id, else None."""
    import gymnasium

    try:
        return gymnasium.spec(env_id)
    except gymnasium.error.Error:
        return None


def export_minari(store: Store, dataset: DatasetManifest, directory: str | Path) -> list[ExportedRun]:
    """Write each included run of `dataset` as a Minari dataset under `directory`; an existing export of the
    same run is replaced."""
    import minari

    from ldm_core.envs.wire import space_from_json

    root = Path(directory).resolve()
    root.mkdir(parents=True, exist_ok=True)
    exported = []
    with _minari_root(root), warnings.catch_warnings():
        # Minari warns about every optional metadata field left empty; these have no value to give here.
        warnings.filterwarnings(
            "ignore", message=r"`(code_permalink|author_email|eval_env)` is set to None", category=UserWarning
        )
        for entry in dataset.included:
            run = RunManifest.model_validate(store.get_json(entry.manifest_key))
            action_space = space_from_json(run.action_space)
            dataset_id = minari_dataset_id(dataset.name, run)
            if dataset_id in minari.list_local_datasets():
                minari.delete_dataset(dataset_id)
            spec = _env_spec(run.env_id)
            created = minari.create_dataset_from_buffers(
                dataset_id,
                run_episodes(store, run, action_space),
                env=spec,
                action_space=action_space,
                observation_space=observation_space(run),
                algorithm_name=f"LDM reference run, candidate {run.candidate}",
                author="LDM",
                description=(
                    f"Reference-policy run {run.run_id} of env {run.env_id} (library {run.library}), "
                    f"candidate {run.candidate}, seed {run.seed}, from LDM dataset {dataset.name}. "
                    "Observations are LDM's flattened representation; infos['ref_action'] holds the "
                    "final policy's relabel."
                ),
                data_format="arrow",
            )
            exported.append(
                ExportedRun(run.run_id, dataset_id, created.total_episodes, created.total_steps, root / dataset_id)
            )
    return exported
