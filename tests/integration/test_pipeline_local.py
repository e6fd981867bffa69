"""The local executor's pool: a crashing unit (exception or hard process death) fails alone, with its reason."""

from __future__ import annotations

import os

from ldm_core.pipeline.local import Job, run_jobs
from ldm_core.storage import LocalStore


def ok_unit(path: str, key: str) -> None:
    LocalStore(path).put_bytes(key, b"done")


def raising_unit(path: str, key: str) -> None:
    raise RuntimeError("env exploded at step 3")


def dying_unit(path: str, key: str) -> None:
    os._exit(7)


def test_failures_are_reported_and_the_rest_goes_on(tmp_path):
    storage = {"uri": str(tmp_path)}
    jobs = [Job("ok-1", ok_unit, (str(tmp_path), "a")),
            Job("raises", raising_unit, (str(tmp_path), "b"), (storage, "failed/raises.json")),
            Job("dies", dying_unit, (str(tmp_path), "c"), (storage, "failed/dies.json")),
            Job("ok-2", ok_unit, (str(tmp_path), "d"))]
    failed = run_jobs(jobs, parallelism=2, title="test")
    store = LocalStore(tmp_path)
    assert store.get_bytes("a") == b"done" and store.get_bytes("d") == b"done"
    assert failed == {"raises": "RuntimeError: env exploded at step 3",
                      "dies": "worker process died (exit code 7)"}
    assert "env exploded" in store.get_json("failed/raises.json")["traceback"]
    assert store.get_json("failed/dies.json")["error"] == "worker process died (exit code 7)"
