"""`ldmctl bench …`: performance measurements; each prints a final JSON line with ratios against a baseline.

Areas add their own bench commands to `bench_app` from their `register()`.
"""

import typer

bench_app = typer.Typer(help="Measure performance (final line of output is JSON).", no_args_is_help=True)
