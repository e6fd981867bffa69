"""`ldmctl apply -f FILE [--local]`: run any resource document on one machine or submit it to a cluster."""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from ldm_core.cli.common import console, fail, out
from ldm_core.errors import EXIT_TEMPORARY
from ldm_core.specs import Resource, SpecError, load_documents
from ldm_core.specs.references import check_references


def _resolve(target: str) -> Callable[..., Any]:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def run_local(resources: list[Resource]) -> dict[str, Any]:
    """Run the resources of a file together with the local executor (the planner decides the order: a
    library before the sweep that uses it, a sweep before the PretrainJob that curates its runs)."""
    return _resolve("ldm_core.pipeline.local:run_resources")(resources)


def has_cluster() -> bool:
    """Whether a kubeconfig is present (KUBECONFIG or ~/.kube/config) or we run inside a cluster."""
    if os.environ.get("KUBERNETES_SERVICE_HOST"):
        return True
    cfg = os.environ.get("KUBECONFIG") or str(Path.home() / ".kube" / "config")
    return any(Path(p).is_file() for p in cfg.split(os.pathsep) if p)


def submit(
    resources: list[Resource],
    dry_run: bool = False,
    output: str = "",
    children: bool = False,
    values: Path | None = None,
    observe_store: str | None = None,
) -> None:
    """Submit resources to the cluster and say what happened; with `dry_run`, print what would be created.

    `--dry-run -o yaml|json` prints the resources and, with `children`, what the operator's first pass creates
    for them under a Helm install with the `values` file (`ldm_core.kube.dryrun`).
    """
    from ldm_core.kube import client

    if not dry_run:
        for what, verb in _cluster(client.apply_resources, resources):
            console.print(f"{what} {verb}")
        return
    docs, notes = _cluster(client.dry_run_documents, resources, children, values, observe_store)
    for note in notes:
        console.print(f"[yellow]note[/]: {note}")
    if output in ("yaml", "json"):
        import json

        import yaml

        text = (
            "---\n".join(yaml.safe_dump(d, sort_keys=False) for d in docs)
            if output == "yaml"
            else json.dumps(docs, indent=2)
        )
        out.print(text, highlight=False, markup=False, soft_wrap=True)
    else:
        for d in docs:
            console.print(f"{d['kind']}/{d['metadata']['name']}: valid (dry run, nothing submitted)")


def _cluster(fn: Callable[..., Any], *args: Any) -> Any:
    """Call a cluster-side function; a bad spec, bad values or an invalid manifest is an error naming it."""
    try:
        return fn(*args)
    except (SpecError, ValueError, RuntimeError) as exc:
        fail(exc)


def register(app: typer.Typer) -> None:
    """Add `apply` to the CLI."""

    @app.command()
    def apply(
        file: Path = typer.Option(..., "-f", "--filename", exists=True, dir_okay=False, help="YAML with resources"),
        local: bool = typer.Option(False, "--local", help="run here (local disk, local processes)"),
        dry_run: bool = typer.Option(False, "--dry-run", help="validate and print what would be created"),
        output: str = typer.Option("", "-o", "--output", help="with --dry-run: yaml | json"),
        children: bool = typer.Option(
            False,
            "--children",
            help="with --dry-run: also what the operator creates "
            "first for each resource (Jobs with sidecars, PyTorchJobs, RefPolicyRuns)",
        ),
        values: Path = typer.Option(
            None,
            "--values",
            exists=True,
            dir_okay=False,
            help="with --children: the Helm chart's values file (as for helm install -f)",
        ),
        observe_store: str = typer.Option(
            None,
            "--observe-store",
            help="with --children: read this store (e.g. "
            "one holding probe catalogs) instead of an empty one; nothing is written",
        ),
    ) -> None:
        """Validate the documents of FILE and run them (locally, or on the cluster when a kubeconfig exists)."""
        on_cluster = not local and (dry_run or has_cluster())
        try:
            resources = load_documents(file)
            check_references(resources, local=not on_cluster)
        except SpecError as exc:
            fail(exc)
        if on_cluster:
            submit(
                resources, dry_run=dry_run, output=output, children=children, values=values, observe_store=observe_store
            )
            return
        if dry_run:
            for r in resources:
                console.print(f"{r.kind}/{r.metadata.name}: valid (local run)")
            return
        console.print(f"[bold]running locally[/]: {', '.join(f'{r.kind}/{r.metadata.name}' for r in resources)}")
        summary = run_local(resources)
        console.print(summary)
        failed = [k for k, s in summary.items() if s["phase"] != "Succeeded"]
        if failed:
            fail(
                "not succeeded: "
                + "; ".join(
                    f"{k}: {summary[k]['phase']} ({summary[k]['reason']}) {summary[k]['message']}" for k in failed
                ),
                EXIT_TEMPORARY,  # a run that did not succeed (applying again resumes it), not a bad command line
            )
