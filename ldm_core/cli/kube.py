"""`ldmctl get|status|logs|delete|crds`: LDM resources on a cluster (kubeconfig or in-cluster)."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from ldm_core.cli.common import console, fail, out
from ldm_core.errors import EXIT_TEMPORARY


def _age(created: str | None) -> str:
    from ldm_core.kube.lifecycle import timestamp

    if not created:
        return "-"
    seconds = dt.datetime.now(dt.UTC) - timestamp(created)
    s = int(seconds.total_seconds())
    return f"{s // 86400}d" if s >= 86400 else f"{s // 3600}h" if s >= 3600 else f"{s // 60}m" if s >= 60 else f"{s}s"


def resource_table(items: list[dict[str, Any]], kind: str) -> Table:
    """A kubectl-like table: name, the kind's own columns, phase, progress, age."""
    from ldm_core.kube.crds import KIND_INFO

    info = KIND_INFO[kind]
    table = Table(title=f"{info.plural}", header_style="bold")
    for col in ["NAME", *(c[0].upper() for c in info.columns), "PHASE", "PROGRESS", "AGE"]:
        table.add_column(col)
    for item in items:
        spec, status = item.get("spec", {}), item.get("status") or {}
        own = [str(spec.get(path.split(".")[-1], "")) for _, _, path in info.columns]
        table.add_row(
            item["metadata"]["name"],
            *own,
            status.get("phase", "Pending"),
            status.get("progress") or "",
            _age(item["metadata"].get("creationTimestamp")),
        )
    return table


def _cluster_call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        fail(exc)
    except Exception as exc:
        fail(f"cluster: {getattr(exc, 'reason', '')} {getattr(exc, 'body', '') or exc}".strip(), EXIT_TEMPORARY)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the CLI."""

    @app.command()
    def get(
        kind: str = typer.Argument(..., help="envlib | sweep | refrun | ptjob (or the full kind)"),
        name: str = typer.Argument(None, help="one resource"),
        namespace: str = typer.Option(None, "-n", "--namespace"),
        output: str = typer.Option("", "-o", "--output", help="json | yaml"),
    ) -> None:
        """List LDM resources of KIND with phase and progress."""
        from ldm_core.kube import client

        items = _cluster_call(client.list_resources, kind, name, namespace)
        if output in ("json", "yaml"):
            import yaml

            print(json.dumps(items, indent=2) if output == "json" else yaml.safe_dump(items, sort_keys=False))
            return
        out.print(resource_table(items, client._kind_of(kind)))

    @app.command()
    def status(
        kind: str = typer.Argument(..., help="envlib | sweep | refrun | ptjob"),
        name: str = typer.Argument(None),
        namespace: str = typer.Option(None, "-n", "--namespace"),
    ) -> None:
        """Phase, progress and conditions of LDM resources (all of KIND, or NAME)."""
        from ldm_core.kube import client

        items = _cluster_call(client.list_resources, kind, name, namespace)
        out.print(resource_table(items, client._kind_of(kind)))
        for item in items:
            st = item.get("status") or {}
            conds = Table(title=f"{item['metadata']['name']}: conditions", header_style="bold")
            for col in ("TYPE", "STATUS", "REASON", "MESSAGE", "SINCE"):
                conds.add_column(col)
            for c in st.get("conditions", []):
                conds.add_row(
                    c.get("type", ""),
                    c.get("status", ""),
                    c.get("reason", ""),
                    c.get("message", ""),
                    c.get("lastTransitionTime", ""),
                )
            out.print(conds)
            extra = {k: v for k, v in st.items() if k not in ("phase", "progress", "conditions")}
            if extra:
                out.print_json(json.dumps(extra, default=str))

    @app.command()
    def logs(
        kind: str = typer.Argument(...),
        name: str = typer.Argument(...),
        namespace: str = typer.Option(None, "-n", "--namespace"),
        container: str = typer.Option("", "-c", "--container", help="trainer | env-server | pytorch"),
        tail: int = typer.Option(200, "--tail"),
        store: str = typer.Option(
            None, "--store", help="a local run's store: only where its TensorBoard logs are (no cluster needed)"
        ),
    ) -> None:
        """Logs of the work-unit pods of a resource, then where its SB3 TensorBoard logs are (a sweep's trials and
        reference runs, a reference run's; written with `spec.tensorboard`)."""
        from ldm_core.autorl.tblogs import tensorboard_links
        from ldm_core.kube import client
        from ldm_core.storage import StorageError, open_store

        if store is None:
            print(_cluster_call(client.unit_logs, kind, name, namespace, container, tail) or "(no pods yet)")
        try:
            resolved = client._kind_of(kind)
            if store is None:
                (item,) = _cluster_call(client.list_resources, kind, name, namespace)
                storage = item.get("spec", {}).get("storage") or {}
                st = open_store(storage.get("uri", "./ldm-store"), endpoint=storage.get("endpoint"))
            else:
                st = open_store(store)
            links = tensorboard_links(st, resolved, name)
        except ValueError as exc:
            fail(str(exc), code=2)
        except StorageError as exc:
            fail(f"TensorBoard logs: {exc}", EXIT_TEMPORARY)
        for url in links:
            out.print(f"TensorBoard: {url}", highlight=False, soft_wrap=True)
        if store is not None and not links:
            out.print(f"{kind}/{name}: no TensorBoard logs in {st.url('')} (spec.tensorboard: true writes them)")

    @app.command()
    def delete(
        kind: str = typer.Argument(...),
        name: str = typer.Argument(...),
        namespace: str = typer.Option(None, "-n", "--namespace"),
    ) -> None:
        """Delete a resource; its Jobs, PyTorchJobs and RefPolicyRuns are garbage-collected with it."""
        from ldm_core.kube import client

        _cluster_call(client.delete_resource, kind, name, namespace)
        console.print(f"{kind}/{name} deleted")

    @app.command()
    def crds(out_dir: Path = typer.Option(None, "--out", help="write one file per CRD here (charts/ldm/crds)")) -> None:
        """Print the CRDs generated from the specs (or write them into --out)."""
        from ldm_core.kube.crds import render_all, write_crds

        if out_dir is None:
            print(render_all(), end="")
            return
        for path in write_crds(out_dir):
            print(path)
