"""Helpers shared by the CLI modules: console, error exit, JSON output."""

from __future__ import annotations

import json
import shlex
import sys
from dataclasses import dataclass
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console

from ldm_core.errors import EXIT_PERMANENT, exit_code

# Options shared by every command that reads or writes the store.
StoreOption = Annotated[str, typer.Option(help="store URI: a directory, file://… or s3://bucket/prefix")]
EndpointOption = Annotated[str | None, typer.Option(help="S3 endpoint URL")]
RegionOption = Annotated[str | None, typer.Option(help="S3 region")]

_Names = TypeVar("_Names", str, list[str], None)


def dns_names(param: typer.CallbackParam, value: _Names) -> _Names:
    """Typer callback of an argument or option whose value becomes part of a storage key (a dataset, sweep or
    run name): each must be a DNS label, as in a spec, or the command stops with exit status 2 naming it."""
    from ldm_core.specs.fields import not_a_dns_label

    names: list[str] = [value] if isinstance(value, str) else list(value or [])
    for name in names:
        problem = not_a_dns_label(name)
        if problem:
            where = param.opts[0] if param.param_type_name == "option" else (param.name or "").upper()
            fail(f"{where}: {problem}")
    return value


console = Console(stderr=True)
out = Console()


def fail(error: str | BaseException, code: int | None = None) -> NoReturn:
    """Print one `error:` line and exit: with `code`, else the status the error model gives an exception
    (`ldm_core.errors`: 2 when running again gives the same error, 1 when it may pass), else 2 for a message of
    the CLI's own (about the command line it was given)."""
    if code is None:
        code = exit_code(error) if isinstance(error, BaseException) else EXIT_PERMANENT
    console.print(f"[bold red]error:[/] {error}", highlight=False, soft_wrap=True)  # URIs stay whole
    raise typer.Exit(code)


def print_json_line(obj: Any) -> None:
    """Print `obj` as one JSON line on stdout (the machine-readable result of a bench or query)."""
    print(json.dumps(obj, default=str), flush=True)


@dataclass
class Settings:
    """Global options of `ldmctl` (set by its root callback)."""

    debug: bool = False


settings = Settings()
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


def run_cli(app: typer.Typer, argv: list[str] | None = None) -> int:
    """Run the CLI app → its exit status. Turns an unexpected exception into one `error:` line naming its type
    (the traceback behind `--debug`), and Ctrl-C / SIGTERM into a stop of every worker and one line saying what
    was interrupted and how to resume."""
    from ldm_core import procs

    args = sys.argv[1:] if argv is None else argv

    def interrupted() -> int:
        stopped = procs.stop_children()
        what = f"stopped {len(stopped)} running unit(s): {', '.join(stopped)}" if stopped else "nothing was running"
        console.print(
            f"[bold yellow]interrupted[/] ({procs.stop_requested() or 'SIGINT'}): {what}; finished results "
            f"are kept — resume with: ldmctl {shlex.join(args)}",
            highlight=False,
            soft_wrap=True,
        )
        return EXIT_INTERRUPTED

    try:
        result = app(args=args, standalone_mode=False, prog_name="ldmctl")
        if procs.stop_requested():  # Typer turned the KeyboardInterrupt into exit code 130
            return interrupted()
        return result if isinstance(result, int) else 0
    except (KeyboardInterrupt, typer.Abort):
        return interrupted()
    except typer.TyperException as exc:  # usage errors: shown as Typer shows them
        from typer import rich_utils

        rich_utils.rich_format_error(exc)  # type: ignore[arg-type]
        return int(getattr(exc, "exit_code", 2))
    except Exception as exc:
        if procs.stop_requested():  # an error raised while unwinding from Ctrl-C
            return interrupted()
        if settings.debug:
            import traceback

            traceback.print_exception(type(exc), exc, exc.__traceback__)
        console.print(f"[bold red]error:[/] {type(exc).__name__}: {exc}", highlight=False, soft_wrap=True)
        if not settings.debug:
            console.print("(run with --debug for the traceback)", style="dim", highlight=False)
        return exit_code(exc)
