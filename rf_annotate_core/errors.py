"""Errors of rf_annotate_core: plain Exception subclasses, messages that name the fix."""

from __future__ import annotations


class RFAnnotateError(Exception):
    """Base of every error this library raises on purpose."""


class ConfigError(RFAnnotateError, ValueError):
    """A parameter is out of range or inconsistent."""


class BagError(RFAnnotateError):
    """A recording cannot be read as the input contract describes."""


class MissingTopicError(BagError):
    """A topic the pipeline needs is not in the recording."""


class MessageError(RFAnnotateError):
    """A message cannot be converted (unknown encoding, wrong size, missing field)."""


class TransformError(RFAnnotateError):
    """A transform chain between two frames cannot be resolved."""


class OutputError(RFAnnotateError):
    """An output path cannot be written as asked (exists, not writable)."""


class GroundTruthError(RFAnnotateError):
    """Ground truth beside a recording is missing or malformed."""


class ModelError(RFAnnotateError):
    """A segmentation model cannot be loaded or does not match what is expected."""


class WorkerError(RFAnnotateError):
    """A background job failed, or its worker process could not start or ended."""
