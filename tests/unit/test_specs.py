"""Spec loading: valid documents parse, invalid ones are rejected with the field path named."""

from __future__ import annotations

from pathlib import Path

import pytest

from ldm_core.specs import GROUP_VERSION, CandidateSweep, EnvLibrary, PretrainJob, RefPolicyRun, SpecError
from ldm_core.specs import load_documents, parse_document


def _doc(kind: str, spec: dict) -> dict:
    return {"apiVersion": GROUP_VERSION, "kind": kind, "metadata": {"name": "demo"}, "spec": spec}


@pytest.mark.parametrize(
    ("kind", "spec", "model"),
    [
        ("EnvLibrary", {"envIds": ["CartPole-v1"]}, EnvLibrary),
        ("CandidateSweep", {"library": "classic-control", "budget": 1000}, CandidateSweep),
        ("RefPolicyRun", {"library": "classic-control", "envId": "CartPole-v1", "candidate": "C8"}, RefPolicyRun),
        ("PretrainJob", {"dataset": "./store/datasets/d/manifest.json"}, PretrainJob),
    ],
)
def test_valid_documents_parse(kind: str, spec: dict, model: type) -> None:
    res = parse_document(_doc(kind, spec))
    assert isinstance(res, model)
    assert res.status.phase == "Pending"


@pytest.mark.parametrize(
    ("kind", "spec", "field"),
    [
        ("CandidateSweep", {"library": "x", "alpha": 1.5}, "spec.alpha"),
        ("CandidateSweep", {"library": "x", "seeds": []}, "spec.seeds"),
        ("CandidateSweep", {"budget": 10}, "spec.library"),
        ("RefPolicyRun", {"library": "x", "envId": "E", "candidate": "C20"}, "spec.candidate"),
        ("PretrainJob", {"dataset": "d", "preset": "1B"}, "spec.preset"),
        ("PretrainJob", {"dataset": "d", "bacthSize": 4}, "spec.bacthSize"),
        ("EnvLibrary", {"maxEnvs": 0, "envIds": ["A"]}, "spec.maxEnvs"),
    ],
)
def test_invalid_documents_name_the_field(kind: str, spec: dict, field: str) -> None:
    with pytest.raises(SpecError) as err:
        parse_document(_doc(kind, spec), "doc.yaml")
    assert field in str(err.value)
    assert "doc.yaml" in str(err.value)


def test_envlibrary_needs_some_envs() -> None:
    with pytest.raises(SpecError, match="envIds, envPrefix or envRegex"):
        parse_document(_doc("EnvLibrary", {"packages": ["gymnasium"]}))


def test_bad_metadata_name_and_unknown_kind() -> None:
    doc = _doc("CandidateSweep", {"library": "x"})
    doc["metadata"]["name"] = "Not_A_DNS_Label"
    with pytest.raises(SpecError, match="metadata.name"):
        parse_document(doc)
    with pytest.raises(SpecError, match="unknown kind"):
        parse_document({**doc, "kind": "Sweep"})
    with pytest.raises(SpecError, match="apiVersion"):
        parse_document({**_doc("CandidateSweep", {"library": "x"}), "apiVersion": "v1"})


def test_multi_document_yaml(tmp_path: Path) -> None:
    f = tmp_path / "x.yaml"
    f.write_text(
        f"apiVersion: {GROUP_VERSION}\nkind: EnvLibrary\nmetadata: {{name: a}}\nspec: {{envIds: [CartPole-v1]}}\n"
        f"---\napiVersion: {GROUP_VERSION}\nkind: CandidateSweep\nmetadata: {{name: b}}\nspec: {{library: a}}\n"
    )
    kinds = [r.kind for r in load_documents(f)]
    assert kinds == ["EnvLibrary", "CandidateSweep"]
    f.write_text("kind: [unclosed\n")
    with pytest.raises(SpecError, match="not valid YAML"):
        load_documents(f)
