"""The quickstart suite and its specs: coverage of the brief, shipped YAML in sync, `--full` = paper settings."""

from __future__ import annotations

from pathlib import Path

import pytest
from gymnasium import spaces

from ldm_core.envs.spaces import obs_layout
from ldm_core.pipeline import quickstart as qs
from ldm_core.specs import CandidateSweep, PretrainJob, SpecError, load_documents

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "quickstart"


@pytest.fixture(autouse=True)
def _inprocess_envs(monkeypatch):
    monkeypatch.setenv("LDM_ENV_ISOLATION", "inprocess")


def test_suite_covers_the_required_modalities():
    from ldm_core.envs.launch import make_env

    envs = [(lib.library, e) for lib in qs.SUITE for e in lib.ref_envs]
    assert len(envs) >= 6 and len({lib for lib, _ in envs}) >= 3
    kinds = set()
    for lib, env_id in envs:
        env = make_env(lib, env_id)
        try:
            obs, act = env.observation_space, env.action_space
        finally:
            env.close()
        if isinstance(act, spaces.Box):
            kinds.add("continuous-action")
        if isinstance(obs, spaces.Discrete):
            kinds.add("discrete-observation")
        if obs_layout(obs).image:
            kinds.add("image-observation")
    assert kinds == {"continuous-action", "discrete-observation", "image-observation"}


@pytest.mark.parametrize("full, file", [(False, "quickstart.yaml"), (True, "full.yaml")])
def test_shipped_yaml_matches_the_suite(full, file):
    built = qs.build_resources(full=full)
    shipped = load_documents(EXAMPLES / file)
    assert [r.model_dump() for r in shipped] == [r.model_dump() for r in built]
    assert qs.to_yaml(built) == (EXAMPLES / file).read_text()


def test_full_is_the_paper_settings():
    sweeps, job = qs.split_resources(qs.build_resources(full=True))
    assert all(s.spec.budget == 3_000_000 and s.spec.refBudget == 3_000_000 for s in sweeps)
    assert all(s.spec.topN == 3 and s.spec.candidates == [] for s in sweeps)  # every compatible candidate
    assert all(s.spec.envs == [] and s.spec.maxEnvs == 5 for s in sweeps)  # 5 sweep envs picked per library
    assert all(s.spec.refEnvs == [] and s.spec.maxRefEnvs == 250 for s in sweeps)  # every env, cap 250
    assert job.spec.preset == "308M" and job.spec.batchSize == 1024 and job.spec.lr == 2.5e-4
    assert job.spec.evaluation.rollouts == 2 and job.spec.evaluation.episodes == 10


def test_pipeline_file_validation(tmp_path):
    sweeps, job = qs.split_resources(qs.build_resources("/tmp/store"))
    assert qs.dataset_name(job) == "quickstart"
    assert job.spec.dataset == "/tmp/store/datasets/quickstart/manifest.json"
    with pytest.raises(SpecError, match="exactly one PretrainJob"):
        qs.split_resources(sweeps)
    bad = tmp_path / "bad.yaml"
    bad.write_text(qs.to_yaml(sweeps))
    with pytest.raises(SpecError, match="exactly one PretrainJob"):
        qs.load_pipeline(str(bad))
    odd = job.model_copy(update={"spec": job.spec.model_copy(update={"dataset": "/tmp/x.json"})})
    with pytest.raises(SpecError, match="spec.dataset"):
        qs.dataset_name(odd)
    mixed = [
        sweeps[0],
        job.model_copy(
            update={
                "spec": job.spec.model_copy(
                    update={"storage": job.spec.storage.model_copy(update={"uri": "/elsewhere"})}
                )
            }
        ),
    ]
    with pytest.raises(SpecError, match="one storage.uri"):
        qs.run_pipeline(mixed)
    assert all(isinstance(r, (CandidateSweep, PretrainJob)) for r in qs.build_resources())


def test_pipeline_file_with_a_user_library(tmp_path):
    """A pipeline file may carry the EnvLibraries its sweeps use (a user library, not built in); a sweep naming a
    library that is nowhere fails before any work, naming the field."""
    library = (EXAMPLES.parent / "k8s" / "envlibrary-custom.yaml").read_text()
    sweeps, job = qs.split_resources(qs.build_resources(str(tmp_path / "store"), suite=qs.SUITE[:1]))
    sweeps[0].spec.library = "my-gym26-lib"
    path = tmp_path / "pipeline.yaml"
    path.write_text(library + "\n---\n" + qs.to_yaml([*sweeps, job]))
    loaded = qs.load_pipeline(str(path))
    assert [r.kind for r in loaded] == ["EnvLibrary", "CandidateSweep", "PretrainJob"]
    assert qs.split_resources(loaded) == (sweeps, job)
    with pytest.raises(SpecError, match="spec.library: no EnvLibrary 'my-gym26-lib'"):
        qs.run_pipeline([*sweeps, job])
    assert not (tmp_path / "store").exists() or not list((tmp_path / "store").rglob("*.json"))
