"""What the operator would create for a file, without a cluster (`ldmctl apply -f FILE --dry-run --children`).

The settings are the ones a Helm install gives the operator: the chart (`charts/ldm`) is rendered by the real
Helm engine with the values file, and the operator Deployment's `LDM_*` variables are read back exactly as the
operator reads them (`ClusterSettings.from_env`). The children are what the operator's first pass creates for
each resource on a fresh cluster: the planner (`ldm_core.pipeline.machine.step`) is stepped with no units in
flight, and its RunUnit / CreateResource actions are turned into manifests by the same builders the operator
uses (`manifests.unit_manifest`, `manifests.owned_resource`). Storage is only read (an empty store, or
`observe_store`): nothing is written.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import yaml

from ldm_core.kube import manifests
from ldm_core.kube.settings import ClusterSettings
from ldm_core.specs import EnvLibrary, Resource, SpecError, StorageRef

CHART_DIR = Path(__file__).resolve().parents[2] / "charts" / "ldm"
RELEASE, NAMESPACE = "ldm", "ldm-system"
# Shown as the store when the values leave `storage.uri` unset (the chart requires it on a real install).
STORE_PLACEHOLDER = "s3://chart-storage-uri"
OWNER_UID = "00000000-0000-0000-0000-000000000000"  # what the API server would assign; only for ownerReferences


def render_chart(values: dict[str, Any], chart: Path = CHART_DIR) -> list[dict[str, Any]]:
    """The chart's manifests as `helm template` renders them (values schema checked), with the real Helm engine."""
    try:
        import helm_python as helm
    except ImportError as exc:
        raise RuntimeError("rendering the Helm chart needs helm-python-sdk (pip install helm-python-sdk)") from exc
    if not (chart / "Chart.yaml").is_file():
        raise RuntimeError(f"no Helm chart at {chart}")
    try:
        rendered = helm.Chart.load(str(chart)).render(values, name=RELEASE, namespace=NAMESPACE)
    except helm.HelmError as exc:
        raise ValueError(f"--values: the chart rejects these values: {exc}") from exc
    return [d for path, text in rendered.items() if path.endswith(".yaml") for d in yaml.safe_load_all(text) if d]


def chart_settings(values_file: Path | None = None, chart: Path = CHART_DIR) -> tuple[ClusterSettings, list[str]]:
    """(the operator's settings under a Helm install with these values, notes about assumptions made)."""
    values = yaml.safe_load(values_file.read_text()) if values_file else {}
    if not isinstance(values, dict):
        raise ValueError(f"--values {values_file}: expected a YAML mapping of chart values")
    notes = []
    storage = values.setdefault("storage", {}) if isinstance(values.get("storage", {}), dict) else {}
    if not storage.get("uri"):
        storage["uri"] = STORE_PLACEHOLDER
        notes.append(f"storage.uri is not set in the values (the chart requires it): shown as {STORE_PLACEHOLDER}")
    docs = render_chart(values, chart)
    (deployment,) = [d for d in docs if d["kind"] == "Deployment"]
    (container,) = [c for c in deployment["spec"]["template"]["spec"]["containers"] if c["name"] == "operator"]
    env = {e["name"]: e.get("value", "") for e in container.get("env", []) if "value" in e}
    return ClusterSettings.from_env(env), notes


def _owner_doc(resource: Resource, namespace: str) -> dict[str, Any]:
    """The resource as the API server would return it after create (namespace and uid filled in)."""
    doc = resource.model_dump(mode="json", exclude_none=True, exclude={"status"})
    doc["metadata"].setdefault("namespace", namespace)
    doc["metadata"]["uid"] = OWNER_UID
    return doc


def first_children(
    resources: list[Resource], settings: ClusterSettings, namespace: str = "default", observe_store: str | None = None
) -> list[dict[str, Any]]:
    """The objects the operator's first pass creates for each resource (probe / trial / reference-run Jobs with
    their env-server sidecars, PyTorchJobs, RefPolicyRuns), in the order of `resources`.

    Storage is observed read-only: an empty store (a fresh cluster), or the store at `observe_store` (e.g. one
    holding a library's probe catalog, so a sweep's trial Jobs show instead of its probe Job).
    """
    from ldm_core.envs.libraries import builtin_libraries
    from ldm_core.pipeline import machine
    from ldm_core.storage import open_store

    applied = {r.metadata.name: r for r in resources if isinstance(r, EnvLibrary)}
    builtin = builtin_libraries()

    def library(name: str) -> EnvLibrary:
        if name in applied:
            return applied[name]
        if name not in builtin:
            raise SpecError(f"spec.library: no EnvLibrary {name!r} in the file or the built-in catalog")
        return builtin[name]

    children: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="ldm-dry-run-") as empty:
        store = open_store(observe_store or empty)

        def read_only(_: StorageRef) -> Any:
            return store

        for resource in resources:
            owner = _owner_doc(resource, namespace)
            cluster_resource = manifests.for_cluster(resource, settings)
            step = machine.step(cluster_resource, machine.Observed(open_store=read_only, library=library))
            for action in step.actions:
                if isinstance(action, machine.RunUnit):
                    children.append(manifests.unit_manifest(owner, cluster_resource, action.unit, 0, settings))
                elif isinstance(action, machine.CreateResource):
                    children.append(manifests.owned_resource(owner, action.resource))
    return children
