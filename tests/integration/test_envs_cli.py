"""`ldmctl library list|probe`, `ldmctl env check`, `ldmctl apply -f --local` for an EnvLibrary, and the probe Job's
`ldmctl internal unit probe`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.pipeline.units import probe_unit
from ldm_core.specs import StorageRef, parse_document

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]


def test_library_list_shows_builtins():
    result = runner.invoke(app, ["library", "list"], terminal_width=200)
    assert result.exit_code == 0, result.output
    for name in ("classic-control", "legacy-gym26", "minigrid"):
        assert name in result.output


def test_library_probe_writes_the_catalog(tmp_path):
    result = runner.invoke(app, ["library", "probe", "toy-text", "--store", str(tmp_path)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] == summary["envs"] == 5 and summary["error"] is None
    catalog = json.loads((tmp_path / "catalogs" / "toy-text.json").read_text())
    by_id = {r["id"]: r for r in catalog["envs"]}
    assert by_id["Blackjack-v1"]["observation_space"]["type"] == "Tuple"
    assert by_id["FrozenLake-v1"]["modality"] == "discrete"
    assert by_id["FrozenLake-v1"]["obs_layout"]["sizes"] == [16]
    assert catalog["server"]["protocol"] == 1


def test_env_check_verdicts():
    ok = runner.invoke(app, ["env", "check", "atari", "ALE/Pong-v5"])
    assert ok.exit_code == 0, ok.output
    record = json.loads(ok.stdout.strip().splitlines()[-1])
    assert record["modality"] == "image" and record["obs_layout"]["image"] is True
    bad = runner.invoke(app, ["env", "check", "classic-control", "NoSuchEnv-v0"])
    assert bad.exit_code == 1 and "unknown env id 'NoSuchEnv-v0'" in bad.output


def test_apply_local_and_job_entrypoint_probe_a_user_library(tmp_path):
    store = tmp_path / "store"
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "EnvLibrary",
        "metadata": {"name": "my-mujoco"},
        "spec": {"envRegex": "^(Hopper|Swimmer)-v5$", "storage": {"uri": str(store)}},
    }
    path = tmp_path / "lib.yaml"
    path.write_text(json.dumps(doc))
    result = runner.invoke(app, ["apply", "-f", str(path), "--local"])
    assert result.exit_code == 0, result.output
    catalog = json.loads((store / "catalogs" / "my-mujoco.json").read_text())
    assert [r["id"] for r in catalog["envs"]] == ["Hopper-v5", "Swimmer-v5"] and catalog["ok"] == 2
    assert catalog["envs"][0]["action_kind"] == "continuous"
    # what the probe Job's container runs (`ldmctl` = `python -m ldm_core.cli`), the planner's unit, a fresh store
    unit = probe_unit(parse_document(doc), StorageRef(uri=str(tmp_path / "job-store")))
    job = subprocess.run(
        [sys.executable, "-m", "ldm_core.cli", "internal", "unit", "probe", "--unit", unit.arg()],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert job.returncode == 0, job.stderr
    assert json.loads(job.stdout.strip().splitlines()[-1])["envs"] == 2
    assert json.loads((tmp_path / "job-store" / "catalogs" / "my-mujoco.json").read_text())["ok"] == 2
