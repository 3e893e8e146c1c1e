"""LLRP readers (Impinj Speedway/R700 and compatible) through sllurp, and an emulator."""

from rf_annotate_core.llrp.client import LlrpReader, LlrpSettings, LlrpStats, ReaderInfo, stream
from rf_annotate_core.llrp.emulator import EmulatedTag, LlrpEmulator, SentRead, demo_tags
from rf_annotate_core.llrp.errors import (
    ConnectError,
    ExtensionError,
    FramingError,
    LlrpConfigError,
    LlrpError,
    ReaderBusyError,
    SetupError,
    SilenceError,
    WireError,
)
from rf_annotate_core.llrp.reports import ChannelPlan, LlrpTagRead, to_tag_reads

__all__ = [
    'ChannelPlan',
    'ConnectError',
    'EmulatedTag',
    'ExtensionError',
    'FramingError',
    'LlrpConfigError',
    'LlrpEmulator',
    'LlrpError',
    'LlrpReader',
    'LlrpSettings',
    'LlrpStats',
    'LlrpTagRead',
    'ReaderBusyError',
    'ReaderInfo',
    'SentRead',
    'SetupError',
    'SilenceError',
    'WireError',
    'demo_tags',
    'stream',
    'to_tag_reads',
]
