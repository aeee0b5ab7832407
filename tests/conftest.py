"""Shared test fixtures: paths to the real data the repository ships in ``data/``
(each folder's README says where it comes from and under which licence), and the loader
of the repository's scripts (bench/, tools/: not a package) for the tests of their parts."""

from __future__ import annotations

import importlib.util
import sys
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
    repository root; loaded once per session), its own directory on the import path while it
    loads, as ``python bench/pipeline.py`` has it (its helper modules beside it)."""
    loaded: dict[str, object] = {}

    def load(relpath: str):
        if relpath not in loaded:
            name = relpath.replace("/", "_").removesuffix(".py")
            path = ROOT / relpath
            spec = importlib.util.spec_from_file_location(name, path)
            mod = importlib.util.module_from_spec(spec)
            sys.path.insert(0, str(path.parent))
            try:
                spec.loader.exec_module(mod)
            finally:
                sys.path.remove(str(path.parent))
            loaded[relpath] = mod
        return loaded[relpath]

    return load
