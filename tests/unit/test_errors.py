"""The one error model (ldm_core.errors): a unit's retry is decided by its exception's class, never its text.

Encodes the rule of Kopf's PermanentError / TemporaryError: a permanent error is not retried (exit status 2 and
`deterministic` in the failure record), a temporary one is (exit status 1).
"""

from __future__ import annotations

import pytest
from pydantic import BaseModel

from ldm_core.autorl.refrun import RunFailed
from ldm_core.autorl.trial import IncompatibleCandidate
from ldm_core.data.training_data import LoaderStateMismatch
from ldm_core.data.windows import DatasetError
from ldm_core.envs.client import EnvServerError, RemoteEnvError, UnknownEnv, remote_error
from ldm_core.envs.launch import enumerate_envs, make_env
from ldm_core.envs.spaces import UnsupportedSpace
from ldm_core.errors import EXIT_PERMANENT, EXIT_TEMPORARY, PermanentError, exit_code, is_permanent
from ldm_core.evaluate.job import EvaluationError
from ldm_core.leases import LeaseLost
from ldm_core.model.checkpoint import CheckpointError
from ldm_core.pipeline import units, worker
from ldm_core.pipeline.datasets import NoDataset
from ldm_core.specs import SpecError
from ldm_core.storage import ObjectNotFound, StorageError
from ldm_core.train.trainer import ResumeMismatch

PERMANENT = (
    SpecError,
    IncompatibleCandidate,
    RunFailed,
    EvaluationError,
    ResumeMismatch,
    DatasetError,
    CheckpointError,
    LoaderStateMismatch,
    UnsupportedSpace,
    NoDataset,
)
TEMPORARY = (StorageError, ObjectNotFound, LeaseLost, EnvServerError, RuntimeError, OSError)


@pytest.mark.parametrize("cls", PERMANENT, ids=lambda c: c.__name__)
def test_permanent_classes_are_not_retried(cls):
    exc = cls("x")
    assert is_permanent(exc) and exit_code(exc) == EXIT_PERMANENT


@pytest.mark.parametrize("cls", TEMPORARY, ids=lambda c: c.__name__)
def test_temporary_and_foreign_classes_are_retried(cls):
    assert exit_code(cls("x")) == EXIT_TEMPORARY


def test_a_message_decides_nothing():
    assert not is_permanent(RuntimeError("env id not registered: NameNotFound doesn't exist"))


def test_a_permanent_error_caused_by_a_temporary_one_is_temporary():
    try:
        try:
            raise StorageError("s3://b/k: connection reset")
        except StorageError as cause:
            raise DatasetError("run r1: s3://b/k: connection reset") from cause
    except DatasetError as exc:
        assert not is_permanent(exc)


def test_a_document_that_does_not_validate_is_permanent():
    class Doc(BaseModel):
        n: int

    with pytest.raises(Exception) as info:
        Doc.model_validate({"n": "many"})
    assert is_permanent(info.value)


def test_the_env_client_maps_an_unknown_env_reply_to_a_permanent_error():
    with pytest.raises(UnknownEnv, match="unknown env id 'CartPole-v99'") as info:
        make_env("classic-control", "CartPole-v99", isolation="inprocess")
    assert is_permanent(info.value) and info.value.remote_type == "UnknownEnvId"
    with pytest.raises(UnknownEnv, match="not registered: NoSuch-v0"):
        enumerate_envs(_library_with(["NoSuch-v0"]), isolation="inprocess")
    other = remote_error("step", {"type": "RuntimeError", "message": "the physics exploded"})
    assert type(other) is RemoteEnvError and not is_permanent(other)


def test_failure_record_says_deterministic_by_class(tmp_path):
    unit = units.Unit("trial", "t", {"storage": {"uri": str(tmp_path)}}, "x.json", "failed/t.json")
    assert worker.failure_record(unit, PermanentError("no"))["deterministic"] is True
    assert worker.failure_record(unit, StorageError("later"))["deterministic"] is False


def _library_with(env_ids):
    from ldm_core.specs import EnvLibrary

    return EnvLibrary.model_validate(
        {
            "apiVersion": "ldm.dev/v1alpha1",
            "kind": "EnvLibrary",
            "metadata": {"name": "ids"},
            "spec": {"imports": ["gymnasium.envs.classic_control"], "envIds": list(env_ids)},
        }
    )
