"""Where a pipeline's time goes: wall and CPU time (user + system) per work unit and per stage.

CPU time is the sum over processes: this process's own and that of every descendant it has reaped — a unit's
worker, and through it the worker's env servers and evaluator processes (Linux charges a reaped child's own
children to it). A unit's CPU time is read off `RUSAGE_CHILDREN` around the one call that reaps its worker
(`Pool.finished`), so it holds exactly that worker and its descendants. On a machine shared with other work,
CPU time is the figure that does not depend on the load; wall time does (hence the load average beside it).
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any


def children_cpu_s() -> float:
    """User + system CPU seconds of every reaped descendant of this process so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def own_cpu_s() -> float:
    """User + system CPU seconds of this process alone so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def total_cpu_s() -> float:
    """User + system CPU seconds of this process and its reaped descendants so far."""
    return own_cpu_s() + children_cpu_s()


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages ([] where the platform has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


@dataclass(frozen=True)
class UnitTime:
    """One finished work unit: who ran it, its kind and id, its wall and CPU seconds, how it ended."""

    owner: str  # "Kind/name" of the resource the unit belongs to
    kind: str
    id: str
    wall_s: float
    cpu_s: float | None  # None: not measured (reaped by multiprocessing itself, `Pool._reap`)
    exit_code: int | None

    def to_json(self) -> dict[str, Any]:
        """The record as JSON, seconds rounded to 0.1."""
        d = asdict(self)
        d["wall_s"], d["cpu_s"] = round(self.wall_s, 1), None if self.cpu_s is None else round(self.cpu_s, 1)
        return d


class Meter:
    """Wall and CPU seconds since it was started (or last `lap`ped); CPU by `cpu_s` (default: this process and
    its reaped descendants)."""

    def __init__(self, cpu_s: Callable[[], float] = total_cpu_s) -> None:
        self.cpu_s = cpu_s
        self.wall0, self.cpu0 = time.perf_counter(), cpu_s()

    def lap(self) -> tuple[float, float]:
        """(wall, CPU) seconds since the start or the last lap; starts the next lap."""
        wall, cpu = time.perf_counter(), self.cpu_s()
        out = (wall - self.wall0, cpu - self.cpu0)
        self.wall0, self.cpu0 = wall, cpu
        return out


def by_kind(units: Iterable[UnitTime]) -> dict[str, dict[str, float]]:
    """Unit kind → {"units": count, "wall_s": summed wall, "cpu_s": summed CPU of those measured} (0.1 s)."""
    out: dict[str, dict[str, float]] = {}
    for u in units:
        d = out.setdefault(u.kind, {"units": 0, "wall_s": 0.0, "cpu_s": 0.0})
        d["units"] += 1
        d["wall_s"] += u.wall_s
        d["cpu_s"] += u.cpu_s or 0.0
    return {k: {**d, "wall_s": round(d["wall_s"], 1), "cpu_s": round(d["cpu_s"], 1)} for k, d in out.items()}


def slowest(units: Sequence[UnitTime], n: int = 10) -> list[UnitTime]:
    """The `n` units that took the most CPU time, most first."""
    return sorted(units, key=lambda u: -(u.cpu_s or 0.0))[:n]
