"""Spec documents more than one test module applies."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# A library that is not built in: legacy gym 0.26 with numpy < 2 on Python 3.8, in its own venv (locally) or its
# own image (on a cluster). `STORE` stands for the test's store URI.
USER_LIBRARY = """\
apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata: {name: my-gym26}
spec:
  packages: ["gym==0.26.2", "numpy>=1.17,<2"]
  python: "3.8"
  isolation: venv
  api: gym26
  envIds: [CartPole-v1]
  storage: {uri: STORE}
"""


def apply_library(path: Path, capsys: Any, name: str, env_ids: list[str], store: Path) -> tuple[int, str]:
    """Write an EnvLibrary `name` of `env_ids` on `store` to `path` and `ldmctl apply -f path --local` it in this
    process → (exit status, its stderr on one line)."""
    from ldm_core.cli import app
    from ldm_core.cli.common import run_cli

    path.write_text(
        f"apiVersion: ldm.dev/v1alpha1\nkind: EnvLibrary\nmetadata: {{name: {name}}}\n"
        f"spec: {{envIds: {json.dumps(env_ids)}, storage: {{uri: {store}}}}}\n"
    )
    code = run_cli(app, ["apply", "-f", str(path), "--local"])
    return code, " ".join(capsys.readouterr().err.split())
