"""Helpers shared by the CLI modules: console, error exit, JSON output."""

from __future__ import annotations

import json
from typing import Any, NoReturn

import typer
from rich.console import Console

console = Console(stderr=True)
out = Console()


def fail(message: str, code: int = 1) -> NoReturn:
    """Print a clear error and exit non-zero."""
    console.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


def print_json_line(obj: Any) -> None:
    """Print `obj` as one JSON line on stdout (the machine-readable result of a bench or query)."""
    print(json.dumps(obj, default=str), flush=True)
