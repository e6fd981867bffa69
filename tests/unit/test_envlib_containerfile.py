"""The env-library image naming scheme and the generated Containerfile (no container engine needed)."""

from __future__ import annotations

import re

from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.envs.libraries import get_library
from ldm_core.imagebuild import PROJECT_IMAGES, REPO_ROOT, BuildSettings, host_pip_settings
from ldm_core.images import (
    ENV_SERVER_FILES,
    PIP_BUILD_STAGE,
    PIP_SOURCE_KEYS,
    envlib_containerfile,
    envlib_image_ref,
    envlib_image_tag,
    pip_variable,
)

# An OCI tag: [A-Za-z0-9_][A-Za-z0-9_.-]{0,127}
TAG = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")


def test_reference_shape_and_registry_prefix() -> None:
    lib = get_library("classic-control")
    tag = envlib_image_tag(lib)
    assert TAG.match(tag) and tag.startswith("s-") and len(tag) == 14
    assert envlib_image_ref(lib) == f"ldm-envlib-classic-control:{tag}"
    assert envlib_image_ref(lib, "ghcr.io/me/") == f"ghcr.io/me/ldm-envlib-classic-control:{tag}"
    assert envlib_image_ref(lib, "localhost:5000") == f"localhost:5000/ldm-envlib-classic-control:{tag}"


def test_tag_follows_what_goes_into_the_image_and_nothing_else() -> None:
    lib = get_library("classic-control")
    tag = envlib_image_tag(lib)
    assert envlib_image_tag(lib) == tag  # deterministic

    def changed(**spec: object) -> str:
        return envlib_image_tag(lib.model_copy(update={"spec": lib.spec.model_copy(update=spec)}))

    assert changed(packages=["gymnasium[classic-control]==1.1.1"]) != tag
    assert changed(imports=["my_envs"]) != tag
    assert changed(api="gym26") != tag
    assert changed(python="3.12") != tag
    # make()-time fields travel with each request, not in the image
    assert changed(envIds=["CartPole-v1"]) == tag and changed(maxEnvs=1) == tag


def test_containerfile_is_multistage_non_root_exec_entrypoint() -> None:
    text = envlib_containerfile(get_library("box2d"))
    assert text.count("\nFROM ") == 2 and "AS build" in text
    build, runtime = text.split("\nFROM ${BASE}\n", 1)
    assert "build-essential swig" in build and "build-essential" not in runtime  # compilers stay behind
    assert "'gymnasium[box2d]>=1.0'" in build  # one shell word, never globbed
    assert "USER 10001:10001" in runtime
    assert 'ENTRYPOINT ["/opt/venv/bin/python", "/opt/ldm-envlib/server.py"]' in runtime
    assert (
        'CMD ["--listen", "tcp://127.0.0.1:5555", "--health", "tcp://:5556", "--api", "gymnasium", "--imports", ""]'
        in runtime
    )
    assert "PIP_CERT" not in runtime and "ca-certificates" not in text  # build-time only, never baked in
    for name in ENV_SERVER_FILES:
        assert f"ldm_core/envs/{name}" in runtime
    assert envlib_image_tag(get_library("box2d")) in runtime


def test_host_pip_settings_become_build_args_and_read_only_mounts(tmp_path, monkeypatch) -> None:
    wheels = tmp_path / "wheels"
    index = tmp_path / "mirror" / "simple"
    wheels.mkdir()
    index.mkdir(parents=True)
    monkeypatch.setenv("PIP_FIND_LINKS", str(wheels))
    monkeypatch.setenv("PIP_EXTRA_INDEX_URL", f"file://{index} https://example.org/simple")
    monkeypatch.setenv("PIP_INDEX_URL", "https://pypi.org/simple")
    settings = host_pip_settings("podman")
    assert settings.args["PIP_FIND_LINKS"] == str(wheels)
    assert settings.args["PIP_EXTRA_INDEX_URL"] == f"file://{index} https://example.org/simple"
    assert str(wheels) in settings.mounts and str(index.parent) in settings.mounts  # the index's files beside it
    docker = host_pip_settings("docker")  # no bind mounts in `docker build`: local sources are left out
    assert docker.mounts == [] and "PIP_FIND_LINKS" not in docker.args
    assert docker.args["PIP_EXTRA_INDEX_URL"] == "https://example.org/simple"


def test_every_build_stage_declares_the_builders_pip_settings(monkeypatch) -> None:
    """One definition of a build stage's pip settings (ldm_core.images.PIP_BUILD_STAGE): the generated
    Containerfile renders it, the project's Containerfiles are built as they are (no render step), so this pins
    their copy to it, and every build argument the builder passes is one they declare."""
    for key in PIP_SOURCE_KEYS:
        monkeypatch.setenv(pip_variable(key), "https://example.org/simple" if key.endswith("url") else "7")
    passed = host_pip_settings("docker").args
    assert sorted(passed) == sorted(pip_variable(k) for k in PIP_SOURCE_KEYS)
    texts = {"generated": envlib_containerfile(get_library("classic-control"))}
    texts.update({path: (REPO_ROOT / path).read_text() for path in sorted(set(PROJECT_IMAGES.values()))})
    for where, text in texts.items():
        build_stage = text.split("\nFROM ${BASE}\n", 1)[0]
        assert PIP_BUILD_STAGE in build_stage, f"{where}: its pip settings differ from ldm_core.images.PIP_BUILD_STAGE"
        declared = set(re.findall(r"^ARG (PIP_[A-Z_]+)", build_stage, re.M))
        assert declared == set(passed), where


def test_missing_paths_are_not_mounted() -> None:
    settings = BuildSettings()
    settings.mount("/nonexistent/ldm")
    assert settings.mounts == []


def test_cli_prints_reference_and_containerfile() -> None:
    runner = CliRunner()
    ref = runner.invoke(app, ["library", "image", "classic-control", "--registry", "reg.example/x"])
    assert ref.exit_code == 0 and ref.output.strip() == envlib_image_ref(
        get_library("classic-control"), "reg.example/x"
    )
    printed = runner.invoke(app, ["library", "build", "toy-text", "--print"])
    assert printed.exit_code == 0 and "gymnasium[toy-text]" in printed.output
    bad = runner.invoke(app, ["library", "build", "no-such-library", "--print"])
    assert bad.exit_code == 2 and "unknown env library" in bad.output
