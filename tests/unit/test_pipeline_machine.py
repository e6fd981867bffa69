"""The state machines as pure functions of (resource, observed): storage is the record of what is done, units
carry their library, `parallelism` caps what is in flight, failures end in Failed with the reason."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from ldm_core import layout
from ldm_core.envs.libraries import builtin_libraries
from ldm_core.envs.wire.spaces import space_to_json
from ldm_core.errors import EXIT_PERMANENT
from ldm_core.pipeline import machine, units
from ldm_core.specs import SpecError, parse_document
from ldm_core.storage import LocalStore, open_store

ROOT = Path(__file__).resolve().parents[2]
USER_LIB = {
    "apiVersion": "ldm.dev/v1alpha1",
    "kind": "EnvLibrary",
    "metadata": {"name": "my-lib"},
    "spec": {
        "packages": ["gym==0.26.2", "numpy<2"],
        "python": "3.8",
        "isolation": "venv",
        "api": "gym26",
        "envIds": ["CartPole-v1"],
    },
}


def sweep(store, **spec):
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "CandidateSweep",
        "metadata": {"name": "sw"},
        "spec": {
            "library": "my-lib",
            "envs": ["CartPole-v1"],
            "refEnvs": ["CartPole-v1"],
            "candidates": ["C1", "C7"],
            "budget": 100,
            "numEnvs": 1,
            "seeds": [0, 1],
            "topN": 1,
            "storage": {"uri": str(store)},
            **spec,
        },
    }
    return parse_document(doc)


def observed(units_state=None, phases=None, parallelism=None, libraries=None):
    libs = {"my-lib": parse_document(USER_LIB), **builtin_libraries(), **(libraries or {})}

    def library(name):
        if name not in libs:
            raise SpecError(f"spec.library: no EnvLibrary {name!r}")
        return libs[name]

    return machine.Observed(
        lambda ref: open_store(ref.uri), library, units_state or {}, phases or {}, default_parallelism=parallelism
    )


def write_catalog(store: LocalStore, lib_spec: dict) -> None:
    row = {
        "id": "CartPole-v1",
        "ok": True,
        "usable": True,
        "observation_space": space_to_json(gym.spaces.Box(-1.0, 1.0, (4,))),
        "action_space": space_to_json(gym.spaces.Discrete(2)),
    }
    store.put_json(layout.catalog_key("my-lib"), {"library": "my-lib", "spec": lib_spec, "envs": [row], "error": None})


def probed(tmp_path, sw):
    store = LocalStore(tmp_path)
    probe = units.probe_unit(machine.probe_for(sw, parse_document(USER_LIB)), sw.spec.storage)
    write_catalog(store, probe.args["library"]["spec"])
    return store


def test_sweep_starts_with_a_probe_unit_carrying_the_resolved_library(tmp_path):
    sw = sweep(tmp_path)
    step = machine.step(sw, observed())
    assert step.phase == "Running" and [type(a) for a in step.actions] == [machine.RunUnit]
    unit = step.actions[0].unit
    assert unit.kind == "probe" and unit.args["library"]["spec"]["packages"] == ["gym==0.26.2", "numpy<2"]
    assert unit.args["library"]["spec"]["storage"]["uri"] == str(tmp_path)  # the catalog goes to the sweep's store
    assert units.Unit.from_json(json.loads(unit.arg())) == unit  # what a Job's --unit argument carries


def test_trials_honour_parallelism_and_storage_is_the_record(tmp_path):
    sw = sweep(tmp_path, parallelism=2)
    store = probed(tmp_path, sw)
    step = machine.step(sw, observed())
    trials = [a.unit for a in step.actions]
    assert step.reason == "TrialsRunning" and len(trials) == 2 and step.progress == "trials 0/4"
    assert all(u.args["library"]["metadata"]["name"] == "my-lib" for u in trials)
    running = {trials[0].id: machine.UnitState("running")}
    assert len(machine.step(sw, observed(running)).actions) == 1  # one slot left
    # a finished trial (its result in storage) is done whatever the executor knows: e.g. its Job was deleted
    store.put_json(trials[0].done_key, {"id": trials[0].id})
    again = machine.step(sw, observed())
    assert trials[0].id not in {a.unit.id for a in again.actions} and again.progress == "trials 1/4"
    # without spec.parallelism the executor's default applies (None: unlimited)
    assert len(machine.step(sweep(tmp_path), observed()).actions) == 3


class CountingStore(LocalStore):
    """A local store that counts the calls a pass makes (what would be S3 requests)."""

    def __init__(self, root):
        super().__init__(root)
        self.calls: dict[str, int] = {}

    def _count(self, name):
        self.calls[name] = self.calls.get(name, 0) + 1

    def exists(self, key):
        self._count("exists")
        return super().exists(key)

    def get_json(self, key):
        self._count("get_json")
        return super().get_json(key)

    def list(self, prefix=""):
        self._count("list")
        return super().list(prefix)


def test_tally_lists_the_records_of_many_units_once(tmp_path):
    sw = sweep(tmp_path, seeds=list(range(10)))
    probed(tmp_path, sw)
    trials = [a.unit for a in machine.step(sw, observed()).actions]
    assert len(trials) == 20
    store = CountingStore(tmp_path)
    for u in trials[:5]:
        store.put_json(u.done_key, {"id": u.id})
    store.put_json(trials[5].failure_key, {"error": "EnvServerError: died", "deterministic": False})
    obs_ = observed()
    t = machine.tally(trials, store, obs_)
    assert len(t.done) == 5 and len(t.todo) == 15 and not t.failed
    # one listing of the sweep's folder; a GET only for the one failure record; no per-unit existence check
    assert store.calls == {"list": 1, "get_json": 1}
    # an executor may bound what one step starts; the rest comes on the next step
    bounded = machine.Observed(obs_.open_store, obs_.library, launch_per_step=4)
    assert len(machine.step(sw, bounded).actions) == 4 and len(machine.step(sw, obs_).actions) == 15
    # a single unit keeps the direct check (no listing of a folder for one key)
    store.calls.clear()
    assert machine.tally(trials[:1], store, observed()).done == trials[:1] and store.calls == {"exists": 1}


def test_deterministic_failure_record_fails_the_resource_without_retry(tmp_path):
    run = parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "RefPolicyRun",
            "metadata": {"name": "r"},
            "spec": {
                "library": "classic-control",
                "envId": "CartPole-v1",
                "candidate": "C12",
                "budget": 64,
                "storage": {"uri": str(tmp_path)},
            },
        }
    )
    first = machine.step(run, observed())
    (action,) = first.actions
    unit = action.unit
    assert unit.args["library"]["metadata"]["name"] == "classic-control"
    LocalStore(tmp_path).put_json(
        unit.failure_key,
        {
            "error": "IncompatibleCandidate: C12 on classic-control/CartPole-v1: SAC needs Box actions",
            "deterministic": True,
        },
    )
    failed = machine.step(run, observed())
    assert failed.phase == "Failed" and failed.reason == "RunFailed" and not failed.actions
    assert "SAC needs Box actions" in failed.message
    # a transient record is retried by the executor; once its retries are exhausted the resource fails too
    LocalStore(tmp_path).put_json(unit.failure_key, {"error": "EnvServerError: died", "deterministic": False})
    assert machine.step(run, observed()).actions
    out = machine.step(run, observed({unit.id: machine.UnitState("exhausted", "failed 3 times; last: died")}))
    assert out.phase == "Failed" and "failed 3 times" in out.message


@pytest.mark.parametrize(
    "spec,field", [({"library": "no-such-lib"}, "spec.library"), ({"candidates": ["C99"]}, "spec.candidates")]
)
def test_invalid_spec_is_failed_with_the_field(tmp_path, spec, field):
    step = machine.step(sweep(tmp_path, **spec), observed())
    assert step.phase == "Failed" and step.reason == "InvalidSpec" and field in step.message and not step.actions


def test_env_not_in_the_library_is_an_invalid_spec(tmp_path):
    sw = sweep(tmp_path, envs=["CartPole-v1", "NoSuchEnv-v0"])
    store = LocalStore(tmp_path)
    write_catalog(
        store,
        units.probe_unit(machine.probe_for(sw, parse_document(USER_LIB)), sw.spec.storage).args["library"]["spec"],
    )
    catalog = store.get_json(layout.catalog_key("my-lib"))
    catalog["envs"].append({"id": "NoSuchEnv-v0", "ok": False, "error": "NameNotFound"})
    store.put_json(layout.catalog_key("my-lib"), catalog)
    step = machine.step(sw, observed())
    assert step.phase == "Failed" and step.reason == "InvalidSpec" and "NoSuchEnv-v0" in step.message


def test_pretrainjob_waits_for_its_sweeps_then_curates_them(tmp_path):
    job = parse_document(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "PretrainJob",
            "metadata": {"name": "pj"},
            "spec": {
                "dataset": f"{tmp_path}/datasets/all/manifest.json",
                "sweeps": ["a", "b"],
                "output": f"{tmp_path}/models/pj",
                "storage": {"uri": str(tmp_path)},
            },
        }
    )
    waiting = machine.step(job, observed(phases={("CandidateSweep", "a"): "Succeeded"}))
    assert waiting.phase == "Pending" and "b" in waiting.message and not waiting.actions
    assert machine.step(job, observed(phases={("CandidateSweep", "a"): "Failed"})).reason == "SweepFailed"
    both = {("CandidateSweep", "a"): "Succeeded", ("CandidateSweep", "b"): "Succeeded"}
    (curate,) = [a.unit for a in machine.step(job, observed(phases=both)).actions]
    assert curate.kind == "curate" and curate.args["sweeps"] == ["a", "b"] and curate.args["dataset"] == "all"
    LocalStore(tmp_path).put_json(curate.done_key, {"runs": []})
    (train,) = [a.unit for a in machine.step(job, observed(phases=both)).actions]
    assert train.kind == "pretrain" and train.storage.uri == f"{tmp_path}/models/pj"


def test_unit_entrypoint_exit_status_says_deterministic(tmp_path):
    bad = units.Unit("trial", "t", {"storage": {"uri": str(tmp_path)}}, "x.json", "failed/t.json")
    proc = subprocess.run(
        [sys.executable, "-m", "ldm_core.cli", "internal", "unit", "probe", "--unit", bad.arg()],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == EXIT_PERMANENT and proc.stdout == ""
    assert "`ldmctl internal unit probe` runs probe units, got a trial unit" in proc.stderr


def test_operator_planning_imports_stay_light():
    # the whole sweep pass under an import block: tests/unit/test_operator_light_imports.py
    code = (
        "import sys; import ldm_core.pipeline.machine, ldm_core.pipeline.plan, ldm_core.pipeline.units, "
        "ldm_core.layout, ldm_core.autorl.candidates, ldm_core.autorl.selection, ldm_core.data.manifests; "
        "print(sorted(m for m in ('gymnasium', 'scipy', 'pyarrow', 'torch', 'stable_baselines3') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"


def test_a_pretrainjob_without_a_dataset_trains_on_the_newest_curated_one_and_keeps_it(tmp_path):
    """Issue 26 item 0: no spec.dataset → the newest curated dataset of spec.storage, chosen once (status.dataset;
    a newer one appearing later does not change it); none yet → Pending, waiting for one."""
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": "pj"},
        "spec": {"output": str(tmp_path / "models" / "pj"), "storage": {"uri": str(tmp_path)}},
    }
    job = parse_document(doc)
    waiting = machine.step(job, observed())
    assert (waiting.phase, waiting.reason, waiting.actions) == ("Pending", "NoDataset", [])
    store = LocalStore(tmp_path)
    for name, created in (("a", "2026-01-01"), ("b", "2026-02-01")):
        store.put_json(layout.dataset_key(name), {"name": name, "created": created})
    step = machine.step(job, observed())
    newest = store.url(layout.dataset_key("b"))
    assert step.status["dataset"] == newest
    (train,) = [a.unit for a in step.actions if isinstance(a, machine.RunUnit)]
    assert train.kind == "pretrain" and train.args["job"]["spec"]["dataset"] == newest
    store.put_json(layout.dataset_key("c"), {"name": "c", "created": "2026-03-01"})
    obs = observed()
    kept = machine.step(job, machine.Observed(obs.open_store, obs.library, status={"dataset": newest}))
    assert kept.status["dataset"] == newest  # chosen once: a re-run is reproducible


def test_a_pretrainjob_curating_sweeps_names_its_dataset():
    doc = {"apiVersion": "ldm.dev/v1alpha1", "kind": "PretrainJob", "metadata": {"name": "pj"}}
    with pytest.raises(SpecError, match="spec.dataset: required with spec.sweeps"):
        parse_document({**doc, "spec": {"sweeps": ["s"]}})
