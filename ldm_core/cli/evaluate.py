"""CLI commands of the 'evaluate' area: `ldmctl evaluate`, `ldmctl report`, `ldmctl quickstart`."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from ldm_core.cli.common import console, dns_names, fail, out


def _print_summary(summary: dict, title: str) -> None:
    """The headline figures of a report on the terminal."""
    table = Table(title=title, show_header=True)
    for col in ("env", "normalized"):
        table.add_column(col)
    for env, score in sorted(summary["scores"].items()):
        table.add_row(env, "—" if score is None else f"{100 * score:.0f}%")
    out.print(table)
    ci = summary.get("iqm_ci95")
    iqm = "—" if summary["iqm"] is None else f"{100 * summary['iqm']:.0f}%"
    ci_s = f" (95% CI {100 * ci[0]:.0f}% – {100 * ci[1]:.0f}%)" if ci else ""
    out.print(
        f"envs ≥ 80%: [bold]{summary['at_least_80pct']}[/] of {summary['envs']} · "
        f"≥ 100%: [bold]{summary['at_least_100pct']}[/] · IQM {iqm}{ci_s}",
        highlight=False,
    )


def _print_times(times: dict) -> None:
    """Where the quickstart's time went: per stage wall and CPU seconds and the units' CPU by kind, the units
    that took the most CPU, and the load average the run saw (wall time depends on it, CPU time hardly)."""
    table = Table(title="time per stage", show_header=True)
    for col in ("stage", "wall s", "CPU s", "units: count × kind (CPU s)"):
        table.add_column(col)
    for stage, d in times["stages"].items():
        kinds = ", ".join(f"{k['units']} × {kind} ({k['cpu_s']:.0f})" for kind, k in d["units"].items())
        table.add_row(stage, f"{d['wall_s']:.0f}", f"{d['cpu_s']:.0f}", kinds)
    table.add_row("[bold]total", f"[bold]{times['wall_s']['total']:.0f}", f"[bold]{times['cpu_s']['total']:.0f}", "")
    out.print(table)
    from ldm_core.pipeline.usage import UnitTime, slowest

    units = [UnitTime(**u) for u in times["units"]]
    out.print(
        "most CPU: "
        + ", ".join(f"{u.kind} {u.id} {u.cpu_s or 0:.0f} s (wall {u.wall_s:.0f} s)" for u in slowest(units, 5)),
        highlight=False,
    )
    load = times["load_average"]
    out.print(
        f"{times['cpus']} CPUs; load average (1, 5, 15 min) at start {load['start']}, at end {load['end']}",
        highlight=False,
    )


def _progress_report(models: list[str], compare: bool, output: str, label: str, as_json: bool) -> None:
    """`ldmctl report --progress M` / `--progress --compare M1 M2 …`: the training-progress figure(s)."""
    from ldm_core.evaluate import progress
    from ldm_core.evaluate.job import EvaluationError, resolve_model
    from ldm_core.storage import open_store

    try:
        jobs = [(m, resolve_model(m)[1]) for m in models]
    except EvaluationError as exc:
        fail(exc)
    if compare:
        if len(jobs) < 2:
            fail("--compare needs at least two models")
        try:
            files = progress.compare_progress(open_store(output), jobs, name=label)
        except ValueError as exc:
            fail(exc)
        points = {m: progress.training_progress(s) for m, s in jobs}
    else:
        if len(jobs) != 1:
            fail("one MODEL, or --compare M1 M2 …")
        files = progress.write_progress_report(jobs[0][1], models[0])
        if not files:
            fail(f"{models[0]}: no evaluation during training (set spec.evaluateEvery)")
        points = {models[0]: progress.training_progress(jobs[0][1])}
    if as_json:
        print(json.dumps({"files": files, "points": points}))
        return
    for m, rows in points.items():
        out.print(
            f"[bold]{m}[/]: "
            + ", ".join(
                f"{r['transitions'] or r['step']:,}: {r['at_least_80pct']}/{r['envs']} ≥ 80%, "
                f"{r['at_least_100pct']} ≥ 100%"
                for r in rows
            ),
            highlight=False,
        )
    out.print("\n".join(f"{k}: {v}" for k, v in files.items()), highlight=False)


def _load_evaluation(model: str, name: str | None):
    from ldm_core.evaluate.job import EvaluationError, resolve_model
    from ldm_core.evaluate.result import EVAL_PREFIX, EvaluationResult, evaluation_key

    try:
        _, store = resolve_model(model)
    except EvaluationError as exc:
        fail(exc)
    names = sorted(k.split("/")[1] for k in store.list(f"{EVAL_PREFIX}/") if k.endswith("/evaluation.json"))
    if name is None:
        if len(names) != 1:
            fail(
                f"{model}: {'no evaluation yet (run `ldmctl evaluate`)' if not names else ''}"
                + (f"several evaluations ({', '.join(names)}): pick one with --name" if len(names) > 1 else "")
            )
        name = names[0]
    elif name not in names:
        fail(f"{model}: no evaluation named {name!r} (have: {', '.join(names) or 'none'})")
    return store, EvaluationResult.model_validate(store.get_json(evaluation_key(name)))


def register(app: typer.Typer) -> None:
    """Add this area's commands to the CLI."""

    @app.command()
    def evaluate(
        model: str = typer.Argument(None, help="PretrainJob output / checkpoint folder / model name"),
        file: Path = typer.Option(
            None,
            "-f",
            "--filename",
            exists=True,
            dir_okay=False,
            help="a PretrainJob YAML: evaluate its output by its spec.evaluation",
        ),
        dataset: str = typer.Option(
            None,
            "--dataset",
            help="dataset manifest URI (the normalisation anchors); default: the one MODEL was trained on",
        ),
        envs: list[str] = typer.Option(None, "--env", help="'library/env_id' (repeat); default: all of the dataset"),
        rollouts: int = typer.Option(2, min=1, help="fresh rollouts per env"),
        episodes: int = typer.Option(10, min=1, help="episodes per rollout"),
        seed: int = typer.Option(1000, help="env seed of the first rollout (rollout r uses seed + r)"),
        max_steps: int = typer.Option(None, "--max-steps", min=1, help="cap on steps per episode"),
        name: str = typer.Option(
            None, "--name", help="evaluation name (default: the job / model folder name)", callback=dns_names
        ),
        device: str = typer.Option("cpu", help="torch device"),
        force: bool = typer.Option(False, "--force", help="re-run even if this evaluation is already stored"),
    ) -> None:
        """Evaluate a pretrained LDM by the paper's protocol and write its report (next to the model)."""
        from ldm_core.evaluate.job import (
            EvaluationError,
            evaluate_model,
            report_summary,
            resolve_model,
            run_evaluation,
            trained_on,
        )
        from ldm_core.specs import EvaluationSpec, PretrainJob, SpecError, load_documents

        try:
            if file is not None:
                jobs = [r for r in load_documents(file) if isinstance(r, PretrainJob)]
                if len(jobs) != 1:
                    fail(f"{file}: expected one PretrainJob, found {len(jobs)}")
                summary = run_evaluation(jobs[0], device=device, force=force)
            else:
                if model is None:
                    fail("give MODEL (and --dataset unless it is a PretrainJob output), or -f pretrain.yaml")
                model_uri, store = resolve_model(model)
                dataset = dataset or trained_on(store)
                spec = EvaluationSpec(
                    rollouts=rollouts, episodes=episodes, envs=envs or [], seed=seed, maxStepsPerEpisode=max_steps
                )
                eval_name = name or Path(store.uri.rstrip("/")).name
                result = evaluate_model(model_uri, dataset, spec, store, eval_name, device=device, force=force)
                summary = report_summary(store, result)
        except (EvaluationError, SpecError, ValueError) as exc:
            fail(exc)
        _print_summary(summary, f"evaluation {summary['name']}")
        out.print(f"report: {summary['report']}\nhtml:   {summary['html']}", highlight=False)

    @app.command()
    def report(
        models: list[str] = typer.Argument(..., help="model(s): PretrainJob output, checkpoint folder or name"),
        compare: bool = typer.Option(False, "--compare", help="overlay the threshold curves of several models"),
        name: str = typer.Option(
            None, "--name", help="which evaluation of the model (when it has several)", callback=dns_names
        ),
        output: str = typer.Option("./ldm-store", "--out", help="with --compare: store for compare/<name>.*"),
        label: str = typer.Option("compare", "--label", help="with --compare: file name of the comparison"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as one JSON line"),
        progress_: bool = typer.Option(
            False,
            "--progress",
            help="envs ≥ 80% / ≥ 100% against transitions "
            "processed, from the evaluations during training (spec.evaluateEvery)",
        ),
    ) -> None:
        """Write and show the report of an evaluated model, or (--compare M1 M2 …) overlay several models."""
        from ldm_core.evaluate import report as rep
        from ldm_core.evaluate.job import report_summary
        from ldm_core.storage import open_store

        if progress_:
            _progress_report(models, compare, output, label, as_json)
            return
        if not compare:
            if len(models) != 1:
                fail("one MODEL, or --compare M1 M2 …")
            store, result = _load_evaluation(models[0], name)
            rep.write_report(store, result)
            summary = report_summary(store, result)
            if as_json:
                print(json.dumps(summary, default=str))
                return
            _print_summary(summary, f"evaluation {result.name} of {result.model}")
            out.print(
                f"report: {summary['report']}\nhtml:   {summary['html']}\npng:    {summary['png']}", highlight=False
            )
            return
        if len(models) < 2:
            fail("--compare needs at least two models")
        results = []
        for m in models:
            _, r = _load_evaluation(m, name)
            results.append(r.model_copy(update={"name": m}))  # label each curve by the argument given
        files = rep.compare(open_store(output), results, name=label)
        if as_json:
            print(json.dumps(files))
            return
        out.print("\n".join(f"{k}: {v}" for k, v in files.items()), highlight=False)

    @app.command()
    def quickstart(
        full: bool = typer.Option(False, "--full", help="the paper's settings (3M transitions, top-3, 308M)"),
        file: Path = typer.Option(
            None,
            "-f",
            "--filename",
            exists=True,
            dir_okay=False,
            help="a pipeline file (CandidateSweeps + one PretrainJob, and the EnvLibraries "
            "they use) instead of the suite",
        ),
        store: str = typer.Option("./ldm-store", "--store", help="where everything is written (the record)"),
        export: Path = typer.Option(None, "--export", help="write the suite's YAML to this file and stop"),
    ) -> None:
        """The whole pipeline on this machine: onboard → sweep → reference runs → curate → pretrain → evaluate
        → report. Resumable: a second run reuses every finished stage from storage."""
        from ldm_core.pipeline import quickstart as qs
        from ldm_core.specs import SpecError

        try:
            resources = qs.load_pipeline(str(file)) if file else qs.build_resources(store, full=full)
        except SpecError as exc:
            fail(exc)
        if export is not None:
            export.write_text(qs.to_yaml(resources))
            console.print(f"wrote {export}")
            return
        if full:
            qs.use_local_gpus(resources)
        summary = qs.run_pipeline(resources)
        ev = summary["stages"]["evaluate"]
        _print_summary(ev, "quickstart")
        _print_times(summary["time"])
        out.print(f"[bold]report:[/] {ev['report']}\n[bold]html:[/]   {ev['html']}", highlight=False)
