"""On-demand import of modules that register themselves in a registry (matchers, segmenters)."""

from __future__ import annotations

import importlib
from collections.abc import Iterable


def import_plugins(modules: Iterable[str]) -> None:
    """Import each module; one that is not installed is skipped, any other error propagates."""
    for module in modules:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
