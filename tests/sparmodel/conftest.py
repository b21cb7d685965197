"""Fixtures for the sparmodel tests (tiny configs so the folder stays fast on 2 cores)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

from graph_factory import random_graph  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def small_graphs():
    """Four random scenes (factory), distinct scenario ids."""
    return [random_graph(i, num_agents=7, num_lanes=9) for i in range(4)]
