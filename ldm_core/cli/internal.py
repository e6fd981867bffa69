"""`ldmctl internal …`: the commands that containers and worker processes run, hidden from `ldmctl --help`.

    ldmctl internal unit KIND --unit JSON                       one planned work unit: what a Job's container runs
    torchrun --no-python ldmctl internal unit pretrain --unit JSON  one rank of a PretrainJob (each training pod)
    ldmctl internal progress-eval --resource JSON --step N      evaluate one training snapshot (the trainer starts it)

Each prints its result as one JSON line on stdout. The command lines are rendered by `ldm_core.kube.manifests`
(the operator) and `ldm_core.evaluate.progress` (the trainer); tests/unit/test_cli_internal.py parses every
rendered one with this app. By hand, the same work is `ldmctl apply -f … --local`, `ldmctl library probe`,
`ldmctl evaluate -f pretrain.yaml`.

SIGTERM (a pod deleted, torchrun stopping its workers) ends these as it ends a local worker: `SystemExit`, so
`finally` blocks run and a unit's lease is released (`ldm_core.procs.exit_on_sigterm`); Ctrl-C stays Ctrl-C.
"""

from __future__ import annotations

import sys

import typer

from ldm_core import procs
from ldm_core.cli.common import print_json_line

internal_app = typer.Typer(
    help="Entry points of containers and worker processes (not for interactive use).", no_args_is_help=True
)


@internal_app.callback()
def _worker_signals() -> None:
    """Entry points of containers and worker processes (not for interactive use)."""
    procs.exit_on_sigterm()


@internal_app.command("unit")
def unit_cmd(
    kind: str = typer.Argument(..., help="the unit's kind (ldm_core.pipeline.units.UNIT_KINDS), as in --unit"),
    unit: str = typer.Option(..., "--unit", help="the unit as JSON (ldm_core.pipeline.units.Unit)"),
) -> None:
    """Run one work unit → its summary as a JSON line; exit status 1 on a transient failure, 2 on a
    permanent one (ldm_core.errors; the reason is also recorded at the unit's failure key)."""
    from ldm_core.errors import PermanentError, exit_code
    from ldm_core.pipeline.units import Unit
    from ldm_core.pipeline.worker import rank, run_unit

    try:
        parsed = Unit.from_json(unit)
        if parsed.kind != kind:
            raise PermanentError(f"--unit: `ldmctl internal unit {kind}` runs {kind} units, got a {parsed.kind} unit")
        summary = run_unit(parsed)
    except Exception as exc:
        print(f"{kind} unit failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        raise typer.Exit(exit_code(exc)) from None
    if rank() == 0:  # a distributed unit's ranks each run this; one summary
        print_json_line(summary)


@internal_app.command("progress-eval")
def progress_eval_cmd(
    resource: str = typer.Option(..., "--resource", help="the PretrainJob as a YAML/JSON file or a JSON string"),
    step: int = typer.Option(..., "--step", min=0, help="the step whose snapshot is evaluated"),
    device: str = typer.Option("cpu", "--device", help="torch device"),
) -> None:
    """Evaluate the snapshot of one step of a PretrainJob (`spec.evaluateEvery`) → its headline counts."""
    from ldm_core.evaluate.progress import evaluate_step

    print_json_line(evaluate_step(resource, step, device))


def register(app: typer.Typer) -> None:
    """Add `ldmctl internal …`, hidden from `ldmctl --help`."""
    app.add_typer(internal_app, name="internal", hidden=True)
