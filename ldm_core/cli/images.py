"""CLI commands of the 'images' area: `ldmctl library build|image`, `ldmctl image build`."""

from __future__ import annotations

from pathlib import Path

import typer

from ldm_core.cli.common import console, fail, print_json_line
from ldm_core.cli.envs import library_app

image_app = typer.Typer(
    help="The project's container images: build them with podman, docker or buildah.", no_args_is_help=True
)
BUILDER_HELP = "podman, docker or buildah (default: $LDM_BUILDER, else the first that answers)"
BASE_HELP = "base image (default: python:<version>-slim); 'local' builds and uses a debootstrap base (podman)"
PROJECT_TARGETS = ("base", "operator", "trainer", "pretrain", "envlib")


def _log(message: str) -> None:
    """Build progress on stderr, never wrapped (the engine commands are long)."""
    console.print(message, soft_wrap=True, highlight=False, markup=False)


def _libraries(names: list[str], files: list[Path], all_builtin: bool) -> list:
    """The EnvLibrary resources named on the command line (built-in names, YAML paths, -f files, --all)."""
    from ldm_core.envs.libraries import builtin_libraries, get_library

    chosen = list(builtin_libraries().values()) if all_builtin else []
    try:
        chosen += [get_library(n) for n in names] + [get_library(str(f)) for f in files]
    except ValueError as exc:
        fail(exc)
    if not chosen:
        fail("name a library (built-in name or EnvLibrary YAML), pass -f LIB.yaml, or --all")
    return chosen


def _registry(push: str | None, registry: str) -> str:
    """The registry prefix images are tagged for: --push REGISTRY (tag and push) or --registry (tag only)."""
    if push and registry and push.rstrip("/") != registry.rstrip("/"):
        fail(f"--push {push} and --registry {registry} name different registries")
    return push or registry


def _resolve_base(base: str | None, engine: str) -> str | None:
    from ldm_core.imagebuild import build_local_base

    return build_local_base(engine, log=_log) if base == "local" else base


@library_app.command("build")
def library_build_cmd(
    names: list[str] = typer.Argument(None, help="built-in library names or EnvLibrary YAML paths"),
    files: list[Path] = typer.Option([], "-f", "--file", help="an EnvLibrary YAML file (repeatable)"),
    all_builtin: bool = typer.Option(False, "--all", help="every built-in library"),
    push: str | None = typer.Option(
        None, "--push", metavar="REGISTRY", help="tag for REGISTRY (e.g. ghcr.io/me) and push there"
    ),
    registry: str = typer.Option("", "--registry", help="tag for this registry prefix without pushing"),
    builder: str | None = typer.Option(None, "--builder", help=BUILDER_HELP),
    base: str | None = typer.Option(None, "--base", help=BASE_HELP),
    print_only: bool = typer.Option(False, "--print", help="print the generated Containerfile, build nothing"),
) -> None:
    """Build each library's env-server image from its EnvLibrary spec, tagged by the spec's digest.

    The tag is the one the operator and the chart resolve an EnvLibrary without `spec.image` to
    (ldm_core/images.py). Prints one JSON line: {built: {name: ref}, failed: {name: error}}.
    """
    from ldm_core.imagebuild import BuildError, build_envlib, detect_engine
    from ldm_core.imagebuild import push as push_image
    from ldm_core.images import envlib_containerfile

    registry = _registry(push, registry)
    libraries = _libraries(names or [], files, all_builtin)
    if print_only:
        for lib in libraries:
            print(envlib_containerfile(lib), end="")  # verbatim: rich would wrap the long lines
        return
    try:
        engine = detect_engine(builder)
        base_image = _resolve_base(base, engine)
    except BuildError as exc:
        fail(exc)
    built, failed = {}, {}
    for lib in libraries:
        name = lib.metadata.name
        try:
            ref = build_envlib(lib, engine, base=base_image, registry=registry, log=_log)
            if push:
                push_image(engine, ref, log=_log)
            built[name] = ref
            console.print(f"[bold green]built[/] {name}: {ref}", highlight=False)
        except BuildError as exc:
            failed[name] = str(exc)
            console.print(f"[bold red]failed[/] {name}: {exc}", highlight=False)
    print_json_line({"built": built, "failed": failed})
    if failed:
        raise typer.Exit(1)


@library_app.command("image")
def library_image_cmd(
    name: str = typer.Argument(..., help="built-in library name or an EnvLibrary YAML path"),
    registry: str = typer.Option("", "--registry", help="registry prefix, e.g. ghcr.io/me ('' for a local name)"),
) -> None:
    """Print the image reference of a library (what `library build` tags and the operator resolves to)."""
    from ldm_core.images import envlib_image_ref

    lib = _libraries([name], [], False)[0]
    print(lib.spec.image or envlib_image_ref(lib, registry))


@image_app.command("build")
def image_build_cmd(
    targets: list[str] = typer.Argument(None, help=f"any of: {', '.join(PROJECT_TARGETS)} (default: all but base)"),
    builder: str | None = typer.Option(None, "--builder", help=BUILDER_HELP),
    base: str | None = typer.Option(None, "--base", help=BASE_HELP),
    tag: str = typer.Option("dev", "--tag", help="tag of the operator, trainer and pretrain images"),
    torch_source: str | None = typer.Option(
        None,
        "--torch-source",
        help="torch for trainer/pretrain: an index URL or a wheel directory (default: the CPU / CUDA index)",
    ),
    library: list[str] = typer.Option(["classic-control"], "--library", help="env library for the envlib target"),
    push: str | None = typer.Option(None, "--push", metavar="REGISTRY", help="tag for REGISTRY and push"),
    registry: str = typer.Option("", "--registry", help="tag for this registry prefix without pushing"),
) -> None:
    """Build the project's images (one builder for podman, docker and buildah); prints one JSON line of refs."""
    from ldm_core.envs.libraries import get_library
    from ldm_core.imagebuild import BuildError, build_envlib, build_local_base, build_project_image, detect_engine
    from ldm_core.imagebuild import push as push_image

    wanted = list(targets or [t for t in PROJECT_TARGETS if t != "base"])
    unknown = [t for t in wanted if t not in PROJECT_TARGETS]
    if unknown:
        fail(f"unknown image {', '.join(unknown)}; choose from {', '.join(PROJECT_TARGETS)}")
    registry = _registry(push, registry)
    refs: dict[str, str] = {}
    try:
        engine = detect_engine(builder)
        if "base" in wanted or base == "local":
            refs["base"] = build_local_base(engine, log=_log)
        base_image = refs.get("base") if base == "local" else base
        for target in [t for t in wanted if t not in ("base", "envlib")]:
            refs[target] = build_project_image(
                target, engine, tag, base=base_image, torch_source=torch_source, registry=registry, log=_log
            )
        if "envlib" in wanted:
            for name in library:
                refs[f"envlib/{name}"] = build_envlib(
                    get_library(name), engine, base=base_image, registry=registry, log=_log
                )
        if push:
            for key, ref in refs.items():
                if key != "base":
                    push_image(engine, ref, log=_log)
    except (BuildError, KeyError) as exc:
        fail(exc)
    print_json_line(refs)


def register(app: typer.Typer) -> None:
    """Add this area's commands: `image …` (the `library build|image` commands join the envs area's group)."""
    app.add_typer(image_app, name="image")
