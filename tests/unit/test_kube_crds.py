"""CRDs generated from the specs: committed chart CRDs equal the generated ones, they are valid
apiextensions.k8s.io/v1 objects, every example validates against them, and bad values are rejected."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from ldm_core.kube.crds import KIND_INFO, all_crds, crd, crd_filename, render
from ldm_core.kube.validate import manifest_errors
from ldm_core.specs import KINDS

ROOT = Path(__file__).resolve().parents[2]
CRD_DIR = ROOT / "charts" / "ldm" / "crds"
EXAMPLES = sorted(ROOT.glob("examples/**/*.yaml"))


@pytest.mark.parametrize("kind", list(KINDS))
def test_committed_crd_equals_generated(kind: str) -> None:
    path = CRD_DIR / crd_filename(kind)
    assert path.read_text() == render(crd(kind)), f"{path} is stale: run python -m ldm_core.kube.crds --out {CRD_DIR}"


@pytest.mark.parametrize("doc", all_crds(), ids=lambda d: d["metadata"]["name"])
def test_crd_is_valid_apiextensions_v1(doc: dict) -> None:
    assert manifest_errors(doc) == []
    version = doc["spec"]["versions"][0]
    assert version["subresources"] == {"status": {}}
    assert [c["name"] for c in version["additionalPrinterColumns"]][-3:] == ["Phase", "Progress", "Age"]
    assert doc["spec"]["names"]["shortNames"] == list(KIND_INFO[doc["spec"]["names"]["kind"]].short_names)


def _structural(node: dict, path: str = "") -> None:
    """Every node has a type (or preserves unknown fields); no properties+additionalProperties together."""
    assert "type" in node or node.get("x-kubernetes-preserve-unknown-fields"), path
    assert not ("properties" in node and "additionalProperties" in node), path
    for key, child in node.get("properties", {}).items():
        _structural(child, f"{path}.{key}")
    if isinstance(node.get("items"), dict):
        _structural(node["items"], f"{path}[]")


@pytest.mark.parametrize("kind", list(KINDS))
def test_schema_is_structural_and_keeps_rules(kind: str) -> None:
    schema = crd(kind)["spec"]["versions"][0]["schema"]["openAPIV3Schema"]
    _structural(schema)
    assert schema["required"] == ["spec"]


def test_rules_carried_over() -> None:
    spec = lambda k: crd(k)["spec"]["versions"][0]["schema"]["openAPIV3Schema"]["properties"]["spec"]  # noqa: E731
    sweep, pretrain, ref, lib = spec("CandidateSweep"), spec("PretrainJob"), spec("RefPolicyRun"), spec("EnvLibrary")
    assert sweep["required"] == ["library"]
    assert sweep["properties"]["alpha"] == {**sweep["properties"]["alpha"], "minimum": 0.0, "exclusiveMinimum": True,
                                            "maximum": 1.0, "exclusiveMaximum": True}
    assert sweep["properties"]["seeds"]["minItems"] == 1
    assert pretrain["properties"]["preset"]["enum"] == ["tiny", "32M", "70M", "308M", "736M"]
    assert pretrain["properties"]["betas"]["minItems"] == pretrain["properties"]["betas"]["maxItems"] == 2
    assert pretrain["properties"]["gradClip"]["nullable"] is True
    assert ref["properties"]["candidate"]["pattern"] == "^C([1-9]|1[0-9])$"
    assert lib["x-kubernetes-validations"][0]["rule"] == "has(self.envIds) || has(self.envPrefix) || has(self.envRegex)"
    assert lib["properties"]["makeKwargs"]["x-kubernetes-preserve-unknown-fields"] is True


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_example_validates_against_the_crds(path: Path) -> None:
    docs = [d for d in yaml.safe_load_all(path.read_text()) if d]
    assert docs
    for doc in docs:
        assert manifest_errors(doc) == [], f"{path}: {doc['kind']}/{doc['metadata']['name']}"


@pytest.mark.parametrize("kind,spec,field", [
    ("CandidateSweep", {"library": "x", "alpha": 1.5}, "spec.alpha"),
    ("CandidateSweep", {"budget": 10}, "spec"),  # library missing
    ("PretrainJob", {"dataset": "d", "preset": "huge"}, "spec.preset"),
    ("PretrainJob", {"dataset": "d", "betas": [0.9]}, "spec.betas"),
    ("RefPolicyRun", {"library": "x", "envId": "E", "candidate": "C20"}, "spec.candidate"),
    ("RefPolicyRun", {"library": "x", "envId": "E", "candidate": "C1", "numEnvs": 0}, "spec.numEnvs"),
    ("EnvLibrary", {"packages": ["gym"]}, "spec"),  # none of envIds / envPrefix / envRegex
    ("EnvLibrary", {"envIds": ["A"], "typo": 1}, "spec"),
])
def test_bad_resources_are_rejected_naming_the_field(kind: str, spec: dict, field: str) -> None:
    errors = manifest_errors({"apiVersion": "ldm.dev/v1alpha1", "kind": kind, "metadata": {"name": "x"}, "spec": spec})
    assert errors and any(e.startswith(field) for e in errors), errors
