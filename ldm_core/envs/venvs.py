"""Per-library virtual environments: created once from the library's packages, cached by content hash, reused.

Cache: ``$LDM_VENV_CACHE`` or ``~/.cache/ldm/venvs/<hash>``, where the hash covers the Python version and the
sorted requirements. A venv is built under a temporary name and renamed into place when pip succeeded, so a
half-built venv is never reused; concurrent builders of the same venv serialise on a lock file.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from ldm_core.errors import TemporaryError
from ldm_core.settings import runtime
from ldm_core.specs import EnvLibrary


class VenvError(TemporaryError, RuntimeError):
    """The library's virtual environment could not be created (no such Python, or pip failed)."""


def cache_root() -> Path:
    """Where library venvs live."""
    return runtime().venv_cache.expanduser()


def find_python(version: str) -> str:
    """An interpreter of `version` ("3.8"): this one if it matches, else python3.X on PATH, else pyenv's."""
    if f"{sys.version_info.major}.{sys.version_info.minor}" == version:
        return sys.executable
    found = shutil.which(f"python{version}")
    candidates = [found] if found else []
    pyenv_root = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv"))
    candidates += sorted(str(p) for p in pyenv_root.glob(f"versions/{version}.*/bin/python{version}"))
    for exe in candidates:
        try:
            out = subprocess.run(
                [exe, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                capture_output=True,
                text=True,
                timeout=30,
            )
        except (OSError, subprocess.TimeoutExpired):
            continue
        if out.returncode == 0 and out.stdout.strip() == version:
            return exe
    raise VenvError(
        f"no Python {version} interpreter found (looked for python{version} on PATH and in "
        f"{pyenv_root}/versions); install it or change spec.python"
    )


def venv_key(lib: EnvLibrary) -> str:
    """Content hash naming the library's venv."""
    blob = json.dumps({"python": lib.spec.python, "packages": sorted(lib.spec.packages)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def venv_python(venv: Path) -> Path:
    """The interpreter of a venv."""
    return venv / "bin" / "python"


def ensure_venv(lib: EnvLibrary) -> Path:
    """The interpreter of the library's venv, creating the venv (python -m venv + pip install) if needed."""
    root = cache_root()
    target = root / f"{lib.metadata.name}-{venv_key(lib)}"
    if venv_python(target).exists():
        return venv_python(target)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / f"{target.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if venv_python(target).exists():  # built by a concurrent process while we waited
            return venv_python(target)
        _build(lib, target)
    return venv_python(target)


def _run(cmd: list[str], what: str, lib: EnvLibrary) -> None:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=runtime().pip_timeout)
    except subprocess.TimeoutExpired:
        raise VenvError(f"library {lib.metadata.name}: {what} timed out after {runtime().pip_timeout:.0f}s") from None
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        raise VenvError(f"library {lib.metadata.name}: {what} failed (exit {proc.returncode}):\n{tail}")


def _build(lib: EnvLibrary, target: Path) -> None:
    tmp = target.with_name(target.name + ".building")
    shutil.rmtree(tmp, ignore_errors=True)
    python = find_python(lib.spec.python)
    try:
        _run([python, "-m", "venv", str(tmp)], "python -m venv", lib)
        packages = list(lib.spec.packages)
        if not any(p.replace(" ", "").lower().startswith("numpy") for p in packages):
            packages.append("numpy")
        _run(
            [
                str(venv_python(tmp)),
                "-m",
                "pip",
                "install",
                "--disable-pip-version-check",
                "--no-input",
                "-q",
                *packages,
            ],
            f"pip install {' '.join(packages)}",
            lib,
        )
        tmp.rename(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
