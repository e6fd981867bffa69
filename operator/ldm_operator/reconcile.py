"""One reconcile pass per custom resource: look at the children, create what is missing, report status.

Every pass is level-based and idempotent: state lives in the cluster (children with deterministic names)
and in storage (unit results), so the operator can restart at any moment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from ldm_core.kube import manifests
from ldm_core.kube.lifecycle import attempt_of, decide
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline import plan
from ldm_core.specs import CandidateSweep, EnvLibrary, PretrainJob, RefPolicyRun, SpecError, parse_document
from ldm_operator import kube, planning


EventFn = Callable[[str, str, str], None]  # (type, reason, message)


@dataclass
class Outcome:
    """What a pass concluded: the phase, a progress string, a condition reason/message and extra status."""

    phase: str
    progress: str = ""
    reason: str = ""
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class UnitsReport:
    """Counts over a set of units after one pass, and the first unit that exhausted its retries."""

    total: int = 0
    succeeded: int = 0
    running: int = 0
    failed: str = ""
    children: dict[str, dict[str, Any]] = field(default_factory=dict)  # unit key → latest child


def reconcile_units(owner: dict[str, Any], child_kind: str, units: dict[str, Callable[[int], dict[str, Any]]],
                    settings: ClusterSettings, event: EventFn) -> UnitsReport:
    """Drive every unit (key → manifest builder for an attempt) one step; create attempts as decided."""
    existing = kube.children(child_kind, owner)
    by_unit: dict[str, list[dict[str, Any]]] = {}
    for child in existing:
        by_unit.setdefault(child["metadata"].get("labels", {}).get(manifests.LABEL_UNIT, ""), []).append(child)
    report = UnitsReport(total=len(units))
    for key, build in units.items():
        attempts = by_unit.get(manifests.unit_label(key), [])
        decision = decide(attempts, settings.max_retries, settings.retry_backoff_s)
        if decision.action == "create":
            obj, created = kube.create(build(decision.attempt))
            if created and decision.attempt:
                event("Warning", "Retrying", f"unit {key}: attempt {decision.attempt + 1} after {decision.reason}")
            elif created:
                event("Normal", "Created", f"{child_kind} {obj['metadata']['name']} for unit {key}")
            report.running += 1
        elif decision.action == "succeeded":
            report.succeeded += 1
        elif decision.action == "failed":
            report.failed = report.failed or f"unit {key} {decision.reason}"
        else:
            report.running += 1
        if attempts:
            report.children[key] = max(attempts, key=attempt_of)
    return report


def _units_outcome(report: UnitsReport, what: str) -> Outcome | None:
    """Failed / Running outcome while units are not all done; None once every unit succeeded."""
    progress = f"{what} {report.succeeded}/{report.total}"
    if report.failed:
        return Outcome("Failed", progress, "ChildFailed", report.failed)
    if report.succeeded < report.total:
        return Outcome("Running", progress, "UnitsRunning", f"{report.running} running")
    return None


def _library(name: str, namespace: str) -> EnvLibrary:
    return planning.resolve_library(name, kube.get("EnvLibrary", namespace, name))


def envlibrary(body: dict[str, Any], settings: ClusterSettings, event: EventFn) -> Outcome:
    """EnvLibrary → a probe Job in the library's image; the catalog's summary in status."""
    lib: EnvLibrary = manifests.for_cluster(_parse(body), settings)  # type: ignore[assignment]
    report = reconcile_units(body, "Job", {"probe": lambda a: manifests.probe_job(body, lib, a, settings)},
                             settings, event)
    pending = _units_outcome(report, "probe")
    if pending:
        return pending
    return Outcome("Succeeded", "probe 1/1", "Probed", "catalog written to storage",
                   {"summary": planning.catalog_summary(lib, planning.store_of(lib))})


def _parse(body: dict[str, Any]) -> Any:
    return parse_document(body, f"{body['kind']}/{body['metadata']['name']}")


def _job_units(owner: dict[str, Any], resource: Any, library: EnvLibrary, script: str,
               units: list[planning.Unit], settings: ClusterSettings) -> dict[str, Callable[[int], dict[str, Any]]]:
    def builder(unit: planning.Unit) -> Callable[[int], dict[str, Any]]:
        return lambda a: manifests.unit_job(owner, resource, unit.key, a, script, list(unit.args), settings, library)

    return {u.key: builder(u) for u in units}


def _sweep_spaces(body: dict[str, Any], sweep: CandidateSweep, library: EnvLibrary, settings: ClusterSettings,
                  event: EventFn) -> tuple[dict[str, Any] | None, Outcome | None]:
    """The library's env spaces from its catalog; before it exists, the sweep's own probe Job writes it."""
    spaces = planning.catalog_spaces(library, planning.store_of(sweep))
    if spaces is not None:
        return spaces, None
    probe = manifests.for_cluster(library.model_copy(update={"spec": library.spec.model_copy(
        update={"storage": sweep.spec.storage})}), settings)
    report = reconcile_units(body, "Job", {"probe": lambda a: manifests.probe_job(body, probe, a, settings)},
                             settings, event)
    pending = _units_outcome(report, "probe")
    if pending:
        pending.message = f"probing library {library.metadata.name}: {pending.message}"
        return None, pending
    return None, Outcome("Failed", "probe 1/1", "NoCatalog",
                         f"the probe of {library.metadata.name} succeeded but wrote no catalog")


def candidatesweep(body: dict[str, Any], settings: ClusterSettings, event: EventFn) -> Outcome:
    """CandidateSweep → one Job per trial; when all succeeded, rank; then the RefPolicyRuns it plans."""
    sweep: CandidateSweep = manifests.for_cluster(_parse(body), settings)  # type: ignore[assignment]
    status = body.get("status") or {}
    library = _library(sweep.spec.library, body["metadata"]["namespace"])
    if "refRuns" not in status:
        spaces, outcome = _sweep_spaces(body, sweep, library, settings, event)
        if outcome:
            return outcome
        units, trials = planning.trial_units(sweep, spaces)
        report = reconcile_units(body, "Job", _job_units(body, sweep, library, "trial", units, settings),
                                 settings, event)
        pending = _units_outcome(report, "trials")
        if pending:
            return pending
        result = planning.rank(sweep, trials, spaces)
        if not result["selection"]:
            return Outcome("Failed", f"trials {report.total}/{report.total}", "NoSelection",
                           f"no trial produced a score; failures: {result['failed']}")
        runs = planning.ref_runs(sweep, result, spaces)
        event("Normal", "Ranked", f"selected {', '.join(result['selection'])}; planning {len(runs)} RefPolicyRuns")
        for run in runs:
            kube.create(manifests.owned_resource(body, run))
        return Outcome("Running", f"trials {report.total}/{report.total}, refruns 0/{len(runs)}", "Ranked",
                       "reference-policy runs planned",
                       {"selected": result["selection"], "refRuns": sorted(r.metadata.name for r in runs)})
    names = status["refRuns"]
    phases = {r["metadata"]["name"]: (r.get("status") or {}).get("phase", "Pending")
              for r in kube.children("RefPolicyRun", body)}
    if any(n not in phases for n in names):  # e.g. the operator restarted between ranking and creating
        spaces = planning.catalog_spaces(library, planning.store_of(sweep)) or {}
        result = planning.store_of(sweep).get_json(plan.result_key(sweep.metadata.name))
        for run in planning.ref_runs(sweep, result, spaces):
            if run.metadata.name not in phases:
                kube.create(manifests.owned_resource(body, run))
    done = sum(phases.get(n) == "Succeeded" for n in names)
    failed = [n for n in names if phases.get(n) == "Failed"]
    progress = f"refruns {done}/{len(names)}"
    if failed:
        return Outcome("Failed", progress, "RefRunFailed", f"RefPolicyRun {', '.join(failed)} failed")
    if done < len(names):
        return Outcome("Running", progress, "RefRunsRunning", f"{len(names) - done} reference runs not done")
    return Outcome("Succeeded", progress, "Completed", "every reference-policy run succeeded")


def refpolicyrun(body: dict[str, Any], settings: ClusterSettings, event: EventFn) -> Outcome:
    """RefPolicyRun → one Job (trainer + the library's env server sidecar)."""
    run: RefPolicyRun = _parse(body)
    library = _library(run.spec.library, body["metadata"]["namespace"])
    units = [planning.Unit("refrun", ())]
    report = reconcile_units(body, "Job", _job_units(body, run, library, "refpolicy", units, settings),
                             settings, event)
    return _units_outcome(report, "run") or Outcome("Succeeded", "run 1/1", "Completed", "shards written")


def pretrainjob(body: dict[str, Any], settings: ClusterSettings, event: EventFn) -> Outcome:
    """PretrainJob → a Kubeflow PyTorchJob; its state, step and last checkpoint mirrored into status."""
    job: PretrainJob = _parse(body)
    report = reconcile_units(body, "PyTorchJob",
                             {"pretrain": lambda a: manifests.pytorchjob(body, job, a, settings)}, settings, event)
    child = report.children.get("pretrain")
    extra: dict[str, Any] = {}
    if child is not None:
        extra["pytorchJob"] = child["metadata"]["name"]
        extra["replicaStatuses"] = (child.get("status") or {}).get("replicaStatuses", {})
    extra.update(planning.training_progress(manifests.for_cluster(job, settings)))
    progress = f"step {extra.get('step', 0)}/{job.spec.steps}"
    pending = _units_outcome(report, "pytorchjob")
    if pending:
        pending.progress, pending.extra = progress, extra
        return pending
    return Outcome("Succeeded", progress, "Completed", "pretraining finished", extra)


RECONCILERS: dict[str, Callable[[dict[str, Any], ClusterSettings, EventFn], Outcome]] = {
    "EnvLibrary": envlibrary,
    "CandidateSweep": candidatesweep,
    "RefPolicyRun": refpolicyrun,
    "PretrainJob": pretrainjob,
}


def run_pass(body: dict[str, Any], settings: ClusterSettings, event: EventFn) -> Outcome:
    """Reconcile once; an invalid spec or a missing library becomes a Failed outcome naming the field."""
    try:
        return RECONCILERS[body["kind"]](body, settings, event)
    except SpecError as exc:
        return Outcome("Failed", "", "InvalidSpec", str(exc))
