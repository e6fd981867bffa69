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
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers.images import ENGINE, Images, build_images
from helpers.kube_cluster import (
    INFRA,
    KUBECONFIG,
    NAMESPACE,
    ROOT,
    S3_CREDENTIALS,
    Kube,
    chart_values,
    pipeline_docs,
)

from ldm_core.envs.libraries import get_library
from ldm_core.imagebuild import build_envlib, build_local_base
from ldm_core.specs import EnvLibrary

ENVLIB_REGISTRY = "ldm.local"  # the container tier's name for the env-library images: its builds are cache hits


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test under tests/cluster belongs to the `cluster` tier; test_helm_lifecycle.py runs last, since it
    uninstalls the release the other modules share."""
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.cluster)
    items.sort(key=lambda item: os.path.basename(str(item.fspath)) == "test_helm_lifecycle.py")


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


@pytest.fixture(scope="session")
def images(kube: Kube) -> Images:
    """The project's images, loaded into the node's containerd (infra/cluster/load-images; a warm load only
    compares image ids). The trainer image also pretrains here: the tier pretrains on the CPU, and a second 5.9 GB
    image of the same torch would cost the machine's disk another copy in podman and in containerd."""
    built = build_images(ENVLIB_REGISTRY, pretrain=False)
    # podman names an image it built without a registry host localhost/…; containerd would read such a bare
    # name as Docker Hub's, so the cluster gets the qualified names
    named = {f: qualified(getattr(built, f)) for f in ("operator", "trainer", "pretrain", "envlib")}
    load_images(named["operator"], named["envlib"], named["trainer"])
    return dataclasses.replace(built, **named)


def load_images(*refs: str) -> None:
    """podman's images into the node's containerd (infra/cluster/load-images)."""
    subprocess.run([str(INFRA / "load-images"), *refs], check=True, timeout=1800)


@pytest.fixture(scope="session")
def envlib_image(kube: Kube) -> str:
    """The env-library image alone (classic-control), loaded into the node's containerd: for tests that run no
    project image (and so need not build the trainer's 5.8 GB)."""
    if shutil.which(ENGINE) is None:  # not `podman info`: on a busy machine it outwaits engine_works' timeout
        pytest.skip("no container engine: podman is not installed (.ci/podman-setup.sh sets it up)")
    base = os.environ.get("LDM_BASE", "local")
    ref = qualified(
        build_envlib(
            get_library("classic-control"),
            ENGINE,
            base=build_local_base(ENGINE) if base == "local" else base,
            registry=ENVLIB_REGISTRY,
        )
    )
    load_images(ref)
    return ref


def qualified(ref: str) -> str:
    """`ref` with podman's registry host for local images (localhost) when it names none."""
    first = ref.split("/", 1)[0]
    return ref if "/" in ref and ("." in first or ":" in first or first == "localhost") else f"localhost/{ref}"


@pytest.fixture(scope="session")
def store(kube: Kube, images: Images) -> Iterator[dict[str, str]]:
    """The S3 store in the cluster (moto, bucket `ldm`): the endpoint pods use (by Service name, through cluster
    DNS) and the one this process uses (the Service's cluster IP, through kube-proxy on the node)."""
    # infra/cluster/s3-store: moto's image built on the project's base, loaded, deployed, the bucket created
    env = {**os.environ, "LDM_S3_BASE": images.base, "PYTHON": sys.executable, "KUBECONFIG": str(kube.kubeconfig)}
    out = subprocess.run([str(INFRA / "s3-store")], capture_output=True, text=True, env=env, timeout=900)
    if out.returncode:
        pytest.fail(f"infra/cluster/s3-store failed ({out.returncode}): {out.stderr.strip()[-2000:]}")
    local = out.stdout.strip().splitlines()[-1]
    yield {"endpoint": f"http://s3.{NAMESPACE}:5000", "local_endpoint": local, **S3_CREDENTIALS}
    kube.kubectl("delete", "namespace", NAMESPACE, "--wait=false", check=False)


@pytest.fixture
def s3_env(store: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """This process's AWS credentials set to the store's (for reading what the pods wrote)."""
    for key in S3_CREDENTIALS:
        monkeypatch.setenv(key, store[key])
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    return store


@pytest.fixture(scope="session")
def release(kube: Kube, images: Images, store: dict[str, str]) -> str:
    """charts/ldm installed with `helm install --wait` (once per session: the tier's last module uninstalls it)."""
    chart = str(ROOT / "charts" / "ldm")
    kube.helm("install", "ldm", chart, "-n", NAMESPACE, "--wait", "--timeout", "300s", *chart_values(images))
    return "ldm"


@pytest.fixture(scope="session")
def library_image(images: Images) -> str:
    """The example's user library built as `ldmctl library build` builds it, loaded onto the node."""
    (doc,) = [d for d in pipeline_docs() if d["kind"] == "EnvLibrary"]
    ref = qualified(build_envlib(EnvLibrary.model_validate(doc), ENGINE, base=images.base, registry=ENVLIB_REGISTRY))
    load_images(ref)
    return ref
