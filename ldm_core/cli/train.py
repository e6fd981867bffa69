"""CLI commands of the 'train' area: `ldmctl pretrain …`, `ldmctl bench loader`, `ldmctl bench train`."""

from __future__ import annotations

import inspect
import types
import typing
from typing import Any

import typer
import yaml

from ldm_core.cli.bench import PairsOption, bench_app
from ldm_core.cli.common import console, dns_names, fail, out, print_json_line
from ldm_core.specs.load import SpecError, parse_document

# `ldmctl pretrain`'s spec flags: flag → PretrainJobSpec field. Type, choices and help come from the field, so a
# spec change shows in the CLI (torchtitan's configs as the model); the flags are those a user types most.
SPEC_FLAGS: dict[str, str] = {
    "--dataset": "dataset",
    "--output-uri": "output",
    "--preset": "preset",
    "--context": "context",
    "--steps": "steps",
    "--batch-size": "batchSize",
    "--micro-batch-size": "microBatchSize",
    "--lr": "lr",
    "--warmup": "warmupSteps",
    "--sampling": "sampling",
    "--temperature": "temperature",
    "--seed": "seed",
    "--checkpoint-every": "checkpointEvery",
    "--workers": "loaderWorkers",
    "--compile": "compile",
    "--nodes": "nodes",
    "--gpus": "gpusPerNode",
    "--image": "image",
}
# what the CLI says beyond the field's own description
FLAG_NOTES = {
    "dataset": " (the chart's store on a cluster; with --local this machine's: $LDM_STORE or ./ldm-store)",
    "output": " (default: <the dataset's store>/models/<name>)",
    "nodes": " (locally: processes when --gpus is 0)",
}


def _flag_type(annotation: Any) -> Any:
    """The option's type for a spec field's annotation: Optional unwrapped, a Literal kept (its values are the
    choices), int, float and bool as they are, anything else a string."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) is typing.Literal or annotation in (int, float, bool):
        return annotation
    if args and typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return _flag_type(args[0])
    return str


def spec_options() -> list[inspect.Parameter]:
    """The keyword parameters (Typer options) of `ldmctl pretrain` derived from PretrainJobSpec's fields; each
    defaults to None (left to the spec's default)."""
    from ldm_core.specs import PretrainJobSpec

    params = []
    for flag, name in SPEC_FLAGS.items():
        field = PretrainJobSpec.model_fields[name]
        kind = _flag_type(field.annotation)
        default = field.get_default(call_default_factory=True)
        help_ = (field.description or name) + FLAG_NOTES.get(name, "")
        if default not in (None, "", [], {}) and name not in FLAG_NOTES:
            help_ += f" (default {default})"
        decls = [f"{flag}/--no-{flag[2:]}"] if kind is bool else [flag]
        option = typer.Option(None, *decls, help=help_)
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=kind | None))
    return params


def build_resource(name: str, spec: dict) -> dict:
    """The PretrainJob document for `name` with the given spec fields (None values left to the defaults)."""
    return {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": name},
        "spec": {k: v for k, v in spec.items() if v is not None},
    }


def _pretrain(name: str, local: bool, dry_run: bool, output_format: str, **spec: Any) -> None:
    """Build a PretrainJob from flags and run it here (--local) or submit it to the cluster."""
    from ldm_core.layout import model_output_uri
    from ldm_core.pipeline.datasets import NoDataset, configured_store, newest_dataset, store_root

    dataset = spec.get("dataset")
    if dataset is None and local:
        try:
            newest, found = newest_dataset(configured_store())
        except NoDataset as exc:
            fail(exc)
        dataset = spec["dataset"] = newest.uri
        console.print(
            f"dataset: {newest.name} ({dataset}), the newest of {len(found)} in the store: "
            + ", ".join(d.name for d in found),
            highlight=False,
        )
    elif dataset is None:
        console.print("dataset: the newest curated one in the cluster's store, chosen when the job starts")
    if spec.get("output") is None:
        spec["output"] = model_output_uri((store_root(dataset) if dataset else None) or configured_store(), name)
    try:
        resource = parse_document(build_resource(name, spec), source="ldmctl pretrain")
    except SpecError as exc:
        fail(exc)
    if local:
        if dry_run:
            out.print(
                yaml.safe_dump(resource.model_dump(mode="json", exclude={"status"}, exclude_none=True), sort_keys=False)
            )
            return
        from ldm_core.specs import PretrainJob
        from ldm_core.train.job import run_pretrain_job

        assert isinstance(resource, PretrainJob)  # `build_resource` writes a PretrainJob
        console.print(f"[bold]PretrainJob/{name}[/]: running locally")
        print_json_line(run_pretrain_job(resource))
        return
    from ldm_core.cli.apply import submit

    submit([resource], dry_run=dry_run, output=output_format, children=True)


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""

    def pretrain(
        name: str = typer.Option("ldm", "--name", help="name of the PretrainJob", callback=dns_names),
        local: bool = typer.Option(False, "--local", help="run on this machine"),
        dry_run: bool = typer.Option(False, "--dry-run", help="print what would be created, run nothing"),
        output_format: str = typer.Option("", "-o", "--output", help="with --dry-run: yaml"),
        **spec: Any,
    ) -> None:
        """Build a PretrainJob from flags and run it here (--local) or submit it to the cluster."""
        _pretrain(name, local, dry_run, output_format, **spec)

    own = list(inspect.signature(pretrain).parameters.values())[:-1]
    pretrain.__signature__ = inspect.Signature([*own, *spec_options()])  # type: ignore[attr-defined]
    app.command()(pretrain)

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
