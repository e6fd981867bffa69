"""`PretrainJob` on one machine (`ldmctl apply -f pretrain.yaml --local`) and inside a torchrun worker.

Locally the job runs as `processes(spec)` processes: `nodes × gpusPerNode` on GPUs, `nodes` CPU processes when
gpusPerNode is 0 (each one a gloo rank, as the nodes of a cluster would be). One process runs in this
interpreter; several are spawned with the torchrun variables set (`distributed.spawn_local`). On a cluster
the operator turns the resource into a Job, TrainJob or PyTorchJob whose pods run `torchrun --no-python ldmctl
internal unit pretrain --unit …` (the pretrain unit, as the local executor runs it: `run_pretrain_job`, which is
`run_worker` under torchrun).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from ldm_core.specs.pretrain import PretrainJob, PretrainJobSpec
from ldm_core.storage import LocalStore
from ldm_core.train.distributed import spawn_local
from ldm_core.train.trainer import output_store, train


def processes(spec: PretrainJobSpec) -> int:
    """How many training processes the job runs as."""
    return spec.nodes * max(spec.gpusPerNode, 1)


def tensorboard_dir(resource: PretrainJob) -> Path:
    """Where TensorBoard events are written: `tensorboard/` of a local output store; for S3 a temporary
    directory, mirrored to the store's `tensorboard/` at each flush."""
    store = output_store(resource.spec)
    if isinstance(store, LocalStore):
        return store.local_path("tensorboard")
    return Path(tempfile.gettempdir()) / "ldm-tensorboard" / resource.metadata.name


def run_worker(resource: PretrainJob, progress: bool | None = None) -> dict[str, Any]:
    """Run this process's part of the job: a rank of the DDP group the torchrun variables describe, or the
    whole job alone without them → the summary."""
    summary = train(resource.spec, tensorboard_dir=tensorboard_dir(resource), progress=progress)
    summary["job"] = resource.metadata.name
    return summary


def run_pretrain_job(resource: PretrainJob, progress: bool | None = None) -> dict[str, Any]:
    """Run (or resume) a PretrainJob on this machine; returns the summary (final loss, accuracy, model URI)."""
    n = processes(resource.spec)
    if n == 1 or "WORLD_SIZE" in os.environ:
        return run_worker(resource, progress)
    return spawn_local(run_worker, (resource, progress), n)
