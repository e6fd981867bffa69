"""The status the operator writes: `observedGeneration` says which spec it describes (Kubernetes API
conventions), so `kubectl wait` and users can tell a status of the old spec from one of the current spec."""

from __future__ import annotations

import logging

import pytest

kopf = pytest.importorskip("kopf")


def test_status_carries_the_observed_generation() -> None:
    from ldm_operator.handlers import apply_outcome
    from ldm_operator.reconcile import Outcome

    body = kopf.Body(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "CandidateSweep",
            "metadata": {"name": "s", "namespace": "ml", "uid": "u", "generation": 3},
            "status": {"phase": "Running"},
        }
    )
    patch = kopf.Patch()
    apply_outcome(
        body, patch, Outcome("Running", "trials 1/4", "TrialsRunning", "3 running"), logging.getLogger("test")
    )
    assert patch.status["observedGeneration"] == 3
    assert patch.status["phase"] == "Running" and patch.status["progress"] == "trials 1/4"
