"""CLI commands of the 'model' area."""

import typer


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""
