"""`python -m ldm_operator`: run the operator (all namespaces, or LDM_NAMESPACE), liveness on :8080/healthz."""

from __future__ import annotations

import kopf

import ldm_operator  # noqa: F401  (registers the handlers)
from ldm_operator.handlers import SETTINGS


def main() -> None:
    """Run Kopf in standalone mode (one replica; the Deployment uses the Recreate strategy)."""
    kopf.configure(verbose=SETTINGS.verbose)
    namespace = SETTINGS.namespace
    kopf.run(
        standalone=True,
        clusterwide=not namespace,
        namespaces=[namespace] if namespace else (),
        liveness_endpoint=SETTINGS.liveness,
    )


if __name__ == "__main__":
    main()
