"""Coalescing pass scheduler: which resource gets a reconcile pass next, in a small pool of worker threads.

Watch events `mark` a resource dirty; a worker runs one pass for it. At most one pass per resource runs at a
time; marks that arrive during its pass make exactly one more pass after it (however many there were), so a
burst of child events costs one or two passes, not one each. `wake(key, delay)` marks a resource dirty later
(a retry's backoff, a pod's grace period, a running job's progress); the earliest pending wake-up wins.

Knows nothing of Kubernetes: a key is any string (the operator uses resource uids), `run(key)` does the work
and returns the delay of the next wake-up it wants (None for none). An exception in `run` is logged and the
resource retried after `error_backoff_s`.

Created `held`, it queues marks but runs no pass until `release()`: the operator holds its passes until every
watch has listed (a pass before then would read a registry that lacks what is not listed yet).
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections import deque
from collections.abc import Callable

log = logging.getLogger(__name__)

RunFn = Callable[[str], float | None]


class Dispatcher:
    """Runs `run(key)` for dirty keys in `workers` threads, one pass per key at a time, coalescing marks."""

    def __init__(self, run: RunFn, workers: int = 4, error_backoff_s: float = 5.0, held: bool = False) -> None:
        self._run = run
        self._held = held
        self._workers = workers
        self._error_backoff_s = error_backoff_s
        self._cond = threading.Condition()
        self._queue: deque[str] = deque()  # dirty keys not running, in arrival order
        self._queued: set[str] = set()
        self._running: set[str] = set()
        self._again: set[str] = set()  # running keys marked during their pass
        self._timers: list[tuple[float, str]] = []  # (monotonic due time, key), a heap
        self._due: dict[str, float] = {}  # key → its earliest pending wake-up
        self._threads: list[threading.Thread] = []
        self._stopping = False
        self.passes = 0  # passes run so far (for tests and logs)

    def start(self) -> None:
        """Start the worker threads (and the timer thread)."""
        for i in range(self._workers):
            t = threading.Thread(target=self._work, name=f"ldm-pass-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        t = threading.Thread(target=self._tick, name="ldm-wakeups", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self, timeout: float = 10.0) -> None:
        """Let running passes finish, start no new ones, join the threads."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()

    def release(self) -> None:
        """Start running passes (of a dispatcher created `held`)."""
        with self._cond:
            self._held = False
            self._cond.notify_all()

    @property
    def held(self) -> bool:
        """Whether passes are held back (`release` not called yet)."""
        with self._cond:
            return self._held

    def mark(self, key: str) -> None:
        """`key` needs a pass: queue it, or (while its pass runs) make one more pass after it."""
        with self._cond:
            self._mark_locked(key)

    def _mark_locked(self, key: str) -> None:
        if key in self._running:
            self._again.add(key)
        elif key not in self._queued:
            self._queued.add(key)
            self._queue.append(key)
            self._cond.notify_all()

    def wake(self, key: str, delay_s: float) -> None:
        """Mark `key` after `delay_s` seconds (kept only when earlier than its pending wake-up)."""
        due = time.monotonic() + max(0.0, delay_s)
        with self._cond:
            if self._due.get(key, float("inf")) <= due:
                return
            self._due[key] = due
            heapq.heappush(self._timers, (due, key))
            self._cond.notify_all()

    def forget(self, key: str) -> None:
        """Drop the pending wake-up and queued pass of a key that is gone (a deleted resource)."""
        with self._cond:
            self._due.pop(key, None)
            self._again.discard(key)
            if key in self._queued:
                self._queued.discard(key)
                self._queue.remove(key)

    def idle(self) -> bool:
        """Whether no pass is queued or running (wake-ups may be pending)."""
        with self._cond:
            return not self._queue and not self._running

    def _tick(self) -> None:
        with self._cond:
            while not self._stopping:
                now = time.monotonic()
                while self._timers and self._timers[0][0] <= now:
                    due, key = heapq.heappop(self._timers)
                    if self._due.get(key) != due:
                        continue  # superseded by an earlier wake-up, or forgotten
                    del self._due[key]
                    self._mark_locked(key)
                self._cond.wait(None if not self._timers else max(0.0, self._timers[0][0] - now))

    def _work(self) -> None:
        while True:
            with self._cond:
                while (self._held or not self._queue) and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                key = self._queue.popleft()
                self._queued.discard(key)
                self._running.add(key)
            try:
                delay = self._run(key)
            except Exception:  # a pass's failure must not kill the worker; it is retried
                log.exception("reconcile pass of %s failed; retrying in %.0fs", key, self._error_backoff_s)
                delay = self._error_backoff_s
            with self._cond:
                self.passes += 1
                self._running.discard(key)
                if key in self._again:
                    self._again.discard(key)
                    self._queued.add(key)
                    self._queue.append(key)
                self._cond.notify_all()
            if delay is not None:
                self.wake(key, delay)
