"""The walls that carry load, one test each (issue 25): what each part of the tree may import.

* the transition contract (`ldm_core/transition.py`) is standard library only: the env side, the data side, the
  model and the operator's planner import it without pulling in each other's dependencies;
* the model (`ldm_core/model/`) imports nothing from the env side, and so not gymnasium — it reads transitions
  by the contract, it does not flatten spaces;
* the operator imports the unit contract (`ldm_core/pipeline/units.py`), never the workers that run units
  (`ldm_core/pipeline/worker.py`, the local executor); its heavy-import block: test_operator_light_imports.py;
* the env server (`ldm_core/envs/server.py`, `ldm_core/envs/wire/`) runs in a library's own venv: Python 3.8
  syntax, and at import only the standard library, numpy and the wire package (the library's gym is imported by
  the requests that need it);
* the declared test kits (`ldm_core/testing/`) serve the tests and the benches only: no product module imports
  them;
* no import cycle among the modules of `ldm_core` (every import counted, also those inside functions), but the
  one lazily loaded backend: `open_store` imports `storage_s3` (boto3) only for an `s3://` URI, and `storage_s3`
  builds on `storage`'s Store.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from helpers.imports import ROOT, cycles, import_graph, imports_of, sources


def test_the_transition_contract_is_standard_library_only():
    names = imports_of(ROOT / "ldm_core/transition.py")
    foreign = {n for n in names if n.split(".")[0] not in sys.stdlib_module_names and n != "__future__"}
    assert foreign == set()


def test_the_model_imports_nothing_from_the_env_side():
    crossing = {
        f"{path.relative_to(ROOT)}: {name}"
        for path in sources("ldm_core/model")
        for name in imports_of(path)
        if name.startswith(("ldm_core.envs", "gymnasium", "gym.")) or name == "gym"
    }
    assert crossing == set()


def test_the_model_loads_with_gymnasium_unimportable():
    code = (
        "import sys\n"
        "for m in ('gymnasium', 'gym'): sys.modules[m] = None\n"
        "import ldm_core.model.ldm, ldm_core.model.tokenizer, ldm_core.model.checkpoint, ldm_core.model.presets\n"
        "print(sorted(m for m in sys.modules if m.startswith('ldm_core.envs')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=Path(ROOT))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


HEAVY = ("gymnasium", "gym", "scipy", "pyarrow", "torch", "stable_baselines3", "sb3_contrib", "numpy")
LIGHT = [
    "ldm_core.errors",
    "ldm_core.transition",
    "ldm_core.layout",
    "ldm_core.storage",
    "ldm_core.leases",
    "ldm_core.pipeline.machine",
    "ldm_core.pipeline.plan",
    "ldm_core.pipeline.units",
    "ldm_core.autorl.candidates",
    "ldm_core.autorl.selection",
    "ldm_core.data.manifests",
    *(f"ldm_core.specs.{p.stem}" for p in sources("ldm_core/specs")),
    *(f"ldm_core.kube.{p.stem}" for p in sources("ldm_core/kube")),
]


def test_the_light_modules_load_with_the_heavy_libraries_blocked():
    # the README's table of walls: what the operator may import
    code = (
        f"import importlib, sys\nfor m in {HEAVY!r}: sys.modules[m] = None\n"
        f"for m in {LIGHT!r}: importlib.import_module(m)\n"
        "print(sorted(m for m in sys.modules if m.startswith('ldm_core.pipeline.worker')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_operator_imports_no_worker():
    workers = ("ldm_core.pipeline.worker", "ldm_core.pipeline.local")
    crossing = {
        f"{path.relative_to(ROOT)}: {name}"
        for path in sources("operator/ldm_operator")
        for name in imports_of(path)
        if name.startswith(workers)
    }
    assert crossing == set()
    code = (
        "import sys; import ldm_operator.__main__, ldm_operator.handlers, ldm_operator.reconcile, "
        "ldm_operator.watch; print(sorted(m for m in sys.modules if m.startswith(('ldm_core.pipeline.worker', "
        "'ldm_core.pipeline.local'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


ENV_SERVER = [ROOT / "ldm_core/envs/server.py", *sources("ldm_core/envs/wire")]


def test_the_env_server_is_python_3_8_and_stdlib_plus_numpy():
    for path in ENV_SERVER:
        ast.parse(path.read_text(), filename=str(path), feature_version=(3, 8))  # a SyntaxError names the line
        eager = imports_of(path, eager_only=True)
        foreign = {
            n
            for n in eager
            if n.split(".")[0] not in sys.stdlib_module_names
            and n.split(".")[0] != "numpy"
            and not n.startswith("ldm_core.envs.wire")
            and n != "ldm_core.envs"
        }
        assert foreign == set(), path


def test_only_the_benches_import_the_test_kits():
    crossing = {
        f"{path.relative_to(ROOT)}: {name}"
        for folder in ("ldm_core", "operator/ldm_operator")
        for path in sources(folder)
        if not str(path.relative_to(ROOT)).startswith(("ldm_core/testing/", "ldm_core/bench/", "ldm_core/cli/bench.py"))
        for name in imports_of(path)
        if name.startswith("ldm_core.testing")
    }
    assert crossing == set()


LAZY_BACKENDS = [["ldm_core.storage", "ldm_core.storage_s3"]]


def test_no_import_cycle():
    assert [c for c in cycles(import_graph("ldm_core")) if c not in LAZY_BACKENDS] == []
