"""Helpers shared by the CLI modules: console, error exit, JSON output."""

from __future__ import annotations

import json
from typing import Annotated, Any, NoReturn, Optional

import typer
from rich.console import Console

# Options shared by every command that reads or writes the store.
StoreOption = Annotated[str, typer.Option(help="store URI: a directory, file://… or s3://bucket/prefix")]
EndpointOption = Annotated[Optional[str], typer.Option(help="S3 endpoint URL")]
RegionOption = Annotated[Optional[str], typer.Option(help="S3 region")]

console = Console(stderr=True)
out = Console()


def fail(message: str, code: int = 1) -> NoReturn:
    """Print a clear error and exit non-zero."""
    console.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


def print_json_line(obj: Any) -> None:
    """Print `obj` as one JSON line on stdout (the machine-readable result of a bench or query)."""
    print(json.dumps(obj, default=str), flush=True)
