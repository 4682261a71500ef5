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
