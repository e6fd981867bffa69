"""`ldmctl apply -f FILE [--local]`: run any resource document on one machine or submit it to a cluster."""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any, Callable

import typer

from ldm_core.cli.common import console, fail
from ldm_core.specs import Resource, SpecError, load_documents

# kind → "module:function" running that resource on this machine; each returns a summary dict.
LOCAL_RUNNERS = {
    "EnvLibrary": "ldm_core.envs.probe:apply_library",
    "CandidateSweep": "ldm_core.pipeline.local:run_sweep",
    "RefPolicyRun": "ldm_core.pipeline.local:run_refpolicy",
    "PretrainJob": "ldm_core.train.job:run_pretrain_job",
}


def _resolve(target: str) -> Callable[..., Any]:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def run_local(resource: Resource) -> dict[str, Any]:
    """Run one resource with the local executor."""
    return _resolve(LOCAL_RUNNERS[resource.kind])(resource)


def has_cluster() -> bool:
    """Whether a kubeconfig is present (KUBECONFIG or ~/.kube/config) or we run inside a cluster."""
    if os.environ.get("KUBERNETES_SERVICE_HOST"):
        return True
    cfg = os.environ.get("KUBECONFIG") or str(Path.home() / ".kube" / "config")
    return any(Path(p).is_file() for p in cfg.split(os.pathsep) if p)


def register(app: typer.Typer) -> None:
    """Add `apply` to the CLI."""

    @app.command()
    def apply(
        file: Path = typer.Option(..., "-f", "--filename", exists=True, dir_okay=False, help="YAML with resources"),
        local: bool = typer.Option(False, "--local", help="run here (local disk, local processes)"),
        dry_run: bool = typer.Option(False, "--dry-run", help="validate and print what would be created"),
        output: str = typer.Option("", "-o", "--output", help="with --dry-run: yaml"),
    ) -> None:
        """Validate the documents of FILE and run them (locally, or on the cluster when a kubeconfig exists)."""
        try:
            resources = load_documents(file)
        except SpecError as exc:
            fail(str(exc))
        if not local and (dry_run or has_cluster()):
            _resolve("ldm_core.kube.client:apply_resources")(resources, dry_run=dry_run, output=output)
            return
        if dry_run:
            for r in resources:
                console.print(f"{r.kind}/{r.metadata.name}: valid (local run)")
            return
        for r in resources:
            console.print(f"[bold]{r.kind}/{r.metadata.name}[/]: running locally")
            summary = run_local(r)
            console.print(summary)
