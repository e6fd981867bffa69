"""Typed specs of the four LDM custom resources, and loading of YAML documents into them."""

from ldm_core.specs.common import API_GROUP, API_VERSION, GROUP_VERSION, Metadata, Scheduling, Status, StorageRef
from ldm_core.specs.envlibrary import EnvLibrary, EnvLibrarySpec
from ldm_core.specs.load import KINDS, Resource, SpecError, load_documents, parse_document
from ldm_core.specs.pretrain import EvaluationSpec, PretrainJob, PretrainJobSpec
from ldm_core.specs.refpolicy import RefPolicyRun, RefPolicyRunSpec
from ldm_core.specs.sweep import CandidateSweep, CandidateSweepSpec

__all__ = [
    "API_GROUP",
    "API_VERSION",
    "GROUP_VERSION",
    "KINDS",
    "Metadata",
    "Resource",
    "Scheduling",
    "SpecError",
    "Status",
    "StorageRef",
    "EnvLibrary",
    "EnvLibrarySpec",
    "CandidateSweep",
    "CandidateSweepSpec",
    "RefPolicyRun",
    "RefPolicyRunSpec",
    "PretrainJob",
    "PretrainJobSpec",
    "EvaluationSpec",
    "load_documents",
    "parse_document",
]
