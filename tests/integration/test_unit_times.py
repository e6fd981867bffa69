"""Per-unit wall and CPU time from the local pool: a unit's CPU time is its worker's and its children's, and a
unit that starts alone gets every CPU while one started beside others gets its share."""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import time

import pytest

from ldm_core.pipeline.local import Pool
from ldm_core.pipeline.usage import Meter, UnitTime, by_kind, slowest


def burn(seconds: float, child_seconds: float, out: str) -> None:
    """`Pool.spawn`'s target: spin `seconds` of CPU here and `child_seconds` in a child process; write the
    affinity it ran with to `out`."""
    with open(out, "w") as f:
        f.write(",".join(map(str, sorted(os.sched_getaffinity(0)))))
    code = f"import time\nt = time.process_time()\nwhile time.process_time() - t < {child_seconds}: pass"
    subprocess.run([sys.executable, "-c", code], check=True)
    t = time.process_time()
    while time.process_time() - t < seconds:
        pass


def linger(seconds: float) -> None:
    """`Pool.spawn`'s target: done at once, then its process takes `seconds` to exit (as torch's shutdown does)."""
    atexit.register(time.sleep, seconds)


def _wait(pool: Pool) -> None:
    deadline = time.monotonic() + 120
    while pool.running:
        pool.finished()
        assert time.monotonic() < deadline
        time.sleep(0.02)


def test_a_units_cpu_time_holds_its_children(tmp_path):
    pool = Pool(2)
    meter = Meter()
    pool.spawn("a", burn, (0.4, 0.3, str(tmp_path / "a")), alone=False)
    pool.spawn("b", burn, (0.1, 0.1, str(tmp_path / "b")))
    _wait(pool)
    wall, cpu = meter.lap()
    times = {tag: (w, c, code) for tag, w, c, code in pool.times}
    assert times["a"][1] >= 0.7 and times["b"][1] >= 0.2  # the spin and its child's spin, plus start-up
    assert times["a"][2] == 0 and times["a"][0] > 0
    assert cpu >= times["a"][1] + times["b"][1] - 0.01  # this process's total holds both units
    units = [UnitTime("X/x", "trial", tag, w, c, code) for tag, (w, c, code) in times.items()]
    assert by_kind(units)["trial"]["units"] == 2 and slowest(units, 1)[0].id == "a"


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_unit_started_alone_gets_every_cpu(tmp_path):
    pool = Pool(2)
    pool.spawn("alone", burn, (0.0, 0.0, str(tmp_path / "alone")), alone=True)
    _wait(pool)
    pool.spawn("first", burn, (0.5, 0.0, str(tmp_path / "first")), alone=False)
    pool.spawn("second", burn, (0.0, 0.0, str(tmp_path / "second")), alone=True)  # not alone: "first" runs
    _wait(pool)
    every = ",".join(map(str, sorted(os.sched_getaffinity(0))))
    assert (tmp_path / "alone").read_text() == every
    assert (tmp_path / "first").read_text() != every and (tmp_path / "second").read_text() != every


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_unit_whose_predecessor_is_only_exiting_gets_every_cpu(tmp_path):
    pool = Pool(2)
    pool.spawn("exiting", linger, (1.5,), alone=True)
    deadline = time.monotonic() + 60
    while pool.busy():  # its work is done (reported) but its process is still there
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert pool.running and not pool.finished()
    pool.spawn("next", burn, (0.0, 0.0, str(tmp_path / "next")), alone=True)
    _wait(pool)
    assert (tmp_path / "next").read_text() == ",".join(map(str, sorted(os.sched_getaffinity(0))))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_unit_whose_predecessor_has_recorded_its_result_gets_every_cpu(tmp_path):
    """The executor knows from storage that a running unit is finishing (`finishing`): it does not count."""
    pool = Pool(2)
    pool.spawn("recorded", burn, (1.0, 0.0, str(tmp_path / "recorded")), alone=True)
    pool.spawn("next", burn, (0.0, 0.0, str(tmp_path / "next")), alone=True, finishing=lambda tag: tag == "recorded")
    _wait(pool)
    every = ",".join(map(str, sorted(os.sched_getaffinity(0))))
    assert (tmp_path / "next").read_text() == every
