"""CLI commands of the 'autorl' area: candidates, sweeps, datasets, and `bench recording`."""

from __future__ import annotations

from enum import StrEnum

import typer
from rich.table import Table

from ldm_core.cli.bench import PairsOption, bench_app
from ldm_core.cli.common import (
    EndpointOption,
    RegionOption,
    StoreOption,
    console,
    dns_names,
    fail,
    out,
    print_json_line,
)
from ldm_core.cli.output import Column, Format, OutputOption, emit, emit_data, table_of
from ldm_core.errors import EXIT_TEMPORARY

# `dataset show` reads every shard of a dataset up to this size (checksums); of a larger one only the manifests
# and that each shard exists (`dataset verify` reads everything).
SHOW_VERIFY_TRANSITIONS = 2_000_000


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
    def candidates_list(output: OutputOption = Format.table) -> None:
        """Print the candidates (algorithm, class, non-default hyperparameters, action spaces)."""
        from ldm_core.autorl.candidates import CANDIDATES

        rows = [c.to_json() for c in CANDIDATES.values()]
        columns = [
            Column("id", lambda r: r["id"]),
            Column("algorithm", lambda r: r["algorithm"]),
            Column("class", lambda r: r["class"], wide_only=True),
            Column(
                "non-default hyperparameters",
                lambda r: ", ".join(f"{k}={v}" for k, v in r["kwargs"].items()) or "None",
                flexible=True,
            ),
            Column("actions", lambda r: "/".join(r["actions"]), flexible=True),
        ]
        emit(rows, output, lambda wide: [table_of(rows, columns, wide=wide)])

    @sweep_app.command("show")
    def sweep_show(
        name: str = typer.Argument(..., help="sweep name", callback=dns_names),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        output: SweepFormat = typer.Option(
            SweepFormat.table, "-o", "--output", help="table, wide, json, yaml, or zoo (rl-zoo3 hyperparameters)"
        ),
    ) -> None:
        """Show a sweep's trial table, pairwise matrix, ranking and selection (`-o zoo`: the selected candidates
        as rl-zoo3 hyperparameter YAML)."""
        from ldm_core.layout import sweep_result_key
        from ldm_core.storage import ObjectNotFound

        st = _store(store, endpoint, region)
        try:
            result = st.get_json(sweep_result_key(name))
        except ObjectNotFound:
            fail(f"sweep {name!r} has no result at {st.url(sweep_result_key(name))}", EXIT_TEMPORARY)
        if output == SweepFormat.zoo:
            print(_zoo_yaml(st, name, result), end="")
            return
        if emit_data(result, Format(output.value)):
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
            matrix.add_row(
                a, *["·" if a == b else str(ranking["pairwise"][a][b]) for b in order], str(ranking["points"][a])
            )
        out.print(matrix)
        for f in result["failed"]:
            out.print(f"[red]failed[/] {f.get('id', '')}: {f.get('error')}", highlight=False)
        out.print(f"selection (top {result['topN']}): {', '.join(result['selection'])}")
        _show_run_versions(st, name)

    @dataset_app.command("build")
    def dataset_build(
        name: str = typer.Argument(..., help="dataset name", callback=dns_names),
        sweep: list[str] = typer.Option(
            [], "--sweep", help="include the reference runs of this sweep", callback=dns_names
        ),
        run: list[str] = typer.Option([], "--run", help="include this run id", callback=dns_names),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        alpha: float = typer.Option(0.05, help="level of the improvement test"),
        tolerance: float = typer.Option(0.05, help="keep runs within this fraction of the env's poor→best span"),
        final_policy_check: bool = typer.Option(
            True,
            "--final-policy-check/--paper-rules-only",
            help="beyond the paper: also drop runs whose final deterministic policy falls short of their training",
        ),
        final_tolerance: float = typer.Option(
            0.25, help="final-policy check: fraction of the run's poor→reference span"
        ),
        convert: bool = typer.Option(
            False,
            "--convert",
            help="also rewrite the runs considered that are stored in an older shard format "
            "as the current one (faster to read; see docs/dataset-format.md)",
        ),
    ) -> None:
        """Curate runs (all complete runs when no --sweep/--run) into datasets/NAME/manifest.json."""
        from ldm_core.autorl.curate import build_dataset
        from ldm_core.data.schema import FORMAT_VERSION
        from ldm_core.storage import StorageError

        try:
            ds = build_dataset(
                _store(store, endpoint, region),
                name,
                sweeps=sweep,
                run_ids=run,
                alpha=alpha,
                tolerance=tolerance,
                final_policy_check=final_policy_check,
                final_tolerance=final_tolerance,
                convert=convert,
            )
        except (ValueError, StorageError) as exc:
            fail(exc)
        if ds.rules["converted"]:
            console.print(f"converted {len(ds.rules['converted'])} run(s) to shard format {FORMAT_VERSION}")
        _show_dataset(ds)

    @dataset_app.command("show")
    def dataset_show(
        name: str = typer.Argument(..., help="dataset name", callback=dns_names),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        output: OutputOption = Format.table,
    ) -> None:
        """Per-library / per-env transition counts of a dataset and why runs were dropped; notices a missing or
        invalid run manifest or shard (the checksums: `ldmctl dataset verify`)."""
        from ldm_core.data.verify import verify_dataset

        st = _store(store, endpoint, region)
        ds = _load_dataset_or_fail(st, name)
        if not emit_data(ds.model_dump(mode="json"), output):
            _show_dataset(ds)
        deep = sum(r.transitions for r in ds.runs) <= SHOW_VERIFY_TRANSITIONS  # small: read every shard too
        _report_problems(
            verify_dataset(st, name, deep=deep),
            "" if deep else f"; check every checksum with: ldmctl dataset verify {name}",
        )

    @dataset_app.command("verify")
    def dataset_verify(
        name: str = typer.Argument(..., help="dataset name", callback=dns_names),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
        included_only: bool = typer.Option(False, "--included-only", help="only the runs curation kept"),
    ) -> None:
        """Check every object of a dataset — its manifest, each run manifest, every shard's sha256, rows and
        columns — and name each bad one (exit status 1 when there is one)."""
        from rich.progress import Progress

        from ldm_core.data.verify import verify_dataset

        st = _store(store, endpoint, region)
        ds = _load_dataset_or_fail(st, name)
        total = sum(1 for r in ds.runs if r.included or not included_only)
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task(f"verifying {name}", total=None)
            report = verify_dataset(
                st,
                name,
                included_only=included_only,
                on_object=lambda url: bar.update(task, advance=1, description=url[-60:]),
            )
        _report_problems(report, "")
        out.print(
            f"dataset {name}: {report.runs} runs (of {total}), {report.shards} shards, "
            f"{report.transitions:,} transitions verified: ok",
            highlight=False,
        )

    @dataset_app.command("export")
    def dataset_export(
        name: str = typer.Argument(..., help="dataset name", callback=dns_names),
        directory: str = typer.Argument(..., help="directory to write the exported datasets into"),
        fmt: str = typer.Option("minari", "--format", help="export format: minari | hf"),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
    ) -> None:
        """Export the included runs of a dataset: `minari` — one Minari dataset per run (`minari.load_dataset`
        reads it with MINARI_DATASETS_PATH=DIRECTORY); `hf` — Parquet files with float-list columns and a dataset
        card (`datasets.load_dataset("parquet", data_files=…)`, one config per env)."""
        from ldm_core.autorl.curate import load_dataset
        from ldm_core.storage import ObjectNotFound

        exports = {"minari": ("minari", "minari"), "hf": ("datasets", "hf")}
        if fmt not in exports:
            fail(f"--format: unknown export format {fmt!r} (known: {', '.join(exports)})")
        st = _store(store, endpoint, region)
        try:
            ds = load_dataset(st, name)
        except ObjectNotFound as exc:
            fail(exc)
        package, extra = exports[fmt]
        try:
            __import__(package)
        except ImportError:
            fail(f"the {fmt} export needs the {package} package: pip install 'ldm[{extra}]'")
        if fmt == "hf":
            from ldm_core.data.hf_export import export_hf

            for env in export_hf(st, ds, directory):
                out.print(
                    f"{env.config}: {env.runs} run(s), {env.transitions:,} transitions in {env.files} file(s)",
                    highlight=False,
                )
            out.print(f"dataset card: {directory.rstrip('/')}/README.md", highlight=False)
            return
        from ldm_core.data.minari_export import export_minari

        for run in export_minari(st, ds, directory):
            out.print(f"{run.dataset_id}: {run.episodes} episodes, {run.steps} steps → {run.path}", highlight=False)

    @bench_app.command("recording")
    def bench_recording(
        steps: int = typer.Option(50_000, help="PPO training transitions per run"),
        num_envs: int = typer.Option(8, "--envs", help="sub-envs"),
        pairs: PairsOption = 5,
        vec: str = typer.Option("sb3", help="sb3: SB3 DummyVecEnv; ldm: the Environments API's VecEnv"),
        profile_dir: str = typer.Option(None, "--profile-dir", help="also cProfile one run of each side here"),
    ) -> None:
        """Recording overhead on SB3 PPO CartPole-v1, relabel and shard-write throughput (final line JSON)."""
        from ldm_core.bench.recording import run

        print_json_line(
            run(
                steps=steps,
                num_envs=num_envs,
                pairs=pairs,
                vec=vec,
                profile_dir=profile_dir,
                log=lambda m: console.print(m, highlight=False),
            )
        )

    @bench_app.command("learner-wrappers")
    def bench_learner_wrappers(
        library: str = typer.Option("atari", help="library whose learnerWrappers are compared with none"),
        env_id: str = typer.Option("ALE/Pong-v5", "--env", help="env of the library"),
        candidate: str = typer.Option("C1", help="candidate id (C1: A2C, 5 steps per update)"),
        budget: int = typer.Option(400, help="transitions per trial"),
        pairs: PairsOption = 5,
    ) -> None:
        """Trial steps/s with the library's learner wrappers vs raw observations, paired (final line JSON)."""
        from ldm_core.bench.learner import run

        print_json_line(
            run(library, env_id, candidate, budget, pairs=pairs, log=lambda m: console.print(m, highlight=False))
        )


class SweepFormat(StrEnum):
    """`sweep show`'s output formats: the list/show formats and rl-zoo3's hyperparameter YAML."""

    table = "table"
    wide = "wide"
    json = "json"
    yaml = "yaml"
    zoo = "zoo"


def _zoo_yaml(st, sweep: str, result: dict) -> str:
    """The selected candidates of a sweep as rl-zoo3 hyperparameter YAML (`ldm_core.autorl.zoo`)."""
    from ldm_core.autorl.zoo import zoo_hyperparams
    from ldm_core.data.shards import load_manifest
    from ldm_core.layout import catalog_key, manifest_key, sweep_runs_key, trial_key

    selected = set(result["selection"])
    trials = [st.get_json(trial_key(sweep, t["id"])) for t in result["trials"] if t["candidate"] in selected]
    run_ids = st.get_json(sweep_runs_key(sweep)) if st.exists(sweep_runs_key(sweep)) else []
    runs = [load_manifest(st, rid) for rid in run_ids if st.exists(manifest_key(rid))]
    catalog = st.get_json(catalog_key(result["library"])) if st.exists(catalog_key(result["library"])) else None
    return zoo_hyperparams(result, trials, runs, catalog)


def _load_dataset_or_fail(store, name: str):
    """The dataset manifest, or an error line naming it (missing, unreadable or invalid)."""
    from ldm_core.autorl.curate import load_dataset
    from ldm_core.layout import dataset_key
    from ldm_core.storage import StorageError

    try:
        return load_dataset(store, name)
    except StorageError as exc:
        fail(exc)
    except ValueError as exc:
        fail(f"dataset manifest {store.url(dataset_key(name))} is invalid: {str(exc).splitlines()[0]}")


def _report_problems(report, hint: str) -> None:
    """Print each bad object of a verification as an error line and exit 1 when there is one."""
    if report.ok:
        return
    for problem in report.problems:
        console.print(f"[bold red]bad:[/] {problem.url}: {problem.reason}", highlight=False, soft_wrap=True)
    fail(f"dataset {report.dataset}: {len(report.problems)} bad object(s){hint}", EXIT_TEMPORARY)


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
    _show_final_policy_check(ds)
    if ds.rules.get("unfinished"):
        out.print(f"unfinished runs left out: {', '.join(ds.rules['unfinished'])}")


def _show_final_policy_check(ds) -> None:
    """The final-policy check (beyond the paper), apart from the paper's rules: both numbers per run."""
    judged = [r for r in ds.runs if r.final_policy_mean is not None]
    if not ds.rules.get("final_policy_check", False):
        out.print("final-policy check: off (the paper's curation rules alone)")
        return
    table = Table(
        "run",
        "env",
        "candidate",
        "last-10% training",
        "final policy",
        "verdict",
        title=f"final-policy check (beyond the paper; tolerance {ds.rules.get('final_tolerance')} of "
        "the run's poor→reference span)",
    )
    for r in judged:
        table.add_row(
            r.run_id,
            r.env_id,
            r.candidate,
            f"{r.last10_mean:.4g}",
            f"{r.final_policy_mean:.4g}",
            "[red]dropped[/]" if r.final_policy_dropped else "passes",
        )
    out.print(table)
    unjudged = len(ds.runs) - len(judged)
    if unjudged:
        out.print(f"{unjudged} run(s) have no final-policy evaluation (written before it existed): not judged")


def _show_run_versions(st, sweep: str) -> None:
    """The package versions recorded in the manifests of a sweep's reference runs (one line per distinct set)."""
    from ldm_core.data.shards import load_manifest
    from ldm_core.layout import manifest_key, sweep_runs_key

    if not st.exists(sweep_runs_key(sweep)):
        return
    seen: dict[tuple, list[str]] = {}
    for rid in st.get_json(sweep_runs_key(sweep)):
        if st.exists(manifest_key(rid)):
            versions = load_manifest(st, rid).versions
            seen.setdefault(tuple(sorted(versions.items())), []).append(rid)
    for pinned, rids in seen.items():
        text = ", ".join(f"{k} {v}" for k, v in pinned) or "not recorded (runs predate it)"
        out.print(f"versions ({len(rids)} reference run(s)): {text}", highlight=False)
