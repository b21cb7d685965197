"""Fixtures of the womd_io tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from womd_io.tfrecord import iter_records


@pytest.fixture(scope="session")
def sample_payload(womd_sample_path: Path) -> bytes:
    """Serialized Scenario of the real WOMD sample."""
    return next(iter_records(womd_sample_path)).payload
