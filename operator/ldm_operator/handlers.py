"""Kopf handlers: one timer per LDM kind runs a reconcile pass and writes phase, progress and conditions.

Timers (not one-shot create handlers) make the operator level-based: after a restart, or when a child
changes, the next tick sees the cluster as it is and continues from there.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import kopf

from ldm_core.kube.crds import KIND_INFO
from ldm_core.kube.lifecycle import phase_conditions
from ldm_core.kube.settings import ClusterSettings
from ldm_core.specs import API_GROUP, API_VERSION
from ldm_operator.reconcile import Outcome, run_pass

INTERVAL_S = float(os.environ.get("LDM_OPERATOR_INTERVAL", "10"))
TERMINAL = ("Succeeded", "Failed")
SETTINGS = ClusterSettings.from_env()


@kopf.on.startup()
def configure(settings: kopf.OperatorSettings, **_: Any) -> None:
    """Events at INFO and above, our own finalizer name, and status-field progress storage."""
    settings.posting.level = logging.INFO
    settings.persistence.finalizer = f"{API_GROUP}/operator"
    settings.persistence.progress_storage = kopf.AnnotationsProgressStorage(prefix=API_GROUP)
    settings.persistence.diffbase_storage = kopf.AnnotationsDiffBaseStorage(prefix=API_GROUP)
    settings.watching.server_timeout = int(os.environ.get("LDM_WATCH_TIMEOUT", "300"))


def apply_outcome(body: kopf.Body, patch: kopf.Patch, outcome: Outcome, logger: logging.Logger) -> None:
    """Write an outcome into status; emit an Event when the phase changes."""
    status = body.get("status") or {}
    old_phase = status.get("phase")
    patch.status["phase"] = outcome.phase
    patch.status["progress"] = outcome.progress
    patch.status["conditions"] = phase_conditions(list(status.get("conditions") or []), outcome.phase,
                                                  outcome.reason, outcome.message)
    for key, value in outcome.extra.items():
        patch.status[key] = value
    if old_phase != outcome.phase:
        kind = "Warning" if outcome.phase == "Failed" else "Normal"
        kopf.event(body, type=kind, reason=outcome.phase, message=outcome.message or outcome.phase)
        logger.info("phase %s -> %s: %s", old_phase, outcome.phase, outcome.message)


def _reconcile(body: kopf.Body, patch: kopf.Patch, logger: logging.Logger, **_: Any) -> None:
    if (body.get("status") or {}).get("phase") in TERMINAL:
        return

    def event(type_: str, reason: str, message: str) -> None:
        kopf.event(body, type=type_, reason=reason, message=message)

    apply_outcome(body, patch, run_pass(dict(body), SETTINGS, event), logger)


for _kind, _info in KIND_INFO.items():
    kopf.timer(API_GROUP, API_VERSION, _info.plural, interval=INTERVAL_S, backoff=INTERVAL_S * 3, id=f"reconcile-{_info.singular}")(_reconcile)
