"""The operator plans a whole sweep without gymnasium, scipy, pyarrow, torch, SB3 — or even numpy (issue 11, "the
operator's own imports stay light"; issue 13: the operator image carries none of them).

A subprocess makes those imports impossible (`sys.modules[name] = None` before anything is imported), loads the
operator's modules and steps a CandidateSweep as a reconcile pass does: the probe's catalog holds the spaces as
JSON, compatibility is decided from it, the trial units become Jobs, and once the trials' results exist the
planner asks for the rank unit — a Job running `ldmctl internal unit rank` — instead of ranking in the operator.
The rank unit itself (scipy's Welch tests) runs in this test process, as a Job's container would, and the next
blocked pass goes on to the RefPolicyRuns.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ldm_core import layout
from ldm_core.pipeline import units, worker
from ldm_core.storage import LocalStore

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("gymnasium", "gym", "scipy", "pyarrow", "torch", "stable_baselines3", "sb3_contrib", "numpy")

# One reconcile-like pass of the sweep under the import block; prints what it decided as one JSON line.
PASS = r"""
import json, sys
for name in HEAVY:
    sys.modules[name] = None  # `import name` now raises ImportError

import ldm_operator.reconcile  # noqa: F401  the operator's own modules
import ldm_operator.watch  # noqa: F401  the event-driven handlers, registry, dispatcher
from ldm_core.kube import manifests
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline import machine
from ldm_core.pipeline.units import store_of
from ldm_core.specs import SpecError, parse_document
from ldm_operator import planning

store_uri = sys.argv[1]
body = {"apiVersion": "ldm.dev/v1alpha1", "kind": "CandidateSweep",
        "metadata": {"name": "light", "namespace": "ml", "uid": "u-1"},
        "spec": {"library": "classic-control", "envs": ["CartPole-v1"], "refEnvs": ["CartPole-v1"],
                 "candidates": ["C1", "C7", "C12"], "budget": 100, "numEnvs": 1, "seeds": [0, 1], "topN": 1,
                 "storage": {"uri": store_uri}}}
sweep = parse_document(body)
obs = machine.Observed(open_store=store_of, library=lambda name: planning.resolve_library(name, None))
step = machine.step(sweep, obs)
out = {"phase": step.phase, "reason": step.reason, "message": step.message, "units": [], "jobs": [], "written": [],
       "created": [a.resource.metadata.name for a in step.actions if isinstance(a, machine.CreateResource)]}
for action in step.actions:
    if isinstance(action, machine.WriteJSON):  # as the operator's pass does, before it creates the Jobs
        store_of(action.storage).put_json(action.key, action.value)
        out["written"].append(action.key)
    if isinstance(action, machine.RunUnit):
        job = manifests.unit_manifest(body, sweep, action.unit, 0, ClusterSettings())
        spec = job["spec"]["template"]["spec"]
        out["units"].append(action.unit.to_json())
        out["jobs"].append({"kind": job["kind"], "command": spec["containers"][0]["command"],
                            "sidecar": bool(spec.get("initContainers"))})
out["heavy"] = sorted(m for m in HEAVY if sys.modules.get(m) is not None)
print(json.dumps(out))
""".replace("HEAVY", repr(HEAVY))

BOX4 = {"type": "Box", "shape": [4], "dtype": "<f4", "low": -1.0, "high": 1.0}
DISCRETE2 = {"type": "Discrete", "n": 2, "start": 0}


def blocked_pass(store: Path) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", PASS, str(store)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["heavy"] == []
    return out


def test_operator_plans_a_sweep_with_the_heavy_libraries_blocked(tmp_path):
    store = LocalStore(tmp_path)
    first = blocked_pass(tmp_path)
    (probe,) = [units.Unit.from_json(u) for u in first["units"]]
    assert probe.kind == "probe" and first["jobs"][0]["command"] == ["ldmctl", "internal", "unit", "probe"]
    # the probe Job (in the library's image) writes the catalog: spaces as JSON descriptions
    store.put_json(
        probe.done_key,
        {
            "library": "classic-control",
            "spec": probe.args["library"]["spec"],
            "envs": [
                {"id": "CartPole-v1", "ok": True, "usable": True, "observation_space": BOX4, "action_space": DISCRETE2}
            ],
            "error": None,
        },
    )

    second = blocked_pass(tmp_path)
    trials = [units.Unit.from_json(u) for u in second["units"]]
    # C12 (SAC) needs Box actions: decided from the catalog's JSON `type`, no gymnasium in the process
    assert second["reason"] == "TrialsRunning" and sorted({u.args["candidate"] for u in trials}) == ["C1", "C7"]
    assert len(trials) == 4 and all(
        j["kind"] == "Job" and j["command"] == ["ldmctl", "internal", "unit", "trial"] and j["sidecar"]
        for j in second["jobs"]
    )
    for i, u in enumerate(trials):  # what the trial Jobs write (one candidate clearly better)
        returns = [float(i // 2 * 100 + k) for k in range(20)]
        store.put_json(
            u.done_key,
            {
                "id": u.id,
                "env_id": u.args["env_id"],
                "candidate": u.args["candidate"],
                "seed": u.args["seed"],
                "score": returns[-1],
                "transitions": 100,
                "wall_s": 1.0,
                "returns": returns,
                "last10": returns[-2:],
            },
        )

    third = blocked_pass(tmp_path)
    (rank,) = [units.Unit.from_json(u) for u in third["units"]]
    assert third["phase"] == "Running" and rank.kind == "rank" and rank.done_key == layout.sweep_result_key("light")
    assert third["jobs"] == [{"kind": "Job", "command": ["ldmctl", "internal", "unit", "rank"], "sidecar": False}]
    assert not store.exists(layout.sweep_result_key("light")), "the operator does not rank"
    # what to rank is in storage, not in the Job's argv (which stays the same size at any number of trials)
    assert third["written"] == [layout.sweep_rank_plan_key("light")] and "trials" not in rank.args
    assert len(store.get_json(layout.sweep_rank_plan_key("light"))["trials"]) == 4

    worker.run_unit(rank)  # the rank Job's work: scipy runs here, as in the trainer image
    result = store.get_json(layout.sweep_result_key("light"))
    assert result["selection"] == ["C7"] and {i["candidate"] for i in result["incompatible"]} == {"C12"}

    fourth = blocked_pass(tmp_path)
    assert fourth["reason"] == "RefRunsRunning" and len(fourth["created"]) == 1


def test_operator_entrypoint_imports_none_of_the_heavy_libraries():
    code = (
        "import sys; import ldm_operator.__main__, ldm_operator.handlers, ldm_operator.reconcile; "
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120, cwd=ROOT
    )
    assert out.stdout.strip() == "[]"
