"""The local executor: the pipeline's state machines (`ldm_core.pipeline.machine`) on this machine.

`LocalExecutor.run` steps every resource (those of the file and the children they create, e.g. a sweep's
RefPolicyRuns, held in memory) and translates the actions: a RunUnit becomes a spawned worker process running
`ldm_core.pipeline.worker.run_unit`, a WriteJSON a write to storage, a CreateResource one more resource to step.
What runs next is the planner's decision only, exactly as on a cluster.

Each work unit runs in its own (spawned) process, at most `parallelism` at once (default: one per core), so a
unit that crashes — even hard, e.g. a segfaulting env — fails alone: its reason is recorded and shown, and the
rest goes on. A transient failure is retried after a backoff (`LDM_MAX_RETRIES`, default 2;
`LDM_RETRY_BACKOFF_S`, default 1 s, doubling); a deterministic one is not.

When several units run at once, each gets its own share of the CPUs (Linux affinity), which its env server
inherits: a trainer and its server then take turns on their own CPUs instead of waking each other across the
machine, and no unit's server polls on a CPU another unit needs (see ldm_core.envs.launch). A unit that starts
with nothing else running or queued (pretraining, the evaluation) gets every CPU.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, NoReturn

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ldm_core import layout, procs
from ldm_core.errors import EXIT_PERMANENT, exit_code
from ldm_core.leases import clear_dead
from ldm_core.pipeline import machine
from ldm_core.pipeline.units import Unit, is_done, store_of
from ldm_core.pipeline.usage import UnitTime, children_cpu_s
from ldm_core.pipeline.worker import run_unit
from ldm_core.settings import runtime
from ldm_core.specs import EnvLibrary, Resource, SpecError
from ldm_core.specs.common import StorageRef
from ldm_core.specs.refpolicy import RefPolicyRun
from ldm_core.specs.sweep import CandidateSweep
from ldm_core.storage import ObjectNotFound, StorageError, Store

console = Console(stderr=True)


# --- the process pool -------------------------------------------------------------------------------------
def _end_worker(exc: BaseException, report: Connection) -> NoReturn:
    """End a worker on `exc`: its error line goes to the parent through `report` first (a store that cannot take
    the failure record, a full disk, must not hide the first error), then it exits with its class's status."""
    if isinstance(exc, Exception):
        try:
            report.send(f"{type(exc).__name__}: {exc}")
        except (OSError, ValueError):
            pass
    procs.work_done()
    raise SystemExit(exit_code(exc)) from exc


def worker_main(target: Callable[..., object], args: tuple, report: Connection, cpus: set[int] | None) -> None:
    """The pool's worker process: run `target(*args)` on the CPUs `cpus`; on an error, its line goes to the
    parent through `report` and the exit status says whether a retry can help (`_end_worker`). The executor's
    target is `run_unit`, which records the unit's own failure."""
    procs.worker_setup()  # dies with its parent, SIGTERM runs cleanup: a unit's lease is released (ldm_core.procs)
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    try:
        target(*args)
        report.send(None)  # done: the pool stops counting this process as busy while it exits (`Pool.busy`)
        procs.work_done()
    except BaseException as exc:
        _end_worker(exc, report)


def cpu_shares(width: int) -> list[set[int]] | None:
    """`width` CPU sets that split this process's CPUs evenly (several per set when there are more CPUs than
    slots, one CPU shared by several slots when there are fewer); None where affinity is unavailable or there is
    only one slot."""
    if width < 2 or not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < width:
        return [{cpus[k % len(cpus)]} for k in range(width)]
    size = len(cpus) // width
    return [set(cpus[k * size : (k + 1) * size]) for k in range(width)]


class Pool:
    """At most `width` worker processes, each on its own CPU share; the one place processes are spawned."""

    def __init__(self, width: int) -> None:
        self.width = max(width, 1)
        self.ctx = mp.get_context("spawn")
        self.shares = cpu_shares(self.width)
        self.running: dict[Any, tuple[Any, int, Connection]] = {}  # process → (tag, slot, its error line's pipe)
        self.started: dict[Any, float] = {}  # process → when it started (perf_counter)
        self.times: list[tuple[Any, float, float | None, int | None]] = []  # (tag, wall s, CPU s, exit code)
        self.ended: list[tuple[Any, int | None, str | None]] = []  # reaped by `spawn`, not yet returned

    def free(self) -> bool:
        """Whether a slot is free."""
        return len(self.running) < self.width

    def busy(self, finishing: Callable[[Any], bool] | None = None) -> int:
        """Processes still at work: not those that have reported their end (done, or their error line) and are
        only exiting, nor those whose tag `finishing` says is finishing (its result already recorded). The planner
        moves on as soon as a unit's result is in storage, before its process has gone (lease release, torch's
        shutdown), and the next unit must not take a CPU share for it."""
        return sum(
            not reader.poll() and not (finishing is not None and finishing(tag))
            for tag, _, reader in self.running.values()
        )

    def spawn(
        self,
        tag: Any,
        target: Callable[..., object],
        args: tuple,
        alone: bool = False,
        finishing: Callable[[Any], bool] | None = None,
    ) -> None:
        """Start `target(*args)` in a new worker process (`worker_main`) on a free slot and its CPU share. `alone`:
        nothing else waits, so when nothing else is at work either (`busy`, with `finishing`) it gets every CPU
        rather than its slot's share (a lone pretraining or evaluation unit and its env servers would otherwise
        share one CPU of an idle machine)."""
        self.ended.extend(self._reap())  # before `start`, which would reap them unmeasured
        slot = min(set(range(self.width)) - {s for _, s, _ in self.running.values()})
        cpus = self.shares[slot] if self.shares and not (alone and not self.busy(finishing)) else None
        reader, report = self.ctx.Pipe(duplex=False)
        proc = self.ctx.Process(
            target=worker_main,
            args=(target, args, report, cpus),
            daemon=False,
            name=procs.describe(tag),
        )
        proc.start()
        report.close()
        self.running[proc] = (tag, slot, reader)
        self.started[proc] = time.perf_counter()

    def finished(self) -> list[tuple[Any, int | None, str | None]]:
        """(tag, exit code, the error line it reported or None) of every process that ended since the last call;
        each one's wall and CPU time (its own and its descendants', `usage`) go to `times`."""
        out, self.ended = [*self.ended, *self._reap()], []
        return out

    def _reap(self) -> list[tuple[Any, int | None, str | None]]:
        out = []
        for proc in list(self.running):
            # multiprocessing reaps ended children itself when it starts a process (spawn collects them first,
            # so that is rare): such a one's CPU time went uncounted, and it is recorded as unknown (None)
            reaped = getattr(proc._popen, "returncode", None) is not None
            before = children_cpu_s()
            if proc.is_alive():  # the call that reaps an ended process: its CPU time is what it adds
                continue
            proc.join()
            cpu = None if reaped else children_cpu_s() - before
            tag, _, reader = self.running.pop(proc)
            self.times.append((tag, time.perf_counter() - self.started.pop(proc), cpu, proc.exitcode))
            try:
                reported = reader.recv() if reader.poll() else None
            except (EOFError, OSError):
                reported = None
            reader.close()
            out.append((tag, proc.exitcode, reported))
        return out


def failure_reason(failure: tuple[dict[str, Any], str] | None, exitcode: int | None, reported: str | None) -> str:
    """Why a worker failed: the error line it reported (its first error, also where the store could not take
    the failure record), else the one recorded; a worker that died without a word gets that recorded now (best
    effort: a store that cannot take it must not hide why the worker died)."""
    if reported:
        return reported
    died = f"worker process died (exit code {exitcode})"
    if failure is None:
        return died
    storage, key = failure
    store = store_of(StorageRef.model_validate(storage))
    try:
        return store.get_json(key)["error"]
    except ObjectNotFound:
        pass
    except StorageError as exc:
        return f"{died}; its failure record is unreadable: {exc}"
    try:
        store.put_json(key, {"error": died})
    except StorageError:
        pass
    return died


# --- the executor -----------------------------------------------------------------------------------------
def resolver(documents: Sequence[Resource], stores: Callable[[], Sequence[Store]]) -> Callable[[str], EnvLibrary]:
    """Library name → EnvLibrary: a document of the file, else the spec recorded in a probe catalog of one of
    `stores` (a library applied earlier), else the built-in catalog; SpecError naming what exists otherwise."""
    given = {d.metadata.name: d for d in documents if isinstance(d, EnvLibrary)}

    def resolve(name: str) -> EnvLibrary:
        if name in given:
            return given[name]
        from ldm_core.envs.libraries import builtin_libraries

        builtin = builtin_libraries()
        if name in builtin:
            return builtin[name]
        for store in stores():
            try:
                catalog = store.get_json(layout.catalog_key(name))
            except ObjectNotFound:
                continue
            return EnvLibrary.model_validate({"metadata": {"name": name}, "spec": catalog["spec"]})
        raise SpecError(
            f"spec.library: no EnvLibrary {name!r} in the file, in a probe catalog of the store, or "
            f"built in ({', '.join(sorted(builtin))})"
        )

    return resolve


@dataclass
class _Attempts:
    count: int = 0
    retry_at: float = 0.0
    exhausted: str = ""


@dataclass
class LocalExecutor:
    """Steps resources with the planner and runs their units as local processes until nothing moves."""

    resources: list[Resource]
    parallelism: int | None = None
    max_retries: int = field(default_factory=lambda: runtime().max_retries)
    backoff_s: float = field(default_factory=lambda: runtime().retry_backoff_s)
    steps: dict[tuple[str, str], machine.Step] = field(default_factory=dict)
    libraries: Sequence[EnvLibrary] = ()  # resolvable by name like the file's EnvLibraries, but not stepped
    on_pass: Callable[[dict[tuple[str, str], machine.Step]], None] | None = None  # after every pass (progress)

    def __post_init__(self) -> None:
        self.items: dict[tuple[str, str], Resource] = {}
        for r in self.resources:
            self.items.setdefault((r.kind, r.metadata.name), r)
        self.pool = Pool(self.parallelism or os.cpu_count() or 1)
        self.queue: list[tuple[tuple[str, str], Unit]] = []
        self.in_flight: set[tuple[tuple[str, str], str]] = set()
        self.attempts: dict[tuple[tuple[str, str], str], _Attempts] = {}
        self._stores: dict[str, Store] = {}
        self.library = resolver([*self.resources, *self.libraries], lambda: list(self._stores.values()))

    def open_store(self, ref: StorageRef) -> Store:
        """One store object per URI."""
        if ref.uri not in self._stores:
            self._stores[ref.uri] = store_of(ref)
        return self._stores[ref.uri]

    def _recorded(self, tag: tuple[tuple[str, str], Unit]) -> bool:
        """Whether a running unit's result is already in storage (its process is only finishing)."""
        unit = tag[1]
        return is_done(unit, self.open_store(unit.storage))

    def observed(self, owner: tuple[str, str]) -> machine.Observed:
        """What the planner sees for `owner`: storage, its units in flight or exhausted, every phase."""
        states: dict[str, machine.UnitState] = {}
        for (o, uid), a in self.attempts.items():
            if o != owner:
                continue
            if a.exhausted:
                states[uid] = machine.UnitState("exhausted", a.exhausted)
            elif (o, uid) in self.in_flight or a.retry_at > time.monotonic():
                states[uid] = machine.UnitState("running")
        # a local trainer evaluates its own snapshots in processes (ldm_core.evaluate.progress)
        return machine.Observed(
            self.open_store,
            self.library,
            states,
            {k: s.phase for k, s in self.steps.items()},
            self.items,
            default_parallelism=self.pool.width,
            evaluate_snapshots=False,
            status=self.steps[owner].status if owner in self.steps else {},
        )

    def _apply(self, owner: tuple[str, str], step: machine.Step) -> bool:
        moved = False
        for action in step.actions:
            if isinstance(action, machine.WriteJSON):
                self.open_store(action.storage).put_json(action.key, action.value)
                moved = True
            elif isinstance(action, machine.CreateResource):
                key = (action.resource.kind, action.resource.metadata.name)
                if key not in self.items:
                    self.items[key] = action.resource
                    self.steps[key] = machine.Step("Pending", "Created")  # counted in flight from now on
                    moved = True
            elif isinstance(action, machine.RunUnit):
                tag = (owner, action.unit.id)
                if tag not in self.in_flight:
                    self.in_flight.add(tag)
                    self.attempts.setdefault(tag, _Attempts())
                    self.queue.append((owner, action.unit))
                    moved = True
        return moved

    def _finish(self, owner: tuple[str, str], unit: Unit, code: int | None, reported: str | None) -> None:
        tag = (owner, unit.id)
        self.in_flight.discard(tag)
        if code == 0:
            return
        reason = failure_reason((unit.args["storage"], unit.failure_key), code, reported)
        a = self.attempts[tag]
        a.count += 1
        if code == EXIT_PERMANENT or a.count > self.max_retries:
            a.exhausted = f"failed {a.count} time(s); last: {reason}"
            console.print(f"[red]failed[/] {owner[0]}/{owner[1]} {unit.kind} {unit.id}: {reason}", highlight=False)
        else:
            a.retry_at = time.monotonic() + self.backoff_s * 2 ** (a.count - 1)
            console.print(
                f"[yellow]retrying[/] {owner[0]}/{owner[1]} {unit.kind} {unit.id} (attempt {a.count + 1}): {reason}",
                highlight=False,
            )

    def unit_times(self) -> list[UnitTime]:
        """Wall and CPU time of every unit that ended so far, in the order they ended (retries included)."""
        return [
            UnitTime(f"{owner[0]}/{owner[1]}", unit.kind, unit.id, wall, cpu, code)
            for (owner, unit), wall, cpu, code in self.pool.times
        ]

    def run(self) -> dict[tuple[str, str], machine.Step]:
        """Step and run until every resource is terminal or waits on something no unit here will produce."""
        with Progress(
            TextColumn("[bold]{task.fields[name]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.description}"),
            console=console,
        ) as bar:
            tasks: dict[tuple[str, str], Any] = {}
            while True:
                moved = False
                for owner, resource in list(self.items.items()):
                    if owner in self.steps and self.steps[owner].phase in machine.TERMINAL:
                        continue
                    step = machine.step(resource, self.observed(owner))
                    old = self.steps.get(owner)
                    self.steps[owner] = step
                    moved |= self._apply(owner, step)
                    moved |= old is None or (old.phase, old.progress) != (step.phase, step.progress)
                    if owner not in tasks:
                        tasks[owner] = bar.add_task("", total=None, name=f"{owner[0]}/{owner[1]}")
                    bar.update(tasks[owner], description=f"{step.phase} {step.progress} {step.message}"[:100])
                    if step.phase in machine.TERMINAL:
                        bar.update(tasks[owner], total=1, completed=1)
                if self.on_pass is not None:
                    self.on_pass(self.steps)
                while self.queue and self.pool.free():
                    owner, unit = self.queue.pop(0)
                    self.pool.spawn(
                        (owner, unit), run_unit, (unit.to_json(),), alone=not self.queue, finishing=self._recorded
                    )
                for (owner, unit), code, reported in self.pool.finished():
                    self._finish(owner, unit, code, reported)
                    moved = True
                waiting = any(a.retry_at > time.monotonic() and not a.exhausted for a in self.attempts.values())
                if not moved and not self.pool.running and not self.queue and not waiting:
                    return self.steps
                time.sleep(0.05 if self.pool.running or waiting else 0)


def run_resources(resources: Sequence[Resource], parallelism: int | None = None) -> dict[str, Any]:
    """Run every resource of a file with one local executor → {"Kind/name": status summary}. After a run in which
    every resource succeeded, the dead leases of done units are cleared from their stores (`leases.clear_dead`:
    those of a run killed with -9 before this one)."""
    steps = LocalExecutor(list(resources), parallelism).run()
    if all(s.phase == "Succeeded" for s in steps.values()):
        uris = {r.spec.storage.model_dump_json(): r.spec.storage for r in resources if hasattr(r.spec, "storage")}
        for storage in uris.values():
            clear_dead(store_of(storage))
    return {
        f"{k}/{n}": {"phase": s.phase, "reason": s.reason, "message": s.message, "progress": s.progress, **s.status}
        for (k, n), s in steps.items()
    }


def require(steps: dict[tuple[str, str], machine.Step], key: tuple[str, str]) -> machine.Step:
    """The final step of resource `key`; RuntimeError with its reason unless it succeeded."""
    step = steps[key]
    if step.phase != "Succeeded":
        raise RuntimeError(f"{key[0]}/{key[1]}: {step.phase} ({step.reason}): {step.message}")
    return step


def run_sweep(resource: CandidateSweep) -> dict[str, Any]:
    """`ldmctl apply -f sweep.yaml --local`: probe → trials → ranking → reference runs → curated dataset."""
    return sweep_summary(resource, LocalExecutor([resource], resource.spec.parallelism).run())


def sweep_summary(resource: CandidateSweep, steps: dict[tuple[str, str], machine.Step]) -> dict[str, Any]:
    """What a finished sweep produced (trials, failures, selection, reference runs, dataset), from storage and
    the executor's final steps; RuntimeError unless it succeeded."""
    name = resource.metadata.name
    step = require(steps, ("CandidateSweep", name))
    store = store_of(resource.spec.storage)
    result = store.get_json(layout.sweep_result_key(name))
    run_ids = store.get_json(layout.sweep_runs_key(name))
    runs_failed = {rid: s.message for (k, rid), s in steps.items() if k == "RefPolicyRun" and s.phase == "Failed"}
    dataset = store.get_json(layout.dataset_key(resource.spec.dataset or name))
    return {
        "sweep": name,
        "trials": len(result["trials"]) + len(result["failed"]),
        "trials_failed": {f["id"]: f.get("error", "failed") for f in result["failed"]},
        "selection": result["selection"],
        "points": result["ranking"]["points"],
        "reference_runs": len(run_ids),
        "runs_failed": runs_failed,
        "dataset": step.status["dataset"],
        "dataset_runs_included": sum(r["included"] for r in dataset["runs"]),
    }


def run_refpolicy(resource: RefPolicyRun) -> dict[str, Any]:
    """`ldmctl apply -f run.yaml --local` for one RefPolicyRun (run as one unit here, in this process)."""
    from ldm_core.pipeline.units import refrun_unit

    lib = resolver([], lambda: [store_of(resource.spec.storage)])(resource.spec.library)
    return run_unit(refrun_unit(resource.spec, lib))
