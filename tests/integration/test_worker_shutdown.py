"""Ctrl-C as a user sees it (issue 28 item 15): the interrupt line names units by their ids, a worker that is
already exiting when the stop's SIGTERM comes ends quietly, and `ldmctl … --help | head` ends without noise."""

from __future__ import annotations

import atexit
import subprocess
import sys
import time
from pathlib import Path

from ldm_core import procs
from ldm_core.pipeline.local import Pool
from ldm_core.pipeline.units import probe_unit
from ldm_core.specs import EnvLibrary, StorageRef


def exits_slowly(marker: str) -> None:
    """A worker's target whose interpreter shutdown takes a while (as torch's or multiprocessing's own
    atexit work does), writing `marker` when it has begun."""

    def slow_shutdown() -> None:
        Path(marker).write_text("exiting")
        time.sleep(3)

    atexit.register(slow_shutdown)


def test_a_worker_stopped_while_it_exits_ends_quietly(tmp_path, capfd):
    """SIGTERM to a worker in its atexit callbacks printed `Exception ignored in atexit callback … SystemExit: 143`
    (in 3 of 5 Ctrl-Cs): its work is over, so it ends at once, with the status of the signal."""
    pool = Pool(1)
    marker = tmp_path / "exiting"
    pool.spawn("slow", exits_slowly, (str(marker),))  # run as every unit is, by the pool's worker_main
    (proc,) = list(pool.running)
    deadline = time.monotonic() + 60
    while not marker.exists():
        assert proc.is_alive() and time.monotonic() < deadline
        time.sleep(0.01)
    start = time.monotonic()
    procs.stop_children()
    assert time.monotonic() - start < 2
    ((_, code, _),) = pool.finished()
    err = capfd.readouterr().err
    assert "Exception ignored" not in err and "SystemExit" not in err, err
    assert code == 128 + 15


def test_the_interrupt_line_names_a_units_owner_where_its_id_is_its_kind():
    """The interrupt message said `refrun refrun`, `rank rank`, `probe probe`: a resource's one unit of a kind has
    its kind as id, so its process is named by the resource it belongs to."""
    lib = EnvLibrary.model_validate({"metadata": {"name": "cc"}, "spec": {"envIds": ["CartPole-v1"]}})
    unit = probe_unit(lib, StorageRef())
    assert unit.id == unit.kind == "probe"
    assert procs.describe((("EnvLibrary", "cc"), unit)) == "probe EnvLibrary/cc"


def test_help_into_a_closed_pipe_ends_without_noise():
    """`ldmctl dataset --help | head -1` printed `terminate called without an active exception`."""
    ldmctl = [sys.executable, "-m", "ldm_core.cli"]
    pipeline = subprocess.run(
        f"{' '.join(ldmctl)} dataset --help | head -1", shell=True, capture_output=True, text=True, timeout=120
    )
    assert pipeline.returncode == 0 and pipeline.stderr == "", pipeline.stderr
