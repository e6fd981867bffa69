"""CustomResourceDefinitions generated from the pydantic specs (the one source of truth).

`ldmctl crds --out charts/ldm/crds` rewrites the chart's CRDs (`ldmctl crds` prints them);
a unit test checks that the committed files equal what this module generates.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel

from ldm_core.specs import API_GROUP, API_VERSION, KINDS


@dataclass(frozen=True)
class KindInfo:
    """Naming and table columns of one custom resource kind."""

    kind: str
    plural: str
    singular: str
    short_names: tuple[str, ...]
    columns: tuple[tuple[str, str, str], ...] = ()  # (name, type, jsonPath) shown before phase/progress/age


KIND_INFO: dict[str, KindInfo] = {
    "EnvLibrary": KindInfo(
        "EnvLibrary", "envlibraries", "envlibrary", ("envlib", "el"), (("Image", "string", ".spec.image"),)
    ),
    # Not "cs": kubectl resolves that to the built-in componentstatuses first.
    "CandidateSweep": KindInfo(
        "CandidateSweep",
        "candidatesweeps",
        "candidatesweep",
        ("sweep", "csweep"),
        (("Library", "string", ".spec.library"),),
    ),
    "RefPolicyRun": KindInfo(
        "RefPolicyRun",
        "refpolicyruns",
        "refpolicyrun",
        ("refrun", "rpr"),
        (("Env", "string", ".spec.envId"), ("Candidate", "string", ".spec.candidate")),
    ),
    "PretrainJob": KindInfo(
        "PretrainJob",
        "pretrainjobs",
        "pretrainjob",
        ("ptjob", "pj"),
        (
            ("Preset", "string", ".spec.preset"),
            ("Nodes", "integer", ".spec.nodes"),
            ("GPUs", "integer", ".spec.gpusPerNode"),
        ),
    ),
}

# Cross-field rules that pydantic expresses as model validators: at least one of these fields must be set
# and non-empty. They become CEL rules in the CRD (and `anyOf` in the JSON Schema used for offline validation).
ANY_OF_REQUIRED: dict[str, tuple[str, ...]] = {"EnvLibrarySpec": ("envIds", "envPrefix", "envRegex")}

_DROP = {"title", "default", "additionalProperties", "$defs", "examples"}


def _cel_set(field: str, node: dict[str, Any]) -> str:
    """CEL for "`field` is given and not empty". In Kubernetes CEL `has()` is true for `[]` and `""` (and for
    every defaulted field), false for an absent or null one; so lists and strings also need `size() > 0`."""
    if node.get("type") in ("array", "string"):
        return f"(has(self.{field}) && size(self.{field}) > 0)"
    return f"has(self.{field})"


def _default(node: dict[str, Any]) -> Any:
    """The pydantic default worth giving the API server: scalars and non-empty lists (not None, {} or [])."""
    value = node.get("default")
    if value is None or value == [] or isinstance(value, dict):
        return None
    return value


def _resolve(node: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    if "$ref" in node:
        target = copy.deepcopy(defs[node["$ref"].split("/")[-1]])
        extra = {k: v for k, v in node.items() if k != "$ref"}
        target.update(extra)
        return target
    return node


def _structural(node: dict[str, Any], defs: dict[str, Any], defaults: bool = True) -> dict[str, Any]:
    """Convert one pydantic JSON-Schema node into a structural OpenAPI v3 schema node (with `defaults`: the
    pydantic defaults as API-server defaults)."""
    node = _resolve(node, defs)
    out: dict[str, Any] = {}
    any_of = node.get("anyOf")
    if any_of:
        non_null = [n for n in any_of if n.get("type") != "null"]
        if len(non_null) != 1:
            raise ValueError(f"cannot express union {any_of} in a structural schema")
        inner = _structural(non_null[0], defs, defaults)
        if len(non_null) < len(any_of):
            inner["nullable"] = True
        if "description" in node:
            inner["description"] = node["description"]
        if defaults and _default(node) is not None:
            inner["default"] = _default(node)
        return inner
    if "const" in node:
        out["type"] = "string"
        out["enum"] = [node["const"]]
    for key, value in node.items():
        if key in _DROP or key in ("anyOf", "const", "$ref", "properties", "items", "prefixItems", "required"):
            continue
        if key == "exclusiveMinimum":
            out["minimum"], out["exclusiveMinimum"] = value, True
        elif key == "exclusiveMaximum":
            out["maximum"], out["exclusiveMaximum"] = value, True
        else:
            out[key] = value
    if defaults and _default(node) is not None:
        # Defaults the API server applies (so `kubectl get` columns show them, and so does every reader).
        out["default"] = _default(node)
    if "properties" in node:
        out["type"] = "object"
        out["properties"] = {k: _structural(v, defs, defaults) for k, v in node["properties"].items()}
        if node.get("required"):
            out["required"] = list(node["required"])
        if node.get("additionalProperties") is True:
            out["x-kubernetes-preserve-unknown-fields"] = True
        fields = ANY_OF_REQUIRED.get(node.get("title", ""))
        if fields:
            rule = " || ".join(_cel_set(f, out["properties"][f]) for f in fields)
            out["x-kubernetes-validations"] = [{"rule": rule, "message": f"one of {', '.join(fields)} is required"}]
    elif node.get("type") == "object":
        extra = node.get("additionalProperties")
        if isinstance(extra, dict) and extra:
            out["additionalProperties"] = _structural(extra, defs, defaults)
        else:
            out["x-kubernetes-preserve-unknown-fields"] = True
    if "prefixItems" in node:
        items = [_structural(n, defs, defaults) for n in node["prefixItems"]]
        out["type"] = "array"
        out["items"] = items[0]
        out["minItems"] = out["maxItems"] = len(items)
    elif "items" in node:
        out["items"] = _structural(node["items"], defs, defaults)
    if "type" not in out and not out.get("x-kubernetes-preserve-unknown-fields"):
        raise ValueError(f"schema node without a type: {node}")
    return out


def openapi_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The `openAPIV3Schema` of a resource model (apiVersion, kind, metadata, spec, status)."""
    raw = model.model_json_schema(mode="validation")
    defs = raw.get("$defs", {})
    props = raw["properties"]
    spec = _structural(props["spec"], defs)
    status = _structural(props["status"], defs, defaults=False)  # status is written by the operator
    status["x-kubernetes-preserve-unknown-fields"] = True
    status["properties"]["observedGeneration"] = {
        "type": "integer",
        "format": "int64",
        "description": "metadata.generation of the spec the status describes",
    }
    return {
        "type": "object",
        "description": (model.__doc__ or "").strip(),
        "required": ["spec"],
        "properties": {
            "apiVersion": {"type": "string"},
            "kind": {"type": "string"},
            "metadata": {"type": "object"},
            "spec": spec,
            "status": status,
        },
    }


def crd(kind: str) -> dict[str, Any]:
    """The full apiextensions.k8s.io/v1 CustomResourceDefinition of one LDM kind."""
    info = KIND_INFO[kind]
    columns = [{"name": n, "type": t, "jsonPath": p} for n, t, p in info.columns] + [
        {"name": "Phase", "type": "string", "jsonPath": ".status.phase"},
        {"name": "Progress", "type": "string", "jsonPath": ".status.progress"},
        {"name": "Age", "type": "date", "jsonPath": ".metadata.creationTimestamp"},
    ]
    return {
        "apiVersion": "apiextensions.k8s.io/v1",
        "kind": "CustomResourceDefinition",
        "metadata": {"name": f"{info.plural}.{API_GROUP}", "labels": {"app.kubernetes.io/part-of": "ldm"}},
        "spec": {
            "group": API_GROUP,
            "scope": "Namespaced",
            "names": {
                "kind": kind,
                "listKind": f"{kind}List",
                "plural": info.plural,
                "singular": info.singular,
                "shortNames": list(info.short_names),
                "categories": ["ldm"],
            },
            "versions": [
                {
                    "name": API_VERSION,
                    "served": True,
                    "storage": True,
                    "subresources": {"status": {}},
                    "additionalPrinterColumns": columns,
                    "schema": {"openAPIV3Schema": openapi_schema(KINDS[kind])},
                }
            ],
        },
    }


def all_crds() -> list[dict[str, Any]]:
    """Every LDM CRD, in the order of `ldm_core.specs.KINDS`."""
    return [crd(kind) for kind in KINDS]


def crd_filename(kind: str) -> str:
    """File name of a kind's CRD in the chart's `crds/` folder."""
    return f"{API_GROUP}_{KIND_INFO[kind].plural}.yaml"


def render(doc: dict[str, Any]) -> str:
    """YAML text of one CRD, with the header that says it is generated."""
    header = "# Generated by `ldmctl crds --out charts/ldm/crds` from ldm_core.specs; do not edit.\n"
    return header + yaml.safe_dump(doc, sort_keys=False, width=120)


def write_crds(out_dir: str | Path) -> list[Path]:
    """Write one file per CRD into `out_dir`; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind in KINDS:
        path = out / crd_filename(kind)
        path.write_text(render(crd(kind)))
        paths.append(path)
    return paths


def render_all() -> str:
    """Every CRD as one multi-document YAML text."""
    return "---\n".join(render(d) for d in all_crds())
