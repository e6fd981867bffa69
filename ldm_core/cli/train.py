"""CLI commands of the 'train' area: `ldmctl pretrain …`, `ldmctl bench loader`, `ldmctl bench train`."""

from __future__ import annotations

import typer
import yaml

from ldm_core.cli.bench import bench_app
from ldm_core.cli.common import console, fail, out, print_json_line
from ldm_core.specs.load import SpecError, parse_document


def build_resource(name: str, spec: dict) -> dict:
    """The PretrainJob document for `name` with the given spec fields (None values left to the defaults)."""
    return {"apiVersion": "ldm.dev/v1alpha1", "kind": "PretrainJob", "metadata": {"name": name},
            "spec": {k: v for k, v in spec.items() if v is not None}}


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""

    @app.command()
    def pretrain(
        dataset: str = typer.Option(..., "--dataset", help="URI of the dataset manifest (or its folder)"),
        name: str = typer.Option("ldm", "--name", help="name of the PretrainJob"),
        output_uri: str = typer.Option(None, "--output-uri", help="URI for checkpoints, metrics, final model"),
        preset: str = typer.Option("308M", "--preset", help="model preset: tiny, 32M, 70M, 308M, 736M"),
        context: int = typer.Option(None, "--context", help="context length (default: the preset's)"),
        steps: int = typer.Option(None, "--steps", help="optimiser steps"),
        batch_size: int = typer.Option(None, "--batch-size", help="global batch in sequences"),
        micro_batch_size: int = typer.Option(None, "--micro-batch-size", help="per-process batch"),
        lr: float = typer.Option(None, "--lr", help="learning rate"),
        warmup: int = typer.Option(None, "--warmup", help="linear warmup steps"),
        sampling: str = typer.Option(None, "--sampling", help="runs | transitions | temperature"),
        temperature: float = typer.Option(None, "--temperature", help="with --sampling temperature"),
        seed: int = typer.Option(None, "--seed"),
        checkpoint_every: int = typer.Option(None, "--checkpoint-every", help="steps between checkpoints"),
        workers: int = typer.Option(None, "--workers", help="loader worker processes"),
        compile_: bool = typer.Option(None, "--compile/--no-compile", help="torch.compile the model"),
        nodes: int = typer.Option(None, "--nodes", help="nodes (locally: processes when --gpus is 0)"),
        gpus: int = typer.Option(None, "--gpus", help="GPUs per node (0: CPU, gloo)"),
        image: str = typer.Option(None, "--image", help="container image (cluster)"),
        local: bool = typer.Option(False, "--local", help="run on this machine"),
        dry_run: bool = typer.Option(False, "--dry-run", help="print what would be created, run nothing"),
        output: str = typer.Option("", "-o", "--output", help="with --dry-run: yaml"),
    ) -> None:
        """Build a PretrainJob from flags and run it here (--local) or submit it to the cluster."""
        doc = build_resource(name, {
            "dataset": dataset, "output": output_uri, "preset": preset, "context": context, "steps": steps,
            "batchSize": batch_size, "microBatchSize": micro_batch_size, "lr": lr, "warmupSteps": warmup,
            "sampling": sampling, "temperature": temperature, "seed": seed, "checkpointEvery": checkpoint_every,
            "loaderWorkers": workers, "compile": compile_, "nodes": nodes, "gpusPerNode": gpus, "image": image,
        })
        try:
            resource = parse_document(doc, source="ldmctl pretrain")
        except SpecError as exc:
            fail(str(exc))
        if local:
            if dry_run:
                out.print(yaml.safe_dump(resource.model_dump(mode="json", exclude={"status"}, exclude_none=True), sort_keys=False))
                return
            from ldm_core.train.job import run_pretrain_job

            console.print(f"[bold]PretrainJob/{name}[/]: running locally")
            print_json_line(run_pretrain_job(resource))
            return
        from ldm_core.kube.client import apply_resources

        apply_resources([resource], dry_run=dry_run, output=output)

    @bench_app.command("loader")
    def bench_loader_cmd(
        seconds: float = typer.Option(3.0, help="measuring time per figure"),
        context: int = typer.Option(2048, help="window length"),
        batch: int = typer.Option(16, help="windows per batch"),
    ) -> None:
        """Loader throughput (transitions/s) on vector and image shards, one process; final line JSON."""
        from ldm_core.bench.train import bench_loader

        with console.status("measuring the window loader"):
            print_json_line(bench_loader(seconds=seconds, context=context, batch=batch))

    @bench_app.command("train")
    def bench_train_cmd(steps: int = typer.Option(8, help="steps per measurement (2 are warm-up)")) -> None:
        """Training throughput: tiny preset on CPU (1 vs 2 gloo processes), 308M on CUDA; final line JSON."""
        from ldm_core.bench.train import bench_train

        with console.status("measuring training throughput"):
            print_json_line(bench_train(steps=steps))
