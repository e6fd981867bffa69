"""The container tier (`pytest -m containers`): the project's images built with podman and run as pods.

Skipped, with the reason, where podman does not answer (`.ci/podman-setup.sh` installs and configures it).
Images are built once per session (tests/helpers/images.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from helpers.images import Images, build_images
from podrunner import bridge_gateway

from ldm_core.train.distributed import free_port

ENVLIB_REGISTRY = "ldm.local"  # a name only: the pods run local images (imagePullPolicy Never)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test under tests/containers belongs to the `containers` tier."""
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.containers)


@pytest.fixture(scope="session")
def images() -> Images:
    """Build (or find in the layer cache) every image the tier runs."""
    return build_images(ENVLIB_REGISTRY)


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
