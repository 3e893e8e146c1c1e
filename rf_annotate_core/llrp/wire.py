"""LLRP byte layout (EPCglobal LLRP 1.0.1): message framing, parameter walking, encoding.

A message is a 10-byte header (3 reserved bits, 3 version bits, 10 type bits; u32 length of
the whole message; u32 message ID), for a custom message followed by the vendor (u32) and
subtype (u8), then the body: fixed fields and parameters. A parameter is either TV (one byte
``0x80 | type``, then a value whose length the type fixes) or TLV (u16 type, u16 length of the
whole parameter; a custom TLV, type 1023, carries vendor u32 and subtype u32 after it).

Everything here is strict: a length that does not fit its container is a
:class:`~rf_annotate_core.llrp.errors.WireError`, never a short read.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

from rf_annotate_core.llrp.errors import FramingError, WireError

VERSION = 1
HEADER = struct.Struct('!HII')
HEADER_BYTES = HEADER.size
CUSTOM_MESSAGE_HEAD = struct.Struct('!IB')
TLV_HEAD = struct.Struct('!HH')
CUSTOM_PARAM_HEAD = struct.Struct('!II')
MAX_MESSAGE_BYTES = 4 << 20
"""Longest message accepted (bytes); a longer length field means the stream lost its framing."""

VENDOR_IMPINJ = 25882
TYPE_CUSTOM = 1023


class Msg:
    """Message types (LLRP 1.0.1 section 16)."""

    GET_READER_CAPABILITIES = 1
    GET_READER_CONFIG = 2
    SET_READER_CONFIG = 3
    CLOSE_CONNECTION_RESPONSE = 4
    GET_READER_CAPABILITIES_RESPONSE = 11
    GET_READER_CONFIG_RESPONSE = 12
    SET_READER_CONFIG_RESPONSE = 13
    CLOSE_CONNECTION = 14
    ADD_ROSPEC = 20
    DELETE_ROSPEC = 21
    START_ROSPEC = 22
    STOP_ROSPEC = 23
    ENABLE_ROSPEC = 24
    DISABLE_ROSPEC = 25
    ADD_ROSPEC_RESPONSE = 30
    DELETE_ROSPEC_RESPONSE = 31
    START_ROSPEC_RESPONSE = 32
    STOP_ROSPEC_RESPONSE = 33
    ENABLE_ROSPEC_RESPONSE = 34
    DISABLE_ROSPEC_RESPONSE = 35
    DELETE_ACCESSSPEC = 41
    DELETE_ACCESSSPEC_RESPONSE = 51
    RO_ACCESS_REPORT = 61
    KEEPALIVE = 62
    READER_EVENT_NOTIFICATION = 63
    ENABLE_EVENTS_AND_REPORTS = 64
    KEEPALIVE_ACK = 72
    ERROR_MESSAGE = 100
    CUSTOM = TYPE_CUSTOM


IMPINJ_ENABLE_EXTENSIONS = 21
IMPINJ_ENABLE_EXTENSIONS_RESPONSE = 22
"""Subtypes of Impinj's custom messages."""


class Par:
    """Parameter types used here (TV types are below 128)."""

    ANTENNA_ID = 1
    FIRST_SEEN_UTC = 2
    FIRST_SEEN_UPTIME = 3
    LAST_SEEN_UTC = 4
    LAST_SEEN_UPTIME = 5
    PEAK_RSSI = 6
    CHANNEL_INDEX = 7
    TAG_SEEN_COUNT = 8
    ROSPEC_ID = 9
    INVENTORY_PARAMETER_SPEC_ID = 10
    C1G2_PC = 12
    EPC_96 = 13
    SPEC_INDEX = 14
    UTC_TIMESTAMP = 128
    GENERAL_DEVICE_CAPABILITIES = 137
    LLRP_CAPABILITIES = 142
    REGULATORY_CAPABILITIES = 143
    UHF_BAND_CAPABILITIES = 144
    TRANSMIT_POWER_LEVEL = 145
    FREQUENCY_INFORMATION = 146
    FREQUENCY_HOP_TABLE = 147
    FIXED_FREQUENCY_TABLE = 148
    ROSPEC = 177
    RO_BOUNDARY_SPEC = 178
    AISPEC = 183
    AISPEC_STOP_TRIGGER = 184
    TAG_OBSERVATION_TRIGGER = 185
    INVENTORY_PARAMETER_SPEC = 186
    KEEPALIVE_SPEC = 220
    ANTENNA_CONFIGURATION = 222
    RF_TRANSMITTER = 224
    RO_REPORT_SPEC = 237
    TAG_REPORT_CONTENT_SELECTOR = 238
    TAG_REPORT_DATA = 240
    EPC_DATA = 241
    READER_EVENT_NOTIFICATION_DATA = 246
    CONNECTION_ATTEMPT_EVENT = 256
    LLRP_STATUS = 287
    C1G2_LLRP_CAPABILITIES = 327
    UHF_C1G2_RF_MODE_TABLE = 328
    UHF_C1G2_RF_MODE_ENTRY = 329
    C1G2_INVENTORY_COMMAND = 330
    C1G2_RF_CONTROL = 335
    C1G2_SINGULATION_CONTROL = 336
    CUSTOM = TYPE_CUSTOM


class Impinj:
    """Subtypes of Impinj's custom parameters (vendor 25882)."""

    TAG_REPORT_CONTENT_SELECTOR = 50
    ENABLE_RF_PHASE_ANGLE = 52
    ENABLE_PEAK_RSSI = 53
    RF_PHASE_ANGLE = 56
    PEAK_RSSI = 57


TV_VALUE_BYTES: dict[int, int] = {
    1: 2, 2: 8, 3: 8, 4: 8, 5: 8, 6: 1, 7: 2, 8: 2, 9: 4, 10: 2, 11: 2, 12: 2, 13: 12, 14: 2,
    15: 2, 16: 4, 17: 2, 18: 4, 19: 2, 20: 2,
}
"""Value length (bytes) of each TV parameter type: a TV parameter has no length field."""

STATUS_NAMES: dict[int, str] = {
    0: 'M_Success', 100: 'M_ParameterError', 101: 'M_FieldError', 102: 'M_UnexpectedParameter',
    103: 'M_MissingParameter', 104: 'M_DuplicateParameter', 105: 'M_OverflowParameter',
    106: 'M_OverflowField', 107: 'M_UnknownParameter', 108: 'M_UnknownField',
    109: 'M_UnsupportedMessage', 110: 'M_UnsupportedVersion', 111: 'M_UnsupportedParameter',
    401: 'R_DeviceError',
}
"""LLRPStatus codes by number (the ones a reader sends for set-up errors)."""

CONNECTION_STATUS: dict[int, str] = {
    0: 'Success',
    1: 'failed: a reader-initiated connection already exists',
    2: 'failed: another client is connected',
    3: 'failed: reader refused the connection',
    4: 'another connection attempted',
}
"""ConnectionAttemptEvent status by number."""


@dataclass(frozen=True)
class Message:
    """One framed LLRP message.

    Attributes:
        type: Message type (10 bits).
        msg_id: Message ID.
        body: Bytes after the header (after vendor and subtype for a custom message).
        version: Protocol version (1 for LLRP 1.0.1).
        vendor: Vendor of a custom message, 0 otherwise.
        subtype: Subtype of a custom message, 0 otherwise.
        raw: The whole message as received (header included).
    """

    type: int
    msg_id: int
    body: bytes
    version: int = VERSION
    vendor: int = 0
    subtype: int = 0
    raw: bytes = b''


@dataclass(frozen=True)
class Param:
    """One parameter inside a buffer: its type and where its value lies.

    Attributes:
        type: Parameter type (TV types below 128).
        start: Offset of the value (after the header) in the buffer walked.
        end: Offset just past the parameter.
        vendor: Vendor of a custom parameter, 0 otherwise.
        subtype: Subtype of a custom parameter, 0 otherwise.
    """

    type: int
    start: int
    end: int
    vendor: int = 0
    subtype: int = 0


class Framer:
    """Cuts a TCP byte stream into messages.

    A header whose length is below the header's own or above :data:`MAX_MESSAGE_BYTES` means
    the stream lost its framing: :class:`FramingError` (the connection must be restarted).
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes held that do not make a whole message yet."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Message]:
        """Add bytes; return the messages now complete, in order."""
        self._buf += data
        out: list[Message] = []
        while len(self._buf) >= HEADER_BYTES:
            word, length, msg_id = HEADER.unpack_from(self._buf)
            msg_type = word & 0x3FF
            head = HEADER_BYTES + (CUSTOM_MESSAGE_HEAD.size if msg_type == TYPE_CUSTOM else 0)
            if not head <= length <= MAX_MESSAGE_BYTES:
                msg = (f'LLRP message header claims {length} bytes (type {msg_type}, '
                       f'id {msg_id}); the stream lost its framing')
                raise FramingError(msg)
            if len(self._buf) < length:
                break
            raw = bytes(self._buf[:length])
            del self._buf[:length]
            out.append(_message(raw, word, msg_id))
        return out


def _message(raw: bytes, word: int, msg_id: int) -> Message:
    msg_type = word & 0x3FF
    version = (word >> 10) & 0x7
    if msg_type == TYPE_CUSTOM:
        vendor, subtype = CUSTOM_MESSAGE_HEAD.unpack_from(raw, HEADER_BYTES)
        return Message(msg_type, msg_id, raw[HEADER_BYTES + CUSTOM_MESSAGE_HEAD.size:], version,
                       vendor, subtype, raw)
    return Message(msg_type, msg_id, raw[HEADER_BYTES:], version, raw=raw)


def params(buf: bytes, start: int = 0, end: int | None = None) -> Iterator[Param]:
    """The parameters in ``buf[start:end]``, in order.

    Raises:
        WireError: A parameter runs past ``end``, claims a length below its header, or is a
            TV parameter of an unknown type (whose length cannot be known).
    """
    for ptype, vstart, vend, vendor, subtype in walk(buf, start, end):
        yield Param(ptype, vstart, vend, vendor, subtype)


def walk(buf: bytes, start: int = 0,
         end: int | None = None) -> Iterator[tuple[int, int, int, int, int]]:
    """:func:`params` as plain tuples (type, value start, end, vendor, subtype): the fast path."""
    stop = len(buf) if end is None else end
    if stop > len(buf):
        raise WireError(f'parameters end at byte {stop} of a {len(buf)}-byte buffer')
    pos = start
    tv_bytes = TV_VALUE_BYTES
    unpack_tlv = TLV_HEAD.unpack_from
    while pos < stop:
        first = buf[pos]
        if first & 0x80:
            ptype = first & 0x7F
            size = tv_bytes.get(ptype)
            if size is None:
                raise WireError(f'unknown TV parameter type {ptype} at byte {pos}')
            if pos + 1 + size > stop:
                raise WireError(f'TV parameter {ptype} at byte {pos} is cut short '
                                f'({stop - pos - 1} of {size} bytes)')
            yield ptype, pos + 1, pos + 1 + size, 0, 0
            pos += 1 + size
            continue
        if pos + 4 > stop:
            raise WireError(f'parameter header at byte {pos} is cut short')
        word, length = unpack_tlv(buf, pos)
        ptype = word & 0x3FF
        head = 12 if ptype == TYPE_CUSTOM else 4
        if length < head or pos + length > stop:
            raise WireError(f'parameter {ptype} at byte {pos} claims {length} bytes, '
                            f'{stop - pos} left in its container')
        if ptype == TYPE_CUSTOM:
            vendor, subtype = CUSTOM_PARAM_HEAD.unpack_from(buf, pos + 4)
            yield ptype, pos + head, pos + length, vendor, subtype
        else:
            yield ptype, pos + head, pos + length, 0, 0
        pos += length


def find(buf: bytes, start: int, end: int, ptype: int, subtype: int = 0) -> Param | None:
    """The first parameter of a type (and custom subtype) in ``buf[start:end]``, or None."""
    for p in params(buf, start, end):
        if p.type == ptype and p.subtype == subtype:
            return p
    return None


# --- encoding ---------------------------------------------------------------------------------

def tv(ptype: int, value: bytes) -> bytes:
    """A TV parameter."""
    if TV_VALUE_BYTES.get(ptype) != len(value):
        raise WireError(f'TV parameter {ptype} takes {TV_VALUE_BYTES.get(ptype)} bytes, '
                        f'got {len(value)}')
    return bytes((0x80 | ptype,)) + value


def tlv(ptype: int, *parts: bytes) -> bytes:
    """A TLV parameter of the given parts (fixed fields, then sub-parameters)."""
    body = b''.join(parts)
    return TLV_HEAD.pack(ptype, TLV_HEAD.size + len(body)) + body


def custom(vendor: int, subtype: int, *parts: bytes) -> bytes:
    """A custom TLV parameter."""
    body = b''.join(parts)
    size = TLV_HEAD.size + CUSTOM_PARAM_HEAD.size + len(body)
    return TLV_HEAD.pack(TYPE_CUSTOM, size) + CUSTOM_PARAM_HEAD.pack(vendor, subtype) + body


def message(msg_type: int, msg_id: int, *parts: bytes, version: int = VERSION) -> bytes:
    """A whole message."""
    body = b''.join(parts)
    return HEADER.pack((version << 10) | msg_type, HEADER_BYTES + len(body), msg_id) + body


def custom_message(vendor: int, subtype: int, msg_id: int, *parts: bytes) -> bytes:
    """A whole custom message."""
    body = CUSTOM_MESSAGE_HEAD.pack(vendor, subtype) + b''.join(parts)
    return HEADER.pack((VERSION << 10) | TYPE_CUSTOM, HEADER_BYTES + len(body), msg_id) + body


def status(code: int = 0, text: str = '') -> bytes:
    """An LLRPStatus parameter."""
    raw = text.encode()
    return tlv(Par.LLRP_STATUS, struct.pack('!HH', code, len(raw)), raw)


def read_status(body: bytes) -> tuple[int, str] | None:
    """(code, description) of the first LLRPStatus in a message body, None when absent."""
    p = find(body, 0, len(body), Par.LLRP_STATUS)
    if p is None or p.end - p.start < 4:
        return None
    code, n = struct.unpack_from('!HH', body, p.start)
    return code, body[p.start + 4:min(p.end, p.start + 4 + n)].decode('utf-8', 'replace')


def status_name(code: int) -> str:
    """Name of an LLRPStatus code."""
    return STATUS_NAMES.get(code, f'status {code}')
