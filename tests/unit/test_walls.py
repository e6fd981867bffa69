"""The walls that carry load, one test each (issue 25): what each part of the tree may import.

* the transition contract (`ldm_core/transition.py`) is standard library only: the env side, the data side, the
  model and the operator's planner import it without pulling in each other's dependencies;
* the model (`ldm_core/model/`) imports nothing from the env side, and so not gymnasium — it reads transitions
  by the contract, it does not flatten spaces.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from helpers.imports import ROOT, imports_of, sources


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
