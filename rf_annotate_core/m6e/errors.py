"""Errors of the M6e driver: every one is an :class:`~rf_annotate_core.errors.RFAnnotateError`."""

from __future__ import annotations

import struct

from rf_annotate_core.errors import ConfigError, RFAnnotateError

STATUS_NAMES: dict[int, str] = {
    0x0100: 'wrong data length',
    0x0101: 'invalid opcode',
    0x0105: 'invalid parameter',
    0x010A: 'invalid baud rate',
    0x010B: 'invalid region',
    0x0400: 'no tags found',
    0x0401: 'no protocol defined',
    0x0503: 'antenna not connected',
    0x0504: 'temperature limit exceeded',
    0x0505: 'high return loss',
    0x0601: 'tag buffer full',
    0x7F00: 'unknown error',
    0x7F01: 'firmware assertion',
}
"""Reply status codes (u16) and what they mean."""

STATUS_FIRMWARE_ASSERTION = 0x7F01


class M6eError(RFAnnotateError):
    """Base of the errors of the M6e driver."""


class PortError(M6eError):
    """The serial port is missing, cannot be opened, or went away (unplugged)."""


class ReaderNotFoundError(M6eError):
    """The port opens but nothing on it answers like an M6e reader."""


class ReplyTimeoutError(M6eError):
    """A command got no reply within its timeout."""


class FrameError(M6eError):
    """Bytes that do not form a valid frame, reply or tag record."""


class CrcError(FrameError):
    """A frame whose CRC does not match its content."""


class UnsupportedError(M6eError, ConfigError):
    """A setting this driver does not support (e.g. a fixed carrier frequency)."""


class StatusError(M6eError):
    """The module answered a command with a non-zero status.

    Attributes:
        status: The reply status (u16), e.g. 0x0105.
        opcode: Opcode of the reply.
        data: Data bytes of the reply (a firmware assertion carries line and file here).
        port: Serial port of the reader, '' when unknown.
    """

    def __init__(self, status: int, *, opcode: int, data: bytes = b'', port: str = '') -> None:
        self.status = status
        self.opcode = opcode
        self.data = bytes(data)
        self.port = port
        super().__init__(_status_message(status, opcode, self.data, port))

    @property
    def name(self) -> str:
        """Human name of the status code."""
        return status_name(self.status)


def status_name(status: int) -> str:
    """Human name of a reply status code, 'unnamed status' when not in the table."""
    return STATUS_NAMES.get(status, 'unnamed status')


def firmware_assertion(data: bytes) -> tuple[int, str] | None:
    """Decode the data of a 0x7F01 reply.

    Args:
        data: Reply data: u32 source line, then the source file name (ASCII, maybe NUL-ended).

    Returns:
        (line, file name), or None when the data is too short.
    """
    if len(data) < 4:
        return None
    (line,) = struct.unpack_from('>I', data)
    name = bytes(data[4:]).split(b'\0', 1)[0].decode('ascii', 'replace')
    return line, name


def _status_message(status: int, opcode: int, data: bytes, port: str) -> str:
    where = f'M6e reader on {port}' if port else 'M6e reader'
    name = status_name(status)
    text = f'{where} answered opcode 0x{opcode:02X} with status 0x{status:04X} ({name})'
    if status == STATUS_FIRMWARE_ASSERTION:
        decoded = firmware_assertion(data)
        if decoded is not None:
            text += f' at {decoded[1] or "?"} line {decoded[0]}'
        text += '; power-cycle the module'
    return text
