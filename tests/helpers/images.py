"""The project's images for the tiers that run them (containers, cluster): built once per session with the project's
one builder (ldm_core/imagebuild.py, the code behind images/build.sh), so a build `.ci/run` already made is a
layer-cache hit.

Settings (environment): LDM_BASE (a base image; default "local": the debootstrap base, no registry needed),
LDM_TORCH_SOURCE (default: .ci/run's wheelhouse or /opt/wheels, the first that holds a torch wheel, else the CPU
index), TAG (default dev).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import pytest

from ldm_core.envs.libraries import get_library
from ldm_core.imagebuild import build_envlib, build_local_base, build_project_image, engine_works

ENGINE = "podman"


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


def build_images(envlib_registry: str, pretrain: bool = True) -> Images:
    """Build (or find in the layer cache) every image a tier runs; skips the test where podman does not answer.
    With `pretrain=False` the trainer image stands in for the pretrain image (a CPU tier: same torch build)."""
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
        for name in ("operator", "trainer", *(("pretrain",) if pretrain else ()))
    }
    refs.setdefault("pretrain", refs["trainer"])
    envlib = build_envlib(get_library("classic-control"), ENGINE, base=base, registry=envlib_registry)
    return Images(base=base, registry=envlib_registry, envlib=envlib, **refs)
