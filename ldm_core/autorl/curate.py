"""Dataset curation: keep the reference runs that learned and are close to the best run on their env.

Rules (paper, "Reference-Policy Data Generation"), applied to every run of the dataset:

1. *No significant improvement*: dropped unless the one-tailed Welch test "last-10% returns > first-10%
   returns" of the run has p < `alpha` (default 0.05).
2. *Below 95% of the best*: per env, let best = the highest last-10% mean among the env's runs and
   poor = the mean of their first-10% means (what an untrained policy gets there). A run is kept when
   `R >= best - tolerance * |best - poor|` (tolerance 0.05: "within 5% of the env's poor→best span"), so it is
   correct whatever the sign or offset of the returns (Pendulum's negative returns, CartPole's positive
   ones). When best == poor (no run learned anything) the span falls back to |best|; when that is 0 too,
   only runs equal to the best pass.

Every run ends up in the manifest, included or not, with the reason it was dropped.
"""

from __future__ import annotations

from collections import defaultdict
from datetime import datetime, timezone
from typing import Sequence

from ldm_core.data.schema import DatasetManifest, DatasetRun, RunManifest
from ldm_core.data.shards import load_manifest, manifest_key
from ldm_core.storage import Store

DEFAULT_ALPHA = 0.05
DEFAULT_TOLERANCE = 0.05


def dataset_key(name: str) -> str:
    """Key of a dataset's manifest."""
    return f"datasets/{name}/manifest.json"


def sweep_runs_key(sweep: str) -> str:
    """Key of the list of reference-run ids a sweep planned."""
    return f"sweeps/{sweep}/refruns.json"


def keep_threshold(best: float, poor: float, tolerance: float = DEFAULT_TOLERANCE) -> float:
    """The lowest last-10% mean a run on an env may have and still be kept (see the module docstring)."""
    span = abs(best - poor) or abs(best)
    return best - tolerance * span


def curate(runs: Sequence[RunManifest], alpha: float = DEFAULT_ALPHA,
           tolerance: float = DEFAULT_TOLERANCE) -> list[DatasetRun]:
    """Apply the two rules to `runs` → one DatasetRun each (included or dropped with its reason)."""
    by_env: dict[tuple[str, str], list[RunManifest]] = defaultdict(list)
    for m in runs:
        by_env[(m.library, m.env_id)].append(m)
    out = []
    for m in runs:
        peers = by_env[(m.library, m.env_id)]
        best = max(p.stats.last10_mean for p in peers)
        poor = sum(p.stats.first10_mean for p in peers) / len(peers)
        threshold = keep_threshold(best, poor, tolerance)
        p = m.stats.improvement_p
        reasons = []
        if p is None or not p < alpha:
            reasons.append(f"no significant improvement (p={p if p is None else round(p, 4)} >= {alpha})")
        if m.stats.last10_mean < threshold:
            reasons.append(f"below 95% of the best on the env (last10 {m.stats.last10_mean:.4g} < "
                           f"{threshold:.4g}; best {best:.4g}, poor {poor:.4g})")
        out.append(DatasetRun(run_id=m.run_id, manifest_key=manifest_key(m.run_id), library=m.library,
                              env_id=m.env_id, candidate=m.candidate, transitions=m.transitions,
                              included=not reasons, reason="; ".join(reasons),
                              first10_mean=m.stats.first10_mean, last10_mean=m.stats.last10_mean))
    return out


def _run_ids(store: Store, sweeps: Sequence[str], run_ids: Sequence[str]) -> list[str]:
    ids = list(run_ids)
    for sweep in sweeps:
        if not store.exists(sweep_runs_key(sweep)):
            raise ValueError(f"sweep {sweep!r} has planned no reference runs ({store.url(sweep_runs_key(sweep))} "
                             "is missing): run the sweep first")
        ids += store.get_json(sweep_runs_key(sweep))
    if not sweeps and not run_ids:
        ids = [k.split("/")[1] for k in store.list("runs/") if k.endswith("/manifest.json")]
    return list(dict.fromkeys(ids))


def build_dataset(store: Store, name: str, *, sweeps: Sequence[str] = (), run_ids: Sequence[str] = (),
                  alpha: float = DEFAULT_ALPHA, tolerance: float = DEFAULT_TOLERANCE) -> DatasetManifest:
    """Curate the runs of `sweeps` and `run_ids` (all complete runs in the store when both are empty) and
    write `datasets/<name>/manifest.json`. Runs not finished yet (no manifest) are listed under
    `rules["unfinished"]` and left out."""
    manifests, unfinished = [], []
    for rid in _run_ids(store, sweeps, run_ids):
        if store.exists(manifest_key(rid)):
            manifests.append(load_manifest(store, rid))
        else:
            unfinished.append(rid)
    dataset = DatasetManifest(
        name=name, store=store.uri, sweeps=list(sweeps), runs=curate(manifests, alpha, tolerance),
        rules={"alpha": alpha, "tolerance": tolerance, "unfinished": unfinished,
               "improvement": "one-tailed Welch last10 > first10, p < alpha",
               "near_best": "last10 >= best - tolerance * |best - mean(first10)| per env"},
        created=datetime.now(timezone.utc).isoformat(),
    )
    store.put_json(dataset_key(name), dataset.model_dump(mode="json"))
    return dataset


def load_dataset(store: Store, name: str) -> DatasetManifest:
    """Read a dataset manifest."""
    return DatasetManifest.model_validate(store.get_json(dataset_key(name)))
