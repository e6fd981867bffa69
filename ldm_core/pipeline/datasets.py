"""Finding the datasets a store holds (for `ldmctl pretrain` without `--dataset`)."""

from __future__ import annotations

from dataclasses import dataclass

from ldm_core import layout
from ldm_core.errors import PermanentError
from ldm_core.settings import runtime
from ldm_core.specs import StorageRef
from ldm_core.storage import Store, open_store


@dataclass(frozen=True)
class FoundDataset:
    """A curated dataset in a store: its name, manifest URI and creation time (ISO 8601)."""

    name: str
    uri: str
    created: str


def configured_store() -> str:
    """The store the CLI works with: $LDM_STORE, else the specs' default (`./ldm-store`)."""
    return runtime().store or StorageRef().uri


def list_datasets(store: Store) -> list[FoundDataset]:
    """Every dataset manifest under `datasets/` of `store`, oldest first."""
    found = []
    for key in store.list(layout.DATASETS):
        name = layout.dataset_name_of_key(key)
        if name is not None:
            found.append(FoundDataset(name, store.url(key), str(store.get_json(key).get("created", ""))))
    return sorted(found, key=lambda d: (d.created, d.name))


class NoDataset(PermanentError, LookupError):
    """The store holds no curated dataset (the message lists where it looked)."""


def newest_dataset(store_uri: str) -> tuple[FoundDataset, list[FoundDataset]]:
    """(the newest curated dataset of the store, every dataset found); NoDataset when there is none."""
    found = list_datasets(open_store(store_uri))
    if not found:
        raise NoDataset(
            f"no curated dataset in {store_uri} (looked for {layout.dataset_key('<name>')}): run a "
            "CandidateSweep or `ldmctl dataset build` first, or pass --dataset"
        )
    return found[-1], found


def store_root(dataset_uri: str) -> str | None:
    """The store holding a `<store>/datasets/<name>/manifest.json` dataset, None for another layout."""
    marker = "/" + layout.DATASETS
    return dataset_uri.rsplit(marker, 1)[0] if marker in dataset_uri else None
