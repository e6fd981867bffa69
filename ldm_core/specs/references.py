"""Cross-references of a file's resources, checked before anything runs (also by `--dry-run`): candidate ids
against the candidate table, library names against the file, the built-in catalog and the probe catalogs of a
local store, env ids against the library's env selection. Errors name the document and the field.

An env id is checked without importing the library: it must be one of the library's `envIds`, or match its
`envPrefix` / `envRegex`, and not be excluded; where a probe catalog of the library is in a local store, it
must be one of the envs that passed the probe. A RefPolicyRun's candidate must be able to act in its env's
spaces where they are known: the probe catalog's, else those the built-in catalog stores
(`ldm_core.envs.catalog_spaces`). A library the check cannot see (an `EnvLibrary` applied to a
cluster, or a catalog in S3) is left to the run, which names it.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from urllib.parse import urlparse

from ldm_core.specs.common import StorageRef
from ldm_core.specs.envlibrary import EnvLibrary
from ldm_core.specs.load import Resource, SpecError
from ldm_core.specs.pretrain import PretrainJob
from ldm_core.specs.refpolicy import RefPolicyRun
from ldm_core.specs.sweep import CandidateSweep


def _known_candidates() -> list[str]:
    from ldm_core.autorl.candidates import CANDIDATES

    return list(CANDIDATES)


def _local_catalog(storage: StorageRef, library: str) -> dict | None:
    """The probe catalog of `library` in a local store (None for S3 or when there is none)."""
    from ldm_core import layout
    from ldm_core.storage import LocalStore, ObjectNotFound, StorageError

    parsed = urlparse(storage.uri)
    if parsed.scheme not in ("", "file"):
        return None
    try:
        return LocalStore(parsed.path if parsed.scheme == "file" else storage.uri).get_json(layout.catalog_key(library))
    except (ObjectNotFound, StorageError, ValueError):
        return None


def selects(library: EnvLibrary, env_id: str) -> bool:
    """Whether the library's env selection (ids, prefix, regex, minus exclude) can hold `env_id`."""
    s = library.spec
    chosen = (
        env_id in s.envIds
        or bool(s.envPrefix and env_id.startswith(s.envPrefix))
        or bool(s.envRegex and re.search(s.envRegex, env_id))
    )
    return chosen and not any(env_id == x or re.fullmatch(x, env_id) for x in s.exclude)


class _Checker:
    def __init__(self, resources: Sequence[Resource], local: bool) -> None:
        from ldm_core.envs.libraries import builtin_libraries

        self.given = {r.metadata.name: r for r in resources if isinstance(r, EnvLibrary)}
        self.builtin = builtin_libraries()
        self.local = local
        self.errors: list[str] = []

    def error(self, resource: Resource, field: str, message: str) -> None:
        self.errors.append(f"{resource.kind}/{resource.metadata.name}: {field}: {message}")

    def library(
        self, resource: Resource, field: str, name: str, storage: StorageRef
    ) -> tuple[EnvLibrary | None, dict[str, dict] | None]:
        """The library named `name` (None where it cannot be seen here) and the records of the envs that passed
        its probe, by id (None without a probe catalog)."""
        catalog = _local_catalog(storage, name)
        envs = None if catalog is None else {e["id"]: e for e in catalog.get("envs", []) if e.get("ok")}
        lib = self.given.get(name) or self.builtin.get(name)
        if lib is None and catalog is not None and "spec" in catalog:
            lib = EnvLibrary.model_validate({"metadata": {"name": name}, "spec": catalog["spec"]})
        if lib is None and self.local:
            known = sorted(set(self.given) | set(self.builtin))
            self.error(
                resource,
                field,
                f"unknown library {name!r}: not in this file, not built in "
                f"({', '.join(known)}), and no probe catalog of it in {storage.uri}",
            )
        return lib, envs

    def envs(
        self,
        resource: Resource,
        fields: Iterable[tuple[str, str]],
        lib: EnvLibrary | None,
        probed: dict[str, dict] | None,
    ) -> None:
        """Check each (field, env id)."""
        for where, env_id in fields:
            if probed is not None and env_id not in probed:
                self.error(
                    resource,
                    where,
                    f"env {env_id!r} is not among the {len(probed)} envs of library "
                    f"{lib.metadata.name if lib else '?'} that passed the probe",
                )
            elif probed is None and lib is not None and not selects(lib, env_id):
                self.error(
                    resource,
                    where,
                    f"env {env_id!r} is not in library {lib.metadata.name} (its envIds: "
                    f"{', '.join(lib.spec.envIds) or '-'}; prefix {lib.spec.envPrefix!r}; regex "
                    f"{lib.spec.envRegex!r}) — fix the id or add it to the library's envIds",
                )

    def candidates(self, resource: Resource, field: str, ids: Sequence[str]) -> None:
        known = _known_candidates()
        for i, cid in enumerate(ids):
            if cid not in known:
                self.error(resource, f"{field}[{i}]", f"unknown candidate {cid!r}; known: {', '.join(known)}")

    def builtin_spaces(self, library: str, env_id: str) -> dict | None:
        """The stored spaces of a built-in library's env (not one the file redefines), or None."""
        from ldm_core.envs.catalog_spaces import env_spaces

        return None if library in self.given or library not in self.builtin else env_spaces(library, env_id)

    def acts(self, resource: Resource, cid: str, env: dict | None) -> None:
        """Check that candidate `cid` can run on an env whose spaces are known (a probe catalog's record, else
        the built-in catalog's stored spaces)."""
        from ldm_core.autorl.candidates import get_candidate, incompatibility

        if env is None or "action_space" not in env or "observation_space" not in env:
            return
        reason = incompatibility(get_candidate(cid), env["observation_space"], env["action_space"])
        if reason:
            self.error(resource, "spec.candidate", f"{cid} cannot run on {env['id']}: {reason}")

    def check(self, r: Resource) -> None:
        if isinstance(r, CandidateSweep):
            s = r.spec
            self.candidates(r, "spec.candidates", s.candidates)
            lib, probed = self.library(r, "spec.library", s.library, s.storage)
            self.envs(
                r,
                [(f"spec.envs[{i}]", e) for i, e in enumerate(s.envs)]
                + [(f"spec.refEnvs[{i}]", e) for i, e in enumerate(s.refEnvs)],
                lib,
                probed,
            )
        elif isinstance(r, RefPolicyRun):
            rs = r.spec
            lib, probed = self.library(r, "spec.library", rs.library, rs.storage)
            self.envs(r, [("spec.envId", rs.envId)], lib, probed)
            self.acts(r, rs.candidate, (probed or {}).get(rs.envId) or self.builtin_spaces(rs.library, rs.envId))
        elif isinstance(r, PretrainJob) and r.spec.evaluation is not None:
            for i, ref in enumerate(r.spec.evaluation.envs):
                name, sep, env_id = ref.partition("/")
                if not sep or not env_id:
                    self.error(r, f"spec.evaluation.envs[{i}]", f"{ref!r} is not 'library/env_id'")
                    continue
                lib, probed = self.library(r, f"spec.evaluation.envs[{i}]", name, r.spec.storage)
                self.envs(r, [(f"spec.evaluation.envs[{i}]", env_id)], lib, probed)


def check_references(resources: Sequence[Resource], *, local: bool = True) -> None:
    """Raise SpecError naming every unknown candidate id, library or env id in `resources` (`local`: the run is
    on this machine, so a library must be in the file, built in or probed into the spec's store)."""
    checker = _Checker(resources, local)
    for r in resources:
        checker.check(r)
    if checker.errors:
        raise SpecError("\n".join(checker.errors))
