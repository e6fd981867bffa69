"""The spaces of the built-in catalog's envs, kept as data (`ldm_core/envs/catalog/spaces.json`), so that a spec
can be checked against them before anything runs (`--dry-run` refuses C12/SAC on a Discrete env without a probe).

The file is generated from the real envs, through the Environments API as a run sees them, by
``ldmctl library spaces --write``; `tests/integration/test_catalog_spaces.py` checks that it still matches them.
A probe catalog in the store, where there is one, is what the checks read first: it holds what this machine's
versions of the libraries really give.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Iterable
from importlib import resources as importlib_resources
from pathlib import Path
from typing import Any

CATALOG_PACKAGE = "ldm_core.envs.catalog"
SPACES_FILE = "spaces.json"
GENERATED_BY = "ldmctl library spaces --write"


@functools.lru_cache(maxsize=1)
def builtin_spaces() -> dict[str, dict[str, dict[str, Any]]]:
    """{library: {env id: {"observation_space", "action_space"}}} (the wire's JSON form of a space), read once."""
    entry = importlib_resources.files(CATALOG_PACKAGE) / SPACES_FILE
    return json.loads(entry.read_text())["libraries"]


def env_spaces(library: str, env_id: str) -> dict[str, Any] | None:
    """The stored spaces of a built-in library's env as a record ``{id, observation_space, action_space}``, or
    None when the file does not hold it."""
    spaces = builtin_spaces().get(library, {}).get(env_id)
    return None if spaces is None else {"id": env_id, **spaces}


def real_spaces(library: str, log: Callable[[str], None] | None = None) -> dict[str, dict[str, Any]]:
    """The spaces of every env `library` selects, as its own server describes them (in this process where the
    library runs on this interpreter's gymnasium, else with the library's own isolation)."""
    from ldm_core.envs import wire
    from ldm_core.envs.launch import enumerate_envs, make_env
    from ldm_core.envs.libraries import get_library

    lib = get_library(library)
    isolation = "inprocess" if lib.spec.isolation != "venv" else None
    out: dict[str, dict[str, Any]] = {}
    for env_id in enumerate_envs(lib, isolation=isolation):
        env = make_env(lib, env_id, isolation=isolation)
        try:
            out[env_id] = {
                "observation_space": wire.space_to_json(env.observation_space),
                "action_space": wire.space_to_json(env.action_space),
            }
        finally:
            env.close()
        if log is not None:
            log(f"{library}: {env_id}")
    return out


def generate(libraries: Iterable[str], log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The content of the spaces file for `libraries`; a library that cannot be made here is left out (and
    logged), so that the file holds only what was read from a real env."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name in sorted(libraries):
        try:
            out[name] = real_spaces(name, log)
        except Exception as exc:  # a library this machine cannot run: its envs stay without stored spaces
            if log is not None:
                log(f"{name}: left out: {type(exc).__name__}: {exc}")
    return {"generatedBy": GENERATED_BY, "libraries": out}


def write(content: dict[str, Any]) -> Path:
    """Write the spaces file into the package's catalog folder (a source checkout) → its path."""
    path = Path(str(importlib_resources.files(CATALOG_PACKAGE) / SPACES_FILE))
    path.write_text(json.dumps(content, indent=1, sort_keys=True) + "\n")
    builtin_spaces.cache_clear()
    return path
