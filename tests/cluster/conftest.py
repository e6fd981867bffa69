"""The cluster tier (`pytest -m cluster`): the chart, the operator and the pipeline on the real single-node
Kubernetes of infra/cluster (`infra/cluster/up`; `.ci/cluster-tier.sh` brings it up in CI).

The cluster's kubeconfig is $LDM_KUBECONFIG, else /var/lib/ldm-cluster/kubeconfig. Without a reachable cluster the
tier is skipped, saying why, unless LDM_CLUSTER_REQUIRED=1 (CI), where that is a failure. The project's images
(tests/helpers/images.py) and the tier's S3 store image are built with podman and loaded into the node's containerd
(infra/cluster/load-images); the store (moto) runs in the cluster as a Deployment behind the Service `s3`.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import time
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
from helpers.images import ENGINE, Images, build_images
from helpers.kube_cluster import INFRA, KUBECONFIG, NAMESPACE, RESTRICTED, ROOT, S3_CREDENTIALS, S3_SECRET, Kube

from ldm_core.imagebuild import build, host_pip_settings

ENVLIB_REGISTRY = "ldm.local"  # the container tier's name for the env-library images: its builds are cache hits


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test under tests/cluster belongs to the `cluster` tier."""
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.cluster)


def _reachability(kubeconfig: Path) -> str:
    if not kubeconfig.exists():
        return f"no kubeconfig at {kubeconfig} (bring the cluster up: infra/cluster/up)"
    probe = subprocess.run(
        [str(_bin() / "kubectl"), "--kubeconfig", str(kubeconfig), "get", "--raw", "/readyz", "--request-timeout=5s"],
        capture_output=True,
        text=True,
    )
    return "" if probe.returncode == 0 else f"cluster not reachable: {probe.stderr.strip()[:300]}"


def _bin() -> Path:
    out = subprocess.run([str(INFRA / "build")], capture_output=True, text=True, check=True)
    return Path(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="session")
def kube() -> Kube:
    """The local cluster; skipped (or, with LDM_CLUSTER_REQUIRED=1, failed) when it is not up."""
    reason = _reachability(KUBECONFIG)
    if reason:
        if os.environ.get("LDM_CLUSTER_REQUIRED") == "1":
            pytest.fail(f"LDM_CLUSTER_REQUIRED=1 but {reason}")
        pytest.skip(reason)
    return Kube(bin=_bin(), kubeconfig=KUBECONFIG)


def s3_store_image(base: str) -> str:
    """The tier's moto-server image (tests/cluster/s3/Containerfile), built on the project's base."""
    moto = version("moto")
    ref = f"localhost/ldm-s3-moto:{moto}"
    settings = host_pip_settings(ENGINE)
    settings.args.update({"BASE": base, "MOTO_VERSION": moto})
    build(
        ENGINE, ROOT / "tests" / "cluster" / "s3" / "Containerfile", ROOT / "tests" / "cluster" / "s3", [ref], settings
    )
    return ref


@pytest.fixture(scope="session")
def images(kube: Kube) -> Images:
    """The project's images, with the operator's, the env library's and the store's loaded into the node's
    containerd. Not the trainer's and pretrain's: a CUDA torch makes each 5.8 GB, and this machine's disk does not
    hold them in podman and containerd at once (so no work unit runs to completion in this tier yet)."""
    built = build_images(ENVLIB_REGISTRY)
    # podman names an image it built without a registry host localhost/…; containerd would read such a bare
    # name as Docker Hub's, so the cluster gets the qualified names
    named = {f: qualified(getattr(built, f)) for f in ("operator", "trainer", "pretrain", "envlib")}
    refs = [named["operator"], named["envlib"], s3_store_image(built.base)]
    subprocess.run([str(INFRA / "load-images"), *refs], check=True, timeout=1800)
    return dataclasses.replace(built, **named)


def qualified(ref: str) -> str:
    """`ref` with podman's registry host for local images (localhost) when it names none."""
    first = ref.split("/", 1)[0]
    return ref if "/" in ref and ("." in first or ":" in first or first == "localhost") else f"localhost/{ref}"


def _s3_objects(image: str) -> list[dict[str, Any]]:
    labels = {"app.kubernetes.io/name": "s3"}
    pod = {
        "securityContext": {"runAsNonRoot": True, "runAsUser": 1000, "seccompProfile": {"type": "RuntimeDefault"}},
        "automountServiceAccountToken": False,
        "containers": [
            {
                "name": "moto",
                "image": image,
                "imagePullPolicy": "Never",
                "ports": [{"containerPort": 5000, "name": "s3"}],
                # moto reads the first label of a dotted Host as a virtual-hosted bucket: s3.ldm-system:5000 would
                # be bucket "s3" (NoSuchBucket for every path-style request the operator and the units make)
                "env": [{"name": "S3_IGNORE_SUBDOMAIN_BUCKETNAME", "value": "true"}],
                "readinessProbe": {"tcpSocket": {"port": 5000}, "periodSeconds": 2},
                "resources": {"requests": {"cpu": "50m", "memory": "128Mi"}, "limits": {"memory": "1Gi"}},
                "securityContext": {**RESTRICTED, "readOnlyRootFilesystem": True},
                "volumeMounts": [{"name": "tmp", "mountPath": "/tmp"}],
            }
        ],
        "volumes": [{"name": "tmp", "emptyDir": {}}],
    }
    return [
        {
            "apiVersion": "v1",
            "kind": "Secret",
            "metadata": {"name": S3_SECRET},
            "stringData": S3_CREDENTIALS,
        },
        {
            "apiVersion": "apps/v1",
            "kind": "Deployment",
            "metadata": {"name": "s3", "labels": labels},
            "spec": {
                "replicas": 1,
                "selector": {"matchLabels": labels},
                "template": {"metadata": {"labels": labels}, "spec": pod},
            },
        },
        {
            "apiVersion": "v1",
            "kind": "Service",
            "metadata": {"name": "s3"},
            "spec": {"selector": labels, "ports": [{"name": "s3", "port": 5000, "targetPort": 5000}]},
        },
    ]


@pytest.fixture(scope="session")
def store(kube: Kube, images: Images) -> Iterator[dict[str, str]]:
    """The S3 store in the cluster (moto, bucket `ldm`): the endpoint pods use (by Service name, through cluster
    DNS) and the one this process uses (the Service's cluster IP, through kube-proxy on the node)."""
    import boto3
    import botocore.exceptions

    kube.kubectl("create", "namespace", NAMESPACE, check=False)
    kube.apply(_s3_objects(f"localhost/ldm-s3-moto:{version('moto')}"))
    kube.kubectl("rollout", "status", "-n", NAMESPACE, "deploy/s3", "--timeout=180s")
    cluster_ip = kube.get("service", "s3")["spec"]["clusterIP"]
    local = f"http://{cluster_ip}:5000"
    client = boto3.client(
        "s3",
        endpoint_url=local,
        region_name="us-east-1",
        aws_access_key_id=S3_CREDENTIALS["AWS_ACCESS_KEY_ID"],
        aws_secret_access_key=S3_CREDENTIALS["AWS_SECRET_ACCESS_KEY"],
    )
    # Ready is not yet reachable: until kube-proxy has programmed the Service's endpoints, its rules reject
    # connections to the cluster IP (connection refused).
    deadline = time.monotonic() + 60
    while True:
        try:
            client.create_bucket(Bucket="ldm")
            break
        except botocore.exceptions.EndpointConnectionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(1)
    yield {"endpoint": f"http://s3.{NAMESPACE}:5000", "local_endpoint": local, **S3_CREDENTIALS}
    kube.kubectl("delete", "namespace", NAMESPACE, "--wait=false", check=False)


@pytest.fixture
def s3_env(store: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """This process's AWS credentials set to the store's (for reading what the pods wrote)."""
    for key in S3_CREDENTIALS:
        monkeypatch.setenv(key, store[key])
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    return store
