"""CLI commands of the envs area: `ldmctl library list|probe|spaces`, `env check`, `bench env-api|env-server`."""

from __future__ import annotations

import typer

from ldm_core.cli.bench import bench_app
from ldm_core.cli.common import console, fail, print_json_line
from ldm_core.cli.output import Column, Format, OutputOption, emit, table_of

library_app = typer.Typer(help="Environment libraries: list the catalog, probe a library.", no_args_is_help=True)
env_app = typer.Typer(help="Single environments: check one through the Environments API.", no_args_is_help=True)
ISOLATION_HELP = "override the library's isolation: inprocess, subprocess or venv"


@library_app.command("list")
def list_cmd(output: OutputOption = Format.table) -> None:
    """Show the built-in libraries (name, isolation, API, env selection; `-o wide` adds Python and packages)."""
    from ldm_core.envs.libraries import builtin_libraries

    rows = []
    for name, lib in sorted(builtin_libraries().items()):
        s = lib.spec
        envs = ", ".join(s.envIds) if s.envIds else f"{s.envPrefix or ''}{s.envRegex or ''} (max {s.maxEnvs})"
        rows.append(
            {
                "name": name,
                "isolation": s.isolation,
                "api": s.api,
                "python": s.python,
                "packages": list(s.packages),
                "envs": envs,
            }
        )
    columns = [
        Column("name", lambda r: r["name"]),
        Column("isolation", lambda r: r["isolation"]),
        Column("api", lambda r: r["api"]),
        Column("python", lambda r: r["python"], wide_only=True),
        Column("packages", lambda r: " ".join(r["packages"]), wide_only=True, flexible=True),
        Column("envs", lambda r: r["envs"], flexible=True),
    ]
    emit(rows, output, lambda wide: [table_of(rows, columns, wide=wide, title="environment libraries")])


@library_app.command("probe")
def probe_cmd(
    name: str = typer.Argument(..., help="built-in library name or an EnvLibrary YAML path"),
    store: str | None = typer.Option(None, "--store", help="storage URI (default: the library's spec.storage)"),
    max_envs: int | None = typer.Option(None, "--max", min=1, help="check at most this many envs"),
    isolation: str | None = typer.Option(None, "--isolation", help=ISOLATION_HELP),
) -> None:
    """Enumerate the library's envs through its server, `check_env` each remotely, write catalogs/<name>.json."""
    from ldm_core.envs.libraries import get_library
    from ldm_core.envs.probe import probe_library, summarize

    try:
        lib = get_library(name)
    except ValueError as exc:
        fail(exc)
    summary = summarize(probe_library(lib, store, max_envs, isolation))
    if summary["error"]:
        console.print(f"[bold red]library {lib.metadata.name} failed:[/] {summary['error']}", highlight=False)
    for env_id, error in summary["failures"].items():
        console.print(f"[red]✗ {env_id}[/]: {error}", highlight=False)
    for env_id in summary["no_time_limit"]:
        console.print(
            f"[yellow]! {env_id}[/]: no time limit (episodes may never end): set the library's defaultMaxEpisodeSteps",
            highlight=False,
        )
    console.print(f"{summary['ok']}/{summary['envs']} envs passed; catalog: {summary['catalog']}")
    print_json_line(summary)
    if summary["error"]:
        raise typer.Exit(1)


@library_app.command("spaces")
def spaces_cmd(
    names: list[str] = typer.Argument(None, help="built-in libraries (default: all of them)"),
    write: bool = typer.Option(False, "--write", help="write them into the catalog's spaces.json (a checkout)"),
) -> None:
    """The observation and action spaces of the built-in libraries' envs, read from the real envs (the data the
    spec checks use without a probe catalog)."""
    from ldm_core.envs import catalog_spaces
    from ldm_core.envs.libraries import builtin_libraries

    known = builtin_libraries()
    for name in names or []:
        if name not in known:
            fail(f"NAMES: {name!r} is not a built-in library ({', '.join(sorted(known))})")
    content = catalog_spaces.generate(names or list(known), log=console.print)
    if write:
        if names:  # the other libraries keep their stored spaces
            content["libraries"] = {**catalog_spaces.builtin_spaces(), **content["libraries"]}
        console.print(f"wrote {catalog_spaces.write(content)}")
    print_json_line({lib: len(envs) for lib, envs in content["libraries"].items()})


@env_app.command("check")
def check_cmd(
    library: str = typer.Argument(..., help="built-in library name or an EnvLibrary YAML path"),
    env_id: str = typer.Argument(..., help="the env id, e.g. CartPole-v1"),
    isolation: str | None = typer.Option(None, "--isolation", help=ISOLATION_HELP),
) -> None:
    """Run Gymnasium's check_env on one env through the remote client and print the verdict."""
    from ldm_core.envs.libraries import get_library
    from ldm_core.envs.probe import check_one

    try:
        lib = get_library(library)
    except ValueError as exc:
        fail(exc)
    record = check_one(lib, env_id, isolation)
    if record["ok"]:
        console.print(
            f"[bold green]PASS[/] {library}/{env_id}: {record['modality']} observations, "
            f"{record['action_kind']} actions",
            highlight=False,
        )
    else:
        console.print(f"[bold red]FAIL[/] {library}/{env_id}: {record['error']}", highlight=False)
    print_json_line(record)
    if not record["ok"]:
        raise typer.Exit(1)


@bench_app.command("env-api")
def bench_env_api(
    rtt_steps: int = typer.Option(5000, help="single-env steps timed for the round-trip median"),
    batch_steps: int = typer.Option(300, help="batched steps of the 64-env vector (each side)"),
    ppo_steps: int = typer.Option(20_000, help="PPO timesteps (each side); e.g. 4096 for a quick run"),
    ppo_rounds: int = typer.Option(5, min=1, help="interleaved PPO runs of each headline side (best one kept)"),
    quick: bool = typer.Option(
        False, "--quick", help="small budgets: 2000 RTT steps, 100 batches, 4096 PPO steps, 2 PPO rounds"
    ),
) -> None:
    """CartPole-v1 through the Environments API vs in-process, side by side: RTT, 64-env batch, SB3 PPO."""
    from ldm_core.bench.env_api import run_env_api_bench

    if quick:
        rtt_steps, batch_steps, ppo_steps, ppo_rounds = 2000, 100, 4096, 2
    print_json_line(run_env_api_bench(rtt_steps, batch_steps, ppo_steps, ppo_rounds, log=console.print))


@bench_app.command("env-server")
def bench_env_server(
    steps: int = typer.Option(3000, help="single-env steps timed per round and side"),
    connections: int = typer.Option(50, help="new connections timed per round and side"),
    pairs: int = typer.Option(5, min=1, help="interleaved paired rounds"),
) -> None:
    """A TCP server's child process per connection vs the in-thread path it replaced: step round trip, connect."""
    from ldm_core.bench.env_server import run_env_server_bench

    print_json_line(run_env_server_bench(steps, connections, pairs, log=console.print))


def register(app: typer.Typer) -> None:
    """Add this area's commands (and its `bench` commands) to the CLI."""
    app.add_typer(library_app, name="library")
    app.add_typer(env_app, name="env")
