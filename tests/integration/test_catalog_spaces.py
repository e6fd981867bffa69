"""The spaces the built-in catalog stores (ldm_core/envs/catalog/spaces.json) are those of the real envs.

Each library's envs are made through the Environments API, as a run makes them, and their spaces compared with
the file; a mismatch says to regenerate it with `ldmctl library spaces --write`. Atari (60 envs) and the legacy
gym 0.26 library (a Python 3.8 venv) are slow: `-m slow`.
"""

from __future__ import annotations

import pytest

from ldm_core.envs.catalog_spaces import builtin_spaces, real_spaces
from ldm_core.envs.libraries import builtin_libraries

SLOW = {"atari", "legacy-gym26"}


def test_every_builtin_library_has_stored_spaces():
    assert sorted(builtin_spaces()) == sorted(builtin_libraries())


@pytest.mark.parametrize(
    "library",
    [pytest.param(name, marks=[pytest.mark.slow] if name in SLOW else []) for name in sorted(builtin_libraries())],
)
def test_the_stored_spaces_are_those_of_the_real_envs(library):
    stored = builtin_spaces()[library]
    real = real_spaces(library)
    assert sorted(real) == sorted(stored), "the library selects other envs: run `ldmctl library spaces --write`"
    for env_id, spaces in real.items():
        assert spaces == stored[env_id], f"{library}/{env_id}: run `ldmctl library spaces --write`"
