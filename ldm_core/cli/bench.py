"""`ldmctl bench …`: performance measurements; each prints a final JSON line with ratios against a baseline.

Areas add their own bench commands to `bench_app` from their `register()`. Every bench whose headline is a
wall-time ratio takes `--pairs` (interleaved paired rounds, `ldm_core.bench.paired`) and prints the paired
ratios' median (the headline), min, max and the load average beside it.
"""

from typing import Annotated

import typer

bench_app = typer.Typer(help="Measure performance (final line of output is JSON).", no_args_is_help=True)

PairsOption = Annotated[
    int,
    typer.Option(
        "--pairs", min=1, help="interleaved paired rounds (A then B, then B then A, …); the headline is their median"
    ),
]


@bench_app.command("operator")
def bench_operator_cmd(
    children: int = typer.Option(10_000, "--children", min=2, help="trial Jobs of the one CandidateSweep"),
    rate: float = typer.Option(20.0, help="child Jobs completed per second in the steady window"),
    duration: float = typer.Option(60.0, help="seconds of the steady window (completions: rate × duration)"),
    interval: float = typer.Option(10.0, help="the baseline's timer interval (LDM_OPERATOR_INTERVAL)"),
    baseline: bool = typer.Option(True, "--baseline/--no-baseline", help="also measure the poll design"),
    quick: bool = typer.Option(False, "--quick", help="50 children, 5/s for 6 s, a 2 s baseline timer"),
) -> None:
    """The real operator against kmock: N child Jobs finishing at a steady rate, event-driven vs the poll design."""
    try:
        from ldm_core.bench.operator import QUICK, bench_operator
        from ldm_core.testing import emulator  # noqa: F401  (kmock: a test dependency)
    except ImportError as exc:
        from ldm_core.cli.common import fail

        fail(exc)
    from ldm_core.cli.common import console, print_json_line

    if quick:
        children, rate, duration, interval = int(QUICK["children"]), QUICK["rate"], QUICK["duration"], 2.0
    modes = ("events", "poll") if baseline else ("events",)
    print_json_line(bench_operator(children, rate, duration, interval, modes, progress=console.print))
