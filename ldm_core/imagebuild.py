"""Building the images with podman, docker or buildah: the project's images and the env-library images.

One builder for every image and every engine (`ldmctl image build`, `ldmctl library build`, `images/build.sh`,
`infra/up.sh`, `.ci/run`). What pip needs to reach its package index from inside a build is taken from the
host's own pip configuration and passed **at build time only** (build arguments and read-only bind mounts,
never a layer): the index URLs, local find-links / `file://` index directories and the CA bundle pip trusts.
Docker's `build` has no bind mounts, so with docker only http(s) settings pass (a Docker host reaches its
registries and PyPI directly).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ldm_core.errors import TemporaryError
from ldm_core.images import (
    ENV_SERVER_DIR,
    ENV_SERVER_FILES,
    PIP_SOURCE_KEYS,
    default_base,
    envlib_containerfile,
    envlib_image_ref,
    pip_variable,
)
from ldm_core.specs import EnvLibrary

ENGINES = ("podman", "docker", "buildah")
REPO_ROOT = Path(__file__).resolve().parent.parent
# The project's images: name → Containerfile. The pretrain image is the trainer's recipe with the CUDA build of
# torch (TORCH_INDEX_URL), so both run the same code with the same pins.
PROJECT_IMAGES = {
    "operator": "images/operator/Containerfile",
    "trainer": "images/trainer/Containerfile",
    "pretrain": "images/trainer/Containerfile",
}
# Environment libraries among ldm's dependencies (for local runs); the trainer image leaves them out, and
# gymnasium's extras (box2d, mujoco, …) with them.
ENV_LIBRARY_PACKAGES = ("ale-py", "minigrid", "highway-env")
CUDA_TORCH_INDEX = "https://download.pytorch.org/whl/cu128"
CPU_TORCH_INDEX = "https://download.pytorch.org/whl/cpu"
LOCAL_BASE = "localhost/ldm-base:bookworm"
LOCAL_ROOTFS = "localhost/ldm-rootfs:bookworm"
DEBIAN_SUITE = "bookworm"


class BuildError(TemporaryError, RuntimeError):
    """An image could not be built (no engine, a failed build step, a bad argument); the message says which."""


@dataclass
class BuildSettings:
    """Build-time-only inputs: `--build-arg`s and read-only bind mounts (host path → same path inside)."""

    args: dict[str, str] = field(default_factory=dict)
    mounts: list[str] = field(default_factory=list)

    def mount(self, path: str) -> None:
        """Bind-mount an existing host path read-only at the same path (once)."""
        if os.path.exists(path) and path not in self.mounts:
            self.mounts.append(path)


def engine_works(engine: str) -> bool:
    """Whether `engine` is installed and answers (`docker` without a daemon does not)."""
    if shutil.which(engine) is None:
        return False
    probe = [engine, "info"] if engine != "buildah" else [engine, "version"]
    try:
        return subprocess.run(probe, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def detect_engine(preferred: str | None = None) -> str:
    """The engine to build with: `preferred` (checked), else $LDM_BUILDER, else the first of podman, docker,
    buildah that answers."""
    wanted = preferred or os.environ.get("LDM_BUILDER")
    if wanted:
        if wanted not in ENGINES:
            raise BuildError(f"--builder must be one of {', '.join(ENGINES)}, got {wanted!r}")
        if not engine_works(wanted):
            raise BuildError(f"container engine {wanted!r} is not installed or does not answer `{wanted} info`")
        return wanted
    for engine in ENGINES:
        if engine_works(engine):
            return engine
    raise BuildError("no container engine found: install podman (or docker / buildah); see docs/images.md")


def host_pip_settings(engine: str) -> BuildSettings:
    """The host's pip sources (`pip config list`, then $PIP_* which win) as build arguments and mounts."""
    values: dict[str, str] = {}
    try:
        listing = subprocess.run(
            [sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True, timeout=60
        ).stdout
    except (OSError, subprocess.TimeoutExpired):
        listing = ""
    for line in listing.splitlines():
        match = re.match(r"^(:env:|[a-z]+)\.([a-z-]+)='(.*)'$", line.strip())
        if match and match.group(2) in PIP_SOURCE_KEYS and (match.group(1) == ":env:" or match.group(2) not in values):
            values[match.group(2)] = match.group(3)
    for key in PIP_SOURCE_KEYS:
        env_value = os.environ.get(pip_variable(key))
        if env_value:
            values[key] = env_value
    settings = BuildSettings()
    can_mount = engine != "docker"
    for key, value in values.items():
        kept = []
        for item in value.split():
            local = item[len("file://") :] if item.startswith("file://") else (item if item.startswith("/") else None)
            if local is None:
                kept.append(item)
            elif can_mount and os.path.exists(local):
                # a `file://…/simple` index links to files beside it (../files): mount its parent
                settings.mount(os.path.dirname(local.rstrip("/")) if key.endswith("index-url") else local)
                kept.append(item)
        if kept:
            settings.args[pip_variable(key)] = " ".join(kept)
    return settings


def run_engine(cmd: list[str], log: Callable[[str], None] = print) -> None:
    """Run one engine command, streaming its output; BuildError naming the command if it fails."""
    log("$ " + " ".join(cmd))
    result = subprocess.run(cmd)
    if result.returncode != 0:
        raise BuildError(f"`{' '.join(cmd[:3])} …` failed with exit status {result.returncode}")


def build(
    engine: str,
    containerfile: Path,
    context: Path,
    tags: list[str],
    settings: BuildSettings,
    log: Callable[[str], None] = print,
) -> None:
    """`<engine> build` of one Containerfile with the build-time arguments and mounts of `settings`."""
    cmd = [engine, "build" if engine != "buildah" else "bud", "-f", str(containerfile)]
    for tag in tags:
        cmd += ["-t", tag]
    for key, value in sorted(settings.args.items()):
        cmd += ["--build-arg", f"{key}={value}"]
    for path in settings.mounts:
        cmd += ["-v", f"{path}:{path}:ro"]
    if engine != "docker":
        cmd += ["--layers"]
    run_engine(cmd + [str(context)], log)


def push(engine: str, ref: str, log: Callable[[str], None] = print) -> None:
    """Push one image reference to its registry."""
    run_engine([engine, "push", ref], log)


def image_exists(engine: str, ref: str) -> bool:
    """Whether the engine's local store holds `ref`."""
    cmd = [engine, "image", "inspect", ref] if engine != "buildah" else ["buildah", "inspect", "--type", "image", ref]
    return subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode == 0


def ensure_base(engine: str, base: str, log: Callable[[str], None] = print) -> None:
    """Pull `base` unless the engine's store holds it; one that cannot be pulled (no registry reachable) is a
    BuildError saying so, with the engine's reason and the way to build without a registry (`--base local`)."""
    if image_exists(engine, base):
        return
    log(f"$ {engine} pull {base}")
    pulled = subprocess.run([engine, "pull", base], capture_output=True, text=True)
    if pulled.returncode != 0:
        lines = [line for line in pulled.stderr.splitlines() if line.strip()]
        reason = lines[-1].removeprefix("Error: ") if lines else f"exit status {pulled.returncode}"
        raise BuildError(
            f"base image {base} is not in {engine}'s store and cannot be pulled ({reason}); without a registry, "
            "build a base here with --base local (debootstrap + podman), or pass --base IMAGE of an image you have"
        )


def build_envlib(
    library: EnvLibrary, engine: str, base: str | None = None, registry: str = "", log: Callable[[str], None] = print
) -> str:
    """Build a library's image from its spec (Containerfile from `ldm_core.images`), tagged `envlib_image_ref`.

    The build context is a temporary directory holding only the Containerfile and the env server's files.
    Returns the reference; with `registry` the image is tagged for it (push separately).
    """
    ref = envlib_image_ref(library, registry)
    settings = host_pip_settings(engine)
    if base:
        settings.args["BASE"] = base
    ensure_base(engine, base or default_base(library), log)
    with tempfile.TemporaryDirectory(prefix="ldm-envlib-") as tmp:
        context = Path(tmp)
        (context / "Containerfile").write_text(envlib_containerfile(library))
        server_dir = context / "ldm_core" / "envs"
        server_dir.mkdir(parents=True)
        for name in ENV_SERVER_FILES:
            (server_dir / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ENV_SERVER_DIR / name, server_dir / name)
        build(engine, context / "Containerfile", context, [ref], settings, log=log)
    return ref


def _repo_file(relative: str) -> Path:
    path = REPO_ROOT / relative
    if not path.is_file():
        raise BuildError(f"{relative} not found under {REPO_ROOT}: the project's images build from a checkout")
    return path


def torch_settings(image: str, torch_source: str | None) -> BuildSettings:
    """Where the trainer / pretrain build takes torch from: an index URL, or a local wheel directory (mounted)."""
    settings = BuildSettings()
    source = torch_source or (CUDA_TORCH_INDEX if image == "pretrain" else CPU_TORCH_INDEX)
    if source.startswith(("http://", "https://")):
        settings.args["TORCH_INDEX_URL"] = source
    else:
        path = os.path.abspath(source[len("file://") :] if source.startswith("file://") else source)
        if not os.path.isdir(path):
            raise BuildError(f"--torch-source {source!r}: neither an http(s) index URL nor a wheel directory")
        settings.args["TORCH_FIND_LINKS"] = path
        settings.mount(path)
    return settings


def project_requirements(image: str) -> list[str]:
    """What an image installs besides ldm itself (--no-deps), read from pyproject.toml (where they are declared):
    the `operator` extra for the operator; for trainer and pretrain ldm's dependencies without the environment
    libraries — on a cluster every env runs in its library's own image (the sidecar), never in the trainer."""
    project = tomllib.loads(_repo_file("pyproject.toml").read_text())["project"]
    if image == "operator":
        return list(project["optional-dependencies"]["operator"])
    kept = []
    for requirement in project["dependencies"]:
        name = re.split(r"[\[<>=!~; ]", requirement.strip(), maxsplit=1)[0].lower()
        if name in ENV_LIBRARY_PACKAGES:
            continue
        kept.append(re.sub(r"\[[^\]]*\]", "", requirement) if name == "gymnasium" else requirement)
    return kept


def build_project_image(
    image: str,
    engine: str,
    tag: str,
    base: str | None = None,
    torch_source: str | None = None,
    registry: str = "",
    log: Callable[[str], None] = print,
) -> str:
    """Build one of the project's images (operator, trainer, pretrain) from the repository root."""
    if image not in PROJECT_IMAGES:
        raise BuildError(f"unknown image {image!r}; one of: {', '.join(PROJECT_IMAGES)}, envlib, base")
    containerfile = PROJECT_IMAGES[image]
    settings = host_pip_settings(engine)
    if image != "operator":
        torch = torch_settings(image, torch_source)
        settings.args.update(torch.args)
        settings.mounts += [m for m in torch.mounts if m not in settings.mounts]
    settings.args["LDM_REQUIREMENTS"] = "\n".join(project_requirements(image))
    if base:
        settings.args["BASE"] = base
    prefix = registry.strip().rstrip("/")
    ref = f"{prefix + '/' if prefix else ''}ldm-{image}:{tag}"
    build(engine, _repo_file(containerfile), REPO_ROOT, [ref], settings, log=log)
    return ref


def build_local_base(
    engine: str, mirror: str | None = None, rebuild: bool = False, log: Callable[[str], None] = print
) -> str:
    """A Debian bookworm base with python3 + venv, made without any registry: debootstrap → podman import → apt.

    Needs root (debootstrap), podman and a Debian mirror (the host's own by default). Reused when it exists.
    """
    if engine != "podman":
        raise BuildError("the local base is made with podman; elsewhere use --base python:3.11-slim-bookworm")
    if not rebuild and image_exists(engine, LOCAL_BASE):
        log(f"{LOCAL_BASE} exists (rebuild with --rebuild)")
        return LOCAL_BASE
    if shutil.which("debootstrap") is None:
        raise BuildError("debootstrap is not installed (apt-get install debootstrap)")
    if rebuild or not image_exists(engine, LOCAL_ROOTFS):
        with tempfile.TemporaryDirectory(prefix="ldm-rootfs-") as tmp:
            cmd = ["debootstrap", "--variant=minbase", DEBIAN_SUITE, tmp]
            run_engine(cmd + ([mirror] if mirror else []), log)
            for package in Path(tmp, "var", "cache", "apt", "archives").glob("*.deb"):
                package.unlink()
            shutil.rmtree(Path(tmp) / "var" / "lib" / "apt" / "lists", ignore_errors=True)
            log(f"$ tar -C {tmp} -c . | podman import - {LOCAL_ROOTFS}")
            tar = subprocess.Popen(["tar", "-C", tmp, "-c", "."], stdout=subprocess.PIPE)
            imported = subprocess.run(
                ["podman", "import", "-", LOCAL_ROOTFS], stdin=tar.stdout, stdout=subprocess.DEVNULL
            )
            tar.wait()
            if tar.returncode or imported.returncode:
                raise BuildError(f"importing the debootstrap root as {LOCAL_ROOTFS} failed")
    settings = BuildSettings(args={"ROOTFS": LOCAL_ROOTFS})
    build(
        engine, _repo_file("images/base/Containerfile"), REPO_ROOT / "images" / "base", [LOCAL_BASE], settings, log=log
    )
    return LOCAL_BASE
