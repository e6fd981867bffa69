"""S3Store against a real S3-protocol server (moto) with injected outages through a flaky TCP proxy."""

from __future__ import annotations

import socket
import threading

import boto3
import numpy as np
import pytest

from ldm_core.data.schema import shard_schema
from ldm_core.data.shards import ShardError, StreamArrays, read_stream, to_arrays, write_stream
from ldm_core.storage import ObjectNotFound, StorageError, open_store
from ldm_core.storage_s3 import MIN_PART_SIZE, S3Store
from ldm_core.train.distributed import free_port

moto_server = pytest.importorskip("moto.server")

BUCKET = "ldm-test"


class FlakyProxy:
    """TCP proxy to `target`: the first `fail` connections get an HTTP 503 and are closed (fail=-1: all)."""

    def __init__(self, target: tuple[str, int], fail: int = 0) -> None:
        self.target, self.fail, self.failed = target, fail, 0
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.lock = threading.Lock()
        threading.Thread(target=self._serve, daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        with self.lock:
            refuse = self.fail < 0 or self.failed < self.fail
            if refuse:
                self.failed += 1
        if refuse:
            try:
                conn.recv(65536)
                conn.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            finally:
                conn.close()
            return
        upstream = socket.create_connection(self.target)

        def pipe(a: socket.socket, b: socket.socket) -> None:
            try:
                while data := a.recv(65536):
                    b.sendall(data)
            except OSError:
                pass
            finally:
                for s in (a, b):
                    try:
                        s.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass

        threading.Thread(target=pipe, args=(upstream, conn), daemon=True).start()
        pipe(conn, upstream)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def moto(tmp_path_factory):
    import os

    env = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket=BUCKET)
    yield (host, port), endpoint
    server.stop()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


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
    proxy = FlakyProxy(target, fail=3)
    store = S3Store(BUCKET, "t2", endpoint=proxy.endpoint, retries=5, backoff=0.01)
    store.put_bytes("obj", b"payload")
    assert proxy.failed == 3
    assert store.get_bytes("obj") == b"payload"
    proxy.close()


def test_lasting_outage_fails_clearly_and_leaves_nothing(moto):
    target, endpoint = moto
    proxy = FlakyProxy(target, fail=-1)
    store = S3Store(BUCKET, "t3", endpoint=proxy.endpoint, retries=3, backoff=0.01)
    with pytest.raises(StorageError, match=r"s3://ldm-test/t3/obj.*after 3 attempts"):
        store.put_bytes("obj", b"payload")
    assert proxy.failed == 3
    assert not any(k.startswith("t3/") for k in raw_keys(endpoint))
    proxy.close()


def test_dead_endpoint_fails_clearly():
    port = free_port()  # nothing listens there
    store = S3Store(BUCKET, "t4", endpoint=f"http://127.0.0.1:{port}", retries=2, backoff=0.01)
    with pytest.raises(StorageError, match="after 2 attempts"):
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
    arrays = StreamArrays(obs=np.arange(n * 3, dtype=np.float32).reshape(n, 3), action=np.zeros((n, 1), np.float32),
                          ref_action=np.ones((n, 1), np.float32), reward=np.ones(n, np.float32),
                          terminated=np.arange(n) % 50 == 49, truncated=np.zeros(n, bool),
                          episode=(np.arange(n) // 50).astype(np.int32))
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


def test_refpolicy_run_to_s3_through_outages(moto):
    """A real (tiny) RefPolicyRun writes its shards and manifest to S3 through a proxy that drops the first
    connections; with a lasting outage the run fails with a clear error and leaves nothing."""
    from ldm_core.data.shards import load_manifest
    from ldm_core.pipeline.local import run_refpolicy
    from ldm_core.specs import parse_document

    target, endpoint = moto
    proxy = FlakyProxy(target, fail=2)

    def resource(prefix, ep):
        return parse_document({
            "apiVersion": "ldm.dev/v1alpha1", "kind": "RefPolicyRun", "metadata": {"name": "cp"},
            "spec": {"library": "classic-control", "envId": "CartPole-v1", "candidate": "C1", "budget": 400,
                     "numEnvs": 2, "storage": {"uri": f"s3://{BUCKET}/{prefix}", "endpoint": ep}}})

    import os

    os.environ["LDM_S3_BACKOFF"] = "0.01"
    try:
        summary = run_refpolicy(resource("t7", proxy.endpoint))
        assert proxy.failed == 2
        store = S3Store(BUCKET, "t7", endpoint=endpoint)
        m = load_manifest(store, summary["run_id"])
        assert m.transitions == summary["transitions"] >= 400
        assert sum(s.transitions for s in m.streams) == m.transitions
        table = read_stream(store, m.streams[0])
        assert table.num_rows == m.streams[0].transitions

        dead = FlakyProxy(target, fail=-1)
        with pytest.raises(StorageError, match="s3://ldm-test/t8/runs/.*manifest.json"):
            run_refpolicy(resource("t8", dead.endpoint))
        assert not any(k.startswith("t8/") for k in raw_keys(endpoint))
        dead.close()
    finally:
        os.environ.pop("LDM_S3_BACKOFF", None)
        proxy.close()
