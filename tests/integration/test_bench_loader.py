"""`ldmctl bench loader --quick`: the streaming bench runs end to end, prints its JSON keys, cleans up after itself.

Figures are reported, never asserted (performance is measured, not tested); the test checks the keys, that the
resumed loader reproduced the batches, and that no temporary data is left behind.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ldm_core.cli import app

KEYS = {
    "dataset_gb",
    "loader_transitions_per_s",
    "image_transitions_per_s",
    "peak_rss_mb",
    "rss_growth",
    "cache_hit_rate",
    "bytes_per_transition",
    "resume_exact",
    "baseline_in_memory_transitions_per_s",
    "cpu_s_per_million_transitions",
    "baseline_cpu_s_per_million_transitions",
    "load_average",
}


@pytest.mark.slow  # ~80 s on the shared 2-core VM: five child processes each import torch
def test_bench_loader_quick_prints_every_key_and_cleans_up(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["bench", "loader", "--quick", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert KEYS <= set(out)
    assert out["resume_exact"] is True and out["cache_hit_rate"] is None  # local disk is read in place
    assert out["loader_transitions_per_s"] > 0 and out["peak_rss_mb"] > 0 and out["bytes_per_transition"] > 0
    assert out["cpu_s_per_million_transitions"] > 0 and len(out["load_average"]) == 2
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow  # ~50 s: four child processes each import torch
def test_bench_loader_formats_quick_pairs_both_layouts_and_cleans_up(tmp_path: Path) -> None:
    args = ["bench", "loader", "--formats", "--quick", "--pairs", "1", "--workdir", str(tmp_path)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["list_vs_binary_paired"]["pairs"] == 1 and out["decision"] in ("format 3", "export --format hf")
    assert out["list_transitions_per_s"] > 0 and out["binary_transitions_per_s"] > 0
    assert out["dataset_gb"]["list"] > 0 and out["decode_ms_list_vs_binary_paired"]["median"] > 0
    assert list(tmp_path.iterdir()) == []
