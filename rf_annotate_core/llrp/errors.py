"""Errors of the LLRP reader source; every one is an RFAnnotateError."""

from __future__ import annotations

from rf_annotate_core.errors import ConfigError, RFAnnotateError


class LlrpError(RFAnnotateError):
    """Base of the errors of the LLRP reader source."""


class WireError(LlrpError):
    """Bytes that do not form a valid LLRP message or parameter (lengths that do not add up)."""


class FramingError(WireError):
    """A message header that cannot be right: the TCP stream lost its framing."""


class ConnectError(LlrpError):
    """No LLRP connection: host unreachable, connection refused, or no answer in time."""


class ReaderBusyError(LlrpError):
    """The reader refused the connection because another client holds it."""


class SetupError(LlrpError):
    """The reader refused a set-up message, or the set-up did not finish in time."""


class ExtensionError(SetupError):
    """The reader does not support an Impinj extension that the reads need (RF phase)."""


class SilenceError(LlrpError):
    """Nothing (no report, no keep-alive) arrived for longer than the reader's own keep-alive."""


class LlrpConfigError(LlrpError, ConfigError):
    """Settings of the LLRP source that cannot work (e.g. an antenna the reader lacks)."""
