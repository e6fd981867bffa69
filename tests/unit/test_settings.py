"""One runtime settings model, one default per variable, one table (issue 25 item 4).

`LDM_RETRY_BACKOFF_S` defaulted to 1 s in the local executor and 30 s in ClusterSettings; each reader parsed its
variable its own way, some at import time. Now the runtime model (`ldm_core.settings`) and ClusterSettings hold
every default, a variable read by both has the same one, and docs/settings.md lists every `LDM_*` variable the
code reads, once, with the default the code has.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ldm_core.kube.settings import ClusterSettings
from ldm_core.settings import ENV_PREFIX, RuntimeSettings, SettingsError, runtime

ROOT = Path(__file__).resolve().parents[2]
TABLE = ROOT / "docs" / "settings.md"


def _code_variables() -> set[str]:
    names = set()
    for path in [*(ROOT / "ldm_core").rglob("*.py"), *(ROOT / "operator").rglob("*.py")]:
        if "testing" in path.parts:
            continue
        names.update(re.findall(r"\bLDM_[A-Z][A-Z0-9_]*[A-Z0-9]\b", path.read_text()))
    for model in (RuntimeSettings, ClusterSettings):
        names.update(ENV_PREFIX + field.upper() for field in model.model_fields)
    return names


def _table() -> dict[str, str]:
    rows = {}
    for line in TABLE.read_text().splitlines():
        m = re.match(r"\| `(LDM_[A-Z0-9_]+)` \| ([^|]*) \|", line)
        if m:
            assert m.group(1) not in rows, f"{m.group(1)} is in the table twice"
            rows[m.group(1)] = m.group(2).strip()
    return rows


def test_a_variable_read_by_both_models_has_one_default():
    for name in set(RuntimeSettings.model_fields) & set(ClusterSettings.model_fields):
        assert RuntimeSettings.model_fields[name].default == ClusterSettings.model_fields[name].default, name


def test_every_variable_the_code_reads_is_in_the_one_table():
    table = _table()
    missing = sorted(_code_variables() - set(table))
    assert not missing, f"not in docs/settings.md: {missing}"


@pytest.mark.parametrize("model", [RuntimeSettings, ClusterSettings])
def test_the_table_gives_the_models_defaults(model):
    table = _table()
    for name, field in model.model_fields.items():
        if field.default_factory is not None:
            continue
        shown = table[ENV_PREFIX + name.upper()].strip("`")
        assert shown == (str(field.default) if field.default not in ("", None) else shown), (name, shown)


def test_runtime_settings_are_read_once_and_a_bad_value_is_named(monkeypatch):
    runtime.cache_clear()
    monkeypatch.setenv("LDM_LEASE_TTL", "7")
    first = runtime()
    monkeypatch.setenv("LDM_LEASE_TTL", "8")
    assert runtime() is first and first.lease_ttl == 7.0
    runtime.cache_clear()
    monkeypatch.setenv("LDM_MAX_RETRIES", "many")
    with pytest.raises(SettingsError, match="LDM_MAX_RETRIES='many'"):
        runtime()
    runtime.cache_clear()


def test_the_local_executor_reads_its_retries_when_it_starts(monkeypatch):
    """It read them when its module was imported: a variable set later was ignored."""
    from ldm_core.pipeline.local import LocalExecutor

    monkeypatch.setenv("LDM_RETRY_BACKOFF_S", "0.25")
    monkeypatch.setenv("LDM_MAX_RETRIES", "4")
    runtime.cache_clear()
    executor = LocalExecutor([])
    assert (executor.max_retries, executor.backoff_s) == (4, 0.25)
    runtime.cache_clear()
