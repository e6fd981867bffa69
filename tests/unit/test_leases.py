"""Leases on a local store: concurrent runs never run a unit twice, expired leases are taken over,
live ones are waited for and renewed while the unit runs."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
import time

from ldm_core.layout import lease_key
from ldm_core.leases import Lease, LeaseRecord, run_claimed, try_acquire
from ldm_core.storage import LocalStore

UNITS = [f"sweeps/s/trials/t{i}.json" for i in range(12)]


def _worker(root: str, log: str, start: float, order: int) -> None:
    store = LocalStore(root)
    while time.time() < start:  # both processes begin together
        time.sleep(0.001)
    for key in UNITS[::order]:  # from both ends: they meet in the middle

        def unit(key: str = key) -> None:
            with open(log, "a") as fh:  # O_APPEND: one line per execution, from either process
                fh.write(f"{os.getpid()} {key}\n")
            time.sleep(0.05)
            store.put_json(key, {"by": os.getpid()})

        run_claimed(store, key, unit, ttl=5)


def test_two_concurrent_runs_never_repeat_a_unit(tmp_path):
    root, log = tmp_path / "store", tmp_path / "log"
    ctx = mp.get_context("spawn")
    start = time.time() + 1.5
    procs = [ctx.Process(target=_worker, args=(str(root), str(log), start, order)) for order in (1, -1)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    runs = log.read_text().split("\n")[:-1]
    keys = [line.split()[1] for line in runs]
    assert sorted(keys) == sorted(UNITS), "every unit ran exactly once"
    assert len({line.split()[0] for line in runs}) == 2, "both runs did part of the work"
    store = LocalStore(root)
    assert all(store.exists(k) for k in UNITS)
    assert store.list("leases/") == [], "leases are released"


def test_expired_lease_is_taken_over(tmp_path):
    store = LocalStore(tmp_path)
    key = UNITS[0]
    dead = LeaseRecord(unit=key, owner="gone:1", token="x", expires=time.time() - 1, acquired=time.time() - 61)
    store.put_bytes(lease_key(key), dead.encode())
    done = run_claimed(store, key, lambda: store.put_json(key, {}) or "ran", ttl=5)
    assert done.ran and done.value == "ran"


def test_live_lease_is_waited_for_and_its_result_counts(tmp_path):
    store = LocalStore(tmp_path)
    key = UNITS[1]
    held = try_acquire(store, key, ttl=30)
    assert isinstance(held, Lease)
    other = try_acquire(store, key, ttl=30)
    assert isinstance(other, LeaseRecord) and other.token == held.record.token
    assert not run_claimed(store, key, lambda: None, wait=False).ran

    def finish() -> None:
        time.sleep(0.5)
        store.put_json(key, {"done": True})
        held.release()

    threading.Thread(target=finish).start()
    seen = []
    res = run_claimed(store, key, lambda: seen.append("ran"), on_wait=lambda r: seen.append(r.owner))
    assert not res.ran and seen == [held.record.owner] and res.waited_s >= 0.4


def test_lease_is_renewed_while_the_unit_runs(tmp_path):
    store = LocalStore(tmp_path)
    key = UNITS[2]
    observed = []

    def slow_unit() -> None:
        for _ in range(4):  # 1.2 s, four times the ttl: without renewal the lease would expire
            time.sleep(0.3)
            observed.append(try_acquire(store, key, ttl=0.3))
        store.put_json(key, {})

    assert run_claimed(store, key, slow_unit, ttl=0.3).ran
    assert all(isinstance(o, LeaseRecord) for o in observed), "nobody else could claim it meanwhile"
    assert not store.exists(lease_key(key))


def test_renewal_after_takeover_reports_the_loss(tmp_path):
    store = LocalStore(tmp_path)
    key = UNITS[3]
    mine = try_acquire(store, key, ttl=0.1)
    time.sleep(0.2)
    theirs = try_acquire(store, key, ttl=30)
    assert isinstance(mine, Lease) and isinstance(theirs, Lease)
    try:
        mine.renew()
        raise AssertionError("renewing a lease taken over must fail")
    except Exception as exc:
        assert "taken over" in str(exc)
    mine.release()  # not ours any more: leaves the new holder's lease alone
    assert json.loads(store.get_bytes(lease_key(key)))["token"] == theirs.record.token


def test_lease_of_a_dead_local_process_is_taken_over_at_once(tmp_path):
    import socket
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    store = LocalStore(tmp_path)
    key = UNITS[4]
    stale = LeaseRecord(
        unit=key,
        owner=f"{socket.gethostname()}:{dead.stdout.strip()}",
        token="t",
        expires=time.time() + 3600,
        acquired=time.time(),
    )
    store.put_bytes(lease_key(key), stale.encode())
    assert isinstance(try_acquire(store, key, ttl=5), Lease)


def test_dead_leases_of_done_units_are_cleared(tmp_path):
    """Issue 28 item 13: dead leases (a run killed with -9) of units that were done stayed in the store after a
    successful resume, which never visits a done unit. `clear_dead` (the local executor's last step after a
    run that succeeded) deletes them, and leaves a live lease and the lease of a unit not done yet."""
    import socket
    import subprocess
    import sys

    from ldm_core.leases import clear_dead

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    store = LocalStore(tmp_path)
    now = time.time()

    def lease(key: str, owner: str, expires: float) -> None:
        record = LeaseRecord(unit=key, owner=owner, token="t", expires=expires, acquired=now)
        store.put_bytes(lease_key(key), record.encode())

    killed = f"{socket.gethostname()}:{dead.stdout.strip()}"
    done_dead, done_expired, done_live, pending_dead = UNITS[5:9]
    for key in (done_dead, done_expired, done_live):
        store.put_json(key, {"done": True})
    lease(done_dead, killed, now + 3600)
    lease(done_expired, "elsewhere:1", now - 1)
    lease(done_live, "elsewhere:1", now + 3600)
    lease(pending_dead, killed, now + 3600)
    assert sorted(clear_dead(store)) == sorted([lease_key(done_dead), lease_key(done_expired)])
    assert sorted(store.list("leases/")) == sorted([lease_key(done_live), lease_key(pending_dead)])
