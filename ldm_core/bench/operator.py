"""`ldmctl bench operator --children N`: the real operator against kmock, N child Jobs finishing at a steady rate.

For each design — `events` (watches, the default) and `poll` (one timer per resource LISTing its children every
`LDM_OPERATOR_INTERVAL`, the previous design: the baseline) — a fresh emulator, a fresh `python -m ldm_operator`
process, and a CandidateSweep with N trials (one env, one candidate, N seeds: N trial Jobs, created at once).
The bench plays the Job controller: it runs the probe unit for real, then, once the N trial Jobs exist, completes
`rate` of them per second for `duration` seconds (each trial's result written to storage as the unit would, then
the Job's status patched Complete) while it polls the sweep's `status.progress`.

Measured over that steady window, at the emulator (the operator's requests only, by verb): LIST requests per
minute and all requests per completed child; from each completion to the first status showing it, p50 / p95
seconds; and the operator process's peak RSS (VmHWM). The pods' stuck check is switched off in both designs
(the emulator has no pods); the operator keeps one watch connection for the whole run, and the bench LISTs the
Jobs only once the emulator has counted the operator's N creates (the emulator is single-threaded: the bench
must not load it while the operator is timed on it). Final line: JSON with the events figures, the same under
`baseline`, and ratios.
"""

from __future__ import annotations

import json
import re
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from ldm_core.bench.paired import peak_rss_mb

QUICK = {"children": 50, "rate": 5.0, "duration": 6.0}
PROGRESS = re.compile(r"trials (\d+)/(\d+)")


def _unit_arg(job: dict[str, Any]) -> dict[str, Any]:
    args = job["spec"]["template"]["spec"]["containers"][0]["args"]
    return dict(json.loads(args[args.index("--unit") + 1]))


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q * len(ordered)))], 3)


def _trial_result(unit: dict[str, Any], index: int) -> dict[str, Any]:
    """What a trial unit stores (`TrialResult`), with made-up returns: the training is not what is measured."""
    from ldm_core.autorl.trial import TrialResult  # imported before the steady window (numpy, SB3: seconds)

    a = unit["args"]
    returns = [float(10 + (index * 7 + k) % 40) for k in range(20)]
    return TrialResult(
        id=unit["id"],
        library=a["library"]["metadata"]["name"],
        env_id=a["env_id"],
        candidate=a["candidate"],
        seed=int(a["seed"]),
        budget=int(a["budget"]),
        num_envs=int(a["num_envs"]),
        returns=returns,
        last10=returns[-2:],
        score=sum(returns[-2:]) / 2,
        transitions=int(a["budget"]),
    ).to_json()


class _StatusWatch(threading.Thread):
    """Polls the sweep's progress; records when each count of finished trials was first shown."""

    def __init__(self, cluster: Any, name: str) -> None:
        super().__init__(daemon=True)
        self.cluster, self.name = cluster, name
        self.shown: dict[int, float] = {}  # trials done → first time the status said so
        self.done = 0
        self.stop = threading.Event()

    def run(self) -> None:
        from ldm_core.specs import GROUP_VERSION

        while not self.stop.is_set():
            status = self.cluster.get(GROUP_VERSION, "CandidateSweep", self.name).get("status") or {}
            match = PROGRESS.search(str(status.get("progress", "")))
            if match:
                done, now = int(match.group(1)), time.monotonic()
                for k in range(self.done + 1, done + 1):
                    self.shown.setdefault(k, now)
                self.done = max(self.done, done)
            self.stop.wait(0.05)


def run_design(
    mode: str,
    children: int,
    rate: float,
    duration: float,
    workdir: Path,
    interval: float,
    progress: Any = print,
    catalog: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Measure one design (`events` or `poll`) → its figures, and under `catalog` the probe's (key, catalog).

    With `catalog` (from an earlier design's run) the store already holds it and no probe Job is made."""
    from ldm_core.pipeline.units import Unit
    from ldm_core.pipeline.worker import run_unit
    from ldm_core.specs import GROUP_VERSION
    from ldm_core.storage import open_store
    from ldm_core.testing.emulator import NS, Cluster, Operator, wait_for

    workdir.mkdir(parents=True, exist_ok=True)
    store = str(workdir / "store")
    cluster = Cluster()
    op = Operator(
        cluster.kubeconfig(workdir / "kubeconfig.json"),
        workdir / "operator.log",
        {
            "LDM_OPERATOR_MODE": mode,
            "LDM_STORAGE_URI": store,
            "LDM_OPERATOR_INTERVAL": str(interval),
            # One watch connection for the whole run: kmock ignores a reconnecting watch's resourceVersion and
            # replays every object as ADDED (10,000 Job bodies), which an API server does not do.
            "LDM_WATCH_TIMEOUT": "86400",
            "LDM_STUCK_AFTER_S": "86400",
            "LDM_API_TIMEOUT_S": "120",
        },
    )
    try:
        op.start()
        wait_for("the operator's liveness endpoint", op.alive, 60)
        t_start = time.monotonic()
        if catalog is not None:
            open_store(store).put_json(catalog["key"], catalog["catalog"])
        cluster.create(
            {
                "apiVersion": GROUP_VERSION,
                "kind": "CandidateSweep",
                "metadata": {"name": "bench", "namespace": NS},
                "spec": {
                    "library": "classic-control",
                    "envs": ["CartPole-v1"],
                    "refEnvs": ["CartPole-v1"],
                    "candidates": ["C1"],
                    "budget": 1000,
                    "numEnvs": 1,
                    "seeds": list(range(children)),
                    "storage": {"uri": store},
                },
            }
        )

        def jobs() -> list[dict[str, Any]]:
            return [
                j for j in cluster.list("batch/v1", "Job") if j["metadata"]["labels"].get("ldm.dev/owner") == "bench"
            ]

        probe_jobs = int(catalog is None)  # this run's probe Job: one of the Jobs the operator creates
        if catalog is None:
            probe = wait_for("the probe Job", lambda: [j for j in jobs() if _unit_arg(j)["kind"] == "probe"], 120)[0]
            run_unit(_unit_arg(probe))  # the real probe (one env): the sweep's catalog
            key = _unit_arg(probe)["done_key"]
            catalog = {"key": key, "catalog": open_store(store).get_json(key)}
            when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            cluster.patch_status(
                {**probe, "apiVersion": "batch/v1", "kind": "Job"},
                {"conditions": [{"type": "Complete", "status": "True", "lastTransitionTime": when}], "succeeded": 1},
            )
        progress(f"[{mode}] catalog in storage; waiting for {children} trial Jobs")
        ramp_timeout = 600 + children * 0.2
        # The pass that creates the trial Jobs writes 'trials 0/N' after them: poll that (a GET), not the Job list.
        wait_for(
            "the sweep's status 'trials 0/N'",
            lambda: PROGRESS.search(
                str((cluster.get(GROUP_VERSION, "CandidateSweep", "bench").get("status") or {}).get("progress", ""))
            ),
            ramp_timeout,
        )
        deadline = time.monotonic() + ramp_timeout
        # Until the operator has asked to create them all (its requests, counted by the emulator), no LIST: a LIST
        # of thousands of Jobs every few seconds would load the single-threaded emulator the operator is timed on.
        while cluster.emulator.counts_by_plural[("CREATE", "jobs")] < children + probe_jobs:
            if time.monotonic() > deadline:
                break
            time.sleep(1.0)
        while len(trials := [j for j in jobs() if _unit_arg(j)["kind"] == "trial"]) < children:
            if time.monotonic() > deadline:
                raise TimeoutError(f"only {len(trials)} of {children} trial Jobs after {ramp_timeout:.0f}s")
            time.sleep(2.0)
        ramp_s = time.monotonic() - t_start
        progress(f"[{mode}] {len(trials)} trial Jobs after {ramp_s:.0f}s; completing {rate}/s for {duration}s")

        count = min(children - 1, max(1, int(rate * duration)))
        _trial_result(_unit_arg(trials[0]), 0)  # its imports, outside the window
        watcher = _StatusWatch(cluster, "bench")
        watcher.start()
        time.sleep(max(2.0, 1.5 * interval if mode == "poll" else 2.0))  # let the ramp's passes settle
        before, t0 = dict(cluster.emulator.counts), time.monotonic()
        finished: list[float] = []
        for i, job in enumerate(trials[:count]):
            due = t0 + i / rate
            time.sleep(max(0.0, due - time.monotonic()))
            unit = Unit.from_json(_unit_arg(job))
            open_store(store).put_json(unit.done_key, _trial_result(unit.to_json(), i))
            when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            cluster.patch_status(
                {**job, "apiVersion": "batch/v1", "kind": "Job"},
                {"conditions": [{"type": "Complete", "status": "True", "lastTransitionTime": when}], "succeeded": 1},
            )
            finished.append(time.monotonic())
        wait_for(f"the status showing {count} trials done", lambda: watcher.done >= count, 120 + 3 * interval)
        t1 = time.monotonic()
        after = dict(cluster.emulator.counts)
        watcher.stop.set()
        watcher.join(5)
        window_min = (t1 - t0) / 60
        delta = {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)}
        latencies = [watcher.shown[k + 1] - finished[k] for k in range(count) if k + 1 in watcher.shown]
        rss = round(peak_rss_mb(op.proc.pid), 1) if op.proc else 0.0
        return {
            "children": children,
            "completed": count,
            "window_s": round(t1 - t0, 1),
            "ramp_s": round(ramp_s, 1),
            "list_per_min_steady": round(delta.get("LIST", 0) / window_min, 2),
            "requests_per_child_event": round(sum(delta.values()) / count, 2),
            "requests_by_verb": {k: v for k, v in sorted(delta.items()) if v},
            "status_p50_s": _percentile(latencies, 0.5),
            "status_p95_s": _percentile(latencies, 0.95),
            "status_mean_s": round(statistics.fmean(latencies), 3) if latencies else None,
            "rss_mb": rss,
            "catalog": catalog,
        }
    finally:
        op.stop()
        cluster.close()


def bench_operator(
    children: int,
    rate: float,
    duration: float,
    interval: float = 10.0,
    modes: tuple[str, ...] = ("events", "poll"),
    progress: Any = print,
) -> dict[str, Any]:
    """Both designs one after the other in this process (events first) → the final JSON document."""
    import os

    load = os.getloadavg()
    results: dict[str, dict[str, Any]] = {}
    catalog = None
    with tempfile.TemporaryDirectory(prefix="ldm-bench-operator-") as tmp:
        for mode in modes:
            results[mode] = run_design(mode, children, rate, duration, Path(tmp) / mode, interval, progress, catalog)
            catalog = results[mode].pop("catalog")
    out: dict[str, Any] = dict(results.get("events", {}))
    if "poll" in results:
        out["baseline"] = {"design": f"poll (timer every {interval:g}s, LIST per pass)", **results["poll"]}
        base = results["poll"]
        ratios = {}
        for key in ("list_per_min_steady", "requests_per_child_event", "status_p50_s", "status_p95_s", "rss_mb"):
            if out.get(key) is not None and base.get(key):
                ratios[key] = round(out[key] / base[key], 4)
        out["ratios_events_over_baseline"] = ratios
    out["load_avg"] = [round(x, 2) for x in (*load, *os.getloadavg())]
    return out
