"""Forecast tests run small tensors: one torch thread avoids OpenMP barrier stalls on a busy
2-core machine (and changes no result)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
