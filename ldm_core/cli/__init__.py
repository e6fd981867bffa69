"""`ldmctl`: the one command-line entry point. Each area registers its own commands (see `AREAS`)."""

from __future__ import annotations

import importlib
import sys

import typer

from ldm_core import procs
from ldm_core.cli import common
from ldm_core.cli.bench import bench_app

app = typer.Typer(
    name="ldmctl",
    help="LDM: environment libraries in, a pretrained Large Decision Model and its evaluation report out.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
)
app.add_typer(bench_app, name="bench")

# Modules of ldm_core.cli that each define `register(app)`; one module per area of the system (`internal`: the
# hidden entry points of containers and worker processes).
AREAS = ("apply", "envs", "images", "autorl", "policy", "model", "train", "evaluate", "kube", "internal")

for _area in AREAS:
    importlib.import_module(f"ldm_core.cli.{_area}").register(app)


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", envvar="LDM_DEBUG", help="show the full traceback of an error"),
) -> None:
    """LDM: environment libraries in, a pretrained Large Decision Model and its evaluation report out."""
    common.settings.debug = debug


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: an error is one `error:` line (the traceback with `--debug`); Ctrl-C or
    SIGTERM stops every worker within seconds and says what was interrupted and how to resume."""
    procs.stop_on_signals()
    sys.exit(common.run_cli(app, argv))
