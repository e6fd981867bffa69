"""S3Store against a real S3-protocol server (moto) with injected outages through a flaky TCP proxy."""

from __future__ import annotations

import time

import boto3
import numpy as np
import pytest
from helpers.tcp_proxy import TcpProxy

from ldm_core.data.schema import shard_schema
from ldm_core.data.shards import ShardError, StreamArrays, read_stream, to_arrays, write_stream
from ldm_core.settings import runtime
from ldm_core.storage import ObjectNotFound, StorageError, open_store
from ldm_core.storage_s3 import MIN_PART_SIZE, S3Store
from ldm_core.train.distributed import free_port

BUCKET = "ldm-test"


@pytest.fixture(scope="module")
def moto(moto_s3):
    """The moto server with this module's bucket: ((host, port), endpoint)."""
    return moto_s3(BUCKET)


def raw_keys(endpoint: str) -> list[str]:
    res = boto3.client("s3", endpoint_url=endpoint).list_objects_v2(Bucket=BUCKET)
    return [o["Key"] for o in res.get("Contents", [])]


def test_roundtrip_and_prefix(moto):
    _, endpoint = moto
    store = open_store(f"s3://{BUCKET}/t1", endpoint=endpoint)
    store.put_bytes("a/b.bin", b"hello")
    store.put_json("a/c.json", {"x": 1})
    assert store.get_bytes("a/b.bin") == b"hello" and store.get_json("a/c.json") == {"x": 1}
    assert store.exists("a/b.bin") and not store.exists("a/zzz")
    assert store.list("a/") == ["a/b.bin", "a/c.json"]
    assert store.sub("a").list() == ["b.bin", "c.json"]
    with pytest.raises(ObjectNotFound, match="s3://ldm-test/t1/nope"):
        store.get_bytes("nope")
    store.delete("a/b.bin")
    assert store.list("a/") == ["a/c.json"]


def test_transient_outage_is_retried(moto):
    target, endpoint = moto
    proxy = TcpProxy(target, fail=3)
    store = S3Store(BUCKET, "t2", endpoint=proxy.endpoint, max_attempts=5)
    store.put_bytes("obj", b"payload")
    assert proxy.failed == 3
    assert store.get_bytes("obj") == b"payload"
    proxy.close()


def test_lasting_outage_fails_clearly_and_leaves_nothing(moto):
    target, endpoint = moto
    proxy = TcpProxy(target, fail=-1)
    store = S3Store(BUCKET, "t3", endpoint=proxy.endpoint, max_attempts=3, retry_window=0)
    with pytest.raises(StorageError, match=r"s3://ldm-test/t3/obj.*and 3 attempts.*kept at"):
        store.put_bytes("obj", b"payload")
    assert proxy.failed == 3
    assert not any(k.startswith("t3/") for k in raw_keys(endpoint))
    proxy.close()


def test_dead_endpoint_fails_clearly():
    port = free_port()  # nothing listens there
    store = S3Store(BUCKET, "t4", endpoint=f"http://127.0.0.1:{port}", max_attempts=2, retry_window=0)
    with pytest.raises(StorageError, match="and 2 attempts"):
        store.get_bytes("x")


def test_multipart_roundtrip_and_failed_upload_invisible(moto):
    target, endpoint = moto
    data = np.random.default_rng(0).bytes(2 * MIN_PART_SIZE + 1234)
    store = S3Store(BUCKET, "t5", endpoint=endpoint, multipart_threshold=MIN_PART_SIZE)
    store.put_bytes("big", data)
    assert store.get_bytes("big") == data

    class Boom(RuntimeError):
        pass

    calls = {"n": 0}
    real = store.client.upload_part

    def flaky_upload_part(**kw):  # the 2nd part hits a lasting outage
        calls["n"] += 1
        if calls["n"] == 2:
            raise Boom("connection lost for good")
        return real(**kw)

    store.client.upload_part = flaky_upload_part
    with pytest.raises(StorageError):
        store.put_bytes("big2", data)
    assert "t5/big2" not in raw_keys(endpoint)
    uploads = boto3.client("s3", endpoint_url=endpoint).list_multipart_uploads(Bucket=BUCKET).get("Uploads", [])
    assert not [u for u in uploads if u["Key"] == "t5/big2"], "the failed upload was aborted"


def test_shards_on_s3_and_corruption_detected(moto):
    _, endpoint = moto
    store = open_store(f"s3://{BUCKET}/t6", endpoint=endpoint)
    n = 500
    arrays = StreamArrays(
        obs=np.arange(n * 3, dtype=np.float32).reshape(n, 3),
        action=np.zeros((n, 1), np.float32),
        ref_action=np.ones((n, 1), np.float32),
        reward=np.ones(n, np.float32),
        terminated=np.arange(n) % 50 == 49,
        truncated=np.zeros(n, bool),
        episode=(np.arange(n) // 50).astype(np.int32),
    )
    info = write_stream(store, "run1", 0, arrays, 3, 1, rows_per_shard=200)
    assert [s.rows for s in info.shards] == [200, 200, 100] and info.episodes == 10
    back = to_arrays(read_stream(store, info, shard_schema(3, 1, False)))
    np.testing.assert_array_equal(back.obs, arrays.obs)
    np.testing.assert_array_equal(back.terminated, arrays.terminated)
    # pyarrow's own S3 filesystem reads the same object
    fs = store.arrow_filesystem()
    with fs.open_input_file(store.arrow_path(info.shards[0].key)) as fh:
        assert fh.size() > 0
    store.put_bytes(info.shards[1].key, b"garbage")
    with pytest.raises(ShardError, match="shard-1.parquet is corrupt"):
        read_stream(store, info)
    store.delete(info.shards[2].key)
    info.shards.pop(1)
    with pytest.raises(ShardError, match="shard-2.parquet is missing"):
        read_stream(store, info)


def test_refpolicy_run_to_s3_through_outages(moto, monkeypatch):
    """A real (tiny) RefPolicyRun writes its shards and manifest to S3 through a proxy that drops the first
    connections; with a lasting outage the run fails with a clear error and leaves nothing."""
    from ldm_core.data.shards import load_manifest
    from ldm_core.pipeline.local import run_refpolicy
    from ldm_core.specs import parse_document

    target, endpoint = moto
    proxy = TcpProxy(target, fail=2)

    def resource(prefix, ep):
        return parse_document(
            {
                "apiVersion": "ldm.dev/v1alpha1",
                "kind": "RefPolicyRun",
                "metadata": {"name": "cp"},
                "spec": {
                    "library": "classic-control",
                    "envId": "CartPole-v1",
                    "candidate": "C1",
                    "budget": 400,
                    "numEnvs": 2,
                    "storage": {"uri": f"s3://{BUCKET}/{prefix}", "endpoint": ep},
                },
            }
        )

    try:
        summary = run_refpolicy(resource("t7", proxy.endpoint))
        assert proxy.failed == 2
        store = S3Store(BUCKET, "t7", endpoint=endpoint)
        m = load_manifest(store, summary["run_id"])
        assert m.transitions == summary["transitions"] >= 400
        assert sum(s.transitions for s in m.streams) == m.transitions
        table = read_stream(store, m.streams[0])
        assert table.num_rows == m.streams[0].transitions

        dead = TcpProxy(target, fail=-1)
        monkeypatch.setenv("LDM_S3_RETRY_WINDOW", "0")
        monkeypatch.setenv("LDM_S3_MAX_ATTEMPTS", "2")
        runtime.cache_clear()  # the process read its settings during the first run: it reads them again
        t0 = time.monotonic()
        with pytest.raises(StorageError, match="s3://ldm-test/t8/runs/.*manifest.json"):
            run_refpolicy(resource("t8", dead.endpoint))
        assert time.monotonic() - t0 < 60, "the lasting outage failed within the retry window it was given"
        assert not any(k.startswith("t8/") for k in raw_keys(endpoint))
        dead.close()
    finally:
        proxy.close()


def test_outage_longer_than_botocore_retries_is_survived(moto):
    """The fault of issue 15: a proxy cut for 8 s (more than the ~6 s that lost a trial's result before) while
    objects are written and read; the retry window rides it out and nothing is lost."""
    target, _ = moto
    proxy = TcpProxy(target)
    store = S3Store(BUCKET, "t9", endpoint=proxy.endpoint, max_attempts=3, retry_window=60)
    store.put_json("before.json", {"ok": 1})
    proxy.cut(8.0)
    t0 = time.monotonic()
    store.put_json("trial.json", {"score": 1.5})
    waited = time.monotonic() - t0
    assert proxy.reset > 0 and waited >= 6.0, "the write really met the outage"
    assert store.get_json("trial.json") == {"score": 1.5} and store.list() == ["before.json", "trial.json"]
    proxy.close()


def test_failed_write_is_kept_locally_and_published_by_the_next_run(moto):
    target, endpoint = moto
    proxy = TcpProxy(target, fail=-1)
    down = S3Store(BUCKET, "t10", endpoint=proxy.endpoint, max_attempts=2, retry_window=0)
    with pytest.raises(StorageError, match=r"t10/trials/a.json.*kept at .* written by the next run"):
        down.put_json("trials/a.json", {"score": 2.0})
    with pytest.raises(StorageError):
        down.put_json("trials/b.json", {"score": 3.0})
    proxy.close()
    # meanwhile another run wrote b: the spooled (older) b must not replace it
    boto3.client("s3", endpoint_url=endpoint).put_object(Bucket=BUCKET, Key="t10/trials/b.json", Body=b'"newer"')
    up = S3Store(BUCKET, "t10", endpoint=endpoint)
    assert up.exists("trials/a.json"), "the spooled result is published before the store answers"
    assert up.get_json("trials/a.json") == {"score": 2.0} and up.get_json("trials/b.json") == "newer"
    assert up.publish_spool() == []


def test_conditional_writes(moto):
    _, endpoint = moto
    store = S3Store(BUCKET, "t11", endpoint=endpoint)
    assert store.put_if("k", b"one", None)
    assert not store.put_if("k", b"two", None), "If-None-Match: * refuses an existing object"
    data, version = store.get_versioned("k")
    assert data == b"one"
    assert store.put_if("k", b"three", version)
    assert not store.put_if("k", b"four", version), "If-Match refuses a version that is gone"
    assert store.get_bytes("k") == b"three"
    assert not store.delete_if("k", version) and store.delete_if("k", store.get_versioned("k")[1])
    assert not store.exists("k")


def test_concurrent_claims_on_s3_run_each_unit_once(moto):
    from concurrent.futures import ThreadPoolExecutor

    from ldm_core.leases import run_claimed

    _, endpoint = moto
    units = [f"sweeps/s/trials/u{i}.json" for i in range(8)]
    ran: list[tuple[int, str]] = []

    def runner(who: int) -> None:
        store = S3Store(BUCKET, "t12", endpoint=endpoint)  # its own client, as another run would have
        for key in units[:: 1 if who == 0 else -1]:

            def unit(key: str = key) -> None:
                ran.append((who, key))
                time.sleep(0.05)
                store.put_json(key, {"by": who})

            run_claimed(store, key, unit, ttl=10)

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(runner, (0, 1)))
    assert sorted(k for _, k in ran) == sorted(units) and {w for w, _ in ran} == {0, 1}
    assert S3Store(BUCKET, "t12", endpoint=endpoint).list("leases/") == []


def _claim_forever(endpoint: str, prefix: str) -> None:
    """A worker (SIGTERM → SystemExit, as local workers and Jobs) claiming units on S3 one after another."""
    from ldm_core import procs
    from ldm_core.leases import run_claimed

    procs.exit_on_sigterm()
    store = S3Store(BUCKET, prefix, endpoint=endpoint)
    i = 0
    while True:
        key = f"sweeps/s/trials/u{i}.json"
        run_claimed(store, key, lambda key=key: store.put_json(key, {}), ttl=30)
        i += 1


def test_a_stop_while_a_lease_is_claimed_or_released_leaves_no_lease(moto):
    """Issue 28 item 13: Ctrl-C with an S3 store left a lease object in 2 of 3 tries (the stop came while the lease
    was being claimed). The claim and the release hold off the stop, which comes right after them."""
    import multiprocessing as mp
    import os
    import signal

    _, endpoint = moto
    ctx = mp.get_context("spawn")
    for attempt in range(3):
        prefix = f"t13-{attempt}"
        worker = ctx.Process(target=_claim_forever, args=(endpoint, prefix))
        worker.start()
        store = S3Store(BUCKET, prefix, endpoint=endpoint)
        deadline = time.monotonic() + 60
        while len(store.list("sweeps/")) < 5 + attempt:  # claiming, running and releasing units
            assert worker.is_alive() and time.monotonic() < deadline
            time.sleep(0.02)
        os.kill(worker.pid, signal.SIGTERM)
        worker.join(10)
        assert worker.exitcode == 128 + signal.SIGTERM, worker.exitcode
        assert store.list("leases/") == [], f"try {attempt + 1}: a lease was left"


def test_a_failure_record_is_not_spooled(moto):
    """Issue 28 item 13: a failure record spooled during an outage was published by a later run, after the unit
    had succeeded (its record deleted): it then stayed in the bucket. A failure record is about one attempt, so
    one that cannot be written is dropped, not kept for later."""
    from ldm_core.layout import run_failure_key, trial_failure_key

    target, _ = moto
    proxy = TcpProxy(target, fail=-1)
    down = S3Store(BUCKET, "t14", endpoint=proxy.endpoint, max_attempts=2, retry_window=0)
    for key in (trial_failure_key("s", "t1"), run_failure_key("r1")):
        with pytest.raises(StorageError) as info:
            down.put_json(key, {"error": "x"})
        assert "kept at" not in str(info.value)
    proxy.close()
    assert down.publish_spool() == []


def test_a_run_whose_lease_was_taken_over_is_told_and_leaves_the_records_alone(moto):
    """Issue 28 item 13: a run whose lease was taken over was not told and still deleted `runs/<id>/failed.json`
    (the new holder's). Its renewals fail (the store is cut off from it), the lease expires, another run takes
    it over; when the store comes back the run's unit ends with LeaseLost, and no failure record is written or
    deleted for it."""
    import threading

    from ldm_core.layout import run_failure_key
    from ldm_core.leases import Lease, LeaseLost, run_claimed, try_acquire
    from ldm_core.pipeline.units import Unit
    from ldm_core.pipeline.worker import record_failure

    target, endpoint = moto
    proxy = TcpProxy(target)
    mine = S3Store(BUCKET, "t15", endpoint=proxy.endpoint, max_attempts=1, retry_window=0)
    other = S3Store(BUCKET, "t15", endpoint=endpoint)
    done_key, failure_key = "runs/r1/manifest.json", run_failure_key("r1")
    theirs = {"error": "the new holder's own failure record"}

    def takeover() -> None:
        time.sleep(2.0)  # the lease (ttl 1.5 s) expired: its renewals met the cut
        assert isinstance(try_acquire(other, done_key, ttl=30), Lease)
        other.put_json(failure_key, theirs)

    def unit() -> None:
        proxy.cut(2.6)
        thief = threading.Thread(target=takeover)
        thief.start()
        thief.join()
        time.sleep(1.5)  # the store is back: the next renewal finds another owner

    with pytest.raises(LeaseLost, match="taken over"):
        run_claimed(mine, done_key, unit, ttl=1.5)
    record_failure(mine, Unit("refrun", "refrun", {}, done_key, failure_key), LeaseLost("taken over"))
    assert other.get_json(failure_key) == theirs
    proxy.close()
