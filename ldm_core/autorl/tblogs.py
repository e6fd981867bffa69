"""SB3's TensorBoard logs of a trial or reference run, written to the store beside its results.

SB3 writes TensorBoard events only to a local directory (`tensorboard_log`), so training logs to a temporary
one and `sb3_tensorboard` uploads what it wrote (`<ALGO>_1/events.out.tfevents.…`) under the given store prefix
once training is done: `tensorboard --logdir` on a local store's `sweeps/<sweep>/tensorboard/` or
`runs/<run>/tensorboard/` shows the curves; on S3 copy them down first (docs/outputs-elsewhere.md).
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ldm_core.storage import Store


def upload_tree(local: Path, store: Store) -> list[str]:
    """Put every file under the folder `local` into `store` at its relative path; returns the keys."""
    keys = []
    for path in sorted(p for p in local.rglob("*") if p.is_file()):
        key = path.relative_to(local).as_posix()
        store.put_bytes(key, path.read_bytes())
        keys.append(key)
    return keys


@contextlib.contextmanager
def sb3_tensorboard(to: Store | None) -> Iterator[dict[str, Any]]:
    """The keyword arguments that make an SB3 algorithm log to TensorBoard (none when `to` is None); on a clean
    exit the logs go to `to`, and the temporary folder is removed either way."""
    if to is None:
        yield {}
        return
    local = Path(tempfile.mkdtemp(prefix="ldm-sb3-tb-"))
    try:
        yield {"tensorboard_log": str(local)}
        upload_tree(local, to)
    finally:
        shutil.rmtree(local, ignore_errors=True)


def _logged(store: Store, prefix: str) -> str | None:
    """The URL of `prefix` when it holds TensorBoard events, else None."""
    return store.url(prefix) if any("tfevents" in k for k in store.list(prefix)) else None


def tensorboard_links(store: Store, kind: str, name: str) -> list[str]:
    """Where the TensorBoard logs of a resource are (`kind`: CandidateSweep — its trials' folder and each of its
    reference runs'; RefPolicyRun — the run's, `name` being its run id); empty when none were written."""
    from ldm_core.layout import TENSORBOARD, run_tensorboard_prefix, sweep_prefix, sweep_runs_key

    if kind == "RefPolicyRun":
        candidates = [run_tensorboard_prefix(name)]
    elif kind == "CandidateSweep":
        runs = store.get_json(sweep_runs_key(name)) if store.exists(sweep_runs_key(name)) else []
        candidates = [sweep_prefix(name) + TENSORBOARD, *(run_tensorboard_prefix(r) for r in runs)]
    else:
        return []
    return [url for url in (_logged(store, p) for p in candidates) if url]


def training_logs(output: Store, anchor_runs: list[str], dataset_uri: str) -> list[str]:
    """The TensorBoard logs behind an evaluation: the pretraining's (`tensorboard/` of its output store) and those
    of the reference runs that anchor its scores (in the store holding the dataset manifest `dataset_uri`)."""
    from ldm_core.data.verify import dataset_store_uri
    from ldm_core.layout import TENSORBOARD, run_tensorboard_prefix
    from ldm_core.storage import StorageError, open_store

    links = [f"pretraining: {url}" for url in [_logged(output, TENSORBOARD)] if url]
    root = dataset_store_uri(dataset_uri, "")
    if not root or not anchor_runs:
        return links
    try:
        store = open_store(root)
        links += [
            f"reference run {r}: {url}" for r in anchor_runs if (url := _logged(store, run_tensorboard_prefix(r)))
        ]
    except (StorageError, ValueError):  # the dataset's store is out of reach from here: the report goes on without
        pass
    return links
