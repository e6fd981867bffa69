"""Field types of the specs that carry a rule of their own: names that become storage keys, store URIs."""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import AfterValidator, Field

from ldm_core.storage import unsupported_store_uri

DNS_LABEL = r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$"
DNS_LABEL_MAX = 63
_DNS_LABEL = re.compile(DNS_LABEL)


def not_a_dns_label(name: str) -> str | None:
    """Why `name` cannot be a resource name or a piece of a storage key (None when it is a DNS-1123 label)."""
    if _DNS_LABEL.match(name) and len(name) <= DNS_LABEL_MAX:
        return None
    return (
        f"{name!r} is not a DNS label (at most {DNS_LABEL_MAX} lower-case letters, digits and '-', "
        "beginning and ending with a letter or digit)"
    )


def _store_uri(uri: str) -> str:
    problem = unsupported_store_uri(uri)
    if problem:
        raise ValueError(problem)
    return uri


# A name that becomes part of a storage key (a resource, a library, a sweep, a dataset): a DNS-1123 label.
DnsLabel = Annotated[str, Field(pattern=DNS_LABEL, max_length=DNS_LABEL_MAX)]
# A store URI the run can open (`ldm_core.storage.open_store`), checked when the spec is loaded.
StoreUri = Annotated[str, AfterValidator(_store_uri)]
