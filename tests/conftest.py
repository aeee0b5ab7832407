"""Shared test fixtures: paths to the real data the repository ships in ``data/``
(each folder's README says where it comes from and under which licence), and the loader
of the repository's scripts (bench/, tools/: not a package) for the tests of their parts."""

from __future__ import annotations

import importlib.util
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


@pytest.fixture(scope="session")
def repo_script():
    """``repo_script("bench/pipeline.py")``: that script loaded as a module (path from the
    repository root; loaded once per session)."""
    loaded: dict[str, object] = {}

    def load(relpath: str):
        if relpath not in loaded:
            name = relpath.replace("/", "_").removesuffix(".py")
            spec = importlib.util.spec_from_file_location(name, ROOT / relpath)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            loaded[relpath] = mod
        return loaded[relpath]

    return load
