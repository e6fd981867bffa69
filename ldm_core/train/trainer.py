"""The pretraining loop: one LDM on one dataset, one process or a DDP group, resumable exactly from storage.

Step s (0-based) consumes the global batch the `WindowSampler` draws for (seed, s): each rank takes its slice
and runs it as `accum` micro-batches (gradients summed under `no_sync`, then averaged across ranks by DDP), so
the update does not depend on how the batch is split over processes. The loss of a step is the mean of its
micro-batch losses. A checkpoint after step s holds the model, the optimiser, the step, the RNG states and the
loader position (= s, the sampler being a pure function of the step), so a resumed run replays the same curve.
A dataset larger than `loaderBufferMB` is streamed instead (`ldm_core.data.streaming`): each rank draws from its
own shards, and the checkpoint holds every rank's loader state (`loader.ranks`), restored on resume. Every
`evaluateEvery` steps rank 0 also starts the evaluation of a snapshot in another process
(`ldm_core.evaluate.progress`), or on a cluster only saves the snapshot for the executor to evaluate.
"""

from __future__ import annotations

import contextlib
import json
import posixpath
import sys
import time
from pathlib import Path
from typing import Any, cast

import torch
import torch.distributed as dist
from torch import nn

from ldm_core import layout
from ldm_core.data.batch import Batch
from ldm_core.data.training_data import InMemoryData, LoaderStateMismatch, TrainingData, open_training_data
from ldm_core.data.windows import WindowDataset
from ldm_core.errors import PermanentError
from ldm_core.evaluate import progress
from ldm_core.evaluate.progress import RunningEvaluation
from ldm_core.model.ldm import LDM
from ldm_core.model.presets import get_preset
from ldm_core.model.tokenizer import TokenizerConfig
from ldm_core.specs.pretrain import PretrainJobSpec
from ldm_core.storage import Store, open_store
from ldm_core.train.checkpoint import load_latest, save_checkpoint
from ldm_core.train.distributed import DistContext, init_distributed, shutdown
from ldm_core.train.metrics import MetricsLogger

MODEL_PREFIX = layout.MODEL
# Spec fields a checkpoint must agree on to be resumed (others, like steps or checkpointEvery, may change).
RESUME_FIELDS = ("dataset", "preset", "context", "actionEncoding", "batchSize", "seed", "sampling", "temperature")


class ResumeMismatch(PermanentError, RuntimeError):
    """The output already holds a checkpoint of a different job; the message names the differing fields."""


class _LossModule(nn.Module):
    """`forward(batch) = model.loss(batch)`, so DDP's hooks (gradient all-reduce) see the training call."""

    def __init__(self, model: LDM) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.model.loss(batch)


def _rng_state(ctx: DistContext) -> dict[str, torch.Tensor]:
    state = {"cpu": torch.get_rng_state()}
    if ctx.device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(ctx.device)
    return state


def _set_rng_state(ctx: DistContext, state: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(state["cpu"])
    if ctx.device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], ctx.device)


def output_store(spec: PretrainJobSpec) -> Store:
    """The store the job writes checkpoints, metrics and the final model to."""
    return open_store(spec.output, endpoint=spec.storage.endpoint, region=spec.storage.region)


def save_final_model(model: LDM, store: Store, dataset: str) -> str:
    """Save with the model area's `save_model` under `model/` of the store, with its Hugging Face model card
    (trained on `dataset`); returns the model's URI."""
    from ldm_core.model.checkpoint import save_model
    from ldm_core.model.hub import refresh_model_card

    save_model(model, store.sub(MODEL_PREFIX))
    refresh_model_card(store, dataset)
    return store.url(MODEL_PREFIX)


class Trainer:
    """State of one training process: data, model, optimiser, and the step counter."""

    def __init__(
        self,
        spec: PretrainJobSpec,
        ctx: DistContext,
        *,
        dataset: WindowDataset | None = None,
        tensorboard_dir: str | Path | None = None,
        progress: bool | None = None,
    ) -> None:
        self.spec, self.ctx = spec, ctx
        self.store = output_store(spec)
        torch.manual_seed(spec.seed)  # identical initial weights on every rank
        overrides: dict[str, Any] = {"context": spec.context} if spec.context else {}
        overrides["tokenizer"] = TokenizerConfig(actions=spec.actionEncoding)
        self.config = get_preset(spec.preset, **overrides)
        # the whole dataset in memory when it fits spec.loaderBufferMB, else this rank's streaming loader
        self.data: TrainingData = (
            InMemoryData(dataset, spec, spec.microBatchSize or max(1, spec.batch // ctx.world), ctx.rank, ctx.world)
            if dataset is not None
            else open_training_data(spec, self.config.context, ctx.rank, ctx.world)
        )
        self.model = LDM(self.config).to(ctx.device)
        # foreach: one kernel per op over all tensors instead of a Python loop per tensor — the same update to
        # the bit, 2.8x faster on a CPU (the tiny preset's 4.7M-parameter lookup table dominates a step's optimiser)
        self.optimizer = torch.optim.AdamW(
            self.model.optimizer_groups(spec.weightDecay), lr=spec.lr, betas=spec.betas, eps=spec.eps, foreach=True
        )
        self.step = 0
        # (`progress` is this method's flag here, hence the class imported by name)
        self.evaluations: list[RunningEvaluation] = []  # background evaluations of snapshots (rank 0)
        self._resume()
        module: nn.Module = _LossModule(self.model)
        if ctx.distributed:
            module = nn.parallel.DistributedDataParallel(
                module,
                device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None,
                find_unused_parameters=True,
            )  # the image encoder idles on vector-only batches
        self.module = torch.compile(module) if spec.compile else module
        self.metrics = (
            MetricsLogger(
                self.store,
                start_step=self.step,
                total_steps=spec.steps,
                tensorboard_dir=tensorboard_dir,
                progress=progress,
            )
            if ctx.is_main
            else None
        )

    # ----------------------------------------------------------------------------------------- resume
    def _fingerprint(self) -> dict[str, Any]:
        return {k: getattr(self.spec, k) for k in RESUME_FIELDS}

    def _resume(self) -> None:
        state = load_latest(self.store)
        if state is None:
            return
        saved = state["fingerprint"]
        diff = [k for k, v in self._fingerprint().items() if saved.get(k) != v]
        if diff:
            raise ResumeMismatch(
                f"{self.store.url('checkpoints')} holds a checkpoint of a different job "
                f"(differs in {', '.join(diff)}); use another output or delete it"
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        _set_rng_state(self.ctx, state["rng"])
        if self.data.streaming:
            ranks = state.get("loader", {}).get("ranks")
            if not ranks or len(ranks) != self.ctx.world:
                raise ResumeMismatch(
                    f"{self.store.url('checkpoints')}: the streaming loader's state is for "
                    f"{len(ranks) if ranks else 'no'} processes, this job runs {self.ctx.world}; resume with the "
                    "same process count (or use another output)"
                )
            try:
                self.data.restore(ranks[self.ctx.rank])
            except LoaderStateMismatch as exc:
                raise ResumeMismatch(f"{self.store.url('checkpoints')}: {exc}") from exc
        if self.ctx.is_main:  # a new attempt (a pod replaced, a job retried) says where it picked up
            print(f"resumed from step {self.step} of {self.store.url('checkpoints')}", file=sys.stderr, flush=True)

    def _loader_states(self) -> list[dict[str, Any]]:
        """Every rank's loader position (gathered to all ranks; rank 0 saves it)."""
        local = self.data.state()
        if not self.ctx.distributed:
            return [local]
        states: list[Any] = [None] * self.ctx.world
        dist.all_gather_object(states, local)
        return states

    def checkpoint(self) -> None:
        """Rank 0 writes the metrics so far, then the checkpoint of the current step (atomic; `latest` last).

        Metrics first: a kill between the two leaves lines past the checkpoint, which resume drops, never a gap.
        """
        loader = {"step": self.step, "ranks": self._loader_states()}
        if not self.ctx.is_main:
            return
        if self.metrics:
            self.metrics.flush()
        state = {
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rng": _rng_state(self.ctx),
            "loader": loader,
            "fingerprint": self._fingerprint(),
        }
        save_checkpoint(self.store, self.step, state, self.spec.keepCheckpoints)
        if progress.is_due(self.spec.evaluateEvery, self.step):
            if progress.snapshots_only():
                progress.save_snapshot(self.model, self.store, self.step)  # the executor plans its evaluation
            else:  # evaluated in another process; training goes on
                self.evaluations.append(
                    progress.launch(progress.resource_json(self.spec, "progress"), self.model, self.store, self.step)
                )

    # ------------------------------------------------------------------------------------------- steps
    def _lr(self, step: int) -> float:
        warm = self.spec.warmupSteps
        return self.spec.lr * min(1.0, (step + 1) / warm) if warm else self.spec.lr

    def _reduce(self, values: torch.Tensor) -> torch.Tensor:
        if self.ctx.distributed:
            dist.all_reduce(values)
        return values

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.ctx.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train_step(self, micro_batches: list[Batch]) -> dict[str, Any]:
        """One optimiser step over this rank's micro-batches; returns the step's (all-rank) metrics."""
        for g in self.optimizer.param_groups:
            g["lr"] = self._lr(self.step)
        n_env = len(self.data.envs)
        # loss, correct dims, target dims, valid transitions, then correct / target dims per env
        stats = torch.zeros(4 + 2 * n_env, dtype=torch.float64, device=self.ctx.device)
        accum = len(micro_batches)
        for i, batch in enumerate(micro_batches):
            batch = batch.to(self.ctx.device, non_blocking=True)
            sync = i == accum - 1 or not isinstance(self.module, nn.parallel.DistributedDataParallel)
            ddp = cast(nn.parallel.DistributedDataParallel, self.module)  # when not `sync` (checked just above)
            no_sync = contextlib.nullcontext() if sync else ddp.no_sync()
            with no_sync, self._autocast():
                loss, m = self.module(batch)
            (loss / accum).backward()
            stats[0] += m["loss"].double() / accum
            stats[1] += m["acc"].double() * m["targets"].double()
            stats[2] += m["targets"].double()
            stats[3] += batch.valid.sum().double()
            stats[4 : 4 + n_env].index_add_(0, batch.env_index, m["seq_correct"].double())
            stats[4 + n_env :].index_add_(0, batch.env_index, m["seq_targets"].double())
        grad_norm = None
        if self.spec.gradClip is not None:
            grad_norm = float(nn.utils.clip_grad_norm_(self.model.parameters(), self.spec.gradClip))
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        stats = self._reduce(stats).cpu()
        per_env = {
            name: float(stats[4 + e] / stats[4 + n_env + e])
            for e, name in enumerate(self.data.envs)
            if stats[4 + n_env + e] > 0
        }
        out = {
            "step": self.step,
            "loss": float(stats[0] / self.ctx.world),
            "accuracy": float(stats[1] / stats[2].clamp_min(1)),
            "accuracy_per_env": per_env,
            "lr": self._lr(self.step - 1),
            "transitions": int(stats[3]),
        }
        if grad_norm is not None:
            out["grad_norm"] = grad_norm
        return out

    def run(self, stop_after: int | None = None) -> dict[str, Any]:
        """Train to `spec.steps` (or for `stop_after` more steps, as if stopped there); returns the summary."""
        spec, accum = self.spec, self.data.accum
        end = spec.steps if stop_after is None else min(spec.steps, self.step + stop_after)
        source = self.data.batches(self.step, end)
        last: dict[str, Any] = {}
        t0 = time.perf_counter()
        try:
            while self.step < end:
                micro = []
                for _ in range(accum):
                    step, _m, batch = next(source)
                    assert step == self.step, f"loader at step {step}, trainer at {self.step}"
                    micro.append(batch)
                last = self.train_step(micro)
                now = time.perf_counter()
                last["transitions_per_s"] = last["transitions"] / max(now - t0, 1e-9)
                t0 = now
                if self.metrics:
                    self.metrics.log(last)
                if self.step % spec.checkpointEvery == 0 or self.step == spec.steps:
                    self.checkpoint()
        finally:
            source.close()  # the streaming loader rewinds what it assembled ahead to the last batch taken
        return last

    def finish(self) -> dict[str, Any]:
        """Rank 0 saves the final model and the summary; returns the summary (on every rank)."""
        summary: dict[str, Any] = {"step": self.step, "output": self.store.uri, "dataset": self.spec.dataset}
        if self.ctx.is_main:
            failed = {e.step: err for e in self.evaluations if (err := e.wait()) is not None}
            if failed:
                raise RuntimeError(
                    f"evaluation during training failed at steps {sorted(failed)}: {next(iter(failed.values()))}"
                )
            # snapshots only (a cluster): the executor writes the report; no listing of the store for it here
            if not progress.snapshots_only() and (self.evaluations or self.store.list(layout.PROGRESS)):
                summary["progress"] = progress.write_progress_report(
                    self.store, posixpath.basename(self.store.uri.rstrip("/"))
                )
            summary["model"] = save_final_model(self.model, self.store, self.spec.dataset_uri)
            summary["metrics"] = self.store.url("metrics.jsonl")
            self.metrics.close()  # type: ignore[union-attr]
            self.store.put_json(layout.SUMMARY, summary)
        return summary


def train(
    spec: PretrainJobSpec,
    *,
    tensorboard_dir: str | Path | None = None,
    progress: bool | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Run (or resume) the job `spec` in this process, joining a DDP group if torchrun variables are set.

    Returns a summary: final step, loss, accuracy (overall and per env), throughput, model and metrics URIs.
    `stop_after` stops after that many steps without saving a final model (the resumable state is the last
    checkpoint), as a killed job would.
    """
    ctx = init_distributed(use_cuda=spec.gpusPerNode > 0 and torch.cuda.is_available())
    trainer: Trainer | None = None
    try:
        trainer = Trainer(spec, ctx, tensorboard_dir=tensorboard_dir, progress=progress)
        last = trainer.run(stop_after=stop_after)
        if not last and trainer.metrics and trainer.metrics.lines:  # already complete: report the last step
            last = json.loads(trainer.metrics.lines[-1])
        if trainer.step < spec.steps:
            if trainer.metrics:
                trainer.metrics.progress.stop()
            return {"step": trainer.step, "stopped": True, **last}
        return {**last, **trainer.finish()}
    finally:
        if trainer is not None:
            trainer.data.close()
        shutdown(ctx)
