"""Bad input as a hostile new user gives it (issue 28): each is refused with one line naming the field or the name,
before anything runs, and the store is left as it was."""

from __future__ import annotations

import pytest

from ldm_core.cli import app
from ldm_core.cli.common import run_cli
from ldm_core.storage import LocalStore
from ldm_core.testing.sample_data import write_synthetic_dataset

SWEEP = """\
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata: {{name: {name}}}
spec:
  library: classic-control
  envs: [CartPole-v1]
  candidates: [C1]
  budget: {budget}
  storage: {{uri: "{store}"}}
"""

REFRUN = """\
apiVersion: ldm.dev/v1alpha1
kind: RefPolicyRun
metadata: {{name: r}}
spec:
  library: classic-control
  envId: CartPole-v1
  candidate: {candidate}
  budget: 100
  storage: {{uri: "{store}"}}
"""


def ldmctl(capsys, *args: str) -> tuple[int, list[str]]:
    """Run `ldmctl ARGS` in-process → (exit status, the `error:` lines it printed)."""
    code = run_cli(app, list(args))
    err = capsys.readouterr().err
    return code, [" ".join(line.split()) for line in err.splitlines() if line.startswith("error:")]


def snapshot(store: LocalStore) -> dict[str, bytes]:
    """Every object of a local store, by key (temporary files included)."""
    return {str(p.relative_to(store.root)): p.read_bytes() for p in sorted(store.root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", ["../runs/synthetic-1", "UPPER", "a/b", "../sweeps/s/trials/x", "x-", "a" * 64])
def test_a_name_that_is_not_a_dns_label_is_refused_where_it_enters(tmp_path, capsys, name):
    """Item 1: `dataset build ../runs/<run>` replaced that run's manifest; every name that becomes a storage key
    is checked with the specs' DNS-label rule, exit status 2, and nothing in the store changes."""
    store = LocalStore(tmp_path / "store")
    write_synthetic_dataset(store, runs=2, streams=1, steps=50, obs_dims=2, act_dims=1, name="ds")
    before = snapshot(store)
    for args in (
        ["dataset", "build", name],
        ["dataset", "build", "ok", "--sweep", name],
        ["dataset", "build", "ok", "--run", name],
        ["dataset", "show", name],
        ["dataset", "verify", name],
        ["sweep", "show", name],
    ):
        code, errors = ldmctl(capsys, *args, "--store", store.uri)
        assert code == 2, args
        assert len(errors) == 1 and repr(name) in errors[0] and "DNS label" in errors[0], (args, errors)
    for args in (["evaluate", "--name", name, "m"], ["report", "m", "--name", name], ["pretrain", "--name", name]):
        code, errors = ldmctl(capsys, *args)
        assert code == 2 and len(errors) == 1 and f"--name: {name!r}" in errors[0], (args, errors)
    assert snapshot(store) == before


def test_spec_fields_that_become_keys_are_dns_labels(tmp_path, capsys):
    """Item 1 (specs): a PretrainJob's `sweeps` and a RefPolicyRun's `sweep` and `library` are keys too."""
    store = tmp_path / "store"
    spec = tmp_path / "pt.yaml"
    spec.write_text(
        "apiVersion: ldm.dev/v1alpha1\nkind: PretrainJob\nmetadata: {name: p}\n"
        f"spec: {{dataset: {store}/datasets/d/manifest.json, sweeps: [../runs/x]}}\n"
    )
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    assert code != 0 and len(errors) == 1 and "spec.sweeps[0]" in errors[0]
    spec.write_text(REFRUN.format(candidate="C1", store=store).replace("classic-control", "Classic/Control"))
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    assert code != 0 and len(errors) == 1 and "spec.library" in errors[0]


def test_two_documents_with_the_same_kind_and_name_are_an_error_naming_both(tmp_path, capsys):
    """Item 2: the second CandidateSweep/x was dropped silently and the first ran."""
    spec = tmp_path / "two.yaml"
    store = tmp_path / "store"
    spec.write_text(
        SWEEP.format(name="x", budget=100, store=store) + "---\n" + SWEEP.format(name="x", budget=200, store=store)
    )
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    assert code != 0 and len(errors) == 1
    assert "CandidateSweep/x" in errors[0] and f"{spec}#0" in errors[0] and f"{spec}#1" in errors[0]
    assert not store.exists()


@pytest.mark.parametrize("uri", ["gs://bucket/p", "ftp://host/p", "s3://", "http://host/p"])
def test_dry_run_rejects_a_storage_uri_the_run_cannot_open(tmp_path, capsys, uri):
    """Item 7: `--dry-run` passed a gs:// or ftp:// store that the run then rejected."""
    spec = tmp_path / "s.yaml"
    spec.write_text(SWEEP.format(name="x", budget=100, store=uri))
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    assert code != 0 and len(errors) == 1 and "spec.storage.uri" in errors[0] and uri in errors[0], errors


def test_dry_run_rejects_a_candidate_that_cannot_act_in_the_known_action_space(tmp_path, capsys):
    """Item 7: C12 (SAC, Box actions only) on CartPole-v1 (Discrete) passed `--dry-run`; where the probe catalog
    in the store knows the env's spaces, the pair is refused naming the candidate and the spaces."""
    from gymnasium import spaces

    from ldm_core.envs.wire import space_to_json
    from ldm_core.layout import catalog_key

    store = LocalStore(tmp_path / "store")
    env = {
        "id": "CartPole-v1",
        "ok": True,
        "usable": True,
        "observation_space": space_to_json(spaces.Box(-1.0, 1.0, (4,))),
        "action_space": space_to_json(spaces.Discrete(2)),
    }
    store.put_json(catalog_key("classic-control"), {"library": "classic-control", "envs": [env]})
    spec = tmp_path / "r.yaml"
    spec.write_text(REFRUN.format(candidate="C12", store=store.uri))
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    assert code != 0 and len(errors) == 1
    assert "RefPolicyRun/r: spec.candidate" in errors[0] and "SAC needs Box actions, env has Discrete" in errors[0]
    spec.write_text(REFRUN.format(candidate="C1", store=store.uri))
    assert ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run") == (0, [])


@pytest.mark.parametrize(
    ("candidate", "env_id", "reason"),
    [
        ("C12", "CartPole-v1", "SAC needs Box actions, env has Discrete"),
        ("C1", "Pendulum-v1", None),
        ("C7", "MountainCarContinuous-v0", "env has Box"),
        ("C14", "Acrobot-v1", "needs Box actions, env has Discrete"),
    ],
)
def test_dry_run_knows_the_action_spaces_of_the_builtin_catalog(tmp_path, capsys, candidate, env_id, reason):
    """Item 7, the rest: with no probe catalog in the store, C12 (SAC) on CartPole-v1 passed `--dry-run` — the
    built-in catalog listed env ids, not spaces. It carries the spaces of its envs now (generated from the real
    envs, tests/integration/test_catalog_spaces.py), so the pair is refused before anything runs."""
    spec = tmp_path / "r.yaml"
    spec.write_text(REFRUN.format(candidate=candidate, store=tmp_path / "empty-store").replace("CartPole-v1", env_id))
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    if reason is None:
        assert (code, errors) == (0, [])
    else:
        assert code == 2 and len(errors) == 1, errors
        assert f"RefPolicyRun/r: spec.candidate: {candidate} cannot run on {env_id}: " in errors[0]
        assert reason in errors[0]


def test_malformed_yaml_is_one_line_with_file_line_and_column(tmp_path, capsys):
    """Item 12: a YAML syntax error printed 8 lines of parser context."""
    spec = tmp_path / "bad.yaml"
    spec.write_text("apiVersion: ldm.dev/v1alpha1\nkind: CandidateSweep\nmetadata: {name: x\nspec: [\n")
    code = run_cli(app, ["apply", "-f", str(spec), "--local", "--dry-run"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code != 0 and len(err) == 1, err
    assert err[0].startswith(f"error: {spec}:4:5: not valid YAML: "), err


def test_random_bytes_name_the_file(tmp_path, capsys):
    """Item 12: random bytes gave `UnicodeDecodeError` without the file's name."""
    spec = tmp_path / "random.yaml"
    spec.write_bytes(bytes(range(128, 256)) * 4)
    code, errors = ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")
    assert code != 0 and len(errors) == 1
    assert errors[0].startswith(f"error: {spec}: not UTF-8 text") and "UnicodeDecodeError" not in errors[0]


def test_every_deterministic_error_exits_2_and_a_passing_one_1(tmp_path, capsys):
    """Item 6: spec errors exited 1 (only Typer's own option errors 2), though the docs promise 2 for bad input.
    The exit status follows the error model (ldm_core.errors): permanent 2, temporary 1."""
    store = tmp_path / "store"
    spec = tmp_path / "s.yaml"
    spec.write_text(SWEEP.format(name="x", budget=-1, store=store))
    assert ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")[0] == 2  # a field out of range
    spec.write_text(SWEEP.format(name="x", budget=100, store=store).replace("[C1]", "[C42]"))
    assert ldmctl(capsys, "apply", "-f", str(spec), "--local", "--dry-run")[0] == 2  # an unknown reference
    code, errors = ldmctl(capsys, "library", "probe", "no-such-library", "--store", str(store))
    assert code == 2 and errors == [errors[0]] and errors[0].startswith("error: unknown env library 'no-such-library'")
    assert ldmctl(capsys, "evaluate", str(tmp_path / "no-model"))[0] == 2  # nothing there to evaluate
    assert ldmctl(capsys, "dataset", "build", "d", "--sweep", "never-run", "--store", str(store))[0] == 2
    assert ldmctl(capsys, "candidates", "list", "-o", "yaml")[0] == 0
    assert ldmctl(capsys, "apply", "-f", str(tmp_path / "missing.yaml"))[0] == 2  # Typer's own
    assert not store.exists()
