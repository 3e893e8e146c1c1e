"""The segmenter protocol and the registry of segmenters by name.

Every segmenter turns one :class:`~rf_annotate_core.types.RGBDFrame` into an ``(H, W)`` int32
label image: 0 is background (support surface, far or invalid depth), 1..N are object instances
whose numbering is arbitrary per frame. Segmenters are looked up by name
(:func:`make_segmenter`); a learned model (for example an ONNX one) plugs in with
:func:`register_segmenter`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.plugins import import_plugins
from rf_annotate_core.types import RGBDFrame

LabelImage = NDArray[np.int32]


@runtime_checkable
class Segmenter(Protocol):
    """Anything that labels object instances in an RGB-D frame."""

    name: str

    def segment(self, frame: RGBDFrame) -> LabelImage:
        """Label image of ``frame``.

        Args:
            frame: One colour + depth frame.

        Returns:
            (H, W) int32 labels: 0 background/support/invalid, 1..N instances.
        """
        ...


DEFAULT_SEGMENTER = 'surface'
"""The segmenter used when none is named (the CLI, the pipeline, the ROS graph)."""

SegmenterFactory = Callable[..., Segmenter]
SEGMENTERS: dict[str, SegmenterFactory] = {}
"""Segmenter factories by name; each takes keyword options and returns a :class:`Segmenter`."""


def register_segmenter(name: str, factory: SegmenterFactory | None = None,
                       ) -> Callable[[SegmenterFactory], SegmenterFactory] | SegmenterFactory:
    """Register a segmenter factory under ``name`` (directly or as a decorator).

    Args:
        name: Registry key, e.g. ``'classical'`` or ``'onnx'``.
        factory: Callable taking keyword options and returning a :class:`Segmenter`; when
            omitted, a decorator that registers the decorated callable is returned.

    Returns:
        The factory itself, or the decorator.
    """
    if not name or not name.isidentifier():
        msg = f'Segmenter name {name!r} must be a non-empty identifier such as "classical"'
        raise ConfigError(msg)

    def _register(f: SegmenterFactory) -> SegmenterFactory:
        SEGMENTERS[name] = f
        return f

    if factory is not None:
        return _register(factory)
    return _register


PLUGIN_MODULES: tuple[str, ...] = ('rf_annotate_core.segmentation.onnx',)
"""Modules that register segmenters when imported; imported on demand by
:func:`make_segmenter` (they import this module, so this one cannot import them)."""


def make_segmenter(name: str, **options: object) -> Segmenter:
    """Build the segmenter registered as ``name`` with keyword ``options``.

    Raises:
        ConfigError: The name is unknown (the message lists the known ones) or an option is
            not accepted by that segmenter.
    """
    factory = SEGMENTERS.get(name)
    if factory is None:
        import_plugins(PLUGIN_MODULES)
        factory = SEGMENTERS.get(name)
    if factory is None:
        msg = f'Unknown segmenter {name!r}; known segmenters: {", ".join(sorted(SEGMENTERS))}'
        raise ConfigError(msg)
    try:
        return factory(**options)
    except TypeError as err:
        msg = f'Segmenter {name!r} does not accept options {sorted(options)}: {err}'
        raise ConfigError(msg) from None

