"""`python -m ldm_operator`: run the operator (all namespaces, or LDM_NAMESPACE), liveness on :8080/healthz."""

from __future__ import annotations

import os

import kopf

import ldm_operator  # noqa: F401  (registers the handlers)


def main() -> None:
    """Run Kopf in standalone mode (one replica; the Deployment uses the Recreate strategy)."""
    kopf.configure(verbose=os.environ.get("LDM_VERBOSE", "") == "1")
    namespace = os.environ.get("LDM_NAMESPACE", "")
    kopf.run(
        standalone=True,
        clusterwide=not namespace,
        namespaces=[namespace] if namespace else (),
        liveness_endpoint=os.environ.get("LDM_LIVENESS", "http://0.0.0.0:8080/healthz"),
    )


if __name__ == "__main__":
    main()
