"""The operator's seam to the planner (`ldm_core.pipeline.machine`): what it observes in the cluster.

The planner decides *what* happens next; the operator only says *where*. It never runs third-party env code
itself: env spaces come from the library's probe catalog in storage (written by a probe Job in the library's
image). Everything imported here is light (no gymnasium, scipy, pyarrow, torch).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

from ldm_core import layout
from ldm_core.kube import manifests
from ldm_core.kube.lifecycle import decide
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline.machine import LibraryNotFound, UnitState
from ldm_core.specs import EnvLibrary, PretrainJob, parse_document
from ldm_core.storage import ObjectNotFound, open_store


def resolve_library(name: str, applied: dict[str, Any] | None) -> EnvLibrary:
    """The EnvLibrary applied in the namespace, else the built-in catalog's definition of `name`; neither:
    `LibraryNotFound` (the resource waits, Pending: the library may be applied after it)."""
    if applied is not None:
        return parse_document(applied, f"EnvLibrary/{name}")  # type: ignore[return-value]
    from ldm_core.envs.libraries import builtin_libraries

    builtin = builtin_libraries()
    if name not in builtin:
        raise LibraryNotFound(
            f"spec.library: no EnvLibrary {name!r} in the namespace or the built-in catalog "
            f"({', '.join(sorted(builtin))})"
        )
    return builtin[name]


class UnitStates(Mapping[str, UnitState]):
    """Unit id → state, from the owner's children (Jobs / PyTorchJobs) grouped by their unit label.

    A unit whose latest attempt is pending, running or waiting out its backoff is `running`; one whose retries
    are used up is `exhausted`; one whose attempt succeeded without writing its result is `exhausted` too (the
    planner checks storage first, so a unit with its result is done whatever its Jobs say)."""

    def __init__(
        self,
        children: list[dict[str, Any]],
        settings: ClusterSettings,
        disrupted: Callable[[dict[str, Any]], bool] = lambda child: False,
    ) -> None:
        self.disrupted = disrupted  # whether a failed attempt was lost to a disruption (not counted)
        self.by_label: dict[str, list[dict[str, Any]]] = {}
        for child in children:
            label = child["metadata"].get("labels", {}).get(manifests.LABEL_UNIT, "")
            self.by_label.setdefault(label, []).append(child)
        self.settings = settings

    def decision(self, unit_id: str) -> Any:
        """lifecycle.decide over the unit's attempts (None when it has none)."""
        attempts = self.by_label.get(manifests.unit_label(unit_id))
        if not attempts:
            return None
        return decide(attempts, self.settings.max_retries, self.settings.retry_backoff_s, disrupted=self.disrupted)

    def __getitem__(self, unit_id: str) -> UnitState:
        d = self.decision(unit_id)
        if d is None or (d.action == "create" and d.attempt > 0):  # none yet, or a retry is due now
            raise KeyError(unit_id)
        if d.action == "wait":
            return UnitState("running", d.reason)
        if d.action == "failed":
            return UnitState("exhausted", d.reason)
        return UnitState("exhausted", "its Job succeeded but wrote no result to storage")

    def __iter__(self) -> Iterator[str]:
        return iter(())  # looked up by id only

    def __len__(self) -> int:
        return len(self.by_label)


def training_progress(job: PretrainJob) -> dict[str, Any]:
    """`{"step", "lastCheckpoint"}` of a pretraining run from its checkpoint pointer in storage."""
    s = job.spec
    store = open_store(s.output, endpoint=s.storage.endpoint, region=s.storage.region)
    try:
        pointer = store.get_json(layout.CHECKPOINT_LATEST)
    except ObjectNotFound:
        return {}
    return {"step": pointer.get("step"), "lastCheckpoint": store.url(pointer.get("key", ""))}
