"""Run plain functions on the local executor's process pool (`ldm_core.pipeline.local.Pool`), each through the
pool's own worker entry (`worker_main`), and say why each failure failed (`failure_reason`): the pool's tests."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from ldm_core.pipeline.local import Pool, failure_reason

# (label, function, its arguments, where its failure is recorded: (storage, key) or None)
Call = tuple[str, Callable[..., None], tuple, tuple[dict[str, Any], str] | None]


def run_calls(calls: Sequence[Call], width: int) -> dict[str, str]:
    """Run `calls`, at most `width` processes at once → {label: why it failed} of the failures."""
    pool, queue, failed = Pool(width), list(calls), {}
    while queue or pool.running:
        while queue and pool.free():
            call = queue.pop(0)
            pool.spawn(call, call[1], call[2])
        for (label, _, _, failure), code, reported in pool.finished():
            if code != 0:
                failed[label] = failure_reason(failure, code, reported)
        time.sleep(0.05)
    return failed
