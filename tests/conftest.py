"""Settings shared by every test."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread() -> Iterator[None]:
    """Run every test on one torch intra-op thread.

    The models and SB3 policies in tests are tiny: a second thread gains nothing, and on a shared, loaded
    2-core machine OpenMP synchronisation makes every small op orders of magnitude slower.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
