"""CLI commands of the 'model' area: `ldmctl model info|export`, `ldmctl bench model`, `ldmctl bench inference`."""

from __future__ import annotations

import typer
from rich.table import Table

from ldm_core.cli.bench import PairsOption, bench_app
from ldm_core.cli.common import console, fail, out, print_json_line

model_app = typer.Typer(help="Inspect LDM model presets; export a trained model.", no_args_is_help=True)


def preset_info(name: str, context: int | None = None) -> dict:
    """Parameter breakdown and FLOPs per transition of preset `name` (built on the meta device: no memory)."""
    import torch

    from ldm_core.model.ldm import LDM
    from ldm_core.model.presets import get_preset

    cfg = get_preset(name, **({} if context is None else {"context": context}))
    with torch.device("meta"):
        model = LDM(cfg)
    return {
        "preset": name,
        "n_layer": cfg.n_layer,
        "n_head": cfg.n_head,
        "dim": cfg.dim,
        "context": cfg.context,
        "embed_dim": cfg.embed_dim,
        "intermediate": cfg.intermediate,
        "params": model.param_breakdown(),
        "matmul_params": model.matmul_params(),
        "flops_per_transition": {
            "forward": model.flops_per_transition(train=False),
            "train": model.flops_per_transition(),
            "train_with_image": model.flops_per_transition(image=True),
        },
    }


def _progress(msg: str) -> None:
    console.print(f"[dim]… {msg}[/]")


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""
    app.add_typer(model_app, name="model")

    @model_app.command("info")
    def info(
        preset: list[str] = typer.Option(None, "--preset", "-p", help="preset(s) to show (default: all)"),
        context: int = typer.Option(None, "--context", help="context length for the FLOPs (default: the preset's)"),
        as_json: bool = typer.Option(False, "--json", help="print one JSON line instead of a table"),
    ) -> None:
        """Parameter breakdown (embeddings, backbone, decoder) and FLOPs per transition of model presets."""
        from ldm_core.model.presets import PRESETS

        names = preset or list(PRESETS)
        try:
            rows = [preset_info(n, context) for n in names]
        except KeyError as e:
            fail(str(e.args[0]))
        if as_json:
            print_json_line(rows[0] if len(rows) == 1 else rows)
            return
        table = Table(title="LDM presets (params in millions, FLOPs per transition at the context length)")
        for col in (
            "preset",
            "layers×heads×dim",
            "context",
            "embeddings",
            "backbone",
            "decoder",
            "total",
            "GFLOP fwd",
            "GFLOP train",
        ):
            table.add_column(col, justify="right")
        for r in rows:
            p, f = r["params"], r["flops_per_transition"]
            table.add_row(
                r["preset"],
                f"{r['n_layer']}×{r['n_head']}×{r['dim']}",
                str(r["context"]),
                *(f"{p[k] / 1e6:.2f}" for k in ("embeddings", "backbone", "decoder", "total")),
                f"{f['forward'] / 1e9:.3f}",
                f"{f['train'] / 1e9:.3f}",
            )
        out.print(table)

    @model_app.command("export")
    def export(
        model: str = typer.Argument(..., help="PretrainJob output / checkpoint folder / model name"),
        directory: str = typer.Argument(..., help="local folder to write the Hugging Face layout into"),
        evaluation: list[str] = typer.Option(None, "--evaluation", help="evaluation(s) for the card (default: all)"),
        push: str = typer.Option(None, "--push", help="also upload the folder to this Hub repo (user/name)"),
    ) -> None:
        """Write config.json, model.safetensors and a model card (README.md) into DIRECTORY: what
        `LDMHub.from_pretrained` (huggingface_hub's PyTorchModelHubMixin) loads; `--push` uploads it."""
        from ldm_core import layout
        from ldm_core.evaluate.job import EvaluationError, resolve_model, trained_on
        from ldm_core.model.hub import HubError, PushFailed, evaluations_of, export_model, push_model
        from ldm_core.storage import ObjectNotFound, open_store

        try:
            model_uri, output = resolve_model(model)
            evaluations = evaluations_of(output, evaluation)
            dataset = trained_on(output) if output.exists(layout.SUMMARY) else ""
            name = push or model.rstrip("/").rsplit("/", 1)[-1]
            dest = export_model(open_store(model_uri), directory, name, dataset, evaluations)
        except (EvaluationError, HubError, ObjectNotFound) as exc:
            fail(str(exc), code=2)
        out.print(f"{model_uri} → {dest} ({len(evaluations)} evaluation(s) in the card)", highlight=False)
        if push:
            try:
                out.print(f"pushed: {push_model(dest, push)}", highlight=False)
            except HubError as exc:
                fail(str(exc), code=2)
            except PushFailed as exc:
                fail(exc)

    @bench_app.command("model")
    def bench_model(
        preset: str = typer.Option("308M", "--preset", help="model preset"),
        context: int = typer.Option(None, "--context", help="sequence length (default: the preset's)"),
        batch: int = typer.Option(1, "--batch", help="sequences per CPU step"),
        gpu_batch: int = typer.Option(16, "--gpu-batch", help="sequences per GPU step"),
        repeats: int = typer.Option(1, "--repeats", help="timed model steps per pair (one warm-up step first)"),
        matmul_size: int = typer.Option(4096, "--matmul-size", help="side of the reference fp32 matmul"),
        threads: int = typer.Option(None, "--threads", help="torch CPU threads (default: torch's)"),
        pairs: PairsOption = 5,
    ) -> None:
        """Model FLOP utilisation of a fwd+bwd training step vs a matmul measured in the same run."""
        from ldm_core.bench.model import run

        _set_threads(threads)
        print_json_line(
            run(preset, context, batch, repeats, matmul_size, gpu_batch=gpu_batch, pairs=pairs, progress=_progress)
        )

    @bench_app.command("inference")
    def bench_inference(
        preset: str = typer.Option("308M", "--preset", help="model preset"),
        context: int = typer.Option(None, "--context", help="context length (default: the preset's)"),
        steps: int = typer.Option(4, "--steps", help="cached steps timed per pair (their median is the pair's)"),
        threads: int = typer.Option(None, "--threads", help="torch CPU threads (default: torch's)"),
        pairs: PairsOption = 5,
    ) -> None:
        """KV-cached step latency vs recomputing the full context, and the logit difference of the two."""
        from ldm_core.bench.inference import run

        _set_threads(threads)
        print_json_line(run(preset, context, steps, pairs, progress=_progress))
