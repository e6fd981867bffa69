"""CLI commands of the 'autorl' area: candidates, sweeps, datasets, and `bench recording`."""

from __future__ import annotations

import typer
from rich.table import Table

from ldm_core.cli.bench import bench_app
from ldm_core.cli.common import EndpointOption, RegionOption, StoreOption, fail, out, print_json_line


def _store(uri: str, endpoint: str | None, region: str | None):
    from ldm_core.storage import open_store

    return open_store(uri, endpoint=endpoint, region=region)


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""
    candidates_app = typer.Typer(help="The AutoRL candidate pool C1–C19.", no_args_is_help=True)
    sweep_app = typer.Typer(help="CandidateSweep results.", no_args_is_help=True)
    dataset_app = typer.Typer(help="Curated datasets of reference runs.", no_args_is_help=True)
    app.add_typer(candidates_app, name="candidates")
    app.add_typer(sweep_app, name="sweep")
    app.add_typer(dataset_app, name="dataset")

    @candidates_app.command("list")
    def candidates_list(as_json: bool = typer.Option(False, "--json", help="one JSON line")) -> None:
        """Print the candidates (algorithm, class, non-default hyperparameters, action spaces)."""
        from ldm_core.autorl.candidates import CANDIDATES

        if as_json:
            print_json_line([c.to_json() for c in CANDIDATES.values()])
            return
        table = Table("id", "algorithm", "class", "non-default hyperparameters", "actions")
        for c in CANDIDATES.values():
            kw = ", ".join(f"{k}={v}" for k, v in c.kwargs.items()) or "None"
            table.add_row(c.id, c.algorithm, c.cls, kw, "/".join(a.__name__ for a in c.actions))
        out.print(table)

    @sweep_app.command("show")
    def sweep_show(
        name: str = typer.Argument(..., help="sweep name"),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        as_json: bool = typer.Option(False, "--json", help="print the result as one JSON line"),
    ) -> None:
        """Show a sweep's trial table, pairwise matrix, ranking and selection."""
        from ldm_core.pipeline.plan import result_key
        from ldm_core.storage import ObjectNotFound

        st = _store(store, endpoint, region)
        try:
            result = st.get_json(result_key(name))
        except ObjectNotFound:
            fail(f"sweep {name!r} has no result at {st.url(result_key(name))}")
        if as_json:
            print_json_line(result)
            return
        trials = Table("trial", "env", "candidate", "seed", "episodes", "score", title=f"sweep {name} — trials")
        for t in result["trials"]:
            score = "-" if t["score"] is None else f"{t['score']:.2f}"
            trials.add_row(t["id"], t["env_id"], t["candidate"], str(t["seed"]), str(t["episodes"]), score)
        out.print(trials)
        ranking = result["ranking"]
        order = ranking["order"]
        matrix = Table("A \\ B", *order, "points", title="pairwise wins (envs where A > B significantly)")
        for a in order:
            matrix.add_row(a, *["·" if a == b else str(ranking["pairwise"][a][b]) for b in order],
                           str(ranking["points"][a]))
        out.print(matrix)
        for f in result["failed"]:
            out.print(f"[red]failed[/] {f.get('id', '')}: {f.get('error')}", highlight=False)
        out.print(f"selection (top {result['topN']}): {', '.join(result['selection'])}")

    @dataset_app.command("build")
    def dataset_build(
        name: str = typer.Argument(..., help="dataset name"),
        sweep: list[str] = typer.Option([], "--sweep", help="include the reference runs of this sweep"),
        run: list[str] = typer.Option([], "--run", help="include this run id"),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        alpha: float = typer.Option(0.05, help="level of the improvement test"),
        tolerance: float = typer.Option(0.05, help="keep runs within this fraction of the env's poor→best span"),
    ) -> None:
        """Curate runs (all complete runs when no --sweep/--run) into datasets/NAME/manifest.json."""
        from ldm_core.autorl.curate import build_dataset

        try:
            ds = build_dataset(_store(store, endpoint, region), name, sweeps=sweep, run_ids=run, alpha=alpha,
                               tolerance=tolerance)
        except ValueError as exc:
            fail(str(exc))
        _show_dataset(ds)

    @dataset_app.command("show")
    def dataset_show(
        name: str = typer.Argument(..., help="dataset name"),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        as_json: bool = typer.Option(False, "--json", help="print the manifest as one JSON line"),
    ) -> None:
        """Per-library / per-env transition counts of a dataset and why runs were dropped."""
        from ldm_core.autorl.curate import load_dataset
        from ldm_core.storage import ObjectNotFound

        try:
            ds = load_dataset(_store(store, endpoint, region), name)
        except ObjectNotFound as exc:
            fail(str(exc))
        if as_json:
            print_json_line(ds.model_dump(mode="json"))
        else:
            _show_dataset(ds)

    @bench_app.command("recording")
    def bench_recording(
        steps: int = typer.Option(50_000, help="PPO training transitions per run"),
        num_envs: int = typer.Option(8, "--envs", help="sub-envs"),
        repeats: int = typer.Option(2, help="runs per side (fastest kept)"),
        vec: str = typer.Option("sb3", help="sb3: SB3 DummyVecEnv; ldm: the Environments API's VecEnv"),
    ) -> None:
        """Recording overhead on SB3 PPO CartPole-v1, relabel and shard-write throughput (final line JSON)."""
        from ldm_core.bench.recording import run

        print_json_line(run(steps=steps, num_envs=num_envs, repeats=repeats, vec=vec))


def _show_dataset(ds) -> None:
    from collections import defaultdict

    counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0, 0])
    for r in ds.runs:
        c = counts[(r.library, r.env_id)]
        c[0] += r.transitions if r.included else 0
        c[1] += r.included
        c[2] += not r.included
    table = Table("library", "env", "transitions", "runs kept", "runs dropped", title=f"dataset {ds.name}")
    for (lib, env), (n, kept, dropped) in sorted(counts.items()):
        table.add_row(lib, env, f"{n:,}", str(kept), str(dropped))
    per_lib: dict[str, int] = defaultdict(int)
    for (lib, _), (n, _, _) in counts.items():
        per_lib[lib] += n
    out.print(table)
    for lib, n in sorted(per_lib.items()):
        out.print(f"library {lib}: {n:,} transitions")
    for r in ds.runs:
        if not r.included:
            out.print(f"[yellow]dropped[/] {r.run_id} ({r.env_id}, {r.candidate}): {r.reason}", highlight=False)
    if ds.rules.get("unfinished"):
        out.print(f"unfinished runs left out: {', '.join(ds.rules['unfinished'])}")
