"""Per-step training metrics: a JSONL object in the job's store, TensorBoard events, a rich progress bar.

`metrics.jsonl` (one JSON object per optimiser step) is rewritten whole at every flush (each checkpoint and at
the end), so it is always a complete object; on resume, lines past the checkpoint's step are dropped, so the
file shows one continuous curve. TensorBoard events go to a local directory (TensorBoard cannot write to S3
itself); when the store is not that directory's, each flush mirrors the event files to `tensorboard/` in the
store. Rank 0 alone logs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from ldm_core.layout import METRICS, TENSORBOARD
from ldm_core.storage import LocalStore, ObjectNotFound, Store

METRICS_KEY = METRICS
TENSORBOARD_PREFIX = TENSORBOARD


class MetricsLogger:
    """Collects step records; writes JSONL to `store`, scalars to TensorBoard, and drives a progress bar."""

    def __init__(
        self,
        store: Store,
        *,
        start_step: int,
        total_steps: int,
        tensorboard_dir: str | Path | None,
        progress: bool | None = None,
    ) -> None:
        self.store = store
        self.lines: list[str] = []
        try:
            old = store.get_bytes(METRICS_KEY).decode().splitlines()
            self.lines = [ln for ln in old if ln and json.loads(ln)["step"] <= start_step]
        except ObjectNotFound:
            pass
        self.tb = None
        self.tb_dir = None if tensorboard_dir is None else Path(tensorboard_dir).resolve()
        self.mirror_tb = self.tb_dir is not None and not (
            isinstance(store, LocalStore) and self.tb_dir == store.local_path(TENSORBOARD_PREFIX.rstrip("/"))
        )
        if self.tb_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(log_dir=str(self.tb_dir), purge_step=start_step + 1)
        show = sys.stderr.isatty() if progress is None else progress
        # without a bar (container logs, progress=None off a terminal) a plain line every ~1% of the run
        self.log_every = 0 if show or progress is False else max(1, total_steps // 100)
        self.total = total_steps
        self.progress = Progress(
            TextColumn("[bold]pretrain"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeRemainingColumn(),
            disable=not show,
            transient=False,
        )
        self.task = self.progress.add_task("train", total=total_steps, completed=start_step, info="")
        self.progress.start()

    def log(self, record: dict[str, Any]) -> None:
        """Record one optimiser step (`record["step"]` is the 1-based step count)."""
        self.lines.append(json.dumps(record, sort_keys=True))
        step = record["step"]
        if self.tb is not None:
            for k, v in record.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(f"train/{k}", v, step)
            for env, acc in record.get("accuracy_per_env", {}).items():
                self.tb.add_scalar(f"accuracy/{env}", acc, step)
        info = f"loss {record['loss']:.4f} acc {record['accuracy']:.3f} {record['transitions_per_s']:,.0f} tr/s"
        self.progress.update(self.task, completed=step, info=info)
        if self.log_every and (step % self.log_every == 0 or step == self.total):
            print(f"step {step}/{self.total} {info}", file=sys.stderr, flush=True)

    def flush(self) -> None:
        """Write the JSONL object (whole) and the TensorBoard events."""
        self.store.put_bytes(METRICS_KEY, ("\n".join(self.lines) + "\n").encode() if self.lines else b"")
        if self.tb is not None:
            self.tb.flush()
            if self.mirror_tb:
                for f in sorted(self.tb_dir.glob("events.out.tfevents.*")):  # type: ignore[union-attr]
                    self.store.put_bytes(TENSORBOARD_PREFIX + f.name, f.read_bytes())

    def close(self) -> None:
        """Flush and stop the progress bar."""
        self.flush()
        self.progress.stop()
        if self.tb is not None:
            self.tb.close()


def read_metrics(store: Store) -> list[dict[str, Any]]:
    """The records of a job's `metrics.jsonl`."""
    return [json.loads(ln) for ln in store.get_bytes(METRICS_KEY).decode().splitlines() if ln]
