"""Shared test fixtures."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """Many small torch ops: one thread avoids oversubscribing a shared 2-core machine (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def pytest_collection_modifyitems(items):
    """Run the tests marked ``slow`` first (a stable sort: the rest keep their order).

    ``scripts/test.sh`` runs pytest-xdist with ``--dist loadgroup``, which deals the (ungrouped) tests to the
    workers one at a time, so the long tests start at once on different workers. (The default ``load``
    scheduling first sends each worker a chunk of consecutive tests, which would queue them on one.)
    """
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
