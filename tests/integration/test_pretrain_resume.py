"""A pretraining worker killed with SIGKILL mid-run resumes from storage and ends exactly where an unkilled one does."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.torch import load_file

from ldm_core.pipeline.units import pretrain_unit
from ldm_core.specs.load import load_pretrain_job
from ldm_core.storage import open_store
from ldm_core.testing.sample_data import write_rollout_dataset
from ldm_core.train.checkpoint import LATEST
from ldm_core.train.metrics import read_metrics

REPO = Path(__file__).resolve().parents[2]
STEPS, EVERY = 40, 5


def _resource(dataset: str, output: Path) -> str:
    return json.dumps(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "PretrainJob",
            "metadata": {"name": "resume"},
            "spec": {
                "dataset": dataset,
                "output": str(output),
                "preset": "tiny",
                "context": 16,
                "steps": STEPS,
                "batchSize": 4,
                "checkpointEvery": EVERY,
                "lr": 1e-3,
                "seed": 3,
            },
        }
    )


def _worker(resource: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # what a training pod runs (`ldmctl internal unit pretrain`), as `python -m ldm_core.cli` of this interpreter;
    # a SIGKILLed worker's lease is taken over by the next (its holder, a process of this host, is gone)
    unit = pretrain_unit(load_pretrain_job(resource)).arg()
    return subprocess.Popen(
        [sys.executable, "-m", "ldm_core.cli", "internal", "unit", "pretrain", "--unit", unit],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_killed_worker_resumes_and_matches_uninterrupted_run(tmp_path: Path) -> None:
    dataset = write_rollout_dataset(open_store(str(tmp_path / "data")), streams=2, steps=200)
    whole_dir, cut_dir = tmp_path / "whole", tmp_path / "cut"
    whole = _worker(_resource(dataset, whole_dir))

    cut = _worker(_resource(dataset, cut_dir))
    store = open_store(str(cut_dir))
    deadline = time.monotonic() + 240
    while not (store.exists(LATEST) and store.get_json(LATEST)["step"] >= 2 * EVERY):
        assert cut.poll() is None, cut.communicate()[1]
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.05)
    cut.send_signal(signal.SIGKILL)
    cut.wait(timeout=30)
    killed_at = store.get_json(LATEST)["step"]
    assert killed_at < STEPS, "the worker finished before it could be killed"
    assert not store.exists("model/config.json")

    summary = _finish(_worker(_resource(dataset, cut_dir)))
    reference = _finish(whole)
    assert summary["step"] == reference["step"] == STEPS
    assert summary["loss"] == reference["loss"]
    a = load_file(str(whole_dir / "model" / "model.safetensors"))
    b = load_file(str(cut_dir / "model" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), k
    curve = [(r["step"], r["loss"]) for r in read_metrics(store)]
    assert curve == [(r["step"], r["loss"]) for r in read_metrics(open_store(str(whole_dir)))]
    assert [s for s, _ in curve] == list(range(1, STEPS + 1))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
