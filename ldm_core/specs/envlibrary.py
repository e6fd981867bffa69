"""`EnvLibrary`: one environment library, how to install it, isolate it and enumerate its envs."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from ldm_core.specs.common import GROUP_VERSION, GroupVersion, Metadata, Scheduling, Status, StorageRef, Strict


class LearnerWrapper(Strict):
    """One learner-side wrapper: applied to the view the reference policy trains on, never to what is recorded
    (ldm_core/autorl/learner.py)."""

    name: Literal["warp-frame", "frame-stack", "clip-reward"]
    kwargs: dict[str, Any] = Field(default_factory=dict, description="e.g. {size: 84} or {n: 4}")


class EnvLibrarySpec(Strict):
    """What a library needs and which of its envs to use."""

    packages: list[str] = Field(default_factory=list, description="pip requirements of the library")
    python: str = Field(default="3.11", pattern=r"^3\.\d+$", description="Python version of its environment")
    isolation: Literal["inprocess", "subprocess", "venv"] = Field(
        default="subprocess",
        description="inprocess (tests), subprocess of this interpreter, or subprocess in the library's own venv",
    )
    api: Literal["gymnasium", "gym26", "gym21"] = Field(
        default="gymnasium", description="the library's own API; legacy gym APIs are adapted by the server"
    )
    imports: list[str] = Field(default_factory=list, description="modules imported to register the envs")
    envIds: list[str] = Field(default_factory=list, description="explicit env ids")
    envPrefix: str | None = Field(default=None, description="enumerate registered ids starting with this")
    envRegex: str | None = Field(default=None, description="enumerate registered ids matching this regex")
    exclude: list[str] = Field(default_factory=list, description="ids (or regexes) never used")
    maxEnvs: int = Field(default=250, ge=1, description="cap on the number of envs enumerated")
    makeKwargs: dict[str, Any] = Field(default_factory=dict, description="kwargs passed to every make()")
    wrappers: list[str] = Field(default_factory=list, description="'module:Class' wrappers applied after make()")
    learnerWrappers: list[LearnerWrapper] = Field(
        default_factory=list,
        description="wrappers of the learner's view only (e.g. ALE: 84x84 grey frames, 4 "
        "stacked, clipped rewards); the recorder records the env's own observation",
    )
    maxEpisodeSteps: int | None = Field(default=None, ge=1, description="override of the TimeLimit")
    defaultMaxEpisodeSteps: int | None = Field(
        default=None, ge=1, description="TimeLimit of the envs registered without one (the probe lists them)"
    )
    image: str | None = Field(default=None, description="container image on Kubernetes")
    storage: StorageRef = Field(default_factory=StorageRef)
    scheduling: Scheduling = Field(default_factory=Scheduling)

    @model_validator(mode="after")
    def _some_envs(self) -> EnvLibrarySpec:
        if not (self.envIds or self.envPrefix or self.envRegex):
            raise ValueError("one of envIds, envPrefix or envRegex is required")
        return self


class EnvLibrary(Strict):
    """The `EnvLibrary` custom resource."""

    apiVersion: GroupVersion = GROUP_VERSION
    kind: Literal["EnvLibrary"] = "EnvLibrary"
    metadata: Metadata
    spec: EnvLibrarySpec
    status: Status = Field(default_factory=Status)
