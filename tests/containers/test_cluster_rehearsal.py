"""A cluster rehearsal: the operator's image, run as the chart's rendered Deployment, against kmock as the API
server; every Job it creates runs as a podman pod from that Job's own pod template (podrunner: native sidecars,
startup probe on the pod IP, envFrom Secrets, non-root, read-only root) and the Job's status is written back
as the Job controller would. A CartPole sweep with two candidates reaches Succeeded and its reference run's
manifest is in S3 (moto).

Deviations from a cluster, each because of the emulator: the operator reaches kmock (plain HTTP) through a
kubeconfig mounted from a Secret volume instead of the in-cluster service-account config, and the Secrets the
pods use are held by the test's kubelet rather than by the API server.
"""

from __future__ import annotations

import importlib.util
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import yaml
from helpers.images import Images
from helpers.tcp_proxy import TcpProxy
from podrunner import PodResult, PodRunner, bridge_gateway

from ldm_core.envs.libraries import get_library
from ldm_core.pipeline.units import refrun_unit
from ldm_core.specs import GROUP_VERSION, RefPolicyRunSpec
from ldm_core.storage import open_store

helm = pytest.importorskip("helm_python")
pytest.importorskip("kmock")

ROOT = Path(__file__).resolve().parents[2]
SECRET = "ldm-s3"
KUBECONFIG_SECRET = "kmock-kubeconfig"
SWEEP_TIMEOUT_S = 900


def _kmock_helpers() -> Any:
    """The kmock API-server emulator and the Job-controller helper of the operator's kmock tests (one copy)."""
    path = ROOT / "tests" / "integration" / "test_operator_kmock.py"
    spec = importlib.util.spec_from_file_location("operator_kmock_helpers", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rendered_deployment(images: Images, s3: dict[str, str], namespace: str) -> dict[str, Any]:
    """The chart's operator Deployment, rendered by the real Helm engine for this rehearsal's images and S3."""
    repo, tag = images.operator.rsplit(":", 1)
    trainer_repo, trainer_tag = images.trainer.rsplit(":", 1)
    pretrain_repo, pretrain_tag = images.pretrain.rsplit(":", 1)
    values = {
        "images": {
            "operator": {"repository": repo, "tag": tag},
            "trainer": {"repository": trainer_repo, "tag": trainer_tag},
            "pretrain": {"repository": pretrain_repo, "tag": pretrain_tag},
            "envlibRegistry": images.registry,
            "pullPolicy": "Never",
        },
        # every namespace: in namespaced mode Kopf lists /api/v1/namespaces, which kmock 0.8 answers with a 500
        "watchNamespace": "",
        "storage": {"uri": "s3://ldm/store", "endpoint": s3["endpoint"], "secretName": SECRET},
        "operator": {"reconcileIntervalSeconds": 2, "retryBackoffSeconds": 2},
    }
    out = helm.Chart.load(str(ROOT / "charts" / "ldm")).render(values, name="ldm", namespace=namespace)
    docs = [d for path, text in out.items() if path.endswith(".yaml") for d in yaml.safe_load_all(text) if d]
    (deployment,) = [d for d in docs if d["kind"] == "Deployment"]
    return deployment


class JobKubelet:
    """Watches the emulator for new Jobs; runs each one's pod template as a podman pod; writes its status."""

    def __init__(self, cluster: Any, helpers: Any, runner: PodRunner, workers: int = 2) -> None:
        self.cluster, self.helpers, self.runner = cluster, helpers, runner
        self.pool = ThreadPoolExecutor(workers)
        self.seen: set[str] = set()
        self.results: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(0.5):
            for job in self.cluster.list("batch/v1", "Job"):
                name = job["metadata"]["name"]
                if name not in self.seen and not job.get("status"):
                    self.seen.add(name)
                    self.pool.submit(self._run, job)

    def _run(self, job: dict[str, Any]) -> None:
        name = job["metadata"]["name"]
        self.cluster.patch_status(job, {"active": 1, "startTime": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        try:
            result = self.runner.run(
                job["spec"]["template"]["spec"], name=name[:40], timeout=job["spec"].get("activeDeadlineSeconds") or 600
            )
        except Exception as exc:  # a pod the kubelet cannot create (bad image, missing Secret …): the Job fails
            result = PodResult(phase="Failed", reason=f"{type(exc).__name__}: {exc}")
        self.results[name] = result
        self.helpers.finish(self.cluster, job, ok=result.succeeded, message=result.reason[:500])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.pool.shutdown(wait=True, cancel_futures=True)


def test_operator_image_runs_a_cartpole_sweep_to_succeeded(
    images: Images, s3_env: dict[str, str], tmp_path: Path
) -> None:
    helpers = _kmock_helpers()
    cluster = helpers.Cluster()
    relay = TcpProxy(("127.0.0.1", int(cluster.url.rsplit(":", 1)[1])), host="0.0.0.0")
    ns = helpers.NS
    gateway = bridge_gateway()
    kubeconfig = json.dumps(
        {
            "apiVersion": "v1",
            "kind": "Config",
            "current-context": "kmock",
            "clusters": [{"name": "kmock", "cluster": {"server": f"http://{gateway}:{relay.port}"}}],
            "users": [{"name": "ldm-operator", "user": {"token": "test-token"}}],
            "contexts": [{"name": "kmock", "context": {"cluster": "kmock", "user": "ldm-operator", "namespace": ns}}],
        }
    )
    secrets = {
        SECRET: {k: s3_env[k] for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")},
        KUBECONFIG_SECRET: {"config": kubeconfig},
    }
    runner = PodRunner(secrets=secrets, namespace=ns)
    deployment = rendered_deployment(images, s3_env, ns)
    pod = deployment["spec"]["template"]["spec"]
    (operator,) = pod["containers"]
    assert operator["image"] == images.operator
    pod["volumes"].append({"name": "kubeconfig", "secret": {"secretName": KUBECONFIG_SECRET}})
    operator["volumeMounts"].append({"name": "kubeconfig", "mountPath": "/etc/kmock", "readOnly": True})
    operator["env"].append({"name": "KUBECONFIG", "value": "/etc/kmock/config"})
    kubelet = None
    refruns: list[dict[str, Any]] = []
    try:
        with runner.serving(pod, name="ldm-operator") as running:
            helpers.wait_for(
                "the operator's liveness probe on its pod IP",
                lambda: runner.alive(operator, running.pod_ip),
                timeout=120,
            )
            kubelet = JobKubelet(cluster, helpers, runner)
            sweep = yaml.safe_load((ROOT / "infra" / "tiny-sweep.yaml").read_text())
            sweep["metadata"]["name"] = "rehearsal"
            sweep["spec"]["storage"] = {"uri": "s3://ldm/store", "endpoint": s3_env["endpoint"], "secretName": SECRET}
            created = cluster.create(sweep)
            done = helpers.wait_for(
                "the sweep to reach Succeeded",
                lambda: helpers.phase_of(cluster, created, "Succeeded") or helpers.phase_of(cluster, created, "Failed"),
                timeout=SWEEP_TIMEOUT_S,
            )
            assert (done.get("status") or {}).get("phase") == "Succeeded", json.dumps(done.get("status"), indent=1)
            refruns = cluster.list(GROUP_VERSION, "RefPolicyRun")
    finally:
        if kubelet is not None:
            kubelet.close()
        relay.close()
        cluster.close()
    assert kubelet is not None and kubelet.results, "the operator created no Job"
    assert all(r.succeeded for r in kubelet.results.values()), {n: r.reason for n, r in kubelet.results.items()}
    # the reference run the sweep created: its manifest (written last, atomically) is in S3
    (refrun,) = refruns
    spec = RefPolicyRunSpec.model_validate(refrun["spec"])
    unit = refrun_unit(spec, get_library(spec.library))
    store = open_store("s3://ldm/store", endpoint=s3_env["local_endpoint"])
    manifest = store.get_json(unit.done_key)
    assert "CartPole-v1" in json.dumps(manifest)
