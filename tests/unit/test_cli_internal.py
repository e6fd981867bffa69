"""`ldmctl internal …`: every command line the operator renders into a Job, TrainJob or PyTorchJob, and the one the
trainer starts for evaluation during training, names a hidden command of the one Typer app and parses there;
`internal` stays out of `ldmctl --help` (a unit of the wrong kind: tests/unit/test_pipeline_machine.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import typer
import typer.core
import typer.main
from typer.testing import CliRunner

from ldm_core.cli import app
from ldm_core.evaluate.progress import eval_command, resource_json
from ldm_core.kube.manifests import probe_job, unit_manifest
from ldm_core.kube.settings import ClusterSettings
from ldm_core.pipeline.units import UNIT_KINDS, Unit, pretrain_unit
from ldm_core.specs import EnvLibrary, PretrainJob

S = ClusterSettings(storage_uri="s3://ldm/store")
JOB = PretrainJob(metadata={"name": "pt"}, spec={"dataset": "s3://b/d.json", "nodes": 2, "gpusPerNode": 8})
LIB = EnvLibrary(metadata={"name": "classic-control"}, spec={"envIds": ["CartPole-v1"]})
OWNER = {"apiVersion": "ldm.dev/v1alpha1", "kind": "PretrainJob", "metadata": {"name": "pt", "uid": "u"}}


def resolve(argv: list[str]) -> tuple[list[Any], typer.Context]:
    """The commands `ldmctl argv…` goes through (root, groups, the command) and the command's parsed context, as
    the app parses them (Typer's click): a usage error (TyperException) for an unknown command or option, a
    missing required one or a bad value."""
    path: list[Any] = [typer.main.get_command(app)]
    args = list(argv)
    while isinstance(path[-1], typer.core.TyperGroup):
        group = path[-1]
        name, command, args = group.resolve_command(typer.Context(group, info_name="ldmctl"), args)
        assert command is not None, f"ldmctl has no command {name!r}"
        path.append(command)
    return path, path[-1].make_context(path[-1].name, args)


def containers(obj: dict[str, Any]) -> list[dict[str, Any]]:
    """The LDM containers of a Job, TrainJob or PyTorchJob (not the env-server sidecar)."""
    if obj["kind"] == "TrainJob":
        return [obj["spec"]["trainer"]]
    if obj["kind"] == "PyTorchJob":
        return [r["template"]["spec"]["containers"][0] for r in obj["spec"]["pytorchReplicaSpecs"].values()]
    return obj["spec"]["template"]["spec"]["containers"]


def rendered() -> list[tuple[str, list[str], list[str]]]:
    """(what, container command, container args) for every kind of child the operator renders."""
    out = []
    storage = {"uri": "s3://ldm/store"}
    for kind in UNIT_KINDS:
        unit = (
            pretrain_unit(JOB)
            if kind == "pretrain"
            else Unit(kind, f"{kind}-1", {"storage": storage}, f"done/{kind}", f"failed/{kind}")
        )
        for backend in ("trainjob", "pytorchjob") if kind == "pretrain" else ("trainjob",):
            settings = S.model_copy(update={"pretrain_backend": backend})
            for c in containers(unit_manifest(OWNER, JOB, unit, 0, settings)):
                out.append((f"unit {kind}" + (f" ({backend})" if kind == "pretrain" else ""), c["command"], c["args"]))
    for c in containers(probe_job({**OWNER, "kind": "EnvLibrary"}, LIB, 0, S)):
        out.append(("probe_job", c["command"], c["args"]))
    return out


RENDERED = rendered()


@pytest.mark.parametrize("what,command,args", RENDERED, ids=[what for what, _, _ in RENDERED])
def test_every_rendered_command_is_a_hidden_ldmctl_command(what: str, command: list[str], args: list[str]) -> None:
    if command[0] == "torchrun":
        # torchrun runs `ldmctl …` itself (--no-python); its own parser must leave the rest to ldmctl
        from torch.distributed.run import get_args_parser

        parsed = get_args_parser().parse_args([*command[1:], *args])
        assert parsed.no_python and parsed.training_script == "ldmctl"
        argv = parsed.training_script_args
    else:
        assert command[0] == "ldmctl", what
        argv = [*command[1:], *args]
    path, ctx = resolve(argv)
    assert [c.name for c in path[1:3]] == ["internal", "unit"], what  # every child runs a unit, training too
    assert path[1].hidden, "the internal group must stay out of `ldmctl --help`"
    unit = Unit.from_json(ctx.params["unit"])
    assert unit.kind == ctx.params["kind"] and "--resource" not in args  # the unit is enough
    if unit.kind == "pretrain":
        assert unit.args["job"]["spec"]["nodes"] == 2


def test_progress_evaluation_command_parses() -> None:
    doc = resource_json(JOB.spec, "pt")
    path, ctx = resolve(eval_command(doc, 40))
    assert [c.name for c in path[1:]] == ["internal", "progress-eval"] and path[1].hidden
    assert ctx.params == {"resource": doc, "step": 40, "device": "cpu"}


def test_a_bad_internal_command_line_is_a_usage_error() -> None:
    with pytest.raises(typer.TyperException, match="Missing parameter: unit"):
        resolve(["internal", "unit", "trial"])
    with pytest.raises(typer.TyperException, match="integer"):
        resolve(["internal", "progress-eval", "--resource", "{}", "--step", "many"])


def test_internal_is_hidden_from_help() -> None:
    runner = CliRunner()
    top = runner.invoke(app, ["--help"], terminal_width=200)
    assert top.exit_code == 0 and "internal" not in top.output
    assert "apply" in top.output  # the listing itself is there
    inner = runner.invoke(app, ["internal", "--help"], terminal_width=200)
    assert inner.exit_code == 0
    for name in ("unit", "progress-eval"):
        assert name in inner.output


@pytest.mark.parametrize("rank", ["0", "1"])
def test_a_training_ranks_deterministic_error_is_recorded_once_by_rank_0(
    rank: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every training pod runs `ldmctl internal unit pretrain` (issue 31 item 6): a deterministic error exits 2 and,
    on rank 0 (which holds the unit's lease), is recorded as such, so the planner fails the job instead of retrying
    it; the other ranks leave the records to rank 0."""
    from ldm_core.specs.load import load_pretrain_job
    from ldm_core.storage import open_store

    open_store(str(tmp_path)).put_json("datasets/bad/manifest.json", {"runs": "not a list"})
    doc = {
        "apiVersion": "ldm.dev/v1alpha1",
        "kind": "PretrainJob",
        "metadata": {"name": "bad"},
        "spec": {"dataset": f"{tmp_path}/datasets/bad/manifest.json", "output": f"{tmp_path}/models/bad"},
    }
    unit = pretrain_unit(load_pretrain_job(json.dumps(doc)))
    monkeypatch.setenv("RANK", rank)
    result = CliRunner().invoke(app, ["internal", "unit", "pretrain", "--unit", unit.arg()])
    assert result.exit_code == 2, result.output
    output = open_store(f"{tmp_path}/models/bad")
    if rank == "0":
        assert output.get_json(unit.failure_key)["deterministic"] is True
    else:
        assert not output.exists(unit.failure_key)
