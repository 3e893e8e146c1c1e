"""Pure-Python driver of the ThingMagic Mercury6e (M6e) UHF RFID reader, and an emulator."""

from rf_annotate_core.m6e.driver import (
    DEFAULT_METADATA,
    M6eReader,
    M6eSettings,
    M6eStats,
    M6eTagRead,
    to_tag_reads,
)
from rf_annotate_core.m6e.emulator import EmulatedTag, M6eEmulator, demo_tags
from rf_annotate_core.m6e.errors import (
    CrcError,
    FrameError,
    M6eError,
    PortError,
    ReaderNotFoundError,
    ReplyTimeoutError,
    StatusError,
    UnsupportedError,
)
from rf_annotate_core.m6e.protocol import FrameParser, Meta, Reply, TagRecord

__all__ = [
    'DEFAULT_METADATA',
    'CrcError',
    'EmulatedTag',
    'FrameError',
    'FrameParser',
    'M6eEmulator',
    'M6eError',
    'M6eReader',
    'M6eSettings',
    'M6eStats',
    'M6eTagRead',
    'Meta',
    'PortError',
    'ReaderNotFoundError',
    'Reply',
    'ReplyTimeoutError',
    'StatusError',
    'TagRecord',
    'UnsupportedError',
    'demo_tags',
    'to_tag_reads',
]
