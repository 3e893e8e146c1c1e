"""Shared fixtures: paths of the repository, its shipped bags and the typestore; the loader of
the benchmark scripts whose helpers are tested."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parent.parent
BAGS = REPO / 'bags'


def load_benchmark(name: str) -> ModuleType:
    """The script ``benchmarks/<name>.py`` imported as module ``name`` (scripts are not a
    package)."""
    path = REPO / 'benchmarks' / f'{name}.py'
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        msg = f'cannot load {path}'
        raise ImportError(msg)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope='session')
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope='session')
def store():
    from rf_annotate_core.typestore import typestore

    return typestore()
