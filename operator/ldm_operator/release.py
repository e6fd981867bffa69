"""`python -m ldm_operator.release`: the chart's pre-delete hook.

The event-driven operator (the default) adds no finalizer, but the poll design (`LDM_OPERATOR_MODE=poll`: Kopf
timers) and installs before it put the finalizer `ldm.dev/operator` on every LDM resource, and only the running
operator removes it. After `helm uninstall` such a resource deleted later (or a namespace) would stay Terminating
forever. So before
Helm deletes the operator, this hook stops it (Deployment scaled to 0, its pods gone: nothing re-adds the
finalizer) and removes the finalizer from every LDM resource it watched. The resources themselves and their
children stay; a later install adopts them again.

Environment: LDM_RELEASE_NAMESPACE and LDM_OPERATOR_DEPLOYMENT (the Deployment to stop), LDM_NAMESPACE
(the watched namespace; empty: all), LDM_API_TIMEOUT_S.
"""

from __future__ import annotations

import os
import sys

from ldm_core.kube.settings import ClusterSettings
from ldm_operator import kube


def main() -> int:
    """Stop the operator, release the finalizers, print what was released."""
    release_ns = os.environ["LDM_RELEASE_NAMESPACE"]
    deployment = os.environ["LDM_OPERATOR_DEPLOYMENT"]
    kube.stop_deployment(release_ns, deployment, wait_s=float(os.environ.get("LDM_STOP_WAIT_S", "120")))
    released = kube.release_finalizers(ClusterSettings.from_env().namespace)
    for name in released:
        print(f"released {name}")
    print(
        f"operator {release_ns}/{deployment} stopped; finalizer {kube.FINALIZER} removed from {len(released)} "
        "resources",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
