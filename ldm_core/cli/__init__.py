"""`ldmctl`: the one command-line entry point. Each area registers its own commands (see `AREAS`)."""

from __future__ import annotations

import importlib

import typer

from ldm_core.cli.bench import bench_app

app = typer.Typer(
    name="ldmctl",
    help="LDM: environment libraries in, a pretrained Large Decision Model and its evaluation report out.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
)
app.add_typer(bench_app, name="bench")

# Modules of ldm_core.cli that each define `register(app)`; one module per area of the system.
AREAS = ("apply", "envs", "autorl", "model", "train", "evaluate", "kube")

for _area in AREAS:
    importlib.import_module(f"ldm_core.cli.{_area}").register(app)


def main() -> None:
    """Console-script entry point."""
    app()
