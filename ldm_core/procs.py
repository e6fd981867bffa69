"""Process lifetime: children die with their parent, and Ctrl-C / SIGTERM stop a run within seconds.

* `die_with_parent(sig)` (in a child) and `parent_death_preexec(sig)` (a `subprocess.Popen(preexec_fn=…)`) ask
  Linux to send `sig` to the process when its parent dies — also when the parent is killed with SIGKILL, which
  no handler can see (`prctl(PR_SET_PDEATHSIG)`). Workers get SIGTERM (their handler releases the unit's lease
  and exits), env servers SIGKILL (they hold nothing worth saving). Elsewhere these are no-ops.
* `stop_on_signals()` (in the command's main process) turns SIGTERM into the same `KeyboardInterrupt` as
  Ctrl-C, so one `except KeyboardInterrupt` stops the run either way; `stop_children()` then ends every child
  process (SIGTERM, a grace period, SIGKILL) and says which were interrupted.
* `exit_on_sigterm()` (in a worker) turns SIGTERM into `SystemExit`, so `finally` blocks (lease release,
  temporary files) run before the process ends.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

PR_SET_PDEATHSIG = 1
STOP_GRACE_S = 3.0


def _load_prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl
    except (OSError, AttributeError):
        return None


# Resolved once at import, so that the call after fork() (in preexec_fn) is one C call and loads nothing.
_prctl = _load_prctl()


def die_with_parent(sig: int = signal.SIGTERM, parent: int | None = None) -> bool:
    """Have the kernel send `sig` to this process when its parent dies → whether that is arranged. Exits at once
    when the parent (`parent`, default: the current one) is already gone."""
    if _prctl is None:
        return False
    expected = os.getppid() if parent is None else parent
    if _prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        return False
    if os.getppid() != expected:  # the parent died before the request was in place
        os._exit(128 + int(sig))
    return True


def parent_death_preexec(sig: int = signal.SIGKILL) -> Callable[[], None] | None:
    """A `preexec_fn` for `subprocess.Popen` that makes the child die with this process (None where the
    platform has no parent-death signal, so Popen runs as before)."""
    if _prctl is None:
        return None
    parent = os.getpid()

    def preexec() -> None:
        _prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:
            os._exit(128 + int(sig))

    return preexec


_held: list[int] = []  # signals that came while a stop was held off (`stop_held_off`)
_holding = [0]  # how deep in `stop_held_off` blocks the main thread is


def exit_on_sigterm() -> None:
    """In a worker: SIGTERM raises SystemExit(128 + SIGTERM), so cleanup in `finally` blocks runs; a cleanup
    that takes longer than STOP_GRACE_S ends by SIGALRM (whose default action ends the process). Within a
    `stop_held_off` block the SystemExit comes at the block's end."""

    def handler(signum: int, _frame: Any) -> None:
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(max(1, int(STOP_GRACE_S)))
        if _holding[0]:
            _held.append(signum)
            return
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


@contextmanager
def stop_held_off() -> Iterator[None]:
    """Hold off a worker's SIGTERM stop while the block runs — a step that must not be cut in two, such as
    claiming or releasing a lease (cut, it leaves a lease in the store that nobody releases) — and stop right
    after it. The stop's grace period (SIGALRM) still bounds how long the block may take."""
    _holding[0] += 1
    try:
        yield
    finally:
        _holding[0] -= 1
        if not _holding[0] and _held:
            raise SystemExit(128 + _held.pop())


def work_done() -> None:
    """In a worker whose work is over (done, or failed and reported): SIGTERM now ends it at once, with the
    signal's status. The interpreter's shutdown still runs atexit callbacks (multiprocessing's, torch's), and a
    SystemExit raised inside one is only printed ("Exception ignored in atexit callback"), never obeyed."""
    signal.signal(signal.SIGTERM, lambda signum, _frame: os._exit(128 + signum))


def worker_setup() -> None:
    """The first call of a worker process: die with the parent (via SIGTERM, handled as SystemExit)."""
    exit_on_sigterm()
    die_with_parent(signal.SIGTERM)


_stop_signal: list[str] = []  # the name of the signal that asked the main process to stop, once it came


def stop_on_signals() -> None:
    """In the command's main process: SIGINT (Ctrl-C) and SIGTERM raise KeyboardInterrupt and are remembered
    (`stop_requested`), since libraries on the way up (Typer, click) turn a KeyboardInterrupt into an exit code."""

    def handler(signum: int, _frame: Any) -> None:
        _stop_signal.append(signal.Signals(signum).name)
        raise KeyboardInterrupt(_stop_signal[-1])

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def stop_requested() -> str | None:
    """The signal (SIGINT, SIGTERM) that asked this process to stop, or None."""
    return _stop_signal[0] if _stop_signal else None


def stop_children(grace: float = STOP_GRACE_S) -> list[str]:
    """End every live child process of this one (multiprocessing workers): SIGTERM, up to `grace` seconds for
    them to exit, then SIGKILL → the names of those that were still running (what was interrupted)."""
    children = mp.active_children()
    names = [p.name for p in children]
    for p in children:
        try:
            p.terminate()
        except (OSError, AttributeError):
            pass
    deadline = time.monotonic() + grace
    for p in children:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in children:
        if p.is_alive():
            p.kill()
            p.join(1.0)
    return names


def describe(tag: Any) -> str:
    """A worker's process name from what it runs: a pool job's label, or "<kind> <id>" of an (owner, unit) —
    "<kind> <owner kind>/<owner name>" for a resource's one unit of its kind, whose id is its kind."""
    label = getattr(tag, "label", None)
    if label:
        return str(label)
    owner, unit = tag if isinstance(tag, tuple) and len(tag) == 2 else (None, tag)
    kind, uid = getattr(unit, "kind", None), getattr(unit, "id", None)
    if kind and uid == kind and isinstance(owner, tuple) and len(owner) == 2:
        return f"{kind} {owner[0]}/{owner[1]}"
    return f"{kind} {uid}" if kind and uid else str(tag)
