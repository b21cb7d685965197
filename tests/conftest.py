"""Shared pytest fixtures.

``womd_sample_path``: the real WOMD sample scenario (one record), read from
``$SPARSCENE_DATA/womd/motion_data_one_scenario.tfrecord`` or, by default, from
``<repo>/../shared/data/womd/``. Tests that use it are skipped (with the reason) when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
WOMD_SAMPLE_NAME = "motion_data_one_scenario.tfrecord"


def data_root() -> Path:
    """Root of the shared data folder (``SPARSCENE_DATA`` or ``<repo>/../shared/data``)."""
    env = os.environ.get("SPARSCENE_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def womd_sample_path() -> Path:
    path = data_root() / "womd" / WOMD_SAMPLE_NAME
    if not path.is_file():
        pytest.skip(
            f"real WOMD sample not found at {path} (set SPARSCENE_DATA to the folder holding womd/)"
        )
    return path
