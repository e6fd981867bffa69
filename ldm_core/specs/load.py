"""Turn YAML documents into typed resources, with errors that name the offending field path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, get_args

import yaml
from pydantic import BaseModel, Field, TypeAdapter, ValidationError

from ldm_core.errors import PermanentError
from ldm_core.specs.common import GROUP_VERSION
from ldm_core.specs.envlibrary import EnvLibrary
from ldm_core.specs.pretrain import PretrainJob
from ldm_core.specs.refpolicy import RefPolicyRun
from ldm_core.specs.sweep import CandidateSweep

Resource = EnvLibrary | CandidateSweep | RefPolicyRun | PretrainJob
# One document of any kind: pydantic picks the model by the `kind` field (a discriminated union).
_DOCUMENT: TypeAdapter[Resource] = TypeAdapter(Annotated[Resource, Field(discriminator="kind")])
KINDS: dict[str, type[BaseModel]] = {m.model_fields["kind"].default: m for m in get_args(Resource)}


class SpecError(PermanentError, ValueError):
    """An invalid document; the message names the source and every offending field path."""


def _path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(document)"


def parse_document(doc: Any, source: str = "<document>") -> Resource:
    """Validate one decoded YAML/JSON document into its resource model."""
    if not isinstance(doc, dict):
        raise SpecError(f"{source}: expected a mapping with apiVersion, kind, metadata, spec")
    kind = doc.get("kind")
    if kind not in KINDS:
        raise SpecError(f"{source}: kind: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    if doc.get("apiVersion") != GROUP_VERSION:
        raise SpecError(f"{source}: apiVersion: expected {GROUP_VERSION!r}, got {doc.get('apiVersion')!r}")
    try:
        return _DOCUMENT.validate_python(doc)
    except ValidationError as exc:  # locations start with the union's tag (the kind): drop it
        lines = [f"{_path(e['loc'][1:] if e['loc'][:1] == (kind,) else e['loc'])}: {e['msg']}" for e in exc.errors()]
        sep = " " if len(lines) == 1 else "\n  "  # one error: one line
        raise SpecError(f"{source}: invalid {kind}:{sep}" + "\n  ".join(lines)) from None


def _yaml_documents(path: str | Path) -> list[Any]:
    """The decoded documents of a YAML file; a file that is not UTF-8 or not YAML is one line naming it (and
    the line and column of a syntax error)."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpecError(
            f"{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}): a spec is a YAML file"
        ) from None
    try:
        return [d for d in yaml.safe_load_all(text) if d is not None]
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        raise SpecError(f"{path}{where}: not valid YAML: {exc.problem or exc.context}") from None
    except yaml.YAMLError as exc:
        raise SpecError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None


def load_documents(path: str | Path) -> list[Resource]:
    """Load every document of a YAML file (`---` separated) as typed resources; two documents of one kind and
    name are an error naming both (one of them would be dropped)."""
    docs = _yaml_documents(path)
    if not docs:
        raise SpecError(f"{path}: no documents")
    sources = [f"{path}#{i}" if len(docs) > 1 else str(path) for i in range(len(docs))]
    resources = [parse_document(d, src) for d, src in zip(docs, sources, strict=True)]
    seen: dict[tuple[str, str], str] = {}
    for r, src in zip(resources, sources, strict=True):
        first = seen.setdefault((r.kind, r.metadata.name), src)
        if first != src:
            raise SpecError(f"{r.kind}/{r.metadata.name} is defined twice: {first} and {src}; give each its own name")
    return resources


def load_pretrain_job(text_or_path: str) -> PretrainJob:
    """A PretrainJob from a JSON string or a YAML/JSON file (as `--resource` passes it)."""
    path = Path(text_or_path)
    doc = (
        yaml.safe_load(path.read_text())
        if not text_or_path.lstrip().startswith("{") and path.is_file()
        else json.loads(text_or_path)
    )
    resource = parse_document(doc, source=str(text_or_path)[:80])
    if not isinstance(resource, PretrainJob):
        raise SpecError(f"--resource must be a PretrainJob, got {resource.kind}")
    return resource
