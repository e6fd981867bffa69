"""The container tier (`pytest -m containers`): the project's images built with podman and run as pods.

Skipped, with the reason, where podman does not answer (`.ci/podman-setup.sh` installs and configures it).
Images are built once per session with the project's one builder (ldm_core/imagebuild.py, the code behind
images/build.sh): a build that `.ci/run` already made is a layer-cache hit.

Settings (environment): LDM_BASE (a base image; default "local": the debootstrap base, no registry needed),
LDM_TORCH_SOURCE (default: .ci/run's wheelhouse or /opt/wheels, the first that holds a torch wheel, else the CPU
index), TAG (default dev).
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from podrunner import bridge_gateway

from ldm_core.envs.libraries import get_library
from ldm_core.imagebuild import build_envlib, build_local_base, build_project_image, engine_works
from ldm_core.train.distributed import free_port

ENGINE = "podman"
ENVLIB_REGISTRY = "ldm.local"  # a name only: the pods run local images (imagePullPolicy Never)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test under tests/containers belongs to the `containers` tier."""
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.containers)


@dataclass(frozen=True)
class Images:
    """References of the images under test."""

    base: str
    registry: str  # the prefix of the env-library images (the chart's images.envlibRegistry)
    operator: str
    trainer: str
    pretrain: str
    envlib: str


def _torch_source() -> str | None:
    if os.environ.get("LDM_TORCH_SOURCE"):
        return os.environ["LDM_TORCH_SOURCE"]
    wheelhouses = (os.environ.get("LDM_WHEELHOUSE", "/var/cache/ldm/wheels"), "/opt/wheels")
    return next((path for path in wheelhouses if glob.glob(os.path.join(path, "torch-*.whl"))), None)


@pytest.fixture(scope="session")
def images() -> Images:
    """Build (or find in the layer cache) every image the tier runs."""
    if not engine_works(ENGINE):
        pytest.skip(
            "no container engine: podman is not installed or does not answer `podman info` "
            "(.ci/podman-setup.sh sets it up)"
        )
    base = os.environ.get("LDM_BASE", "local")
    if base == "local":
        base = build_local_base(ENGINE)
    tag = os.environ.get("TAG", "dev")
    torch = _torch_source()
    refs = {
        name: build_project_image(name, ENGINE, tag, base=base, torch_source=torch)
        for name in ("operator", "trainer", "pretrain")
    }
    envlib = build_envlib(get_library("classic-control"), ENGINE, base=base, registry=ENVLIB_REGISTRY)
    return Images(base=base, registry=ENVLIB_REGISTRY, envlib=envlib, **refs)


@pytest.fixture(scope="session")
def pod_s3(images: Images, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """A real S3-protocol server (moto) that pods reach on the bridge gateway; bucket `ldm` created."""
    moto_server = pytest.importorskip("moto.server")
    import boto3

    port = free_port()
    server = moto_server.ThreadedMotoServer(ip_address="0.0.0.0", port=port, verbose=False)
    server.start()
    creds = {"AWS_ACCESS_KEY_ID": "ldm-test", "AWS_SECRET_ACCESS_KEY": "ldm-test-secret"}
    endpoint = f"http://{bridge_gateway()}:{port}"
    boto3.client(
        "s3",
        endpoint_url=f"http://127.0.0.1:{port}",
        region_name="us-east-1",
        aws_access_key_id=creds["AWS_ACCESS_KEY_ID"],
        aws_secret_access_key=creds["AWS_SECRET_ACCESS_KEY"],
    ).create_bucket(Bucket="ldm")
    yield {"endpoint": endpoint, "local_endpoint": f"http://127.0.0.1:{port}", **creds}
    server.stop()


@pytest.fixture
def s3_env(pod_s3: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """This process's AWS credentials set to the test server's (for reading what the pods wrote)."""
    for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.setenv(key, pod_s3[key])
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    return pod_s3
