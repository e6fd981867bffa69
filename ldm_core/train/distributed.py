"""Process-group setup from the torchrun environment (what a Kubeflow PyTorchJob provides), and local launching.

`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`, `MASTER_PORT` set → join the group (NCCL on GPU, gloo on CPU);
absent → one process, no group. `spawn_local` starts N such processes on this machine (a free port on
127.0.0.1), which is what `ldmctl apply --local` does for a multi-process PretrainJob.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in the job."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None  # None: no process group

    @property
    def is_main(self) -> bool:
        """Rank 0 writes checkpoints, metrics and the final model."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether a process group is active."""
        return self.backend is not None


def init_distributed(use_cuda: bool | None = None) -> DistContext:
    """Join the process group described by the torchrun environment, or run as a single process.

    `use_cuda=None` uses CUDA when available. On CUDA each process takes GPU `LOCAL_RANK`.
    """
    cuda = torch.cuda.is_available() if use_cuda is None else use_cuda
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if cuda else torch.device("cpu")
        if cuda:
            torch.cuda.set_device(device)
        return DistContext(device=device)
    missing = [v for v in TORCHRUN_VARS if v not in os.environ]
    if missing:
        raise RuntimeError(f"distributed launch is missing environment variables: {', '.join(missing)}")
    rank, world, local = (int(os.environ[v]) for v in ("RANK", "WORLD_SIZE", "LOCAL_RANK"))
    if cuda:
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
        backend = "nccl"
    else:
        device, backend = torch.device("cpu"), "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world, device_id=device if cuda else None)
    return DistContext(rank=rank, world=world, local_rank=local, device=device, backend=backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (if any)."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _entry(rank: int, world: int, port: int, fn: Callable[..., Any], args: tuple, result_queue: Any) -> None:
    os.environ.update(
        {
            "RANK": str(rank),
            "WORLD_SIZE": str(world),
            "LOCAL_RANK": str(rank),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }
    )
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    out = fn(*args)
    if rank == 0:
        result_queue.put(out)


def spawn_local(fn: Callable[..., Any], args: tuple, nprocs: int) -> Any:
    """Run `fn(*args)` in `nprocs` fresh processes forming one group on this machine; returns rank 0's result.

    A failing rank makes the whole call raise (torch.multiprocessing reports the rank and its traceback).
    """
    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    mp.start_processes(
        _entry, args=(nprocs, free_port(), fn, args, queue), nprocs=nprocs, join=True, start_method="spawn"
    )
    return queue.get()
