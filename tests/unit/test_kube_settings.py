"""ClusterSettings from LDM_* variables: an empty variable keeps its field's default, except where "" is itself a
value — `envlib_registry` "" means local env-library images, with no registry prefix."""

from __future__ import annotations

import pytest

from ldm_core.envs.libraries import get_library
from ldm_core.images import envlib_image_ref
from ldm_core.kube.manifests import library_image
from ldm_core.kube.settings import EMPTY_IS_A_VALUE, ClusterSettings


def test_empty_envlib_registry_means_local_images() -> None:
    settings = ClusterSettings.from_env({"LDM_ENVLIB_REGISTRY": ""})
    assert settings.envlib_registry == ""
    lib = get_library("classic-control")
    assert library_image(lib, settings) == envlib_image_ref(lib, "")
    assert library_image(lib, settings).startswith("ldm-envlib-classic-control:s-")  # no "/": no registry


def test_empty_envlib_registry_in_the_process_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """The operator's own path: ClusterSettings() reads os.environ through the same rule."""
    monkeypatch.setenv("LDM_ENVLIB_REGISTRY", "")
    assert ClusterSettings().envlib_registry == ""
    assert ClusterSettings.from_env().envlib_registry == ""
    monkeypatch.delenv("LDM_ENVLIB_REGISTRY")
    assert ClusterSettings().envlib_registry == ClusterSettings.model_fields["envlib_registry"].default


def test_other_empty_variables_keep_their_defaults() -> None:
    defaults = ClusterSettings.from_env({})
    assert defaults.envlib_registry == "ghcr.io/ldm-project"  # unset: the default registry
    settings = ClusterSettings.from_env({"LDM_TRAINER_IMAGE": "", "LDM_MAX_RETRIES": "", "LDM_IMAGE_PULL_SECRETS": ""})
    assert settings.trainer_image == defaults.trainer_image and settings.max_retries == defaults.max_retries
    assert settings.image_pull_secrets == []
    assert EMPTY_IS_A_VALUE == {"envlib_registry"}  # a field added here must have a meaning for ""
    assert all(ClusterSettings.model_fields[f].annotation is str for f in EMPTY_IS_A_VALUE)
