"""Offline validation of every manifest LDM produces.

- built-in kinds (Job, Deployment, RBAC, …) against the official schemas shipped by `kubernetes-validate`
  (strict: unknown fields are errors), at the newest Kubernetes version it ships;
- LDM custom resources against the CRDs generated in `ldm_core.kube.crds` (as the API server's strict
  field validation would);
- Kubeflow PyTorchJobs against the schema subset in `schemas/kubeflow.org_v1_pytorchjob.json`, and their
  pod templates against the official PodTemplateSpec;
- Kubeflow Trainer v2 TrainJobs against the CRD schema of `github.com/kubeflow/trainer/v2` (the module
  infra/cluster/controllers/trainer builds; descriptions left out):
  `schemas/trainer.kubeflow.org_v1alpha1_trainjob.json`.
"""

from __future__ import annotations

import copy
import json
import re
from functools import cache
from pathlib import Path
from typing import Any

from ldm_core.errors import PermanentError
from ldm_core.specs import GROUP_VERSION

SCHEMAS = Path(__file__).parent / "schemas"


class ManifestError(PermanentError, ValueError):
    """A manifest that does not validate; the message names the object and the offending field paths."""


def _jsonschema_of(node: dict[str, Any]) -> dict[str, Any]:
    """Translate a structural OpenAPI v3 node to JSON Schema draft 4 (strict about unknown fields)."""
    out: dict[str, Any] = {}
    for key, value in node.items():
        if key.startswith("x-kubernetes-") or key in ("nullable", "properties", "items", "additionalProperties"):
            continue
        out[key] = value
    if node.get("nullable"):
        out["type"] = [node["type"], "null"]
        if "enum" in out:
            out["enum"] = [*out["enum"], None]
    if "properties" in node:
        out["properties"] = {k: _jsonschema_of(v) for k, v in node["properties"].items()}
        if not node.get("x-kubernetes-preserve-unknown-fields"):
            out["additionalProperties"] = False
    if isinstance(node.get("additionalProperties"), dict):
        out["additionalProperties"] = _jsonschema_of(node["additionalProperties"])
    if "items" in node:
        out["items"] = _jsonschema_of(node["items"])
    for rule in node.get("x-kubernetes-validations", []):
        # Our generator emits only "one of these is set and non-empty" rules (see crds.ANY_OF_REQUIRED):
        # `has(self.a)` or `(has(self.a) && size(self.a) > 0)` joined by `||`. Other CEL rules of a foreign CRD
        # (transition rules such as `self == oldSelf`) are the API server's to check.
        fields = re.findall(r"has\(self\.(\w+)\)", rule["rule"])
        if not fields:
            continue
        out.setdefault("allOf", []).append({"anyOf": [_set_and_not_empty(f, node["properties"][f]) for f in fields]})
    return out


def _set_and_not_empty(field: str, node: dict[str, Any]) -> dict[str, Any]:
    """JSON Schema for the CEL `has(self.f) [&& size(self.f) > 0]`: present, not null, not empty."""
    size = {"array": {"minItems": 1}, "string": {"minLength": 1}}.get(node.get("type", ""), {})
    return {"required": [field], "properties": {field: {"not": {"type": "null"}, **size}}}


@cache
def _crd_validator(kind: str) -> Any:
    import jsonschema

    from ldm_core.kube.crds import crd

    schema = crd(kind)["spec"]["versions"][0]["schema"]["openAPIV3Schema"]
    return jsonschema.Draft4Validator(_jsonschema_of(schema))


@cache
def _trainjob_validator() -> Any:
    import jsonschema

    schema = json.loads((SCHEMAS / "trainer.kubeflow.org_v1alpha1_trainjob.json").read_text())
    return jsonschema.Draft4Validator(_jsonschema_of(schema))


@cache
def _pytorchjob_validator() -> Any:
    import jsonschema

    schema = json.loads((SCHEMAS / "kubeflow.org_v1_pytorchjob.json").read_text())
    return jsonschema.Draft7Validator(schema)


def kubernetes_version() -> str:
    """The newest Kubernetes version whose schemas `kubernetes-validate` ships (validation is offline)."""
    from kubernetes_validate.utils import latest_version

    return latest_version()


def _name(obj: dict[str, Any]) -> str:
    return f"{obj.get('kind', '?')}/{obj.get('metadata', {}).get('name', '?')}"


def _errors(validator: Any, obj: dict[str, Any]) -> list[str]:
    return [
        f"{'.'.join(str(p) for p in e.absolute_path) or '(root)'}: {e.message}"
        for e in sorted(validator.iter_errors(obj), key=lambda e: list(map(str, e.absolute_path)))
    ]


def _builtin_errors(obj: dict[str, Any]) -> list[str]:
    import kubernetes_validate

    try:
        kubernetes_validate.validate(obj, kubernetes_version(), strict=True)
    except kubernetes_validate.ValidationError as exc:
        return [f"{'.'.join(str(p) for p in exc.absolute_path) or '(root)'}: {exc.message}"]
    return []


def manifest_errors(obj: dict[str, Any]) -> list[str]:
    """Every validation error of one manifest (empty when valid)."""
    api_version = obj.get("apiVersion", "")
    if api_version == GROUP_VERSION:
        return _errors(_crd_validator(obj.get("kind", "")), obj)
    if api_version == "trainer.kubeflow.org/v1alpha1" and obj.get("kind") == "TrainJob":
        return _errors(_trainjob_validator(), obj)
    if api_version == "kubeflow.org/v1" and obj.get("kind") == "PyTorchJob":
        errors = _errors(_pytorchjob_validator(), obj)
        for rtype, rspec in obj.get("spec", {}).get("pytorchReplicaSpecs", {}).items():
            template = {
                "apiVersion": "v1",
                "kind": "PodTemplate",
                "metadata": {"name": rtype.lower()},
                "template": copy.deepcopy(rspec.get("template", {})),
            }
            errors += [f"spec.pytorchReplicaSpecs.{rtype}.{e}" for e in _builtin_errors(template)]
        return errors
    return _builtin_errors(obj)


def validate_manifest(obj: dict[str, Any]) -> None:
    """Raise `ManifestError` naming the object and fields when `obj` does not validate."""
    errors = manifest_errors(obj)
    if errors:
        raise ManifestError(f"{_name(obj)}: invalid:\n  " + "\n  ".join(errors))
