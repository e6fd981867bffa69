"""A reference run that finishes no episode in its budget fails with one line naming the env and the fix."""

from __future__ import annotations

import pytest

from ldm_core.autorl.refrun import RunFailed
from ldm_core.pipeline.units import refrun_unit
from ldm_core.pipeline.worker import run_unit
from ldm_core.specs import EnvLibrary, RefPolicyRunSpec
from ldm_core.storage import LocalStore


def test_no_finished_episode_says_which_env_and_the_fix(tmp_path):
    # Pendulum only ends by its TimeLimit; a limit far beyond the budget is a library without one
    lib = EnvLibrary.model_validate(
        {
            "metadata": {"name": "no-limit"},
            "spec": {"envIds": ["Pendulum-v1"], "maxEpisodeSteps": 1_000_000, "isolation": "inprocess"},
        }
    )
    spec = RefPolicyRunSpec(
        library="no-limit", envId="Pendulum-v1", candidate="C1", budget=300, numEnvs=1, storage={"uri": str(tmp_path)}
    )
    unit = refrun_unit(spec, lib)
    with pytest.raises(RunFailed) as info:
        run_unit(unit)
    message = str(info.value)
    assert "\n" not in message
    assert "env Pendulum-v1 (library no-limit): no episode finished" in message
    assert "set spec.maxEpisodeSteps on EnvLibrary no-limit" in message
    record = LocalStore(tmp_path).get_json(unit.failure_key)
    assert record["deterministic"] and record["error"] == f"RunFailed: {message}"


def test_the_holder_clears_a_killed_writers_temporary_files(tmp_path):
    """Issue 28 item 14: a writer killed in the middle of a write leaves its `.tmp` file, which the local store's
    listing hides, so a reference run restarting after the crash never cleared it. The lease holder clears the
    run's whole prefix, temporary files included."""
    import os
    import signal
    import subprocess
    import sys
    import time

    lib = EnvLibrary.model_validate(
        {"metadata": {"name": "cc"}, "spec": {"envIds": ["CartPole-v1"], "isolation": "inprocess"}}
    )
    spec = RefPolicyRunSpec(
        library="cc", envId="CartPole-v1", candidate="C1", budget=256, numEnvs=1, storage={"uri": str(tmp_path)}
    )
    unit = refrun_unit(spec, lib)
    prefix = unit.done_key.rpartition("/")[0]
    writer = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from ldm_core.storage import LocalStore; "
            "LocalStore(sys.argv[1]).put_bytes(sys.argv[2], bytes(1 << 30))",
            str(tmp_path),
            f"{prefix}/stream-0/shard-0.parquet",
        ]
    )
    stream = tmp_path / prefix / "stream-0"
    deadline = time.monotonic() + 60
    while not (stream.is_dir() and any(p.suffix == ".tmp" for p in stream.iterdir())):
        assert writer.poll() is None and time.monotonic() < deadline, "the writer never began its temporary file"
        time.sleep(0.005)
    os.kill(writer.pid, signal.SIGKILL)
    writer.wait()
    assert [p.name for p in stream.iterdir() if p.suffix == ".tmp"], "the killed writer left no temporary file"
    run_unit(unit)
    assert (tmp_path / unit.done_key).is_file()
    left = [str(p) for p in (tmp_path / prefix).rglob("*.tmp")]
    assert left == [], left
