"""The local executor's pool: a crashing unit (exception or hard process death) fails alone, with its reason."""

from __future__ import annotations

import os
import time

import pytest
from helpers.pool import run_calls

from ldm_core.pipeline.local import cpu_shares
from ldm_core.storage import LocalStore


def ok_unit(path: str, key: str) -> None:
    LocalStore(path).put_bytes(key, b"done")


def raising_unit(path: str, key: str) -> None:
    raise RuntimeError("env exploded at step 3")


def dying_unit(path: str, key: str) -> None:
    os._exit(7)


def affinity_unit(path: str, key: str) -> None:
    time.sleep(0.3)  # both units run at once
    LocalStore(path).put_json(key, sorted(os.sched_getaffinity(0)))


def test_failures_are_reported_and_the_rest_goes_on(tmp_path):
    storage = {"uri": str(tmp_path)}
    calls = [
        ("ok-1", ok_unit, (str(tmp_path), "a"), None),
        ("raises", raising_unit, (str(tmp_path), "b"), (storage, "failed/raises.json")),
        ("dies", dying_unit, (str(tmp_path), "c"), (storage, "failed/dies.json")),
        ("ok-2", ok_unit, (str(tmp_path), "d"), None),
    ]
    failed = run_calls(calls, width=2)
    store = LocalStore(tmp_path)
    assert store.get_bytes("a") == b"done" and store.get_bytes("d") == b"done"
    assert failed == {"raises": "RuntimeError: env exploded at step 3", "dies": "worker process died (exit code 7)"}
    assert not store.exists("failed/raises.json")  # the worker reported its own error line (run_unit records)
    assert store.get_json("failed/dies.json")["error"] == "worker process died (exit code 7)"


needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")


@needs_affinity
@pytest.mark.parametrize(
    "cpus,width,expected",
    [
        ([0, 1], 2, [{0}, {1}]),
        ([0, 1, 2, 3, 4, 5, 6, 7], 2, [{0, 1, 2, 3}, {4, 5, 6, 7}]),
        ([0, 1, 2, 3, 4], 2, [{0, 1}, {2, 3}]),
        ([0, 1], 3, [{0}, {1}, {0}]),
        ([0, 1], 1, None),
    ],
)
def test_cpu_shares_split_the_cpus_evenly(monkeypatch, cpus, width, expected):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(cpus))
    assert cpu_shares(width) == expected


@needs_affinity
def test_units_running_at_once_get_their_own_cpu_shares(tmp_path):
    shares = cpu_shares(2)
    if shares is None or len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs two CPUs")
    failed = run_calls([(k, affinity_unit, (str(tmp_path), k), None) for k in ("a", "b")], width=2)
    store = LocalStore(tmp_path)
    assert not failed
    assert sorted([set(store.get_json("a")), set(store.get_json("b"))], key=min) == shares
