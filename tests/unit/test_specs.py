"""Spec loading: valid documents parse, invalid ones are rejected with the field path named."""

from __future__ import annotations

from pathlib import Path

import pytest

from ldm_core.specs import (
    GROUP_VERSION,
    CandidateSweep,
    EnvLibrary,
    PretrainJob,
    RefPolicyRun,
    SpecError,
    load_documents,
    parse_document,
)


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


# --- cross-references: candidate ids, libraries, env ids (issue 15, item 6) ------------------------------
def _refs(*docs: dict) -> list:
    return [parse_document(d) for d in docs]


@pytest.mark.parametrize(
    ("docs", "field", "what"),
    [
        (
            [_doc("CandidateSweep", {"library": "classic-control", "candidates": ["C1", "C99"]})],
            "CandidateSweep/demo: spec.candidates[1]",
            "unknown candidate 'C99'",
        ),
        (
            [_doc("CandidateSweep", {"library": "no-such-lib"})],
            "CandidateSweep/demo: spec.library",
            "unknown library 'no-such-lib'",
        ),
        (
            [_doc("CandidateSweep", {"library": "classic-control", "envs": ["CartPole-v1", "CartPoel-v1"]})],
            "CandidateSweep/demo: spec.envs[1]",
            "env 'CartPoel-v1' is not in library classic-control",
        ),
        (
            [_doc("CandidateSweep", {"library": "classic-control", "refEnvs": ["Pong-v5"]})],
            "CandidateSweep/demo: spec.refEnvs[0]",
            "'Pong-v5'",
        ),
        (
            [_doc("RefPolicyRun", {"library": "classic-control", "envId": "Nope-v0", "candidate": "C1"})],
            "RefPolicyRun/demo: spec.envId",
            "env 'Nope-v0'",
        ),
        (
            [_doc("PretrainJob", {"dataset": "d", "evaluation": {"envs": ["classic-control/Nope-v1"]}})],
            "PretrainJob/demo: spec.evaluation.envs[0]",
            "env 'Nope-v1'",
        ),
    ],
)
def test_unknown_references_are_named(docs, field, what) -> None:
    from ldm_core.specs.references import check_references

    with pytest.raises(SpecError) as info:
        check_references(_refs(*docs))
    assert f"{field}: " in str(info.value) and what in str(info.value)


def test_references_in_the_file_and_probe_catalogs_are_known(tmp_path: Path) -> None:
    from ldm_core.specs.references import check_references
    from ldm_core.storage import LocalStore

    lib = {
        "apiVersion": GROUP_VERSION,
        "kind": "EnvLibrary",
        "metadata": {"name": "mine"},
        "spec": {"envPrefix": "ALE/", "exclude": ["ALE/Pong-v5"]},
    }
    ok = _doc("CandidateSweep", {"library": "mine", "envs": ["ALE/Breakout-v5"], "candidates": ["C1"]})
    check_references(_refs(lib, ok))
    bad = _doc("CandidateSweep", {"library": "mine", "envs": ["ALE/Pong-v5"]})
    with pytest.raises(SpecError, match=r"spec.envs\[0\]: env 'ALE/Pong-v5'"):
        check_references(_refs(lib, bad))
    # a library applied earlier: its probe catalog in the spec's store names the envs that passed
    store = LocalStore(tmp_path)
    store.put_json(
        "catalogs/applied.json",
        {"spec": {"envIds": ["A-v0", "B-v0"]}, "envs": [{"id": "A-v0", "ok": True}, {"id": "B-v0", "ok": False}]},
    )
    storage = {"uri": str(tmp_path)}
    check_references(_refs(_doc("CandidateSweep", {"library": "applied", "envs": ["A-v0"], "storage": storage})))
    with pytest.raises(SpecError, match="'B-v0' is not among the 1 envs of library applied that passed the probe"):
        check_references(_refs(_doc("CandidateSweep", {"library": "applied", "envs": ["B-v0"], "storage": storage})))
    # on a cluster an EnvLibrary may exist there: not an error here
    check_references(_refs(_doc("CandidateSweep", {"library": "on-cluster"})), local=False)


def test_dry_run_fails_on_unknown_references(tmp_path: Path) -> None:
    import yaml
    from typer.testing import CliRunner

    from ldm_core.cli import app

    path = tmp_path / "sweep.yaml"
    path.write_text(
        yaml.safe_dump(
            _doc(
                "CandidateSweep",
                {"library": "classic-control", "candidates": ["C42"], "storage": {"uri": str(tmp_path / "s")}},
            )
        )
    )
    res = CliRunner().invoke(app, ["apply", "-f", str(path), "--local", "--dry-run"])
    assert res.exit_code == 2
    assert "error: CandidateSweep/demo: spec.candidates[0]: unknown candidate 'C42'" in " ".join(res.output.split())
    assert "Traceback" not in res.output
