"""Shared fixtures: paths of the repository, its shipped bags and the typestore."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
BAGS = REPO / 'bags'


@pytest.fixture(scope='session')
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope='session')
def store():
    from rf_annotate_core.typestore import typestore

    return typestore()
