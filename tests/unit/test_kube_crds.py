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
    assert path.read_text() == render(crd(kind)), f"{path} is stale: run ldmctl crds --out {CRD_DIR}"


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
    spec = lambda k: crd(k)["spec"]["versions"][0]["schema"]["openAPIV3Schema"]["properties"]["spec"]
    sweep, pretrain, ref, lib = spec("CandidateSweep"), spec("PretrainJob"), spec("RefPolicyRun"), spec("EnvLibrary")
    assert sweep["required"] == ["library"]
    assert sweep["properties"]["alpha"] == {
        **sweep["properties"]["alpha"],
        "minimum": 0.0,
        "exclusiveMinimum": True,
        "maximum": 1.0,
        "exclusiveMaximum": True,
    }
    assert sweep["properties"]["seeds"]["minItems"] == 1
    assert pretrain["properties"]["preset"]["enum"] == ["tiny", "32M", "70M", "308M", "736M"]
    assert pretrain["properties"]["betas"]["minItems"] == pretrain["properties"]["betas"]["maxItems"] == 2
    assert pretrain["properties"]["gradClip"]["nullable"] is True
    assert ref["properties"]["candidate"]["pattern"] == "^C([1-9]|1[0-9])$"
    assert lib["x-kubernetes-validations"][0]["rule"] == (
        "(has(self.envIds) && size(self.envIds) > 0) || (has(self.envPrefix) && size(self.envPrefix) > 0)"
        " || (has(self.envRegex) && size(self.envRegex) > 0)"
    )
    assert lib["properties"]["makeKwargs"]["x-kubernetes-preserve-unknown-fields"] is True


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_example_validates_against_the_crds(path: Path) -> None:
    docs = [d for d in yaml.safe_load_all(path.read_text()) if d]
    assert docs
    for doc in docs:
        assert manifest_errors(doc) == [], f"{path}: {doc['kind']}/{doc['metadata']['name']}"


@pytest.mark.parametrize(
    "kind,spec,field",
    [
        ("CandidateSweep", {"library": "x", "alpha": 1.5}, "spec.alpha"),
        ("CandidateSweep", {"budget": 10}, "spec"),  # library missing
        ("PretrainJob", {"dataset": "d", "preset": "huge"}, "spec.preset"),
        ("PretrainJob", {"dataset": "d", "betas": [0.9]}, "spec.betas"),
        ("RefPolicyRun", {"library": "x", "envId": "E", "candidate": "C20"}, "spec.candidate"),
        ("RefPolicyRun", {"library": "x", "envId": "E", "candidate": "C1", "numEnvs": 0}, "spec.numEnvs"),
        ("EnvLibrary", {"packages": ["gym"]}, "spec"),  # none of envIds / envPrefix / envRegex
        ("EnvLibrary", {"envIds": []}, "spec"),  # CEL has() is true for [], the rule needs size() > 0
        ("EnvLibrary", {"envIds": [], "envPrefix": ""}, "spec"),
        ("EnvLibrary", {"envPrefix": None}, "spec"),  # CEL has() is false for null
        ("EnvLibrary", {"envIds": ["A"], "typo": 1}, "spec"),
    ],
)
def test_bad_resources_are_rejected_naming_the_field(kind: str, spec: dict, field: str) -> None:
    errors = manifest_errors({"apiVersion": "ldm.dev/v1alpha1", "kind": kind, "metadata": {"name": "x"}, "spec": spec})
    assert errors and any(e.startswith(field) for e in errors), errors


def test_printer_columns_show_the_defaults() -> None:
    """Kubernetes rule: the API server fills `default`s of the CRD schema on create and read; a printer column
    whose field has no CRD default is blank for every resource that left the field at its pydantic default."""
    for kind, info in KIND_INFO.items():
        spec = crd(kind)["spec"]["versions"][0]["schema"]["openAPIV3Schema"]["properties"]["spec"]["properties"]
        model_defaults = KINDS[kind].model_fields["spec"].annotation.model_fields
        for _, _, path in info.columns:
            field = path.split(".")[-1]
            if model_defaults[field].is_required():
                continue
            default = model_defaults[field].get_default(call_default_factory=True)
            if default is not None:  # a None default has nothing to fill in
                assert spec[field]["default"] == default, f"{kind} {path}"
    pretrain = crd("PretrainJob")["spec"]["versions"][0]["schema"]["openAPIV3Schema"]["properties"]["spec"]
    assert pretrain["properties"]["betas"]["default"] == [0.9, 0.999]
    assert pretrain["properties"]["gradClip"]["default"] == 1.0  # a nullable field keeps its default


def test_status_has_observed_generation_and_no_defaults() -> None:
    """Convention (API conventions, "status.observedGeneration"): the status says which generation of the spec
    it describes; status is the operator's, so the API server must not invent values there."""
    for kind in KINDS:
        status = crd(kind)["spec"]["versions"][0]["schema"]["openAPIV3Schema"]["properties"]["status"]
        assert status["properties"]["observedGeneration"]["type"] == "integer"
        assert "default" not in str(status)


# Short names of built-in resources (kubectl api-resources): kubectl resolves a short name to the first
# match, built-ins first, so one of ours that equals a built-in is unreachable.
BUILTIN_SHORT_NAMES = {
    "cm",
    "cs",
    "csr",
    "cj",
    "crd",
    "crds",
    "deploy",
    "ds",
    "ep",
    "ev",
    "hpa",
    "ing",
    "limits",
    "netpol",
    "no",
    "ns",
    "pc",
    "pdb",
    "po",
    "psp",
    "pv",
    "pvc",
    "quota",
    "rc",
    "rs",
    "sa",
    "sc",
    "sts",
    "svc",
    "ipc",
    "vac",
    "lease",
}


def test_short_names_are_not_shadowed_by_builtins() -> None:
    for info in KIND_INFO.values():
        assert not set(info.short_names) & BUILTIN_SHORT_NAMES, info.kind
