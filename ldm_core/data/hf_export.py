"""Export a curated dataset as Parquet files and a dataset card that Hugging Face `datasets` reads as-is.

The shards keep their vector columns as `fixed_size_binary` (format 2: the streaming loader decodes it fastest;
docs/benchmarks.md, "shard formats"), which `datasets` would show as opaque bytes. The export rewrites every
shard of every included run with the vectors as Arrow `fixed_size_list<float32>` — `datasets` reads them as
float sequences — and adds the run, library and env to each row:

    DIR/README.md                                       the dataset card (YAML: one config per env, its files)
    DIR/data/<config>/<run>-stream<k>-<i>.parquet       one file per shard, rows in the order they happened

Columns: run_id, library, env_id, stream, t, episode, observation (float32[obs dims]), image (64x64x3 frames
as PNG, the `datasets.Image` feature, image envs only), action, ref_action (float32[act dims]: the behaviour
action and the final policy's relabel), reward, terminated, truncated. Observations and actions are flattened by
the documented rule (docs/env-protocol.md): the card lists each env's layout and its normalisation anchors.

    datasets.load_dataset("parquet", data_files="DIR/data/<config>/*.parquet", split="train")
    datasets.load_dataset("DIR", "<config>", split="train")      # the card's configs
"""

from __future__ import annotations

import io
import json
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ldm_core.data.schema import DatasetManifest, RunManifest
from ldm_core.data.shards import COMPRESSION, load_manifest, read_shard, stream_schema, to_arrays
from ldm_core.storage import Store

CARD = "README.md"
DATA = "data"


@dataclass
class ExportedEnv:
    """One env (one `datasets` config) of the export."""

    config: str
    library: str
    env_id: str
    runs: int
    transitions: int
    files: int


def config_name(library: str, env_id: str) -> str:
    """The `datasets` config of an env: `<library>--<env id>`, every character outside [A-Za-z0-9._-] as '-'."""
    return re.sub(r"[^A-Za-z0-9._-]", "-", f"{library}--{env_id}")


def _floats(values: np.ndarray) -> pa.Array:
    """Rows of a (N, dims) float array as `fixed_size_list<float32>[dims]`."""
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, list_size=values.shape[1]) if values.shape[1] else _empty(values)


def _empty(values: np.ndarray) -> pa.Array:
    """A column of empty float lists (image-only observations have no vector dims)."""
    return pa.array([[] for _ in range(len(values))], pa.list_(pa.float32()))


def _png(frames: np.ndarray) -> pa.Array:
    """Frames (N, 64, 64, 3) uint8 as the struct<bytes, path> column of the `datasets.Image` feature."""
    from PIL import Image

    encoded = []
    for frame in frames:
        buf = io.BytesIO()
        Image.fromarray(frame).save(buf, format="PNG")
        encoded.append(buf.getvalue())
    return pa.StructArray.from_arrays(
        [pa.array(encoded, pa.binary()), pa.array([None] * len(encoded), pa.string())], names=["bytes", "path"]
    )


def features(obs_dims: int, act_dims: int, image: bool):
    """The `datasets.Features` of an export file; their Arrow schema (with its "huggingface" metadata) is the
    file's, so `datasets` reads the columns back as these features without guessing."""
    from datasets import Features, Image, List, Value

    def floats(n: int) -> List:
        return List(Value("float32"), length=n if n else -1)

    return Features(
        {
            "run_id": Value("string"),
            "library": Value("string"),
            "env_id": Value("string"),
            "stream": Value("int32"),
            "t": Value("int64"),
            "episode": Value("int32"),
            "observation": floats(obs_dims),
            **({"image": Image()} if image else {}),
            "action": floats(act_dims),
            "ref_action": floats(act_dims),
            "reward": Value("float32"),
            "terminated": Value("bool"),
            "truncated": Value("bool"),
        }
    )


def shard_table(run: RunManifest, stream: int, table: pa.Table) -> pa.Table:
    """One shard (any format version) as an export table: vectors as float lists, the run's ids on each row."""
    a = to_arrays(table)
    n = len(a)
    cols: dict[str, pa.Array] = {
        "run_id": pa.array([run.run_id] * n, pa.string()),
        "library": pa.array([run.library] * n, pa.string()),
        "env_id": pa.array([run.env_id] * n, pa.string()),
        "stream": pa.array(np.full(n, stream, np.int32)),
        "t": pa.array(a.steps()),
        "episode": pa.array(a.episode),
        "observation": _floats(a.obs),
    }
    if a.image is not None:
        cols["image"] = _png(a.image)
    cols |= {
        "action": _floats(a.action),
        "ref_action": _floats(a.ref_action),
        "reward": pa.array(a.reward),
        "terminated": pa.array(a.terminated),
        "truncated": pa.array(a.truncated),
    }
    schema = features(a.obs.shape[1], a.action.shape[1], a.image is not None).arrow_schema
    return pa.Table.from_arrays([cols[name] for name in schema.names], schema=schema)


def export_hf(store: Store, dataset: DatasetManifest, directory: str | Path) -> list[ExportedEnv]:
    """Write every shard of every included run of `dataset` (checksums verified) and the card into
    `directory`; returns one entry per env. Each file is written under a temporary name, then renamed."""
    root = Path(directory)
    envs: dict[str, ExportedEnv] = {}
    layouts: dict[str, RunManifest] = {}
    anchors: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for entry in dataset.included:
        run = load_manifest(store, entry.run_id)
        config = config_name(run.library, run.env_id)
        env = envs.setdefault(config, ExportedEnv(config, run.library, run.env_id, 0, 0, 0))
        layouts.setdefault(config, run)
        anchors[config].append((entry.first10_mean, entry.last10_mean))
        env.runs += 1
        schema = stream_schema(run)
        folder = root / DATA / config
        folder.mkdir(parents=True, exist_ok=True)
        for stream in run.streams:
            for i, shard in enumerate(stream.shards):
                table = shard_table(run, stream.index, read_shard(store, shard, schema))
                path = folder / f"{run.run_id}-stream{stream.index}-{i}.parquet"
                tmp = path.with_name(f".{path.name}.tmp")
                pq.write_table(table, tmp, compression=COMPRESSION)
                tmp.replace(path)
                env.transitions += table.num_rows
                env.files += 1
    exported = sorted(envs.values(), key=lambda e: e.config)
    (root / CARD).write_text(dataset_card(dataset, exported, layouts, anchors))
    return exported


def dataset_card(
    dataset: DatasetManifest,
    envs: list[ExportedEnv],
    layouts: dict[str, RunManifest],
    anchors: dict[str, list[tuple[float, float]]],
) -> str:
    """The card: YAML metadata (one `datasets` config per env with its files) and a body with the columns,
    each env's counts, layouts and normalisation anchors."""
    from huggingface_hub import DatasetCard, DatasetCardData

    data = DatasetCardData(
        pretty_name=f"LDM dataset {dataset.name}",
        task_categories=["reinforcement-learning"],
        tags=["offline-reinforcement-learning", "ldm", "trajectories"],
        size_categories=[_size_category(sum(e.transitions for e in envs))],
        configs=[
            {"config_name": e.config, "data_files": [{"split": "train", "path": f"{DATA}/{e.config}/*.parquet"}]}
            for e in envs
        ],
    )
    rows = [
        "| config | library | env | runs | transitions | obs layout | action layout | poor → reference |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in envs:
        run = layouts[e.config]
        poor, ref = max(anchors[e.config], key=lambda a: a[1])
        rows.append(
            f"| {e.config} | {e.library} | {e.env_id} | {e.runs} | {e.transitions:,} | "
            f"`{json.dumps(run.obs_layout)}` | `{json.dumps(run.action_layout)}` | {poor:.4g} → {ref:.4g} |"
        )
    body = "\n\n".join(
        [
            f"# LDM dataset `{dataset.name}`",
            "Trajectories of reference policies trained by LDM's AutoRL, one stream per (run, sub-env) in the order "
            "the transitions happened, across episode boundaries. Each row: the observation before the step, the "
            "behaviour action, the reference action (the run's final policy's deterministic action on that "
            "observation), the reward and the step's flags.",
            "```python\nimport datasets\n\n"
            f'ds = datasets.load_dataset("parquet", data_files="{DATA}/{envs[0].config if envs else "CONFIG"}'
            '/*.parquet", split="train")\n```',
            "Columns: `run_id`, `library`, `env_id`, `stream`, `t`, `episode`, `observation` (float32 list), "
            "`image` (64x64x3 PNG, image envs only), `action`, `ref_action` (float32 lists), `reward`, "
            "`terminated`, `truncated`. Discrete dims hold the category index as a float; the layouts below give "
            "each dim's size (0: continuous) and bounds. poor / reference: the mean training return over the "
            "first / last 10% of episodes of the env's best run (the normalisation anchors).",
            "\n".join(rows),
        ]
    )
    return str(DatasetCard(f"---\n{data.to_yaml()}\n---\n\n{body}\n"))


SIZE_CATEGORIES = (
    *("n<1K", "1K<n<10K", "10K<n<100K", "100K<n<1M", "1M<n<10M", "10M<n<100M", "100M<n<1B"),
    *("1B<n<10B", "10B<n<100B", "100B<n<1T", "n>1T"),
)


def _size_category(n: int) -> str:
    """The Hub's size category of `n` rows (powers of ten from 1,000)."""
    return SIZE_CATEGORIES[min(len(SIZE_CATEGORIES) - 1, max(0, len(str(max(n, 1))) - 3))]
