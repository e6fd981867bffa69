"""Kopf handlers: the operator-wide settings, then the handlers of the mode `LDM_OPERATOR_MODE` picks.

`events` (the default, `ldm_operator.watch`): watches feed in-memory indexes and trigger passes. `poll` (the
previous design, kept as the baseline of `ldmctl bench operator`): one Kopf timer per resource runs a pass
every `LDM_OPERATOR_INTERVAL` seconds, LISTing its children each time, and writes status every tick. Both are
level-based: after a restart, the first pass sees the cluster as it is and continues from there.
"""

from __future__ import annotations

import logging
from typing import Any

import kopf

from ldm_core.kube.crds import KIND_INFO
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline.machine import TERMINAL
from ldm_core.specs import API_GROUP, API_VERSION
from ldm_operator.kube import FINALIZER
from ldm_operator.reconcile import Outcome, run_pass, status_of

SETTINGS = ClusterSettings.from_env()
INTERVAL_S = SETTINGS.operator_interval
# A pass makes a handful of API calls, each bounded by api_timeout_s, plus storage reads: past this the
# handler is reported as failed and retried on the next tick instead of being waited for.
PASS_TIMEOUT_S = max(60.0, 20 * SETTINGS.api_timeout_s)


@kopf.on.startup()
def configure(settings: kopf.OperatorSettings, **_: Any) -> None:
    """Events at INFO and above, our own finalizer name, annotation progress storage, and timeouts on every
    API request Kopf makes (a stalled connection must not hang a watch or a patch forever).

    Poll mode's timers make Kopf put `FINALIZER` on every resource (events mode adds none); `helm uninstall`
    releases it through the chart's pre-delete hook (`ldm_operator.release`).
    """
    settings.posting.level = logging.INFO
    settings.persistence.finalizer = FINALIZER
    settings.persistence.progress_storage = kopf.AnnotationsProgressStorage(prefix=API_GROUP)
    settings.persistence.diffbase_storage = kopf.AnnotationsDiffBaseStorage(prefix=API_GROUP)
    settings.watching.server_timeout = SETTINGS.watch_timeout
    settings.watching.client_timeout = settings.watching.server_timeout + SETTINGS.api_timeout_s
    settings.watching.connect_timeout = SETTINGS.api_timeout_s
    # A stream that delivers nothing (not even the API server's bookmark, about one a minute) for this long is
    # dead, whatever its connection says (Kopf's issues #1276, #996): Kopf reconnects it from its resourceVersion.
    settings.watching.inactivity_timeout = SETTINGS.watch_inactivity_s
    # Lists (at start-up, after a 410) come in pages: a sweep of 10,000 trials is not one response of every Job
    settings.watching.chunk_size = SETTINGS.list_chunk
    settings.networking.request_timeout = SETTINGS.api_timeout_s
    settings.networking.connect_timeout = SETTINGS.api_timeout_s


def apply_outcome(body: kopf.Body, patch: kopf.Patch, outcome: Outcome, logger: kopf.Logger) -> None:
    """Write an outcome into status; emit an Event when the phase changes."""
    old_phase = (body.get("status") or {}).get("phase")
    for key, value in status_of(dict(body), outcome).items():
        patch.status[key] = value
    if old_phase != outcome.phase:
        kind = "Warning" if outcome.phase == "Failed" else "Normal"
        kopf.event(body, type=kind, reason=outcome.phase, message=outcome.message or outcome.phase)
        logger.info("phase %s -> %s: %s", old_phase, outcome.phase, outcome.message)


def _reconcile(body: kopf.Body, patch: kopf.Patch, logger: kopf.Logger, **_: Any) -> None:
    if (body.get("status") or {}).get("phase") in TERMINAL:
        return

    def event(type_: str, reason: str, message: str) -> None:
        kopf.event(body, type=type_, reason=reason, message=message)

    apply_outcome(body, patch, run_pass(dict(body), SETTINGS, event), logger)


if SETTINGS.operator_mode == "poll":
    for _kind, _info in KIND_INFO.items():
        kopf.timer(
            API_GROUP,
            API_VERSION,
            _info.plural,
            interval=INTERVAL_S,
            backoff=INTERVAL_S * 3,
            timeout=PASS_TIMEOUT_S,
            id=f"reconcile-{_info.singular}",
        )(_reconcile)
else:
    from ldm_operator import watch  # noqa: F401  (registers the watch handlers)
