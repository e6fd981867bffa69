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

Beyond the paper (on by default, `curation.finalPolicyCheck: false` gives the paper's rules alone):

3. *Final policy below its own training*: the final deterministic policy is what relabels every transition, so it
   is judged too. A run is dropped when its final-policy return under the evaluation protocol
   (`RunManifest.final_policy`, `ldm_core.autorl.teacher`) is below its own last-10% training return by more than
   `final_tolerance` (default 0.25) of the run's poor→reference span: `final < last10 - final_tolerance *
   |last10 - first10|` (span falling back to |last10| when flat). Rule 2's "best" is then taken over the runs that
   pass rule 3 (a run whose teacher fails is no bar for the others). A run without a final-policy evaluation
   (written before it existed) is not judged by rule 3. Runs dropped by it carry `final_policy_dropped`; the
   sweep then backfills the env from the ranking (`ldm_core.autorl.selection`).

Every run ends up in the manifest, included or not, with the reason it was dropped.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from datetime import UTC, datetime

from ldm_core.autorl.final_policy import (  # noqa: F401  (rule 3, re-exported)
    DEFAULT_FINAL_TOLERANCE,
    final_policy_failure,
    final_policy_threshold,
)
from ldm_core.data.schema import FORMAT_VERSION, DatasetManifest, DatasetRun, RunManifest
from ldm_core.data.shards import convert_run, load_manifest
from ldm_core.errors import PermanentError
from ldm_core.layout import RUNS, dataset_key, manifest_key, run_id_of_manifest, sweep_runs_key
from ldm_core.storage import Store

DEFAULT_ALPHA = 0.05
DEFAULT_TOLERANCE = 0.05


class CurationError(PermanentError, ValueError):
    """A dataset cannot be curated from what was asked (a sweep that planned no reference runs)."""


def keep_threshold(best: float, poor: float, tolerance: float = DEFAULT_TOLERANCE) -> float:
    """The lowest last-10% mean a run on an env may have and still be kept (see the module docstring)."""
    span = abs(best - poor) or abs(best)
    return best - tolerance * span


def curate(
    runs: Sequence[RunManifest],
    alpha: float = DEFAULT_ALPHA,
    tolerance: float = DEFAULT_TOLERANCE,
    final_policy_check: bool = True,
    final_tolerance: float = DEFAULT_FINAL_TOLERANCE,
) -> list[DatasetRun]:
    """Apply the rules to `runs` → one DatasetRun each (included or dropped with its reason)."""
    final_fail = {m.run_id: final_policy_failure(m, final_tolerance) if final_policy_check else None for m in runs}
    by_env: dict[tuple[str, str], list[RunManifest]] = defaultdict(list)
    for m in runs:
        by_env[(m.library, m.env_id)].append(m)
    out = []
    for m in runs:
        env_runs = by_env[(m.library, m.env_id)]
        peers = [p for p in env_runs if final_fail[p.run_id] is None] or env_runs
        best = max(p.stats.last10_mean for p in peers)
        poor = sum(p.stats.first10_mean for p in peers) / len(peers)
        threshold = keep_threshold(best, poor, tolerance)
        p = m.stats.improvement_p
        reasons = []
        if p is None or not p < alpha:
            reasons.append(f"no significant improvement (p={p if p is None else round(p, 4)} >= {alpha})")
        if m.stats.last10_mean < threshold:
            reasons.append(
                f"below 95% of the best on the env (last10 {m.stats.last10_mean:.4g} < "
                f"{threshold:.4g}; best {best:.4g}, poor {poor:.4g})"
            )
        final_reason = final_fail[m.run_id]
        if final_reason:
            reasons.append(final_reason)
        out.append(DatasetRun.of(m, reasons, final_policy_dropped=final_fail[m.run_id] is not None))
    return out


def _run_ids(store: Store, sweeps: Sequence[str], run_ids: Sequence[str]) -> list[str]:
    ids = list(run_ids)
    for sweep in sweeps:
        if not store.exists(sweep_runs_key(sweep)):
            raise CurationError(
                f"sweep {sweep!r} has planned no reference runs ({store.url(sweep_runs_key(sweep))} "
                "is missing): run the sweep first"
            )
        ids += store.get_json(sweep_runs_key(sweep))
    if not sweeps and not run_ids:
        ids = [rid for k in store.list(RUNS) if (rid := run_id_of_manifest(k))]
    return list(dict.fromkeys(ids))


def build_dataset(
    store: Store,
    name: str,
    *,
    sweeps: Sequence[str] = (),
    run_ids: Sequence[str] = (),
    alpha: float = DEFAULT_ALPHA,
    tolerance: float = DEFAULT_TOLERANCE,
    final_policy_check: bool = True,
    final_tolerance: float = DEFAULT_FINAL_TOLERANCE,
    convert: bool = False,
) -> DatasetManifest:
    """Curate the runs of `sweeps` and `run_ids` (all complete runs in the store when both are empty) and
    write `datasets/<name>/manifest.json`. Runs not finished yet (no manifest) are listed under
    `rules["unfinished"]` and left out. `convert`: also rewrite the runs considered whose shards are in an older
    format as the current one (`shards.convert_run`; their ids go under `rules["converted"]`)."""
    manifests, unfinished = [], []
    for rid in _run_ids(store, sweeps, run_ids):
        if store.exists(manifest_key(rid)):
            manifests.append(load_manifest(store, rid))
        else:
            unfinished.append(rid)
    runs = curate(manifests, alpha, tolerance, final_policy_check, final_tolerance)
    converted = [m.run_id for m in manifests if convert and m.format_version != FORMAT_VERSION]
    for m in manifests:
        if m.run_id in converted:
            convert_run(store, m)
    dataset = DatasetManifest(
        name=name,
        store=store.uri,
        sweeps=list(sweeps),
        runs=runs,
        rules={
            "alpha": alpha,
            "converted": converted,
            "tolerance": tolerance,
            "unfinished": unfinished,
            "improvement": "one-tailed Welch last10 > first10, p < alpha",
            "near_best": "last10 >= best - tolerance * |best - mean(first10)| per env",
            "final_policy_check": final_policy_check,
            "final_tolerance": final_tolerance,
            "final_policy": "final-policy return >= last10 - final_tolerance * |last10 - first10| (beyond the "
            "paper; best of near_best over the runs passing it)",
        },
        created=datetime.now(UTC).isoformat(),
    )
    store.put_json(dataset_key(name), dataset.model_dump(mode="json"))
    return dataset


def load_dataset(store: Store, name: str) -> DatasetManifest:
    """Read a dataset manifest."""
    dataset = DatasetManifest.model_validate(store.get_json(dataset_key(name)))
    dataset.store = store.uri  # its runs are in the store that holds it, wherever it was built
    return dataset
