"""`ldmctl bench learner-wrappers`: trial throughput on an image env with its library's learner wrappers vs
without them (the raw frames), in interleaved paired rounds.

Both sides run the real trial path (`ldm_core.autorl.trial.train`: the Environments API, the recorder with
returns only, SB3) with the same candidate, env, seed and budget; one side uses the library as declared, the
other the same library with ``learnerWrappers`` emptied. ``learner_wrappers_speedup`` is the median of the
paired ratios (wrapped steps/s ÷ raw steps/s), ``learner_wrappers_speedup_paired`` their spread and the load.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

from ldm_core.bench.paired import DEFAULT_PAIRS, load_average, paired_rounds


def run(
    library: str = "atari",
    env_id: str = "ALE/Pong-v5",
    candidate: str = "C1",
    budget: int = 400,
    num_envs: int = 4,
    pairs: int = DEFAULT_PAIRS,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Measure and return the bench result (the final JSON line)."""
    from ldm_core.autorl.trial import train
    from ldm_core.envs.libraries import get_library

    lib = get_library(library)
    if not lib.spec.learnerWrappers:
        raise ValueError(f"library {lib.metadata.name} declares no learnerWrappers: nothing to compare")
    raw = lib.model_copy(update={"spec": lib.spec.model_copy(update={"learnerWrappers": []})})

    def steps_per_s(library_spec: Any) -> float:
        t0 = time.perf_counter()
        _, recorder = train(library_spec, env_id, candidate, 0, budget, num_envs, keep=False)
        steps = recorder.transitions
        recorder.close()
        return steps / (time.perf_counter() - t0)

    start = load_average()
    res = paired_rounds(
        lambda: steps_per_s(lib), lambda: steps_per_s(raw), pairs, log=log, label="steps/s wrapped / raw"
    )
    return {
        "bench": "learner-wrappers",
        "library": lib.metadata.name,
        "env": env_id,
        "candidate": candidate,
        "budget": budget,
        "num_envs": num_envs,
        "pairs": pairs,
        "wrappers": [w.model_dump() for w in lib.spec.learnerWrappers],
        "wrapped_steps_per_s": round(statistics.median(res.a), 2),
        "raw_steps_per_s": round(statistics.median(res.b), 2),
        "learner_wrappers_speedup": round(res.median, 2),
        "learner_wrappers_speedup_paired": res.summary(digits=2),
        "loadavg": {"start": start, "end": load_average()},
    }
