"""Shared test fixtures: paths to the real data in ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout (as CI lays it out), or VISPOS_SHARED_DATA
SHARED_DATA = Path(os.environ.get("VISPOS_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real test data not found at {SHARED_DATA} (the repo expects ../shared beside it)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def sample_quay(shared_data) -> Path:
    return shared_data / "vispos_sample_quay"
