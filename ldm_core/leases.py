"""Leases: claim a work unit in storage before running it, so two runs of one spec never repeat work.

A lease is a small JSON object (`ldm_core.layout.lease_key`) holding its owner (host, pid, a random token)
and an expiry. It is created with a conditional write that only succeeds where no lease exists
(S3 `If-None-Match: *`; local disk: under an exclusive lock), renewed by a background thread while the unit
runs (a compare-and-swap on the version read: S3 `If-Match: <etag>`), taken over by another run once expired
(the holder died or lost the store for longer than the lease), and deleted when the unit ends.

`run_claimed` is the one wrapper both executors put around the function that runs one unit: a unit whose
result exists is skipped, a unit another live run holds is waited for (its result then counts as done here),
and only the holder of the lease runs it — also the only one that may delete a unit's leftovers.
"""

from __future__ import annotations

import json
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TypeVar

from ldm_core.layout import LEASES, lease_key, unit_key_of_lease
from ldm_core.procs import stop_held_off
from ldm_core.settings import runtime
from ldm_core.storage import ObjectNotFound, StorageError, Store

T = TypeVar("T")

POLL_S = 2.0


def default_ttl() -> float:
    """Seconds a lease lasts without renewal (`LDM_LEASE_TTL`, default 60): how long a dead run's unit waits."""
    return runtime().lease_ttl


def owner_id() -> str:
    """This process as a lease owner: host and pid (the token tells two leases of one process apart)."""
    return f"{socket.gethostname()}:{os.getpid()}"


class LeaseLost(StorageError):
    """The lease expired or was taken over while the unit ran; its result may be written twice (harmless:
    units are deterministic and writes atomic) but the run is told."""


@dataclass
class LeaseRecord:
    """What a lease object holds."""

    unit: str
    owner: str
    token: str
    expires: float  # wall-clock seconds since the epoch (leases are compared across machines)
    acquired: float

    def encode(self) -> bytes:
        """As stored."""
        return json.dumps(asdict(self), sort_keys=True).encode()

    @classmethod
    def decode(cls, data: bytes) -> LeaseRecord | None:
        """From storage; None for an unreadable lease (treated as expired)."""
        try:
            return cls(**json.loads(data))
        except (ValueError, TypeError):
            return None


class Lease:
    """A lease held by this process on one unit; renew it while running, release it when done."""

    def __init__(self, store: Store, unit_key: str, record: LeaseRecord, version: str, ttl: float) -> None:
        self.store, self.unit_key, self.record, self.version, self.ttl = store, unit_key, record, version, ttl
        self.key = lease_key(unit_key)
        self.lost = False

    def renew(self) -> None:
        """Extend the expiry by `ttl`; raises LeaseLost where another run holds it now."""
        record = LeaseRecord(**{**asdict(self.record), "expires": time.time() + self.ttl})
        data = record.encode()
        if not self.store.put_if(self.key, data, self.version):
            self.lost = True
            raise LeaseLost(f"lease {self.store.url(self.key)} was taken over: another run holds the unit")
        self.record, self.version = record, self.store.get_versioned(self.key)[1]

    def release(self) -> None:
        """Give the unit up (deletes the lease where it is still ours)."""
        self.store.delete_if(self.key, self.version)


def _read(store: Store, key: str) -> tuple[LeaseRecord | None, str] | None:
    try:
        data, version = store.get_versioned(key)
    except ObjectNotFound:
        return None
    return LeaseRecord.decode(data), version


def _owner_gone(owner: str) -> bool:
    """Whether a lease's owner is a process of this host that no longer exists (killed with -9, say): its lease
    is taken over at once instead of after its expiry."""
    host, _, pid = owner.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def try_acquire(store: Store, unit_key: str, ttl: float | None = None) -> Lease | LeaseRecord:
    """Claim the unit → the Lease, or the live LeaseRecord of the run that holds it."""
    ttl = default_ttl() if ttl is None else ttl
    key = lease_key(unit_key)
    token = secrets.token_hex(8)
    while True:
        now = time.time()
        record = LeaseRecord(unit=unit_key, owner=owner_id(), token=token, expires=now + ttl, acquired=now)
        current = _read(store, key)
        if current is not None and current[0] is not None and current[0].token == token:
            # our own write whose reply was lost (and retried into a conflict): the lease is ours
            return Lease(store, unit_key, current[0], current[1], ttl)
        if (
            current is not None
            and current[0] is not None
            and current[0].expires > now
            and not _owner_gone(current[0].owner)
        ):
            return current[0]
        if store.put_if(key, record.encode(), None if current is None else current[1]):
            data, version = store.get_versioned(key)
            if LeaseRecord.decode(data) == record:
                return Lease(store, unit_key, record, version, ttl)
        # somebody else wrote the lease between our read and our write: look again


def clear_dead(store: Store) -> list[str]:
    """Delete the leases of done units whose holder is gone (expired, or a process of this host that no longer
    exists: killed with -9, no handler released them) → their keys. A resume never visits a done unit, so
    nothing else would; a dead lease of a unit not done yet is taken over when the unit runs."""
    cleared = []
    for key in store.list(LEASES):
        unit_key = unit_key_of_lease(key)
        current = _read(store, key) if unit_key and store.exists(unit_key) else None
        if current is None:
            continue
        record, version = current
        if (record is None or record.expires < time.time() or _owner_gone(record.owner)) and store.delete_if(
            key, version
        ):
            cleared.append(key)
    return cleared


class Renewer:
    """Renews a lease every ttl/3 in a daemon thread while a `with` block runs."""

    def __init__(self, lease: Lease) -> None:
        self.lease = lease
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"lease-{lease.unit_key}", daemon=True)
        self.error: BaseException | None = None

    def _loop(self) -> None:
        while not self._stop.wait(self.lease.ttl / 3):
            try:
                self.lease.renew()
            except LeaseLost as exc:
                self.error = exc
                return
            except StorageError as exc:  # the store is away: keep trying while the lease may still be ours
                self.error = exc

    def __enter__(self) -> Renewer:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)  # a renewal stuck on an unreachable store must not hold the unit's end


@dataclass
class Claimed:
    """What `run_claimed` did: `ran` (this process ran the unit) and, where it did, the value returned."""

    ran: bool
    value: object = None
    waited_s: float = 0.0
    holder: str = ""


def run_claimed(
    store: Store,
    unit_key: str,
    run: Callable[[], T],
    *,
    ttl: float | None = None,
    wait: bool = True,
    on_wait: Callable[[LeaseRecord], None] | None = None,
    done: Callable[[], bool] | None = None,
) -> Claimed:
    """Run one unit under its lease: skipped where it is done (`done()`, default: its result `unit_key` exists);
    where another live run holds it, wait (poll) until it is done (→ not run here) or its lease expires (→ taken
    over and run here); `wait=False` returns at once instead. The lease is renewed while `run` runs and released
    after it."""
    is_done = done or (lambda: store.exists(unit_key))
    start = time.monotonic()
    holder = ""
    got: Lease | LeaseRecord | None = None
    try:
        while True:
            if is_done():
                return Claimed(ran=False, waited_s=time.monotonic() - start, holder=holder)
            with stop_held_off():  # a stop in the middle of the claim would leave the lease behind
                got = try_acquire(store, unit_key, ttl)
            if isinstance(got, Lease):
                break
            if not holder and on_wait is not None:
                on_wait(got)
            holder = got.owner
            if not wait:
                return Claimed(ran=False, holder=holder)
            time.sleep(min(POLL_S, max(0.05, got.expires - time.time())))
        if is_done():  # finished by the previous holder just before its lease ended
            return Claimed(ran=False, waited_s=time.monotonic() - start, holder=holder)
        with Renewer(got) as renewer:
            value = run()
        if isinstance(renewer.error, LeaseLost):  # another run holds the unit now: its records are its own
            raise renewer.error
        return Claimed(ran=True, value=value, waited_s=time.monotonic() - start, holder=holder)
    finally:
        if isinstance(got, Lease):
            with stop_held_off():
                try:
                    got.release()
                except StorageError:
                    pass  # it expires on its own
