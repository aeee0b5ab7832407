"""Shared test fixtures: paths to the real data the repository ships in ``data/``
(each folder's README says where it comes from and under which licence)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def sample_quay(data_dir) -> Path:
    return data_dir / "vispos_sample_quay"
