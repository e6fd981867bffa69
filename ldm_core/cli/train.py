"""CLI commands of the 'train' area: `ldmctl pretrain …`, `ldmctl bench loader`, `ldmctl bench train`."""

from __future__ import annotations

import typer
import yaml

from ldm_core.cli.bench import PairsOption, bench_app
from ldm_core.cli.common import console, dns_names, fail, out, print_json_line
from ldm_core.specs.load import SpecError, parse_document


def build_resource(name: str, spec: dict) -> dict:
    """The PretrainJob document for `name` with the given spec fields (None values left to the defaults)."""
    return {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": name},
        "spec": {k: v for k, v in spec.items() if v is not None},
    }


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""

    @app.command()
    def pretrain(
        dataset: str = typer.Option(
            None,
            "--dataset",
            help="URI of the dataset manifest (or its folder); default: the newest curated dataset of the store — "
            "with --local of this machine's ($LDM_STORE or ./ldm-store), on a cluster of the chart's, chosen by "
            "the operator when the job starts (status.dataset)",
        ),
        name: str = typer.Option("ldm", "--name", help="name of the PretrainJob", callback=dns_names),
        output_uri: str = typer.Option(
            None,
            "--output-uri",
            help="URI for checkpoints, metrics, final model (default: <the dataset's store>/models/<name>)",
        ),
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
        from ldm_core.layout import model_output_uri
        from ldm_core.pipeline.datasets import NoDataset, configured_store, newest_dataset, store_root

        if dataset is None and local:
            try:
                newest, found = newest_dataset(configured_store())
            except NoDataset as exc:
                fail(exc)
            dataset = newest.uri
            console.print(
                f"dataset: {newest.name} ({dataset}), the newest of {len(found)} in the store: "
                + ", ".join(d.name for d in found),
                highlight=False,
            )
        elif dataset is None:
            console.print("dataset: the newest curated one in the cluster's store, chosen when the job starts")
        if output_uri is None:
            output_uri = model_output_uri((store_root(dataset) if dataset else None) or configured_store(), name)
        doc = build_resource(
            name,
            {
                "dataset": dataset,
                "output": output_uri,
                "preset": preset,
                "context": context,
                "steps": steps,
                "batchSize": batch_size,
                "microBatchSize": micro_batch_size,
                "lr": lr,
                "warmupSteps": warmup,
                "sampling": sampling,
                "temperature": temperature,
                "seed": seed,
                "checkpointEvery": checkpoint_every,
                "loaderWorkers": workers,
                "compile": compile_,
                "nodes": nodes,
                "gpusPerNode": gpus,
                "image": image,
            },
        )
        try:
            resource = parse_document(doc, source="ldmctl pretrain")
        except SpecError as exc:
            fail(exc)
        if local:
            if dry_run:
                out.print(
                    yaml.safe_dump(
                        resource.model_dump(mode="json", exclude={"status"}, exclude_none=True), sort_keys=False
                    )
                )
                return
            from ldm_core.specs import PretrainJob
            from ldm_core.train.job import run_pretrain_job

            assert isinstance(resource, PretrainJob)  # `build_resource` writes a PretrainJob
            console.print(f"[bold]PretrainJob/{name}[/]: running locally")
            print_json_line(run_pretrain_job(resource))
            return
        from ldm_core.cli.apply import submit

        submit([resource], dry_run=dry_run, output=output, children=True)

    @bench_app.command("loader")
    def bench_loader_cmd(
        dataset_gb: float = typer.Option(
            None, "--dataset-gb", min=0.001, help="synthetic dataset size in GB (default 16; 0.05 with --quick)"
        ),
        s3: bool = typer.Option(False, "--s3", help="write it to a moto S3 server on loopback, read via the cache"),
        quick: bool = typer.Option(False, "--quick", help="small windows and shards, 1 s per figure (tests)"),
        seconds: float = typer.Option(5.0, help="measuring time per figure"),
        workdir: str = typer.Option(None, "--workdir", help="where the temporary data goes (default: $TMPDIR)"),
        formats: bool = typer.Option(
            False,
            "--formats",
            help="instead: the loader on the same data with vector columns as fixed_size_list<float32> vs "
            "fixed_size_binary, paired (--dataset-gb default 1)",
        ),
        pairs: PairsOption = 5,
    ) -> None:
        """Streaming loader on a dataset much larger than its buffer vs the in-memory loader; final line JSON."""
        from ldm_core.bench.loader import bench_loader

        if formats:
            from ldm_core.bench.loader_formats import bench_formats

            print_json_line(
                bench_formats(
                    dataset_gb=dataset_gb or (0.02 if quick else 1.0),
                    pairs=pairs,
                    seconds=1.0 if quick else seconds,
                    buffer_mb=4 if quick else 256,
                    quick=quick,
                    workdir=workdir,
                    log=lambda m: console.print(m, highlight=False),
                )
            )
            return

        with console.status("measuring the window loader"):
            print_json_line(
                bench_loader(
                    dataset_gb=dataset_gb or (0.05 if quick else 16.0),
                    s3=s3,
                    quick=quick,
                    seconds=seconds,
                    workdir=workdir,
                )
            )

    @bench_app.command("train")
    def bench_train_cmd(
        steps: int = typer.Option(8, help="steps per measurement (2 are warm-up)"), pairs: PairsOption = 5
    ) -> None:
        """Training throughput: tiny preset on CPU (1 vs 2 gloo processes), 308M on CUDA; final line JSON."""
        from ldm_core.bench.train import bench_train

        with console.status("measuring training throughput"):
            print_json_line(bench_train(steps=steps, pairs=pairs))
