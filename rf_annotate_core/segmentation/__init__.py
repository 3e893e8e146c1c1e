"""Instance segmentation of RGB-D frames (paper III-A's first step), every segmenter in one place.

- :mod:`~rf_annotate_core.segmentation.base`: the :class:`Segmenter` protocol and the registry
  (:func:`make_segmenter`, :func:`register_segmenter`);
- :mod:`~rf_annotate_core.segmentation.surface`: ``surface`` (the default), surface patches
  joined by geometry (LCCP-like), colour only where geometry cannot decide: printed
  packaging, real camera frames;
- :mod:`~rf_annotate_core.segmentation.classical`: ``classical``, geometry and colour edges
  (objects of one flat colour each);
- :mod:`~rf_annotate_core.segmentation.onnx`: ``onnx``, a learned model run by onnxruntime
  (imported on first use), with :mod:`~rf_annotate_core.segmentation.meanshift` for embeddings;
- shared stages: :mod:`~rf_annotate_core.segmentation.plane` (the support plane),
  :mod:`~rf_annotate_core.segmentation.cues` (normals, edges, clean-up) and
  :mod:`~rf_annotate_core.segmentation.resolution` (segmenting at a fraction of the size).
"""

from rf_annotate_core.segmentation.base import (
    DEFAULT_SEGMENTER,
    PLUGIN_MODULES,
    SEGMENTERS,
    LabelImage,
    Segmenter,
    SegmenterFactory,
    make_segmenter,
    register_segmenter,
)
from rf_annotate_core.segmentation.classical import ClassicalConfig, ClassicalSegmenter
from rf_annotate_core.segmentation.plane import Plane, backproject_pixels, fit_support_plane
from rf_annotate_core.segmentation.resolution import decimate_frame, upsample_labels
from rf_annotate_core.segmentation.surface import SurfaceConfig, SurfaceSegmenter

__all__ = [
    'DEFAULT_SEGMENTER',
    'PLUGIN_MODULES',
    'SEGMENTERS',
    'ClassicalConfig',
    'ClassicalSegmenter',
    'LabelImage',
    'Plane',
    'Segmenter',
    'SegmenterFactory',
    'SurfaceConfig',
    'SurfaceSegmenter',
    'backproject_pixels',
    'decimate_frame',
    'fit_support_plane',
    'make_segmenter',
    'register_segmenter',
    'upsample_labels',
]
