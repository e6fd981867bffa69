"""Interleaved paired rounds: how every `ldmctl bench …` measures a wall-time ratio on a shared, noisy machine.

A single "A then B" (or best-of-k per side) cannot tell a real difference from the machine's drift: on the
shared VMs the same in-process PPO run moves between 4.4 s and 6.3 s within minutes. So each ratio is taken
in **pairs**: round k measures A and B back to back (A first in even rounds, B first in odd ones, so a
steady drift or a first-runner penalty falls on both sides alike) and yields one ratio a_k / b_k. Other load
hits both halves of a pair nearly equally, so the *paired* ratios are far steadier than either side alone.
The headline is the median of the paired ratios; their min and max and the load average before and after the
rounds are printed beside it, so one run says how far it can be trusted (a max − min wider than the effect
measured means: rerun on a quieter machine, or with more pairs).

`paired_rounds` runs the rounds; `PairedRatio.summary` is the JSON a bench prints beside its headline
(``<headline>_paired``), and `load_average` the ``loadavg`` field.
"""

from __future__ import annotations

import os
import resource
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_PAIRS = 5


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (rounded), as /proc/loadavg gives them."""
    return [round(x, 2) for x in os.getloadavg()]


def peak_rss_mb(pid: int | None = None) -> float:
    """The peak RSS in MB (VmHWM) of process `pid`, this one by default (ru_maxrss would carry the parent's over
    fork + exec)."""
    for line in Path(f"/proc/{pid or 'self'}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 if pid is None else 0.0  # non-Linux: KiB


@dataclass
class PairedRatio:
    """The per-pair measurements of sides A and B, their ratios a/b, and the load around the rounds."""

    a: list[float] = field(default_factory=list)
    b: list[float] = field(default_factory=list)
    load_before: list[float] = field(default_factory=list)
    load_after: list[float] = field(default_factory=list)

    @property
    def ratios(self) -> list[float]:
        """a_k / b_k for every pair k."""
        return [x / y for x, y in zip(self.a, self.b, strict=True)]

    @property
    def median(self) -> float:
        """The median of the paired ratios (the headline)."""
        return statistics.median(self.ratios)

    def summary(self, offset: float = 0.0, digits: int = 4) -> dict:
        """``{median, min, max, ratios, pairs}`` of the ratios minus `offset` (1 for an "overhead"), plus the
        load average before and after the rounds."""
        r = [x - offset for x in self.ratios]
        return {
            "median": round(statistics.median(r), digits),
            "min": round(min(r), digits),
            "max": round(max(r), digits),
            "ratios": [round(x, digits) for x in r],
            "pairs": len(r),
            "loadavg_before": self.load_before,
            "loadavg_after": self.load_after,
        }


def paired_rounds(
    measure_a: Callable[[], float],
    measure_b: Callable[[], float],
    pairs: int = DEFAULT_PAIRS,
    log: Callable[[str], None] | None = None,
    label: str = "",
) -> PairedRatio:
    """Run `pairs` rounds of (A, B) — A first in even rounds, B first in odd ones — and return the measurements.

    Each `measure_*` returns one figure (seconds, or a rate: the ratio is whatever a/b means to the caller).
    """
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    out = PairedRatio(load_before=load_average())
    for k in range(pairs):
        if k % 2 == 0:
            a = measure_a()
            b = measure_b()
        else:
            b = measure_b()
            a = measure_a()
        out.a.append(a)
        out.b.append(b)
        if log is not None:
            log(f"{label} pair {k + 1}/{pairs}: {a:.4g} / {b:.4g} = {a / b:.4f} (load {os.getloadavg()[0]:.2f})")
    out.load_after = load_average()
    return out
