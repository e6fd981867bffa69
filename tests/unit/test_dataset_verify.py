"""`ldmctl dataset verify` / `show` name each bad object of a dataset; a copied or moved store reads itself."""

from __future__ import annotations

import shutil

from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.cli.common import run_cli
from ldm_core.data.schema import RunManifest
from ldm_core.data.verify import dataset_store_uri, verify_dataset
from ldm_core.data.windows import WindowDataset, open_manifest
from ldm_core.storage import LocalStore
from ldm_core.testing.sample_data import write_synthetic_dataset


def make(tmp_path):
    store = LocalStore(tmp_path / "store")
    write_synthetic_dataset(store, runs=2, streams=2, steps=300, obs_dims=3, act_dims=2, name="ds")
    return store


def cli(*args: str):
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, " ".join(res.output.split())


def first_shard(store: LocalStore) -> str:
    run = RunManifest.model_validate(store.get_json("runs/synthetic-1/manifest.json"))
    return run.streams[1].shards[0].key


def test_verify_passes_a_sound_dataset(tmp_path):
    store = make(tmp_path)
    report = verify_dataset(store, "ds")
    assert report.ok and report.runs == 2 and report.shards >= 4 and report.transitions == 2 * 2 * 300
    code, out = cli("dataset", "verify", "ds", "--store", store.uri)
    assert code == 0 and "2 runs (of 2)" in out and "1,200 transitions verified: ok" in out


def test_corrupt_shard_is_named_by_verify_and_show(tmp_path):
    store = make(tmp_path)
    key = first_shard(store)
    data = bytearray(store.get_bytes(key))
    data[len(data) // 2] ^= 0xFF  # one flipped byte
    store.put_bytes(key, bytes(data))
    for command in ("verify", "show"):
        code, out = cli("dataset", command, "ds", "--store", store.uri)
        assert code == 1, out
        assert f"bad: {store.url(key)}: corrupt: sha256" in out and "1 bad object(s)" in out


def test_missing_shard_and_corrupt_run_manifest_are_named(tmp_path):
    store = make(tmp_path)
    key = first_shard(store)
    store.delete(key)
    store.put_bytes("runs/synthetic-0/manifest.json", b'{"run_id": "synthetic-0", "truncat')
    report = verify_dataset(store, "ds")
    bad = {p.url: p.reason for p in report.problems}
    assert bad[store.url(key)] == "missing"
    assert bad[store.url("runs/synthetic-0/manifest.json")].startswith("invalid run manifest")
    code, out = cli("dataset", "show", "ds", "--store", store.uri)
    assert code == 1 and "runs/synthetic-0/manifest.json: invalid run manifest" in out and "2 bad object(s)" in out


def test_corrupt_dataset_manifest_is_one_error_line(tmp_path):
    store = make(tmp_path)
    store.put_bytes("datasets/ds/manifest.json", b'{"name": 3}')
    code, out = cli("dataset", "show", "ds", "--store", store.uri)
    assert code == 2 and f"error: dataset manifest {store.url('datasets/ds/manifest.json')} is invalid" in out


def test_a_moved_store_reads_itself(tmp_path):
    store = make(tmp_path)
    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(store.root, moved)
    shutil.rmtree(store.root)  # the store it was built in is gone
    manifest = open_manifest(str(moved / "datasets" / "ds" / "manifest.json"))
    assert manifest.store == str(moved)
    assert WindowDataset.load(manifest, context=16).transitions == 1200
    code, out = cli("dataset", "verify", "ds", "--store", str(moved))
    assert code == 0, out


def test_dataset_store_uri():
    assert dataset_store_uri("s3://b/p/datasets/d/manifest.json", "s3://old/x") == "s3://b/p"
    assert dataset_store_uri("/data/s/datasets/d/manifest.json", "/gone") == "/data/s"
    assert dataset_store_uri("/somewhere/custom.json", "/built/in") == "/built/in"


def test_pretrain_refuses_a_dataset_verify_rejects(tmp_path, capsys):
    """Issue 28 item 10: `pretrain` trained on a dataset whose run manifest's `transitions` disagree with its
    streams (`verify` rejects it); it now runs verify's consistency checks of the run manifests first."""
    store = make(tmp_path)
    key = "runs/synthetic-1/manifest.json"
    run = store.get_json(key)
    run["transitions"] += 7
    store.put_json(key, run)
    code, out = cli("dataset", "verify", "ds", "--store", store.uri)
    assert code == 1 and "transitions: manifest 607, streams 600, dataset 600" in out
    out_dir = tmp_path / "model"
    dataset = store.url("datasets/ds/manifest.json")
    args = ["pretrain", "--dataset", dataset, "--preset", "tiny", "--steps", "2", "--output-uri", str(out_dir)]
    code = run_cli(app, [*args, "--local", "--context", "4", "--batch-size", "2", "--nodes", "1", "--gpus", "0"])
    out = " ".join(capsys.readouterr().err.split())
    assert code == 2, out
    assert f"error: DatasetError: {store.url(key)}: transitions: manifest 607, streams 600, dataset 600" in out, out
    assert not (out_dir / "model").exists()
