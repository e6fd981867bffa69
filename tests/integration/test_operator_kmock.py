"""The real Kopf operator (`python -m ldm_operator`, a subprocess) against the kmock API emulator over HTTP.

kmock stores objects and serves list/watch/patch; a small subclass adds what the API server assigns on
create (uid, resourceVersion, creationTimestamp, generateName). The tests play the kubelet/Job controller
by patching child status, and poll the emulator's state with timeouts (no sleeps asserting timing).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path
from typing import Any, Callable

import pytest

kmock = pytest.importorskip("kmock")
pytest.importorskip("kopf")

from ldm_core.kube.crds import KIND_INFO  # noqa: E402
from ldm_core.kube.validate import manifest_errors  # noqa: E402
from ldm_core.train.distributed import free_port  # noqa: E402
from ldm_core.specs import API_GROUP, API_VERSION, GROUP_VERSION  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
NS = "ml"
TIMEOUT = 30.0


class ApiServerEmulator(kmock.KubernetesEmulator):
    """kmock's emulator plus the fields the API server fills in on create."""

    async def _handle(self, request: Any) -> Any:
        if request.action == kmock.action.CREATE and isinstance(request.data, dict):
            meta = request.data.setdefault("metadata", {})
            if not meta.get("name") and meta.get("generateName"):
                meta["name"] = meta["generateName"] + uuid.uuid4().hex[:5]
            if request.namespace:
                meta.setdefault("namespace", request.namespace)
            meta.setdefault("uid", str(uuid.uuid4()))
            meta.setdefault("resourceVersion", "1")
            meta.setdefault("creationTimestamp", dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"))
        return await super()._handle(request)


class Cluster:
    """An emulated API server on a background event loop, and a tiny JSON client for the tests."""

    def __init__(self) -> None:
        self.url = ""
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._serve()), daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("kmock did not start")

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with ApiServerEmulator() as emulator, kmock.Server(emulator) as server:
            emulator.resources.load_bundled()
            for kind, info in KIND_INFO.items():
                emulator.resources[f"{API_GROUP}/{API_VERSION}/{info.plural}"] = dict(
                    kind=kind, singular=info.singular, namespaced=True, subresources={"status"},
                    verbs={"get", "list", "watch", "create", "patch", "update", "delete"})
            emulator.resources["kubeflow.org/v1/pytorchjobs"] = dict(
                kind="PyTorchJob", singular="pytorchjob", namespaced=True, subresources={"status"},
                verbs={"get", "list", "watch", "create", "patch", "update", "delete"})
            self.url = str(server.url).rstrip("/")
            self._ready.set()
            await self._stop.wait()

    def close(self) -> None:
        if self._loop and self._stop:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)

    def request(self, method: str, path: str, body: Any = None, content_type: str = "application/json") -> Any:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.url + path, data=data, method=method,
                                     headers={"Content-Type": content_type})
        with urllib.request.urlopen(req, timeout=10) as resp:
            return json.loads(resp.read() or b"null")

    def create(self, obj: dict[str, Any]) -> dict[str, Any]:
        return self.request("POST", _collection(obj["apiVersion"], obj["kind"]), obj)

    def list(self, api_version: str, kind: str) -> list[dict[str, Any]]:
        return self.request("GET", _collection(api_version, kind))["items"]

    def get(self, api_version: str, kind: str, name: str) -> dict[str, Any]:
        return self.request("GET", f"{_collection(api_version, kind)}/{name}")

    def patch_status(self, obj: dict[str, Any], status: dict[str, Any]) -> None:
        path = f"{_collection(obj['apiVersion'], obj['kind'])}/{obj['metadata']['name']}/status"
        self.request("PATCH", path, {"status": status}, "application/merge-patch+json")

    def kubeconfig(self, path: Path) -> Path:
        path.write_text(json.dumps({
            "apiVersion": "v1", "kind": "Config", "current-context": "kmock",
            "clusters": [{"name": "kmock", "cluster": {"server": self.url}}],
            "users": [{"name": "u", "user": {"token": "test-token"}}],
            "contexts": [{"name": "kmock", "context": {"cluster": "kmock", "user": "u", "namespace": NS}}],
        }))
        return path


_PLURALS = {"Job": ("batch/v1", "jobs"), "PyTorchJob": ("kubeflow.org/v1", "pytorchjobs"),
            "Event": ("v1", "events"), **{k: (GROUP_VERSION, i.plural) for k, i in KIND_INFO.items()}}


def _collection(api_version: str, kind: str) -> str:
    prefix = "/api/v1" if api_version == "v1" else f"/apis/{api_version}"
    return f"{prefix}/namespaces/{NS}/{_PLURALS[kind][1]}"


def wait_for(what: str, probe: Callable[[], Any], timeout: float = TIMEOUT) -> Any:
    """Poll `probe` until it returns something truthy; fail naming `what` after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


class Operator:
    """`python -m ldm_operator` as a subprocess; start/stop at will (a restart is stop + start)."""

    def __init__(self, kubeconfig: Path, log: Path, env: dict[str, str]) -> None:
        self.kubeconfig, self.log, self.extra = kubeconfig, log, env
        self.proc: subprocess.Popen[bytes] | None = None
        self.liveness = ""

    def start(self) -> None:
        self.liveness = f"http://127.0.0.1:{free_port()}/healthz"
        env = {**os.environ, "KUBECONFIG": str(self.kubeconfig), "PYTHONPATH": str(ROOT / "operator"),
               "LDM_LIVENESS": self.liveness, "LDM_OPERATOR_INTERVAL": "0.3", "LDM_WATCH_TIMEOUT": "5",
               "LDM_MAX_RETRIES": "1", "LDM_RETRY_BACKOFF_S": "0.2", **self.extra}
        self.proc = subprocess.Popen([sys.executable, "-m", "ldm_operator"], env=env, cwd=ROOT,
                                     stdout=self.log.open("ab"), stderr=subprocess.STDOUT)

    def alive(self) -> bool:
        try:
            with urllib.request.urlopen(self.liveness, timeout=2) as resp:
                return resp.status == 200
        except (urllib.error.URLError, ConnectionError, OSError):
            return False

    def stop(self, sig: str = "kill") -> None:
        if self.proc is not None:
            self.proc.kill() if sig == "kill" else self.proc.terminate()
            self.proc.wait(15)
            self.proc = None


@pytest.fixture(scope="module")
def cluster():
    c = Cluster()
    yield c
    c.close()


@pytest.fixture(scope="module")
def operator(cluster: Cluster, tmp_path_factory: pytest.TempPathFactory):
    """One operator process for the module (tests use distinct resources; one test restarts it)."""
    tmp = tmp_path_factory.mktemp("operator")
    op = Operator(cluster.kubeconfig(tmp / "kubeconfig.json"), tmp / "operator.log", {})
    op.start()
    wait_for("the operator's liveness endpoint", op.alive)
    yield op
    op.stop()
    if os.environ.get("LDM_SHOW_OPERATOR_LOG"):
        print((tmp / "operator.log").read_text()[-20000:])


def children(cluster: Cluster, api_version: str, kind: str, owner: dict[str, Any]) -> list[dict[str, Any]]:
    uid = owner["metadata"]["uid"]
    return [o for o in cluster.list(api_version, kind)
            if any(r["uid"] == uid for r in o["metadata"].get("ownerReferences", []))]


def finish(cluster: Cluster, child: dict[str, Any], ok: bool, minutes_ago: int = 0, message: str = "") -> None:
    """Play the Job controller: mark a Job (or PyTorchJob) finished."""
    when = (dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=minutes_ago)).isoformat(timespec="seconds")
    if child["kind"] == "Job":
        cond = {"type": "Complete" if ok else "Failed", "status": "True", "lastTransitionTime": when,
                "reason": "Completed" if ok else "BackoffLimitExceeded", "message": message}
        status = {"conditions": [cond], "succeeded" if ok else "failed": 1}
    else:
        status = {"conditions": [{"type": "Succeeded" if ok else "Failed", "status": "True",
                                  "lastTransitionTime": when, "reason": "PyTorchJobSucceeded", "message": message}]}
    cluster.patch_status(child, status)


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
    pj = cluster.create(resource("PretrainJob", "pt-2x8", {
        "dataset": "s3://bucket/datasets/d/manifest.json", "output": str(out), "preset": "tiny", "steps": 50,
        "nodes": 2, "gpusPerNode": 8,
        "scheduling": {"queueName": "gpu-queue", "priorityClassName": "high",
                       "tolerations": [{"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"}],
                       "nodeSelector": {"gpu": "h100"}, "imagePullSecrets": ["regcred"]}}))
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
        assert {"name": "LDM_DATASET", "value": "s3://bucket/datasets/d/manifest.json"} in container["env"]
        assert pod["priorityClassName"] == "high" and pod["nodeSelector"] == {"gpu": "h100"}
        assert pod["imagePullSecrets"] == [{"name": "regcred"}] and pod["tolerations"][0]["key"] == "nvidia.com/gpu"
    wait_for("phase Running", lambda: phase_of(cluster, pj, "Running"))

    open_store(str(out)).put_json("checkpoints/latest.json", {"step": 50, "key": "checkpoints/step-00000050.pt"})
    finish(cluster, job, ok=True)
    done = wait_for("phase Succeeded", lambda: phase_of(cluster, pj, "Succeeded"))
    assert done["status"]["step"] == 50 and done["status"]["lastCheckpoint"].endswith("step-00000050.pt")
    assert done["status"]["progress"] == "step 50/50"
    assert {c["type"]: c["status"] for c in done["status"]["conditions"]}["Succeeded"] == "True"
    assert {"Running", "Succeeded"} <= {e["reason"] for e in events_for(cluster, pj)}
    assert_valid({k: v for k, v in done.items() if k != "status"})
    assert len(children(cluster, "kubeflow.org/v1", "PyTorchJob", pj)) == 1


def test_failing_job_is_retried_then_reported(cluster: Cluster, operator: Operator, tmp_path: Path):
    run = cluster.create(resource("RefPolicyRun", "cartpole-c1", {
        "library": "classic-control", "envId": "CartPole-v1", "candidate": "C1", "budget": 64,
        "storage": {"uri": str(tmp_path / "store"), "secretName": "s3-creds"}}))
    first = wait_for("attempt 1", lambda: children(cluster, "batch/v1", "Job", run))[0]
    assert_valid(first)
    pod = first["spec"]["template"]["spec"]
    (sidecar,) = pod["initContainers"]
    assert sidecar["restartPolicy"] == "Always" and sidecar["securityContext"]["runAsNonRoot"]
    assert pod["automountServiceAccountToken"] is False
    trainer = pod["containers"][0]
    assert trainer["command"][-1].endswith("jobs/refpolicy.py")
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
    assert cond["status"] == "True" and cond["reason"] == "ChildFailed"
    assert "failed 2 times" in cond["message"] and "trainer exited with 1" in cond["message"]
    assert "Retrying" in {e["reason"] for e in events_for(cluster, run)}
    time.sleep(1.0)  # a few more operator ticks: nothing new may appear
    assert len(children(cluster, "batch/v1", "Job", run)) == 2


def test_envlibrary_probe_job_runs_in_the_library_image(cluster: Cluster, operator: Operator, tmp_path: Path):
    lib = cluster.create(resource("EnvLibrary", "my-lib", {
        "envIds": ["CartPole-v1"], "image": "registry.example/envlib-my:1.0", "storage": {"uri": str(tmp_path)}}))
    job = wait_for("the probe Job", lambda: children(cluster, "batch/v1", "Job", lib))[0]
    assert_valid(job)
    pod = job["spec"]["template"]["spec"]
    assert pod["initContainers"][0]["image"] == "registry.example/envlib-my:1.0"
    assert pod["initContainers"][0]["securityContext"]["readOnlyRootFilesystem"] is True
    assert pod["containers"][0]["command"][-1].endswith("jobs/probe.py")
    wait_for("phase Running", lambda: phase_of(cluster, lib, "Running"))


def _unit_arg(job: dict[str, Any]) -> dict[str, Any]:
    args = job["spec"]["template"]["spec"]["containers"][0]["args"]
    return json.loads(args[args.index("--unit") + 1])


def test_sweep_probe_trials_restart_ranking_refruns(cluster: Cluster, operator: Operator, tmp_path: Path):
    """Probe → one Job per trial → (operator restart: no duplicates) → real trials → ranking → RefPolicyRuns."""
    from ldm_core.envs.libraries import get_library
    from ldm_core.envs.probe import probe_library

    store = str(tmp_path / "store")
    sweep = cluster.create(resource("CandidateSweep", "cc-tiny", {
        "library": "classic-control", "envs": ["CartPole-v1"], "candidates": ["C1", "C8"], "budget": 256,
        "numEnvs": 1, "seeds": [0], "topN": 1, "refEnvs": ["CartPole-v1"], "maxRefEnvs": 1,
        "storage": {"uri": store}, "scheduling": {"queueName": "cpu-queue"}}))

    # 1. no catalog yet: the sweep's probe Job; play it by running the real probe, then mark it complete.
    probe = wait_for("the probe Job", lambda: children(cluster, "batch/v1", "Job", sweep))[0]
    assert_valid(probe)
    lib = get_library("classic-control")
    lib = lib.model_copy(update={"spec": lib.spec.model_copy(update={"envIds": ["CartPole-v1"], "envPrefix": None,
                                                                      "envRegex": None})})
    probe_library(lib, store, isolation="inprocess", progress=False)
    finish(cluster, probe, ok=True)

    # 2. one Job per trial, trainer + env-server sidecar, Kueue label passed through.
    trials = wait_for("two trial Jobs", lambda: [j for j in children(cluster, "batch/v1", "Job", sweep)
                                                 if "--unit" in j["spec"]["template"]["spec"]["containers"][0]["args"]]
                      if len(children(cluster, "batch/v1", "Job", sweep)) == 3 else None)
    assert sorted(_unit_arg(j)["candidate"] for j in trials) == ["C1", "C8"]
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

    # 4. the trial Jobs "run": the real jobs/trial.py with the Job's own arguments (tiny budget; its env
    #    server is a local subprocess here instead of the sidecar) writes real results to storage.
    for job in trials:
        container = job["spec"]["template"]["spec"]["containers"][0]
        script = ROOT / "jobs" / Path(container["command"][-1]).name
        subprocess.run([sys.executable, str(script), *container["args"]], cwd=ROOT, check=True, timeout=300,
                       capture_output=True, env={k: v for k, v in os.environ.items() if k != "LDM_ENV_SERVER"})
        finish(cluster, job, ok=True)

    # 5. ranking, then RefPolicyRuns owned by the sweep.
    runs = wait_for("RefPolicyRuns", lambda: children(cluster, GROUP_VERSION, "RefPolicyRun", sweep))
    ranked = cluster.get(GROUP_VERSION, "CandidateSweep", "cc-tiny")["status"]
    assert len(ranked["selected"]) == 1 and ranked["selected"][0] in ("C1", "C8")
    assert [r["metadata"]["name"] for r in runs] == ranked["refRuns"]
    (run,) = runs
    assert run["spec"]["candidate"] == ranked["selected"][0] and run["spec"]["envId"] == "CartPole-v1"
    assert_valid({k: v for k, v in run.items() if k != "status"})
    from ldm_core.storage import open_store

    assert open_store(store).get_json("sweeps/cc-tiny/result.json")["selection"] == ranked["selected"]

    # 6. the RefPolicyRun's own Job completes → the run and then the sweep succeed.
    ref_job = wait_for("the reference-run Job", lambda: children(cluster, "batch/v1", "Job", run))[0]
    assert ref_job["spec"]["template"]["spec"]["containers"][0]["command"][-1].endswith("jobs/refpolicy.py")
    finish(cluster, ref_job, ok=True)
    wait_for("RefPolicyRun Succeeded", lambda: phase_of(cluster, run, "Succeeded"))
    done = wait_for("sweep Succeeded", lambda: phase_of(cluster, sweep, "Succeeded"))
    assert done["status"]["progress"] == "refruns 1/1"
    assert len(children(cluster, "batch/v1", "Job", sweep)) == 3


def test_ldmctl_pretrain_get_delete_against_the_api(cluster: Cluster, operator: Operator):
    env = {**os.environ, "KUBECONFIG": str(operator.kubeconfig)}
    cli = [str(Path(sys.executable).parent / "ldmctl")]
    subprocess.run([*cli, "pretrain", "--name", "cli-pt", "--nodes", "2", "--gpus", "8", "--preset", "tiny",
                    "--dataset", "s3://b/datasets/d/manifest.json"], env=env, check=True, capture_output=True)
    pj = cluster.get(GROUP_VERSION, "PretrainJob", "cli-pt")
    job = wait_for("the PyTorchJob", lambda: children(cluster, "kubeflow.org/v1", "PyTorchJob", pj))[0]
    assert job["spec"]["nprocPerNode"] == "8" and job["spec"]["pytorchReplicaSpecs"]["Worker"]["replicas"] == 1
    wait_for("phase Running", lambda: phase_of(cluster, pj, "Running"))
    table = subprocess.run([*cli, "get", "ptjob"], env=env, check=True, capture_output=True, text=True).stdout
    assert "cli-pt" in table and "Running" in table
    subprocess.run([*cli, "delete", "ptjob", "cli-pt"], env=env, check=True, capture_output=True)
    assert all(o["metadata"]["name"] != "cli-pt" for o in cluster.list(GROUP_VERSION, "PretrainJob"))
