"""A reference run that finishes no episode in its budget fails with one line naming the env and the fix."""

from __future__ import annotations

import pytest

from ldm_core.autorl.refrun import RunFailed
from ldm_core.pipeline.units import refrun_unit, run_unit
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
