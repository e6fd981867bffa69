"""The dataset contract: Arrow schema of a shard and the per-run / per-dataset manifests.

Storage layout (keys relative to a store root; see docs/dataset-format.md):

    runs/<run_id>/manifest.json            RunManifest (written last: a run exists once this exists)
    runs/<run_id>/stream-<k>/shard-<i>.parquet   transitions of sub-env k, in order, across episodes
    datasets/<name>/manifest.json          DatasetManifest (what pretraining reads)
"""

from __future__ import annotations

import pyarrow as pa

# The manifests and the format version they record live in the light `ldm_core.data.manifests` (no pyarrow),
# re-exported here: the dataset contract stays one import.
from ldm_core.data.manifests import (  # noqa: F401
    FORMAT_VERSION,
    FORMAT_VERSIONS,
    DatasetManifest,
    DatasetRun,
    FinalPolicyEval,
    RunManifest,
    RunStats,
    ShardInfo,
    StreamInfo,
    _Model,
)
from ldm_core.transition import IMAGE_SHAPE

IMAGE_BYTES = IMAGE_SHAPE[0] * IMAGE_SHAPE[1] * IMAGE_SHAPE[2]


def vector_type(dims: int, version: int = FORMAT_VERSION) -> pa.DataType:
    """Arrow type of a per-transition float vector column (`obs`, `action`, `ref_action`) in format `version`.

    v1: `fixed_size_list<float32>[dims]`; v2: `fixed_size_binary[4 * dims]` holding the float32 values as
    little-endian bytes — Parquet decodes it ~12x faster (one flat byte column, no list levels to rebuild).
    """
    if version not in FORMAT_VERSIONS:
        raise ValueError(f"format_version {version} is not one of {FORMAT_VERSIONS}")
    return pa.list_(pa.float32(), dims) if version == 1 else pa.binary(4 * dims)


def shard_schema(obs_dims: int, act_dims: int, image: bool, version: int = FORMAT_VERSION) -> pa.Schema:
    """Arrow schema of one shard (format `version`) for a run with the given flattened sizes.

    One row per transition: the observation *before* the step, the behaviour action taken, the reference
    action (final policy's deterministic action on that observation), the reward, and the flags of the step.
    """
    fields = [
        pa.field("t", pa.int64(), nullable=False),
        pa.field("episode", pa.int32(), nullable=False),
        pa.field("obs", vector_type(obs_dims, version), nullable=False),
    ]
    if image:
        fields.append(pa.field("image", pa.binary(IMAGE_BYTES), nullable=False))
    fields += [
        pa.field("action", vector_type(act_dims, version), nullable=False),
        pa.field("ref_action", vector_type(act_dims, version), nullable=False),
        pa.field("reward", pa.float32(), nullable=False),
        pa.field("terminated", pa.bool_(), nullable=False),
        pa.field("truncated", pa.bool_(), nullable=False),
    ]
    return pa.schema(fields, metadata={"ldm_format_version": str(version)})
