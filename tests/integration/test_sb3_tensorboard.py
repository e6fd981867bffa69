"""SB3's TensorBoard logs of trials and reference runs (`spec.tensorboard`): written to the store beside the
results, read back by TensorBoard's own event reader, linked from `ldmctl logs` and the evaluation report; off
unless asked for (on in the paper preset)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from helpers.evaluations import cartpole_evaluation
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from typer.testing import CliRunner

from ldm_core import layout
from ldm_core.autorl.refrun import run_reference
from ldm_core.autorl.trial import run_trial
from ldm_core.cli import app
from ldm_core.envs.libraries import get_library
from ldm_core.evaluate.report import write_report
from ldm_core.pipeline import quickstart as qs
from ldm_core.pipeline.plan import plan_ref_runs
from ldm_core.pipeline.units import trial_units
from ldm_core.specs.refpolicy import RefPolicyRunSpec
from ldm_core.storage import LocalStore


def _scalars(folder: Path) -> set[str]:
    (events,) = folder.rglob("events.out.tfevents.*")
    acc = EventAccumulator(str(events.parent))
    acc.Reload()
    return set(acc.Tags()["scalars"])


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    """A real reference run with its TensorBoard logs: PPO (C8) on CartPole-v1, two updates."""
    store = LocalStore(tmp_path_factory.mktemp("store"))
    spec = RefPolicyRunSpec(
        library="classic-control", envId="CartPole-v1", candidate="C8", budget=4096, numEnvs=1, tensorboard=True
    )
    return store, run_reference(spec, store)


def test_a_reference_runs_logs_are_in_the_store_and_tensorboard_reads_them(run) -> None:
    store, manifest = run
    keys = store.list(layout.run_tensorboard_prefix(manifest.run_id))
    assert keys and all(k.startswith(f"runs/{manifest.run_id}/tensorboard/PPO_") for k in keys)
    tags = _scalars(store.root / layout.run_tensorboard_prefix(manifest.run_id))
    assert {"rollout/ep_rew_mean", "time/fps", "train/loss", "train/entropy_loss"} <= tags


def test_a_trials_logs_and_none_without_the_flag(tmp_path: Path) -> None:
    store = LocalStore(tmp_path)
    prefix = layout.trial_tensorboard_prefix("s", "t1")
    run_trial("classic-control", "CartPole-v1", "C1", 0, 500, 1, trial_id="t1", tensorboard_to=store.sub(prefix))
    assert {"rollout/ep_rew_mean", "train/value_loss"} <= _scalars(tmp_path / prefix)
    run_trial("classic-control", "CartPole-v1", "C1", 0, 500, 1, trial_id="t2")
    assert store.list("sweeps/") == store.list(prefix)  # t2 wrote nothing


def test_the_flag_reaches_trials_and_reference_runs_and_the_paper_preset_sets_it() -> None:
    sweeps, _ = qs.split_resources(qs.build_resources(full=True))
    assert all(s.spec.tensorboard for s in sweeps)
    quick, _ = qs.split_resources(qs.build_resources())
    assert not any(s.spec.tensorboard for s in quick)  # off by default
    sweep, lib = sweeps[0], get_library("classic-control")
    off = sweep.model_copy(update={"spec": sweep.spec.model_copy(update={"tensorboard": False})})
    unit = trial_units(sweep, lib, [("CartPole-v1", "C8")])[0]
    plain = trial_units(off, lib, [("CartPole-v1", "C8")])[0]
    assert unit.args["tensorboard"] is True and unit.parsed().tensorboard and "tensorboard" not in plain.args
    cartpole = (spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2))
    runs = plan_ref_runs(sweep, {"ranking": {"order": ["C8"]}}, {"CartPole-v1": cartpole})
    assert runs and all(r.spec.tensorboard for r in runs)


def test_ldmctl_logs_and_the_report_link_them(run, tmp_path: Path) -> None:
    store, manifest = run
    url = store.url(layout.run_tensorboard_prefix(manifest.run_id))
    res = CliRunner().invoke(app, ["logs", "refrun", manifest.run_id, "--store", str(store.root)])
    assert res.exit_code == 0 and f"TensorBoard: {url}" in res.output, res.output
    store.put_json(layout.sweep_runs_key("s"), [manifest.run_id])
    res = CliRunner().invoke(app, ["logs", "sweep", "s", "--store", str(store.root)])
    assert res.exit_code == 0 and f"TensorBoard: {url}" in res.output, res.output
    res = CliRunner().invoke(app, ["logs", "sweep", "other", "--store", str(store.root)])
    assert res.exit_code == 0 and "no TensorBoard logs" in res.output

    out = LocalStore(tmp_path / "job")
    dataset = f"{store.root}/datasets/d/manifest.json"
    result = cartpole_evaluation("e", dataset, [[30.0, 40.0]], poor=20.0, reference=60.0, anchor_run=manifest.run_id)
    write_report(out, result)
    report = out.get_bytes(layout.report_prefix("e") + "report.md").decode()
    assert "## Training logs (TensorBoard)" in report and f"- reference run {manifest.run_id}: {url}" in report
