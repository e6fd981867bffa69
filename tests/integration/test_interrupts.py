"""Interruption of a real local sweep (`ldmctl apply --local`): Ctrl-C or SIGTERM stops every worker and env
server within seconds and says how to resume; kill -9 of the parent leaves no orphan training (PPID 1)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from ldm_core.leases import Lease, try_acquire
from ldm_core.storage import LocalStore

STOP_LIMIT_S = 10.0  # what "within a few seconds" must mean here, on a loaded 2-core machine


def write_sweep(tmp_path: Path) -> Path:
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "CandidateSweep",
        "metadata": {"name": "long"},
        "spec": {
            "library": "classic-control",
            "envs": ["CartPole-v1"],
            "candidates": ["C1", "C3"],
            "budget": 5_000_000,
            "numEnvs": 2,
            "seeds": [0],
            "parallelism": 2,
            "storage": {"uri": str(tmp_path / "store")},
        },
    }
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def descendants(pid: int) -> set[int]:
    """Every live (non-zombie) process below `pid`, from /proc."""
    parents: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if fields[0] != "Z":
            parents.setdefault(int(fields[1]), []).append(int(entry.name))
    out, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def alive(pids: set[int]) -> set[int]:
    """The processes of `pids` still running (zombies count as gone)."""
    left = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            left.add(pid)
    return left


def start_sweep(tmp_path: Path) -> tuple[subprocess.Popen, set[int]]:
    """`ldmctl apply --local` of a sweep whose two trials train for minutes; returns once both trials hold their
    lease and run, with the process tree below the command (workers, env servers)."""
    spec = write_sweep(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ldm_core.cli", "apply", "-f", str(spec), "--local"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    store = LocalStore(tmp_path / "store")
    deadline = time.monotonic() + 240
    while len(store.list("leases/sweeps/long/trials/")) < 2:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the sweep did not start its trials: {proc.communicate()[0][-3000:]}")
        time.sleep(0.5)
    while len(servers := [p for p in descendants(proc.pid) if "--fd" in cmdline(p)]) < 2:  # env servers up
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the trials' env servers did not start: {proc.communicate()[0][-3000:]}")
        time.sleep(0.5)
    time.sleep(2)  # training runs
    tree = descendants(proc.pid)
    assert len(tree) >= 4 and set(servers) <= tree, f"expected 2 workers and their env servers, found {tree}"
    return proc, tree


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def wait_gone(pids: set[int], limit: float) -> float:
    t0 = time.monotonic()
    while alive(pids) and time.monotonic() - t0 < limit:
        time.sleep(0.05)
    return time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_interrupt_stops_everything_and_says_how_to_resume(tmp_path, how):
    proc, tree = start_sweep(tmp_path)
    t0 = time.monotonic()
    if how == "SIGINT":  # Ctrl-C in a terminal: the whole foreground process group gets it
        os.killpg(proc.pid, signal.SIGINT)
    else:  # a process manager stopping the command itself
        proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    took = wait_gone(tree | {proc.pid}, STOP_LIMIT_S)
    assert not alive(tree), f"left running after {how}: {alive(tree)}"
    assert took < STOP_LIMIT_S and time.monotonic() - t0 < STOP_LIMIT_S
    assert proc.returncode == 130
    lines = [line for line in out.splitlines() if line.startswith("interrupted")]
    assert len(lines) == 1, out[-3000:]
    assert "trial" in lines[0] and "resume with: ldmctl apply -f" in lines[0] and "--local" in lines[0]
    assert "Traceback" not in out
    store = LocalStore(tmp_path / "store")
    # the stopped units released their leases (or, killed after the grace period, left leases of dead processes,
    # which the next run on this host takes over at once): a resume starts at once
    for key in store.list("leases/"):
        unit_key = key.removeprefix("leases/").removesuffix(".lease.json")
        assert isinstance(try_acquire(store, unit_key, ttl=5), Lease), f"{key} still blocks a resume"
    assert store.exists("catalogs/classic-control.json"), "the finished probe is kept"


@pytest.mark.slow
def test_kill_9_of_the_parent_leaves_no_orphans(tmp_path):
    proc, tree = start_sweep(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    took = wait_gone(tree, STOP_LIMIT_S)
    assert not alive(tree), f"orphans still running after kill -9 of the parent: {alive(tree)}"
    assert took < STOP_LIMIT_S
