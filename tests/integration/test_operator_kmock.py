"""The real Kopf operator (`python -m ldm_operator`, a subprocess) against the kmock API emulator over HTTP.

kmock stores objects and serves list/watch/patch; a small subclass (`ldm_core.testing.emulator`) adds what the API
server assigns on create (uid, resourceVersion, creationTimestamp, generateName). The tests play the kubelet/Job
controller by patching child status, and poll the emulator's state with timeouts (no sleeps asserting timing).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

kmock = pytest.importorskip("kmock")
pytest.importorskip("kopf")

from helpers.specs import USER_LIBRARY  # noqa: E402

from ldm_core.kube.validate import manifest_errors  # noqa: E402
from ldm_core.specs import GROUP_VERSION  # noqa: E402

# The emulator, its client and the operator process live in ldm_core.testing.emulator (shared with `ldmctl bench
# operator`); re-exported here for the other kmock test modules that import them from this one.
from ldm_core.testing.emulator import (  # noqa: E402,F401
    HEAVY,
    NS,
    ROOT,
    RUN_OPERATOR,
    TIMEOUT,
    ApiServerEmulator,
    Cluster,
    Operator,
    _collection,
    wait_for,
)


def children(cluster: Cluster, api_version: str, kind: str, owner: dict[str, Any]) -> list[dict[str, Any]]:
    uid = owner["metadata"]["uid"]
    return [
        o
        for o in cluster.list(api_version, kind)
        if any(r["uid"] == uid for r in o["metadata"].get("ownerReferences", []))
    ]


def cartpole_run(cluster: Cluster, name: str, candidate: str, tmp_path: Path) -> dict[str, Any]:
    """Create a RefPolicyRun of `candidate` on CartPole-v1 (budget 64) storing under tmp_path/store."""
    spec = {"library": "classic-control", "envId": "CartPole-v1", "candidate": candidate, "budget": 64}
    return cluster.create(resource("RefPolicyRun", name, {**spec, "storage": {"uri": str(tmp_path / "store")}}))


def post_pod(cluster: Cluster, name: str, labels: dict[str, str], container: str, status: dict[str, Any]) -> None:
    """Play the kubelet: a pod of a child (its template's labels) with the given status."""
    pod = {
        "apiVersion": "v1",
        "kind": "Pod",
        "metadata": {"name": name, "labels": labels},
        "spec": {"containers": [{"name": container, "image": "i"}]},
        "status": status,
    }
    cluster.request("POST", f"/api/v1/namespaces/{NS}/pods", pod)


def finish(cluster: Cluster, child: dict[str, Any], ok: bool, minutes_ago: int = 0, message: str = "") -> None:
    """Play the Job controller: mark a Job (or PyTorchJob) finished."""
    when = (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=minutes_ago)).isoformat(timespec="seconds")
    if child["kind"] == "Job":
        cond = {
            "type": "Complete" if ok else "Failed",
            "status": "True",
            "lastTransitionTime": when,
            "reason": "Completed" if ok else "BackoffLimitExceeded",
            "message": message,
        }
        status = {"conditions": [cond], "succeeded" if ok else "failed": 1}
    else:
        status = {
            "conditions": [
                {
                    "type": "Succeeded" if ok else "Failed",
                    "status": "True",
                    "lastTransitionTime": when,
                    "reason": "PyTorchJobSucceeded",
                    "message": message,
                }
            ]
        }
    cluster.patch_status(child, status)


def run_job(cluster: Cluster, job: dict[str, Any]) -> subprocess.CompletedProcess[str]:
    """Play the kubelet: run the Job's (or the PyTorchJob master's) container as a local process with that
    container's own arguments — the unit carries the library, so no sidecar is needed here (the env server is
    a local subprocess) — then mark the Job finished by the process's exit status."""
    if job["kind"] == "PyTorchJob":
        container = job["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]["containers"][0]
    else:
        container = job["spec"]["template"]["spec"]["containers"][0]
    # `ldmctl …` as `python -m ldm_core.cli …` of this interpreter; a PyTorchJob's master alone, without torchrun
    command = container["command"]
    ldmctl_args = command[command.index("ldmctl") + 1 :]
    env = {k: v for k, v in os.environ.items() if k not in ("LDM_ENV_SERVER", "WORLD_SIZE", "RANK")}
    proc = subprocess.run(
        [sys.executable, "-m", "ldm_core.cli", *ldmctl_args, *container["args"]],
        cwd=ROOT,
        timeout=600,
        capture_output=True,
        text=True,
        env=env,
    )
    finish(
        cluster,
        job,
        ok=proc.returncode == 0,
        message=proc.stderr.strip().splitlines()[-1] if proc.returncode and proc.stderr.strip() else "",
    )
    return proc


def unfinished(cluster: Cluster, seen: set[str]) -> list[dict[str, Any]]:
    """Jobs and PyTorchJobs of the namespace not run yet by this test (by uid)."""
    out = []
    for api_version, kind in (("batch/v1", "Job"), ("kubeflow.org/v1", "PyTorchJob")):
        for obj in cluster.list(api_version, kind):
            obj.setdefault("kind", kind)
            obj.setdefault("apiVersion", api_version)
            if obj["metadata"]["uid"] not in seen and not (obj.get("status") or {}).get("conditions"):
                out.append(obj)
    return out


def drive(
    cluster: Cluster, done: Callable[[], Any], timeout: float = 600.0, skip: set[str] | None = None
) -> dict[str, tuple[int, str]]:
    """The test-side runner: run every Job the operator creates (as `run_job`, except those whose uid is in
    `skip`) until `done()` is truthy → {Job name: (exit status, last line of its stderr)} of what ran."""
    seen: set[str] = set(skip or ())
    ran: dict[str, tuple[int, str]] = {}
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, f"timed out after {timeout}s; ran {ran}"
        for job in unfinished(cluster, seen):
            seen.add(job["metadata"]["uid"])
            proc = run_job(cluster, job)
            ran[job["metadata"]["name"]] = (proc.returncode, (proc.stderr.strip().splitlines() or [""])[-1])
        time.sleep(0.2)
    return ran


def phase_of(cluster: Cluster, obj: dict[str, Any], phase: str) -> dict[str, Any] | None:
    current = cluster.get(obj["apiVersion"], obj["kind"], obj["metadata"]["name"])
    return current if (current.get("status") or {}).get("phase") == phase else None


def events_for(cluster: Cluster, obj: dict[str, Any]) -> list[dict[str, Any]]:
    return [e for e in cluster.list("v1", "Event") if e["involvedObject"]["uid"] == obj["metadata"]["uid"]]


def resource(kind: str, name: str, spec: dict[str, Any]) -> dict[str, Any]:
    return {"apiVersion": GROUP_VERSION, "kind": kind, "metadata": {"name": name, "namespace": NS}, "spec": spec}


def assert_valid(obj: dict[str, Any]) -> None:
    errors = manifest_errors(obj)
    assert not errors, f"{obj['kind']}/{obj['metadata']['name']}: {errors}"


def test_pretrainjob_creates_pytorchjob_and_mirrors_status(cluster: Cluster, operator: Operator, tmp_path: Path):
    from ldm_core.storage import open_store

    out = tmp_path / "model"
    pj = cluster.create(
        resource(
            "PretrainJob",
            "pt-2x8",
            {
                "dataset": "s3://bucket/datasets/d/manifest.json",
                "output": str(out),
                "preset": "tiny",
                "steps": 50,
                "nodes": 2,
                "gpusPerNode": 8,
                "scheduling": {
                    "queueName": "gpu-queue",
                    "priorityClassName": "high",
                    "tolerations": [{"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"}],
                    "nodeSelector": {"gpu": "h100"},
                    "imagePullSecrets": ["regcred"],
                },
            },
        )
    )
    job = wait_for("the PyTorchJob", lambda: children(cluster, "kubeflow.org/v1", "PyTorchJob", pj))[0]
    assert_valid(job)
    spec = job["spec"]
    assert spec["nprocPerNode"] == "8"
    assert spec["pytorchReplicaSpecs"]["Master"]["replicas"] == 1
    assert spec["pytorchReplicaSpecs"]["Worker"]["replicas"] == 1
    assert job["metadata"]["labels"]["kueue.x-k8s.io/queue-name"] == "gpu-queue"
    for replica in spec["pytorchReplicaSpecs"].values():
        pod = replica["template"]["spec"]
        (container,) = pod["containers"]
        assert container["command"][0] == "torchrun"
        assert container["resources"]["requests"]["nvidia.com/gpu"] == "8"
        assert container["resources"]["limits"]["nvidia.com/gpu"] == "8"
        assert (
            json.loads(container["args"][container["args"].index("--unit") + 1])["args"]["job"]["spec"]["dataset"]
            == "s3://bucket/datasets/d/manifest.json"
        )
        assert pod["priorityClassName"] == "high" and pod["nodeSelector"] == {"gpu": "h100"}
        assert pod["imagePullSecrets"] == [{"name": "regcred"}] and pod["tolerations"][0]["key"] == "nvidia.com/gpu"
    wait_for("phase Running", lambda: phase_of(cluster, pj, "Running"))

    out_store = open_store(str(out))
    out_store.put_json("checkpoints/latest.json", {"step": 50, "key": "checkpoints/step-00000050.pt"})
    time.sleep(1.0)  # a Job that says it succeeded is not enough: storage is the record (no model yet → no success)
    assert phase_of(cluster, pj, "Running")
    out_store.put_json("model/config.json", {"preset": "tiny"})  # what the trainer writes last
    finish(cluster, job, ok=True)
    done = wait_for("phase Succeeded", lambda: phase_of(cluster, pj, "Succeeded"))
    assert done["status"]["step"] == 50 and done["status"]["lastCheckpoint"].endswith("step-00000050.pt")
    assert done["status"]["progress"] == "step 50/50"
    assert {c["type"]: c["status"] for c in done["status"]["conditions"]}["Succeeded"] == "True"
    assert {"Running", "Succeeded"} <= {e["reason"] for e in events_for(cluster, pj)}
    assert_valid({k: v for k, v in done.items() if k != "status"})
    assert len(children(cluster, "kubeflow.org/v1", "PyTorchJob", pj)) == 1


def test_failing_job_is_retried_then_reported(cluster: Cluster, operator: Operator, tmp_path: Path):
    run = cluster.create(
        resource(
            "RefPolicyRun",
            "cartpole-c1",
            {
                "library": "classic-control",
                "envId": "CartPole-v1",
                "candidate": "C1",
                "budget": 64,
                "storage": {"uri": str(tmp_path / "store"), "secretName": "s3-creds"},
            },
        )
    )
    first = wait_for("attempt 1", lambda: children(cluster, "batch/v1", "Job", run))[0]
    assert_valid(first)
    pod = first["spec"]["template"]["spec"]
    (sidecar,) = pod["initContainers"]
    assert sidecar["restartPolicy"] == "Always" and sidecar["securityContext"]["runAsNonRoot"]
    assert pod["automountServiceAccountToken"] is False
    trainer = pod["containers"][0]
    assert trainer["command"] == ["ldmctl", "internal", "unit", "refrun"]
    assert {"name": "LDM_ENV_SERVER", "value": "tcp://127.0.0.1:5555"} in trainer["env"]
    assert trainer["envFrom"] == [{"secretRef": {"name": "s3-creds"}}]

    finish(cluster, first, ok=False, minutes_ago=5, message="trainer exited with 1")
    jobs = wait_for("attempt 2", lambda: (j := children(cluster, "batch/v1", "Job", run)) and len(j) == 2 and j)
    second = next(j for j in jobs if j["metadata"]["name"] != first["metadata"]["name"])
    assert second["metadata"]["labels"]["ldm.dev/attempt"] == "1"
    assert_valid(second)
    finish(cluster, second, ok=False, message="trainer exited with 1")
    failed = wait_for("phase Failed", lambda: phase_of(cluster, run, "Failed"))
    cond = {c["type"]: c for c in failed["status"]["conditions"]}["Failed"]
    assert cond["status"] == "True" and cond["reason"] == "RunFailed"
    assert "failed 2 times" in cond["message"] and "trainer exited with 1" in cond["message"]
    assert "Retrying" in {e["reason"] for e in events_for(cluster, run)}
    time.sleep(1.0)  # a few more operator ticks: nothing new may appear
    assert len(children(cluster, "batch/v1", "Job", run)) == 2


def test_envlibrary_probe_job_runs_in_the_library_image(cluster: Cluster, operator: Operator, tmp_path: Path):
    lib = cluster.create(
        resource(
            "EnvLibrary",
            "my-lib",
            {"envIds": ["CartPole-v1"], "image": "registry.example/envlib-my:1.0", "storage": {"uri": str(tmp_path)}},
        )
    )
    job = wait_for("the probe Job", lambda: children(cluster, "batch/v1", "Job", lib))[0]
    assert_valid(job)
    pod = job["spec"]["template"]["spec"]
    assert pod["initContainers"][0]["image"] == "registry.example/envlib-my:1.0"
    assert pod["initContainers"][0]["securityContext"]["readOnlyRootFilesystem"] is True
    assert pod["containers"][0]["command"] == ["ldmctl", "internal", "unit", "probe"]
    wait_for("phase Running", lambda: phase_of(cluster, lib, "Running"))


def _unit_arg(job: dict[str, Any]) -> dict[str, Any]:
    args = job["spec"]["template"]["spec"]["containers"][0]["args"]
    return json.loads(args[args.index("--unit") + 1])


def test_sweep_probe_trials_restart_ranking_refruns(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Probe → one Job per trial → (operator restart: no duplicates) → real trials → ranking → RefPolicyRuns."""
    store = str(tmp_path / "store")
    sweep = cluster.create(
        resource(
            "CandidateSweep",
            "cc-tiny",
            {
                "library": "classic-control",
                "envs": ["CartPole-v1"],
                "candidates": ["C1", "C8"],
                "budget": 256,
                "numEnvs": 1,
                "seeds": [0],
                "topN": 1,
                "refEnvs": ["CartPole-v1"],
                "maxRefEnvs": 1,
                "storage": {"uri": store},
                "scheduling": {"queueName": "cpu-queue"},
            },
        )
    )

    # 1. no catalog yet: the sweep's probe Job (only the sweep's envs); run it with its own arguments.
    probe = wait_for("the probe Job", lambda: children(cluster, "batch/v1", "Job", sweep))[0]
    assert_valid(probe)
    assert _unit_arg(probe)["args"]["library"]["spec"]["envIds"] == ["CartPole-v1"]
    assert run_job(cluster, probe).returncode == 0

    # 2. one Job per trial, trainer + env-server sidecar, Kueue label passed through.
    trials = wait_for(
        "two trial Jobs",
        lambda: (
            [j for j in children(cluster, "batch/v1", "Job", sweep) if _unit_arg(j)["kind"] == "trial"]
            if len(children(cluster, "batch/v1", "Job", sweep)) == 3
            else None
        ),
    )
    assert sorted(_unit_arg(j)["args"]["candidate"] for j in trials) == ["C1", "C8"]
    for job in trials:
        assert_valid(job)
        assert job["metadata"]["labels"]["kueue.x-k8s.io/queue-name"] == "cpu-queue"
        assert job["spec"]["template"]["spec"]["initContainers"][0]["name"] == "env-server"

    # 3. restart the operator mid-sweep: it adopts the existing Jobs and creates no duplicates.
    names = sorted(j["metadata"]["name"] for j in children(cluster, "batch/v1", "Job", sweep))
    operator.stop("kill")
    operator.start()
    wait_for("the restarted operator", operator.alive)
    time.sleep(1.5)  # several reconcile ticks of the new process
    assert sorted(j["metadata"]["name"] for j in children(cluster, "batch/v1", "Job", sweep)) == names

    # 4. the trial Jobs "run": the real `ldmctl internal unit trial` with the Job's own arguments (tiny budget; its env
    #    server is a local subprocess here instead of the sidecar) writes real results to storage.
    for job in trials:
        proc = run_job(cluster, job)
        assert proc.returncode == 0, proc.stderr
    # a finished unit whose Job is gone (deleted, or a TTL) is done: storage is the record, it is not run again
    cluster.delete(trials[0])

    # 5. the rank Job (scipy's Welch tests run there, not in the operator: no env-server sidecar), then the
    #    RefPolicyRuns owned by the sweep.
    rank = wait_for(
        "the rank Job",
        lambda: [j for j in children(cluster, "batch/v1", "Job", sweep) if _unit_arg(j)["kind"] == "rank"],
    )[0]
    assert_valid(rank)
    assert rank["spec"]["template"]["spec"]["containers"][0]["command"] == ["ldmctl", "internal", "unit", "rank"]
    assert "initContainers" not in rank["spec"]["template"]["spec"]
    assert run_job(cluster, rank).returncode == 0
    runs = wait_for("RefPolicyRuns", lambda: children(cluster, GROUP_VERSION, "RefPolicyRun", sweep))
    ranked = cluster.get(GROUP_VERSION, "CandidateSweep", "cc-tiny")["status"]
    assert len(ranked["selected"]) == 1 and ranked["selected"][0] in ("C1", "C8")
    assert [r["metadata"]["annotations"]["ldm.dev/planned-name"] for r in runs] == ranked["refRuns"]
    (run,) = runs
    assert run["spec"]["candidate"] == ranked["selected"][0] and run["spec"]["envId"] == "CartPole-v1"
    assert_valid({k: v for k, v in run.items() if k != "status"})
    from ldm_core.storage import open_store

    st = open_store(store)
    assert st.get_json("sweeps/cc-tiny/result.json")["selection"] == ranked["selected"]
    assert st.get_json("sweeps/cc-tiny/refruns.json") == ranked["refRuns"]

    # 6. the RefPolicyRun's own Job runs → the run succeeds; then the sweep's curation Job → the sweep succeeds.
    ref_job = wait_for("the reference-run Job", lambda: children(cluster, "batch/v1", "Job", run))[0]
    assert ref_job["spec"]["template"]["spec"]["containers"][0]["command"] == ["ldmctl", "internal", "unit", "refrun"]
    assert run_job(cluster, ref_job).returncode == 0
    wait_for("RefPolicyRun Succeeded", lambda: phase_of(cluster, run, "Succeeded"))
    curate = wait_for(
        "the curation Job",
        lambda: [
            j
            for j in children(cluster, "batch/v1", "Job", sweep)
            if "--unit" in j["spec"]["template"]["spec"]["containers"][0]["args"] and _unit_arg(j)["kind"] == "curate"
        ],
    )[0]
    assert_valid(curate)
    assert "initContainers" not in curate["spec"]["template"]["spec"]  # no env server: curation reads storage only
    assert run_job(cluster, curate).returncode == 0
    done = wait_for("sweep Succeeded", lambda: phase_of(cluster, sweep, "Succeeded"))
    assert done["status"]["progress"] == "trials 2/2, refruns 1/1"
    assert done["status"]["dataset"].endswith("datasets/cc-tiny/manifest.json")
    assert st.get_json("datasets/cc-tiny/manifest.json")["sweeps"] == ["cc-tiny"]
    jobs = children(cluster, "batch/v1", "Job", sweep)
    assert len(jobs) == 4 and trials[0]["metadata"]["name"] not in {j["metadata"]["name"] for j in jobs}


def test_ldmctl_pretrain_get_delete_against_the_api(cluster: Cluster, operator: Operator, tmp_path: Path):
    env = {**os.environ, "KUBECONFIG": str(operator.kubeconfig)}
    cli = [str(Path(sys.executable).parent / "ldmctl")]
    # The design card's command on a laptop with a kubeconfig and no store of its own (issue 26 item 0): the dataset
    # is the newest curated one in the cluster's store (the operator's LDM_STORAGE_URI), chosen by the operator.
    store = Path(operator.extra["LDM_STORAGE_URI"])
    for name, created in (("old", "2026-01-01"), ("new", "2026-02-01")):
        (store / "datasets" / name).mkdir(parents=True)
        (store / "datasets" / name / "manifest.json").write_text(json.dumps({"name": name, "created": created}))
    laptop = tmp_path / "laptop"
    laptop.mkdir()
    subprocess.run(
        [*cli, "pretrain", "--name", "cli-pt", "--nodes", "2", "--gpus", "8", "--preset", "tiny"],
        env={**env, "LDM_STORE": str(laptop / "no-store")},
        cwd=laptop,
        check=True,
        capture_output=True,
    )
    assert not (laptop / "no-store").exists() and not (laptop / "ldm-store").exists()  # no store read or written
    pj = cluster.get(GROUP_VERSION, "PretrainJob", "cli-pt")
    assert "dataset" not in pj["spec"]
    job = wait_for("the PyTorchJob", lambda: children(cluster, "kubeflow.org/v1", "PyTorchJob", pj))[0]
    newest = str(store / "datasets" / "new" / "manifest.json")
    unit = json.loads(job["spec"]["pytorchReplicaSpecs"]["Master"]["template"]["spec"]["containers"][0]["args"][1])
    assert unit["args"]["job"]["spec"]["dataset"] == newest
    status = wait_for("status.dataset", lambda: cluster.get(GROUP_VERSION, "PretrainJob", "cli-pt").get("status"))
    assert status.get("dataset") == newest
    assert any(e["reason"] == "DatasetResolved" and newest in e["message"] for e in events_for(cluster, pj))
    assert job["spec"]["nprocPerNode"] == "8" and job["spec"]["pytorchReplicaSpecs"]["Worker"]["replicas"] == 1
    wait_for("phase Running", lambda: phase_of(cluster, pj, "Running"))
    table = subprocess.run([*cli, "get", "ptjob"], env=env, check=True, capture_output=True, text=True).stdout
    assert "cli-pt" in table and "Running" in table
    subprocess.run([*cli, "delete", "ptjob", "cli-pt"], env=env, check=True, capture_output=True)
    # Deletion is asynchronous: gone once the operator has released its finalizer.
    wait_for(
        "cli-pt deleted",
        lambda: all(o["metadata"]["name"] != "cli-pt" for o in cluster.list(GROUP_VERSION, "PretrainJob")),
    )


# --- one spec, one planner, two executors (the user library: tests/helpers/specs.py) ----------------------
def pipeline_docs(store: str) -> list[dict[str, Any]]:
    """Two libraries (one built in, one a user library from YAML), a sweep each, a PretrainJob that curates
    both sweeps' reference runs, pretrains a tiny model and evaluates it. Budgets are tiny."""
    import yaml

    storage = {"uri": store}

    def sweep(name: str, library: str, candidates: list[str]) -> dict[str, Any]:
        return {
            "apiVersion": GROUP_VERSION,
            "kind": "CandidateSweep",
            "metadata": {"name": name},
            "spec": {
                "library": library,
                "envs": ["CartPole-v1"],
                "refEnvs": ["CartPole-v1"],
                "candidates": candidates,
                "budget": 300,
                "refBudget": 3000,
                "numEnvs": 1,
                "seeds": [0],
                "topN": 1,
                "parallelism": 1,
                "curation": {"finalPolicyCheck": False},
                "storage": storage,
            },
        }

    return [
        yaml.safe_load(USER_LIBRARY.replace("STORE", store)),
        sweep("cc", "classic-control", ["C1", "C2"]),
        sweep("legacy", "my-gym26", ["C1"]),
        {
            "apiVersion": GROUP_VERSION,
            "kind": "PretrainJob",
            "metadata": {"name": "parity"},
            "spec": {
                "dataset": f"{store}/datasets/parity/manifest.json",
                "output": f"{store}/models/parity",
                "sweeps": ["cc", "legacy"],
                "preset": "tiny",
                "context": 16,
                "steps": 4,
                "batchSize": 4,
                "checkpointEvery": 2,
                "storage": storage,
                "evaluation": {"rollouts": 1, "episodes": 1, "maxStepsPerEpisode": 20},
            },
        },
    ]


VOLATILE = {"created", "probed_at", "seconds", "wall_s", "store", "catalog_url", "server"}


def _stable(value: Any) -> Any:
    """`value` without the fields that differ run to run (times, the store's own location, process info)."""
    if isinstance(value, dict):
        return {k: _stable(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_stable(v) for v in value]
    return value


def pipeline_record(store: Path) -> dict[str, Any]:
    """What the parity test compares: storage keys and the planner's records, with volatile fields dropped."""
    from ldm_core.storage import LocalStore

    st = LocalStore(store)
    keys = st.list("")
    pipeline = sorted(k for k in keys if k.startswith(("catalogs/", "sweeps/", "runs/", "datasets/")))
    model = sorted(k for k in keys if k.startswith(("models/parity/model/", "models/parity/eval/")))
    record: dict[str, Any] = {"keys": pipeline, "model_keys": model}
    for k in pipeline:
        if k.endswith(("result.json", "refruns.json", "manifest.json")) or "/trials/" in k:
            record[k] = _stable(st.get_json(k))
    for k in [k for k in pipeline if k.startswith("catalogs/") and k.endswith(".json")]:
        envs = _stable(st.get_json(k)["envs"])
        for row in envs:  # a ResourceWarning names a file descriptor number, which differs run to run
            row["warnings"] = [w for w in row.get("warnings", []) if not w.startswith("unclosed file")]
        record[k] = envs
    return record


def _has_python38() -> bool:
    from ldm_core.envs.venvs import VenvError, find_python

    try:
        find_python("3.8")
    except VenvError:
        return False
    return True


@pytest.mark.slow  # ~20 work-unit processes (torch + SB3 each) and a venv for the user library: minutes
@pytest.mark.timeout(2700)
@pytest.mark.skipif(not _has_python38(), reason="the user library needs a Python 3.8 interpreter")
def test_parity_local_executor_and_operator(cluster: Cluster, operator: Operator, tmp_path: Path):
    """The same multi-document spec through the local executor and through the real operator (each Job it
    creates run as a local process with that Job's arguments) → the same storage keys, trial ids, ranking,
    selection, run manifests, dataset manifest; a curated dataset and an evaluation on both."""
    from ldm_core.pipeline.local import run_resources
    from ldm_core.specs import parse_document

    local_store, cluster_store = tmp_path / "local", tmp_path / "cluster"
    summary = run_resources([parse_document(d) for d in pipeline_docs(str(local_store))])
    assert all(s["phase"] == "Succeeded" for s in summary.values()), summary

    # Jobs left by the module's earlier tests (kmock has no garbage collector for a deleted owner's children)
    earlier = {job["metadata"]["uid"] for job in unfinished(cluster, set())}
    created = [
        cluster.create({**d, "metadata": {**d["metadata"], "namespace": NS}}) for d in pipeline_docs(str(cluster_store))
    ]
    pj = created[-1]
    ran = drive(cluster, lambda: phase_of(cluster, pj, "Succeeded") or phase_of(cluster, pj, "Failed"), 2000, earlier)
    done = phase_of(cluster, pj, "Succeeded")
    assert done is not None, cluster.get(GROUP_VERSION, "PretrainJob", "parity")["status"]
    assert not {name: r for name, r in ran.items() if r[0]}, "a Job failed"
    for obj in created:
        assert phase_of(cluster, obj, "Succeeded"), obj["metadata"]["name"]

    # the user library's spec travelled in every unit of its sweep (no lookup by name in a pod)
    legacy_jobs = [
        j
        for j in cluster.list("batch/v1", "Job")
        if j["metadata"]["labels"].get("ldm.dev/owner") == "legacy" and "library" in _unit_arg(j)["args"]
    ]
    assert legacy_jobs and all(
        _unit_arg(j)["args"]["library"]["spec"]["packages"][0] == "gym==0.26.2" for j in legacy_jobs
    )

    local, remote = pipeline_record(local_store), pipeline_record(cluster_store)
    assert local["keys"] == remote["keys"]
    assert any(k.startswith("runs/") and k.endswith("manifest.json") for k in local["keys"])
    assert "datasets/parity/manifest.json" in local["keys"] and "sweeps/legacy/refruns.json" in local["keys"]
    assert (
        local["model_keys"] == remote["model_keys"]
        and "models/parity/eval/parity/evaluation.json" in local["model_keys"]
    )
    for key in local:
        assert local[key] == remote[key], key
    assert done["status"]["evaluation"].endswith("eval/parity/evaluation.json")


def test_missing_image_shows_as_the_status_reason(cluster: Cluster, operator: Operator, tmp_path: Path):
    """A probe Job whose sidecar image does not exist: the kubelet reports ImagePullBackOff on the pod only (the Job
    stays active); the EnvLibrary's Running condition says so instead of a bare 'N running'."""
    lib = cluster.create(
        resource(
            "EnvLibrary",
            "no-such-image",
            {"envIds": ["CartPole-v1"], "image": "registry.example/missing:1", "storage": {"uri": str(tmp_path)}},
        )
    )
    job = wait_for("the probe Job", lambda: children(cluster, "batch/v1", "Job", lib))[0]
    labels = job["spec"]["template"]["metadata"]["labels"]
    cluster.request(
        "POST",
        f"/api/v1/namespaces/{NS}/pods",
        {
            "apiVersion": "v1",
            "kind": "Pod",
            "metadata": {"name": f"{job['metadata']['name']}-x1y2z", "labels": labels},
            "spec": {"containers": [{"name": "trainer", "image": "t"}]},
            "status": {
                "phase": "Pending",
                "initContainerStatuses": [
                    {
                        "name": "env-server",
                        "image": "registry.example/missing:1",
                        "imageID": "",
                        "ready": False,
                        "restartCount": 0,
                        "started": False,
                        "state": {
                            "waiting": {
                                "reason": "ImagePullBackOff",
                                "message": 'Back-off pulling image "registry.example/missing:1"',
                            }
                        },
                    }
                ],
            },
        },
    )
    cluster.patch_status(job, {"active": 1, "ready": 0})
    # Unready for longer than the operator's grace period (LDM_STUCK_AFTER_S, 60 s): its pods are looked at.
    created = (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=10)).isoformat(timespec="seconds")
    cluster.request(
        "PATCH",
        f"/apis/batch/v1/namespaces/{NS}/jobs/{job['metadata']['name']}",
        {"metadata": {"creationTimestamp": created}},
        "application/merge-patch+json",
    )

    def stuck() -> dict[str, Any] | None:
        current = cluster.get(GROUP_VERSION, "EnvLibrary", "no-such-image")
        conds = {c["type"]: c for c in (current.get("status") or {}).get("conditions", [])}
        running = conds.get("Running", {})
        return running if running.get("reason") == "ImagePullBackOff" else None

    cond = wait_for("the ImagePullBackOff reason", stuck)
    assert "registry.example/missing:1" in cond["message"] and "env-server" in cond["message"]
    cluster.request("DELETE", f"/api/v1/namespaces/{NS}/pods/{job['metadata']['name']}-x1y2z")


def test_uninstall_hook_releases_the_finalizers(cluster: Cluster, operator: Operator, tmp_path: Path):
    """`python -m ldm_operator.release` (the chart's pre-delete hook): the operator's Deployment scaled to 0, then
    the Kopf finalizer removed from every LDM resource, other finalizers kept."""
    operator.stop("kill")  # the real operator would add its finalizer back; the hook first stops it
    try:
        cluster.request(
            "POST",
            f"/apis/apps/v1/namespaces/{NS}/deployments",
            {
                "apiVersion": "apps/v1",
                "kind": "Deployment",
                "metadata": {"name": "ldm-operator"},
                "spec": {
                    "replicas": 1,
                    "selector": {"matchLabels": {"app.kubernetes.io/name": "ldm-operator"}},
                    "template": {
                        "metadata": {"labels": {"app.kubernetes.io/name": "ldm-operator"}},
                        "spec": {"containers": [{"name": "operator", "image": "o"}]},
                    },
                },
            },
        )
        held = resource(
            "RefPolicyRun", "held-run", {"library": "classic-control", "envId": "CartPole-v1", "candidate": "C1"}
        )
        held["metadata"]["finalizers"] = ["ldm.dev/operator", "example.com/keep"]
        cluster.create(held)
        env = {
            **os.environ,
            "KUBECONFIG": str(operator.kubeconfig),
            "PYTHONPATH": str(ROOT / "operator"),
            "LDM_RELEASE_NAMESPACE": NS,
            "LDM_OPERATOR_DEPLOYMENT": "ldm-operator",
            "LDM_NAMESPACE": NS,
            "LDM_API_TIMEOUT_S": "5",
        }
        proc = subprocess.run(
            [sys.executable, "-m", "ldm_operator.release"],
            env=env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "released RefPolicyRun/ml/held-run" in proc.stdout
        deployment = cluster.request("GET", f"/apis/apps/v1/namespaces/{NS}/deployments/ldm-operator")
        assert deployment["spec"]["replicas"] == 0
        for obj in cluster.list(GROUP_VERSION, "RefPolicyRun") + cluster.list(GROUP_VERSION, "EnvLibrary"):
            assert "ldm.dev/operator" not in (obj["metadata"].get("finalizers") or []), obj["metadata"]["name"]
        assert cluster.get(GROUP_VERSION, "RefPolicyRun", "held-run")["metadata"]["finalizers"] == ["example.com/keep"]
    finally:
        operator.start()


def test_deterministic_unit_failure_is_failed_with_the_reason_and_not_retried(
    cluster: Cluster, operator: Operator, tmp_path: Path
):
    """SAC (C12) on CartPole's discrete actions: the unit's own error, recorded as deterministic (exit status 2),
    ends the RefPolicyRun in Failed with that reason; no second attempt is created."""
    run = cartpole_run(cluster, "cartpole-sac", "C12", tmp_path)
    job = wait_for("the Job", lambda: children(cluster, "batch/v1", "Job", run))[0]
    proc = run_job(cluster, job)
    assert proc.returncode == 2, proc.stderr
    failed = wait_for("phase Failed", lambda: phase_of(cluster, run, "Failed"))
    cond = {c["type"]: c for c in failed["status"]["conditions"]}["Failed"]
    assert cond["reason"] == "RunFailed" and "IncompatibleCandidate" in cond["message"]
    time.sleep(1.0)  # more ticks: no retry of a deterministic failure
    assert len(children(cluster, "batch/v1", "Job", run)) == 1


def test_api_server_rejection_is_failed_rejected_and_not_retried(cluster: Cluster, operator: Operator, tmp_path: Path):
    """A ResourceQuota refusing the unit's Job (403 on create, deterministic): the RefPolicyRun ends Failed with
    reason Rejected and the server's message; the operator does not create it again."""
    quota = 'jobs.batch "x" is forbidden: exceeded quota: team-quota, requested: count/jobs.batch=1'
    cluster.emulator.reject[("jobs", "quota-run")] = (403, quota)
    run = cluster.create(
        resource(
            "RefPolicyRun",
            "quota-run",
            {
                "library": "classic-control",
                "envId": "CartPole-v1",
                "candidate": "C1",
                "budget": 64,
                "storage": {"uri": str(tmp_path / "store")},
            },
        )
    )
    failed = wait_for("phase Failed", lambda: phase_of(cluster, run, "Failed"))
    cond = {c["type"]: c for c in failed["status"]["conditions"]}["Failed"]
    assert cond["reason"] == "Rejected" and "exceeded quota: team-quota" in cond["message"]
    attempts = list(cluster.emulator.rejected)
    time.sleep(1.5)  # several operator ticks (0.3 s): a rejection is final, no new create
    assert cluster.emulator.rejected == attempts
    # One Job, tried once — or twice when a pass that began before the Failed status was written (it read the
    # resource as it was then) reached the create too; never again once the verdict is in status.
    assert len(set(attempts)) == 1 and len(attempts) <= 2
    assert children(cluster, "batch/v1", "Job", run) == []


def test_dead_leases_of_done_units_are_cleared_when_a_resource_succeeds(
    cluster: Cluster, operator: Operator, tmp_path: Path
):
    """Issue 28 item 13, the operator's part: a unit whose worker was killed with -9 after it wrote its result
    leaves a dead lease that no resume visits (the unit is done). The local executor cleared them after a run
    that succeeded; the operator did not. The pass in which a resource turns Succeeded clears them too."""
    from ldm_core.layout import catalog_key, lease_key
    from ldm_core.leases import LeaseRecord
    from ldm_core.storage import LocalStore

    store = LocalStore(tmp_path / "store")
    spec = {"envIds": ["CartPole-v1"], "storage": {"uri": store.uri}}
    envs = [{"id": "CartPole-v1", "ok": True}]
    store.put_json(catalog_key("done-lib"), {"library": "done-lib", "spec": spec, "envs": envs, "error": None})
    expired = LeaseRecord(
        unit=catalog_key("done-lib"), owner="gone:1", token="t", expires=time.time() - 60, acquired=time.time() - 120
    )
    store.put_bytes(lease_key(catalog_key("done-lib")), expired.encode())
    lib = cluster.create(resource("EnvLibrary", "done-lib", spec))
    wait_for("phase Succeeded", lambda: phase_of(cluster, lib, "Succeeded"))
    assert not children(cluster, "batch/v1", "Job", lib)  # nothing ran: the unit was done
    wait_for("the dead lease cleared", lambda: not store.exists(lease_key(catalog_key("done-lib"))) or None)


def test_a_disrupted_training_attempt_does_not_use_up_a_retry(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Issue 26 item 3: a PyTorchJob attempt that failed because a pod of it was evicted (condition DisruptionTarget,
    as the kubelet / the eviction API set it) is retried without counting: with max_retries 1, two disrupted
    attempts and then one failure of its own still leave a retry; the next failure of its own fails the job."""
    pj = cluster.create(
        resource(
            "PretrainJob",
            "pt-evicted",
            {"dataset": "s3://bucket/datasets/d/manifest.json", "output": str(tmp_path / "m"), "nodes": 2},
        )
    )

    def attempt(n: int) -> dict[str, Any]:
        def found() -> dict[str, Any] | None:
            jobs = children(cluster, "kubeflow.org/v1", "PyTorchJob", pj)
            return next((j for j in jobs if j["metadata"]["labels"]["ldm.dev/attempt"] == str(n)), None)

        return wait_for(f"attempt {n + 1}", found)

    def evict_and_fail(job: dict[str, Any]) -> None:
        labels = job["spec"]["pytorchReplicaSpecs"]["Worker"]["template"]["metadata"]["labels"]
        conditions = [{"type": "DisruptionTarget", "status": "True", "reason": "EvictionByEvictionAPI"}]
        status = {"phase": "Failed", "reason": "Evicted", "conditions": conditions}
        post_pod(cluster, f"{job['metadata']['name']}-worker-0", labels, "pytorch", status)
        finish(cluster, job, ok=False, message="PyTorchJob failed because 1 Worker replica(s) failed")

    evict_and_fail(attempt(0))
    evict_and_fail(attempt(1))
    finish(cluster, attempt(2), ok=False, minutes_ago=5, message="trainer exited with 1")  # its own failure: counted
    finish(cluster, attempt(3), ok=False, message="trainer exited with 1")
    failed = wait_for("phase Failed", lambda: phase_of(cluster, pj, "Failed"))
    cond = {c["type"]: c for c in failed["status"]["conditions"]}["Failed"]
    assert "failed 2 times" in cond["message"], cond
    retries = [e["message"] for e in events_for(cluster, pj) if e["reason"] == "Retrying"]
    assert sum("disrupted (not counted)" in m for m in retries) == 2, retries
    assert len(children(cluster, "kubeflow.org/v1", "PyTorchJob", pj)) == 4


def test_a_queued_child_is_reported_as_queued(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Issue 26 item 2: a Job that Kueue holds (spec.suspend, what Kueue sets until the workload is admitted) shows
    as reason Queued in its owner's Running condition, not as stuck; admitted, the reason goes."""
    run = cartpole_run(cluster, "queued-c1", "C1", tmp_path)
    job = wait_for("the Job", lambda: children(cluster, "batch/v1", "Job", run))[0]
    path = f"/apis/batch/v1/namespaces/{NS}/jobs/{job['metadata']['name']}"
    cluster.request("PATCH", path, {"spec": {"suspend": True}}, "application/merge-patch+json")

    def running_reason() -> str:
        current = cluster.get(GROUP_VERSION, "RefPolicyRun", "queued-c1")
        conds = {c["type"]: c for c in (current.get("status") or {}).get("conditions", [])}
        return conds.get("Running", {}).get("reason", "")

    wait_for("reason Queued", lambda: running_reason() == "Queued")
    cluster.request("PATCH", path, {"spec": {"suspend": False}}, "application/merge-patch+json")
    wait_for("the Queued reason gone", lambda: running_reason() not in ("Queued", ""))
