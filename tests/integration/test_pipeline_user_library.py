"""A user library (not built in: legacy gym 0.26 + numpy < 2 on Python 3.8, in its own venv) from a YAML file
through probe → sweep → reference run → dataset with `ldmctl apply -f FILE --local`; and deterministic errors
ending in Failed with their reason on the local executor, without a retry."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.specs import USER_LIBRARY
from typer.testing import CliRunner

from ldm_core import layout
from ldm_core.cli import app
from ldm_core.envs.venvs import VenvError, find_python
from ldm_core.pipeline.local import run_resources
from ldm_core.specs import parse_document
from ldm_core.storage import LocalStore

FILE = (
    USER_LIBRARY
    + """\
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata: {name: mine}
spec:
  library: my-gym26
  envs: [CartPole-v1]
  refEnvs: [CartPole-v1]
  candidates: [C1]
  budget: 200
  refBudget: 300
  numEnvs: 1
  topN: 1
  storage: {uri: STORE}
"""
)


@pytest.mark.slow  # builds the library's venv once (pip), then probe, trial, reference run and curation processes
def test_apply_local_runs_a_user_library_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    try:
        find_python("3.8")
    except VenvError as exc:  # pragma: no cover - depends on the machine
        pytest.skip(f"the user library needs its interpreter: {exc}")
    store_dir = tmp_path / "store"
    path = tmp_path / "my-library-and-sweep.yaml"
    path.write_text(FILE.replace("STORE", str(store_dir)))
    monkeypatch.setenv("COLUMNS", "300")
    result = CliRunner().invoke(app, ["apply", "-f", str(path), "--local"])
    assert result.exit_code == 0, result.output
    store = LocalStore(store_dir)
    catalog = store.get_json(layout.catalog_key("my-gym26"))
    assert catalog["server"]["python"].startswith("3.8.") and catalog["server"]["numpy"].startswith("1.")
    (run_id,) = store.get_json(layout.sweep_runs_key("mine"))
    manifest = store.get_json(layout.manifest_key(run_id))
    assert manifest["library"] == "my-gym26" and manifest["transitions"] >= 300
    assert (
        store.get_json(layout.trial_key("mine", store.get_json(layout.sweep_result_key("mine"))["trials"][0]["id"]))[
            "library"
        ]
        == "my-gym26"
    )
    dataset = store.get_json(layout.dataset_key("mine"))
    assert [r["run_id"] for r in dataset["runs"]] == [run_id]


def test_deterministic_errors_fail_with_their_reason_without_retry(tmp_path: Path, capfd: pytest.CaptureFixture):
    storage = {"uri": str(tmp_path)}
    sac_on_cartpole = parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "RefPolicyRun",
            "metadata": {"name": "sac"},
            "spec": {
                "library": "classic-control",
                "envId": "CartPole-v1",
                "candidate": "C12",
                "budget": 64,
                "storage": storage,
            },
        }
    )
    unknown = parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "CandidateSweep",
            "metadata": {"name": "nolib"},
            "spec": {"library": "no-such-lib", "storage": storage},
        }
    )
    summary = run_resources([sac_on_cartpole, unknown])
    run = summary["RefPolicyRun/sac"]
    assert run["phase"] == "Failed" and run["reason"] == "RunFailed"
    assert "IncompatibleCandidate" in run["message"] and "SAC needs Box actions" in run["message"]
    assert "retrying" not in capfd.readouterr().err  # a deterministic failure is not retried
    record = next(
        LocalStore(tmp_path).get_json(k) for k in LocalStore(tmp_path).list("runs/") if k.endswith("failed.json")
    )
    assert record["deterministic"] is True
    sweep = summary["CandidateSweep/nolib"]
    assert sweep["phase"] == "Failed" and sweep["reason"] == "InvalidSpec" and "no-such-lib" in sweep["message"]
