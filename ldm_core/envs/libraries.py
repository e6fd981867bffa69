"""The library catalog: built-in `EnvLibrary` resources (YAML files in `ldm_core/envs/catalog/`) and lookups."""

from __future__ import annotations

import functools
from importlib import resources as importlib_resources
from pathlib import Path

import yaml

from ldm_core.specs import EnvLibrary, SpecError, load_documents, parse_document

CATALOG_PACKAGE = "ldm_core.envs.catalog"


@functools.lru_cache(maxsize=1)
def builtin_libraries() -> dict[str, EnvLibrary]:
    """The built-in libraries by name (parsed once from the packaged YAML files)."""
    out: dict[str, EnvLibrary] = {}
    for entry in sorted(importlib_resources.files(CATALOG_PACKAGE).iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".yaml"):
            lib = parse_document(yaml.safe_load(entry.read_text()), source=f"catalog/{entry.name}")
            assert isinstance(lib, EnvLibrary)
            out[lib.metadata.name] = lib
    return out


def list_libraries() -> list[str]:
    """Names of the built-in libraries, sorted."""
    return sorted(builtin_libraries())


def get_library(name: str | EnvLibrary) -> EnvLibrary:
    """A built-in library by name, an `EnvLibrary` YAML file by path, or an `EnvLibrary` passed through."""
    if isinstance(name, EnvLibrary):
        return name
    libs = builtin_libraries()
    if name in libs:
        return libs[name]
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        docs = [d for d in load_documents(path) if isinstance(d, EnvLibrary)]
        if len(docs) != 1:
            raise SpecError(f"{path}: expected exactly one EnvLibrary document, found {len(docs)}")
        return docs[0]
    raise SpecError(f"unknown env library {name!r}; built-in: {', '.join(libs)} (or pass an EnvLibrary YAML path)")
