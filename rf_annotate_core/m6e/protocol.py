"""ThingMagic Mercury6e serial protocol: CRC, command frames, reply parsing, tag records.

Host to module: ``FF LEN OP DATA[LEN] CRC_HI CRC_LO``. Module to host:
``FF LEN OP STATUS_HI STATUS_LO DATA[LEN] CRC_HI CRC_LO``; ``LEN`` counts ``DATA`` only and the
CRC covers everything after ``FF``. Every multi-byte field is big-endian. The module may be
configured to send replies without the CRC; :class:`FrameParser` accepts both.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from typing import NamedTuple

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.m6e.errors import FrameError

SOF = 0xFF
"""Start-of-frame byte."""
MAX_DATA_LEN = 0xF8
"""Largest LEN a valid frame can carry; a larger value means the FF was not a frame start."""
REPLY_OVERHEAD = 7
"""Bytes of a reply besides its data: FF, LEN, OP, status (2), CRC (2)."""

STATUS_OK = 0x0000
STATUS_NO_TAGS = 0x0400
"""Status of the keep-alive that ends each search cycle while streaming."""

PROTOCOL_GEN2 = 0x05
READ_FILTER_KEY = 0x0C
REPLY_CRC_KEY = 0x1B
GEN2_SESSION_KEY = 0x00
GEN2_TARGET_KEY = 0x01
GEN2_Q_KEY = 0x12
SEARCH_FLAGS_STREAMING = 0x001B
"""Configured antenna list | streaming | large tag population."""
STREAM_OPTION = 0x10
MULTISELECT_MARKER = 0x88
"""Extra byte some firmware puts before the option byte of streamed records."""

CONTINUOUS_START = 0x01
CONTINUOUS_STOP = 0x02
PROGRAM_BOOTLOADER = 0x01

RECORD_TAG = 0x01
RECORD_STATUS = 0x02
RECORD_END = 0x00


class Opcode(IntEnum):
    """Command opcodes used by the driver."""

    GET_VERSION = 0x03
    BOOT_FIRMWARE = 0x04
    GET_CURRENT_PROGRAM = 0x0C
    READ_TAG_MULTIPLE = 0x22
    CLEAR_TAG_BUFFER = 0x2A
    MULTI_PROTOCOL_TAG_OP = 0x2F
    SET_ANTENNA = 0x91
    SET_READ_POWER = 0x92
    SET_PROTOCOL = 0x93
    SET_REGION = 0x97
    SET_READER_CONFIG = 0x9A
    SET_PROTOCOL_PARAM = 0x9B


REGIONS: dict[str, int] = {'NA': 0x01, 'NA2': 0x0D, 'NA3': 0x0E, 'EU3': 0x08, 'OPEN': 0xFF}
"""Region names and their codes for Set Region (0x97)."""

GEN2_TARGETS: dict[str, bytes] = {
    'A': b'\x01\x00', 'B': b'\x01\x01', 'AB': b'\x00\x00', 'BA': b'\x00\x01',
}
"""Gen2 inventory target names and their two value bytes for key 0x01."""

MODELS: dict[int, str] = {0x18: 'M6e', 0x19: 'M6e-I', 0x20: 'M6e Micro', 0x30: 'M6e Nano'}
"""First hardware-version byte of Get Version and the module it names."""


class Meta:
    """Metadata flags (u16) of a tag record; fields appear in ascending bit order."""

    READ_COUNT = 0x0001
    RSSI = 0x0002
    ANTENNA = 0x0004
    FREQUENCY = 0x0008
    TIMESTAMP = 0x0010
    PHASE = 0x0020
    PROTOCOL = 0x0040
    DATA = 0x0080
    GPIO = 0x0100
    GEN2_Q = 0x0200
    GEN2_LF = 0x0400
    GEN2_TARGET = 0x0800
    BRAND_ID = 0x1000
    ALL = 0x1FFF


GEN2_ONLY_FLAGS = Meta.GEN2_Q | Meta.GEN2_LF | Meta.GEN2_TARGET

_NIBBLE_TABLE = tuple(
    (0x1021 * (n & 1)) ^ (0x2042 * (n >> 1 & 1)) ^ (0x4084 * (n >> 2 & 1)) ^ (0x8108 * (n >> 3 & 1))
    for n in range(16))
"""The 16 multiples of 0x1021 (carry-less) used by the nibble-wise CRC."""

_AUGMENTED_SEED = binascii.crc_hqx(b'\xff\xff', 0)
"""0x1D0F: preset 0xFFFF moved through 16 zero bits, so that crc_hqx yields the module CRC."""


def crc16_reference(data: bytes) -> int:
    """The module CRC, computed nibble by nibble as the protocol defines it.

    Polynomial 0x1021, register preset 0xFFFF, data shifted into the low end of the register
    four bits at a time (high nibble first), no reflection, no final XOR.

    Args:
        data: Bytes after the ``FF`` start byte of a frame.

    Returns:
        The 16-bit CRC.
    """
    crc = 0xFFFF
    table = _NIBBLE_TABLE
    for byte in data:
        crc = (((crc << 4) | (byte >> 4)) ^ table[crc >> 12]) & 0xFFFF
        crc = (((crc << 4) | (byte & 0x0F)) ^ table[crc >> 12]) & 0xFFFF
    return crc


def crc16(data: bytes | bytearray | memoryview) -> int:
    """The module CRC (same result as :func:`crc16_reference`), fast.

    The augmented CRC of ``A + B`` (``B`` the last two bytes) equals the plain CCITT CRC of
    ``A`` from the seed 0x1D0F, XOR ``B``; :func:`binascii.crc_hqx` computes the latter in C.

    Args:
        data: Bytes after the ``FF`` start byte of a frame.

    Returns:
        The 16-bit CRC.
    """
    if len(data) < 2:
        return crc16_reference(bytes(data))
    return binascii.crc_hqx(data[:-2], _AUGMENTED_SEED) ^ (data[-2] << 8 | data[-1])


def gen2_crc16(data: bytes) -> int:
    """CRC-16 of EPC Gen2 (a tag's own CRC over PC + EPC): 0x1021, preset 0xFFFF, inverted."""
    return binascii.crc_hqx(data, 0xFFFF) ^ 0xFFFF


# --- commands ------------------------------------------------------------------------------


def encode_command(opcode: int, data: bytes = b'') -> bytes:
    """One host-to-module frame ``FF LEN OP DATA CRC``.

    Args:
        opcode: Command opcode (0..255).
        data: Command data, at most 0xF8 bytes.

    Returns:
        The frame bytes.
    """
    if len(data) > MAX_DATA_LEN:
        msg = f'Command data of {len(data)} bytes exceeds {MAX_DATA_LEN}; split the command'
        raise FrameError(msg)
    body = bytes((len(data), opcode)) + bytes(data)
    return bytes((SOF,)) + body + struct.pack('>H', crc16(body))


def get_version() -> bytes:
    """Get Version (0x03)."""
    return encode_command(Opcode.GET_VERSION)


def get_current_program() -> bytes:
    """Get Current Program (0x0C): tells bootloader from application firmware."""
    return encode_command(Opcode.GET_CURRENT_PROGRAM)


def boot_firmware() -> bytes:
    """Boot Firmware (0x04): leave the bootloader and start the application."""
    return encode_command(Opcode.BOOT_FIRMWARE)


def clear_tag_buffer() -> bytes:
    """Clear Tag Buffer (0x2A)."""
    return encode_command(Opcode.CLEAR_TAG_BUFFER)


def region_code(region: str | int) -> int:
    """The Set Region code of a region name (see :data:`REGIONS`) or a raw code 0..255."""
    if isinstance(region, int):
        if 0 <= region <= 0xFF:
            return region
        msg = f'Region code {region} is out of range 0..255'
        raise ConfigError(msg)
    code = REGIONS.get(region.upper())
    if code is None:
        msg = f'Unknown region {region!r}; use one of {", ".join(REGIONS)}'
        raise ConfigError(msg)
    return code


def set_region(region: str | int) -> bytes:
    """Set Region (0x97), e.g. ``'NA'``."""
    return encode_command(Opcode.SET_REGION, bytes((region_code(region),)))


def set_protocol_gen2() -> bytes:
    """Set Tag Protocol (0x93) to EPC Gen2."""
    return encode_command(Opcode.SET_PROTOCOL, struct.pack('>H', PROTOCOL_GEN2))


def set_antennas(antennas: Sequence[int | tuple[int, int]]) -> bytes:
    """Set Antenna Search List (0x91): option 0x02, then (tx, rx) port pairs.

    Args:
        antennas: 1-based ports (transmit and receive on the same port) or (tx, rx) pairs.
    """
    if not antennas:
        msg = 'The antenna list is empty; give at least one port, e.g. (1,)'
        raise ConfigError(msg)
    data = bytearray((0x02,))
    for item in antennas:
        tx, rx = (item, item) if isinstance(item, int) else item
        for port in (tx, rx):
            if not 1 <= port <= 0x0F:
                msg = f'Antenna port {port} is out of range 1..15'
                raise ConfigError(msg)
        data += bytes((tx, rx))
    return encode_command(Opcode.SET_ANTENNA, bytes(data))


def set_read_power(power_dbm: float) -> bytes:
    """Set Read TX Power (0x92) as s16 centi-dBm, e.g. 30 dBm -> ``0B B8``."""
    centi = round(power_dbm * 100)
    if not -0x8000 <= centi <= 0x7FFF:
        msg = f'Read power {power_dbm} dBm does not fit in s16 centi-dBm'
        raise ConfigError(msg)
    return encode_command(Opcode.SET_READ_POWER, struct.pack('>h', centi))


def set_reader_config(key: int, value: int) -> bytes:
    """Set Reader Configuration (0x9A): ``01 key value``."""
    return encode_command(Opcode.SET_READER_CONFIG, bytes((0x01, key, value)))


def set_read_filter(enabled: bool) -> bytes:
    """Reader config key 0x0C; continuous reading wants it off (0)."""
    return set_reader_config(READ_FILTER_KEY, int(enabled))


def set_reply_crc(enabled: bool) -> bytes:
    """Reader config key 0x1B: whether replies carry a CRC (``FF 03 9A 01 1B 01 B4 5C``)."""
    return set_reader_config(REPLY_CRC_KEY, int(enabled))


def set_gen2_param(key: int, value: bytes) -> bytes:
    """Set Protocol Parameter (0x9B) for Gen2: ``05 key value...``."""
    return encode_command(Opcode.SET_PROTOCOL_PARAM, bytes((PROTOCOL_GEN2, key)) + value)


def set_gen2_session(session: int) -> bytes:
    """Gen2 session S0..S3 (key 0x00)."""
    if session not in (0, 1, 2, 3):
        msg = f'Gen2 session {session} is invalid; use 0, 1, 2 or 3'
        raise ConfigError(msg)
    return set_gen2_param(GEN2_SESSION_KEY, bytes((session,)))


def set_gen2_target(target: str) -> bytes:
    """Gen2 inventory target (key 0x01): 'A', 'B', 'AB' or 'BA'."""
    value = GEN2_TARGETS.get(target.upper())
    if value is None:
        msg = f'Gen2 target {target!r} is invalid; use one of {", ".join(GEN2_TARGETS)}'
        raise ConfigError(msg)
    return set_gen2_param(GEN2_TARGET_KEY, value)


def set_gen2_q(q: int | None) -> bytes:
    """Gen2 Q (key 0x12): None for the dynamic Q algorithm (``00``), else static ``01 q``."""
    if q is None:
        return set_gen2_param(GEN2_Q_KEY, b'\x00')
    if not 0 <= q <= 15:
        msg = f'Gen2 Q {q} is out of range 0..15; use None for dynamic Q'
        raise ConfigError(msg)
    return set_gen2_param(GEN2_Q_KEY, bytes((0x01, q)))


def start_continuous(on_time_ms: int, metadata: int) -> bytes:
    """Start continuous reading (0x2F) on the configured antenna list, Gen2.

    Args:
        on_time_ms: Length of one search cycle (ms), 1..65535.
        metadata: Metadata flags (:class:`Meta`) every tag record carries.
    """
    if not 1 <= on_time_ms <= 0xFFFF:
        msg = f'On-time {on_time_ms} ms is out of range 1..65535'
        raise ConfigError(msg)
    check_metadata(metadata)
    data = (b'\x00\x00' + bytes((CONTINUOUS_START, Opcode.READ_TAG_MULTIPLE)) + b'\x00\x00'
            + bytes((PROTOCOL_GEN2, 0x07, Opcode.READ_TAG_MULTIPLE, STREAM_OPTION))
            + struct.pack('>HHH', SEARCH_FLAGS_STREAMING, on_time_ms, metadata))
    return encode_command(Opcode.MULTI_PROTOCOL_TAG_OP, data)


def stop_continuous() -> bytes:
    """Stop continuous reading: ``FF 03 2F 00 00 02 5E 86``."""
    return encode_command(Opcode.MULTI_PROTOCOL_TAG_OP, bytes((0x00, 0x00, CONTINUOUS_STOP)))


def check_metadata(metadata: int) -> int:
    """Check that metadata flags only name fields this module can decode; returns them."""
    if metadata & ~Meta.ALL or metadata < 0:
        msg = (f'Metadata flags 0x{metadata:04X} name unknown fields; '
               f'use flags within 0x{Meta.ALL:04X}')
        raise ConfigError(msg)
    return metadata


# --- replies -------------------------------------------------------------------------------


class Reply(NamedTuple):
    """One module-to-host frame.

    Attributes:
        opcode: Opcode the reply answers (or reports, when unsolicited).
        status: Status word (u16); 0 is success.
        data: Data bytes after the status.
        crc: Whether the frame carried a CRC (verified).
    """

    opcode: int
    status: int
    data: bytes
    crc: bool


class Command(NamedTuple):
    """One host-to-module frame, as the module sees it."""

    opcode: int
    data: bytes


def encode_reply(opcode: int, status: int = STATUS_OK, data: bytes = b'', *,
                 crc: bool = True) -> bytes:
    """One module-to-host frame (for emulation and tests).

    Args:
        opcode: Opcode of the reply.
        status: Status word (u16).
        data: Reply data, at most 0xF8 bytes.
        crc: Whether to append the CRC.
    """
    if len(data) > MAX_DATA_LEN:
        msg = f'Reply data of {len(data)} bytes exceeds {MAX_DATA_LEN}'
        raise FrameError(msg)
    body = bytes((len(data), opcode)) + struct.pack('>H', status) + bytes(data)
    tail = struct.pack('>H', crc16(body)) if crc else b''
    return bytes((SOF,)) + body + tail


_Bytes = bytes | bytearray | memoryview
_Found = tuple[int, int, bool]
"""A frame found in a buffer: start index, end of its body, whether it carried a CRC."""


class _Scanner:
    """Shared resynchronising frame scanner; subclasses set the header size and build items."""

    _HEADER = 5

    def __init__(self, *, crc: bool | None = None) -> None:
        self.crc = crc
        self.frames = 0
        self.bad_crc = 0
        self.resyncs = 0
        self.skipped_bytes = 0
        self._buf = b''
        self._lost = False

    def reset(self, *, crc: bool | None = None) -> None:
        """Drop buffered bytes and set the CRC mode; counters are kept."""
        self._buf = b''
        self._lost = False
        self.crc = crc

    @property
    def pending(self) -> int:
        """Bytes buffered while waiting for the rest of a frame."""
        return len(self._buf)

    def _skip(self, count: int) -> None:
        self.skipped_bytes += count
        self._lost = True

    def _accepted(self) -> None:
        self.frames += 1
        if self._lost:
            self.resyncs += 1
            self._lost = False

    def _crc_ok(self, view: memoryview, start: int, length: int) -> bool:
        end = start + length + self._HEADER
        expected = (view[end] << 8) | view[end + 1]
        return binascii.crc_hqx(view[start + 1:end - 2], _AUGMENTED_SEED) ^ (
            (view[end - 2] << 8) | view[end - 1]) == expected

    def _later_frame(self, buf: bytes, view: memoryview, start: int, idle: bool) -> int:
        """Start of a complete, valid frame after ``start`` (-1 if none)."""
        n = len(buf)
        head = self._HEADER
        p = buf.find(SOF, start + 1)
        while 0 <= p <= n - head:
            length = buf[p + 1]
            if length <= MAX_DATA_LEN:
                end = p + length + head
                if end + 2 <= n and self._crc_ok(view, p, length):
                    return p
                if idle and self.crc is None and end == n:
                    return p
            p = buf.find(SOF, p + 1)
        return -1

    def _scan(self, buf: bytes, idle: bool) -> tuple[list[_Found], int]:
        """Find frames in ``buf``: list of (start, end of body, has CRC) and bytes consumed."""
        found: list[_Found] = []
        view = memoryview(buf)
        n = len(buf)
        head = self._HEADER
        mode = self.crc
        pos = 0
        while pos < n:
            start = buf.find(SOF, pos)
            if start < 0:
                self._skip(n - pos)
                return found, n
            if start != pos:
                self._skip(start - pos)
            if start + 1 >= n:
                return found, start
            length = buf[start + 1]
            if length > MAX_DATA_LEN:
                self._skip(1)
                pos = start + 1
                continue
            end = start + length + head
            if mode is not False and end + 2 <= n and self._crc_ok(view, start, length):
                found.append((start, end, True))
                self._accepted()
                pos = end + 2
                continue
            if mode is False:
                if end > n:
                    return found, start
                found.append((start, end, False))
                self._accepted()
                pos = end
                continue
            if end + 2 > n:
                if mode is None and idle and end <= n and (end == n or buf[end] == SOF):
                    found.append((start, end, False))
                    self._accepted()
                    pos = end
                    continue
                later = self._later_frame(buf, view, start, idle)
                if later < 0:
                    return found, start
                self._skip(later - start)
                pos = later
                continue
            if mode is None and buf[end] == SOF:
                found.append((start, end, False))
                self._accepted()
                pos = end
                continue
            self.bad_crc += 1
            self._skip(1)
            pos = start + 1
        return found, n

    def _consume(self, data: _Bytes, idle: bool) -> tuple[bytes, list[_Found]]:
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        found, used = self._scan(buf, idle)
        self._buf = buf[used:]
        return buf, found


class FrameParser(_Scanner):
    """Streaming parser of module replies: feed bytes, get complete replies.

    It resynchronises after garbage by scanning for ``FF`` with ``LEN <= 0xF8``, rejects frames
    whose CRC does not match (``bad_crc``), and counts each regained sync (``resyncs``).

    Args:
        crc: True: every reply carries a CRC. False: no reply does. None (auto): accept either;
            a frame without CRC is recognised when the next frame starts right after it, or
            when the line goes idle (:meth:`flush`).
    """

    _HEADER = 5

    def feed(self, data: _Bytes) -> list[Reply]:
        """Add received bytes; return the replies they complete, in order."""
        return _replies(*self._consume(data, idle=False))

    def flush(self) -> list[Reply]:
        """The line went idle: also accept a complete reply without CRC at the end."""
        return _replies(*self._consume(b'', idle=True))


def _replies(buf: bytes, found: list[_Found]) -> list[Reply]:
    return [Reply(buf[s + 2], (buf[s + 3] << 8) | buf[s + 4], buf[s + 5:e], c)
            for s, e, c in found]


class CommandParser(_Scanner):
    """Streaming parser of host commands (the module side, for emulation); CRC required."""

    _HEADER = 3

    def __init__(self) -> None:
        super().__init__(crc=True)

    def feed(self, data: _Bytes) -> list[Command]:
        """Add received bytes; return the commands they complete, in order."""
        buf, found = self._consume(data, idle=False)
        return [Command(buf[s + 2], buf[s + 3:e]) for s, e, _ in found]


# --- reply contents ------------------------------------------------------------------------


@dataclass(frozen=True)
class VersionInfo:
    """Data of a Get Version reply.

    Attributes:
        bootloader: Bootloader version (4 bytes).
        hardware: Hardware version (4 bytes); the first byte names the model.
        firmware_date: Firmware date (4 bytes, BCD yyyymmdd).
        firmware_version: Firmware version (4 bytes).
        protocols: Bitmask of supported tag protocols.
    """

    bootloader: bytes
    hardware: bytes
    firmware_date: bytes
    firmware_version: bytes
    protocols: int

    @property
    def model(self) -> str:
        """Module name from the hardware version, e.g. 'M6e'."""
        code = self.hardware[0]
        return MODELS.get(code, f'unknown model 0x{code:02X}')

    @property
    def firmware(self) -> str:
        """Firmware version as dotted hex, e.g. '01.23.00.15'."""
        return '.'.join(f'{b:02X}' for b in self.firmware_version)

    def encode(self) -> bytes:
        """The 20 reply data bytes."""
        return (self.bootloader + self.hardware + self.firmware_date + self.firmware_version
                + struct.pack('>I', self.protocols))


def decode_version(data: bytes) -> VersionInfo:
    """Decode Get Version reply data (at least 20 bytes)."""
    if len(data) < 20:
        msg = f'Get Version reply has {len(data)} data bytes, expected 20'
        raise FrameError(msg)
    (protocols,) = struct.unpack_from('>I', data, 16)
    return VersionInfo(bytes(data[0:4]), bytes(data[4:8]), bytes(data[8:12]),
                       bytes(data[12:16]), protocols)


def in_bootloader(data: bytes) -> bool:
    """Whether Get Current Program reply data says the module sits in its bootloader."""
    if not data:
        msg = 'Get Current Program reply has no data'
        raise FrameError(msg)
    return data[0] & 0x03 == PROGRAM_BOOTLOADER


class StreamHeader(NamedTuple):
    """Header of a streamed 0x22 reply.

    Attributes:
        option: Option byte (0x10).
        search_flags: Search flags (u16).
        metadata: Metadata flags of the record that follows (u16).
        kind: 0x01 tag record, 0x02 status report, 0x00 end of stream.
        offset: Index in the reply data where the record starts.
        multiselect: Whether the extra 0x88 byte led the data.
    """

    option: int
    search_flags: int
    metadata: int
    kind: int
    offset: int
    multiselect: bool


def decode_stream_header(data: bytes) -> StreamHeader:
    """Decode the header of a streamed reply (opcode 0x22, status 0)."""
    shift = 1 if data[:1] == b'\x88' else 0
    if len(data) < shift + 6:
        msg = f'Streamed reply has {len(data)} data bytes, too short for its header'
        raise FrameError(msg)
    option = data[shift]
    search_flags, metadata = struct.unpack_from('>HH', data, shift + 1)
    return StreamHeader(option, search_flags, metadata, data[shift + 5], shift + 6, bool(shift))


class TagRecord(NamedTuple):
    """One tag record (immutable); a metadata field is None when its flag was not requested.

    Attributes:
        epc: EPC bytes.
        read_count: Times the tag was read in the cycle.
        rssi_dbm: Signal strength (dBm).
        tx_port: Transmit antenna port (1-based).
        rx_port: Receive antenna port (1-based).
        frequency_khz: Carrier frequency (kHz).
        timestamp_ms: Time since the start of the search cycle (ms).
        phase_raw: Phase as the module sent it (u16, nominally degrees 0..180).
        protocol_id: Tag protocol (Gen2 = 5).
        data: Tag memory read with the inventory.
        gpio: GPIO state byte.
        gen2_q: Gen2 Q of the reply.
        gen2_link_frequency: Gen2 link frequency code.
        gen2_target: Gen2 target (0 = A, 1 = B).
        brand_id: Brand identifier (u16).
        pc: Protocol-control word (2 bytes); b'' means the standard PC for the EPC length.
        xpc: XPC_W1 (+ XPC_W2) bytes, usually empty.
        tag_crc: The tag's own CRC (None: computed when encoding).
    """

    epc: bytes
    read_count: int | None = None
    rssi_dbm: int | None = None
    tx_port: int | None = None
    rx_port: int | None = None
    frequency_khz: int | None = None
    timestamp_ms: int | None = None
    phase_raw: int | None = None
    protocol_id: int | None = None
    data: bytes | None = None
    gpio: int | None = None
    gen2_q: int | None = None
    gen2_link_frequency: int | None = None
    gen2_target: int | None = None
    brand_id: int | None = None
    pc: bytes = b''
    xpc: bytes = b''
    tag_crc: int | None = None

    @property
    def epc_hex(self) -> str:
        """EPC as upper-case hex without separators."""
        return self.epc.hex().upper()

    @property
    def tag_crc_ok(self) -> bool:
        """Whether the tag CRC matches PC + XPC + EPC."""
        return self.tag_crc == gen2_crc16(self.pc + self.xpc + self.epc)


def phase_degrees(raw: int) -> int:
    """Normalise a raw phase (u16) into [0, 180) degrees.

    Values near 65535 from some firmware are read as int16 (65535 -> -1 -> 179).
    """
    signed = raw - 0x10000 if raw & 0x8000 else raw
    return signed % 180


def phase_radians(raw: int) -> float:
    """Raw phase (u16) as radians in [0, pi); the period is pi (180 degree ambiguity)."""
    return phase_degrees(raw) * (math.pi / 180.0)


def standard_pc(epc: bytes) -> bytes:
    """PC word for an EPC of ``len(epc)`` bytes without XPC: length in words in bits 15..11."""
    if len(epc) % 2 or len(epc) > 62:
        msg = f'EPC of {len(epc)} bytes must be a whole number of 16-bit words, at most 31'
        raise ConfigError(msg)
    return struct.pack('>H', (len(epc) // 2) << 11)


_PRE_DATA = ((Meta.READ_COUNT, 'read_count', 'B'), (Meta.RSSI, 'rssi_dbm', 'b'),
             (Meta.ANTENNA, 'antenna', 'B'), (Meta.FREQUENCY, 'frequency_khz', '3s'),
             (Meta.TIMESTAMP, 'timestamp_ms', 'I'), (Meta.PHASE, 'phase_raw', 'H'),
             (Meta.PROTOCOL, 'protocol_id', 'B'))
_POST_DATA = ((Meta.GPIO, 'gpio', 'B'), (Meta.GEN2_Q, 'gen2_q', 'B'),
              (Meta.GEN2_LF, 'gen2_link_frequency', 'B'), (Meta.GEN2_TARGET, 'gen2_target', 'B'),
              (Meta.BRAND_ID, 'brand_id', 'H'))


@lru_cache(maxsize=64)
def _layout(metadata: int, gen2: bool) -> tuple[struct.Struct, tuple[str, ...], struct.Struct,
                                                tuple[str, ...]]:
    """Compiled formats of the fixed fields before and after the variable data field."""
    flags = metadata if gen2 else metadata & ~GEN2_ONLY_FLAGS
    pre = [(name, fmt) for bit, name, fmt in _PRE_DATA if flags & bit]
    post = [(name, fmt) for bit, name, fmt in _POST_DATA if flags & bit]
    return (struct.Struct('>' + ''.join(f for _, f in pre)), tuple(n for n, _ in pre),
            struct.Struct('>' + ''.join(f for _, f in post)), tuple(n for n, _ in post))


def decode_tag_record(data: bytes, offset: int, metadata: int) -> tuple[TagRecord, int]:
    """Decode one tag record: metadata fields in flag order, EPC length, PC, (XPC), EPC, CRC.

    Args:
        data: Reply data holding the record.
        offset: Index of the record's first byte in ``data``.
        metadata: Metadata flags the record was sent with.

    Returns:
        The record and the index just after it.
    """
    try:
        return _decode_tag_record(data, offset, check_metadata(metadata))
    except (struct.error, IndexError, ConfigError) as err:
        msg = f'Tag record at byte {offset} of {len(data)} is malformed: {err}'
        raise FrameError(msg) from None


def _decode_tag_record(data: bytes, offset: int, metadata: int) -> tuple[TagRecord, int]:
    pre, pre_names, post, post_names = _layout(metadata, True)
    fields = dict(zip(pre_names, pre.unpack_from(data, offset), strict=True))
    pos = offset + pre.size
    if metadata & Meta.DATA:
        (bits,) = struct.unpack_from('>H', data, pos)
        nbytes = (bits + 7) // 8
        fields['data'] = _take(data, pos + 2, nbytes)
        pos += 2 + nbytes
    if fields.get('protocol_id', PROTOCOL_GEN2) != PROTOCOL_GEN2:
        _, _, post, post_names = _layout(metadata, False)
    fields.update(zip(post_names, post.unpack_from(data, pos), strict=True))
    pos += post.size
    antenna = fields.pop('antenna', None)
    if antenna is not None:
        fields['tx_port'] = antenna >> 4
        fields['rx_port'] = antenna & 0x0F
    freq = fields.get('frequency_khz')
    if freq is not None:
        fields['frequency_khz'] = int.from_bytes(freq, 'big')
    epc_bits, pc = struct.unpack_from('>H2s', data, pos)
    xpc = _xpc(data, pos + 4, pc) if pc[0] & 0x02 else b''
    epc_len = epc_bits // 8 - 4 - len(xpc)
    if epc_len < 0:
        msg = f'EPC length of {epc_bits} bits leaves no room for PC, XPC and CRC'
        raise FrameError(msg)
    start = pos + 4 + len(xpc)
    end = start + epc_len
    (tag_crc,) = struct.unpack_from('>H', data, end)
    record = TagRecord(epc=bytes(data[start:end]), pc=pc, xpc=xpc, tag_crc=tag_crc, **fields)
    return record, end + 2


def _take(data: bytes, start: int, count: int) -> bytes:
    if start + count > len(data):
        msg = f'needs bytes {start}..{start + count - 1}, has {len(data)}'
        raise IndexError(msg)
    return bytes(data[start:start + count])


def _xpc(data: bytes, pos: int, pc: bytes) -> bytes:
    w1 = _take(data, pos, 2)
    return w1 + _take(data, pos + 2, 2) if w1[0] & 0x80 else w1


def encode_tag_record(record: TagRecord, metadata: int) -> bytes:
    """Encode one tag record with the fields ``metadata`` asks for (missing values are 0).

    Args:
        record: The record; ``pc`` b'' means :func:`standard_pc`, ``tag_crc`` None computes it.
        metadata: Metadata flags (:class:`Meta`).
    """
    check_metadata(metadata)
    gen2 = (record.protocol_id or PROTOCOL_GEN2) == PROTOCOL_GEN2
    values = {name: getattr(record, name, None) or 0 for _, name, _ in _PRE_DATA + _POST_DATA
              if name not in ('antenna', 'frequency_khz')}
    values['antenna'] = ((record.tx_port or record.rx_port or 1) << 4) | (record.rx_port or 1)
    values['frequency_khz'] = int(record.frequency_khz or 0).to_bytes(3, 'big')
    if metadata & Meta.PROTOCOL:
        values['protocol_id'] = record.protocol_id or PROTOCOL_GEN2
    if metadata & Meta.PHASE:
        values['phase_raw'] = (record.phase_raw or 0) & 0xFFFF
    pre, pre_names, _, _ = _layout(metadata, True)
    out = bytearray(pre.pack(*(values[n] for n in pre_names)))
    if metadata & Meta.DATA:
        payload = record.data or b''
        out += struct.pack('>H', len(payload) * 8) + payload
    _, _, post, post_names = _layout(metadata, gen2)
    out += post.pack(*(values[n] for n in post_names))
    pc = record.pc or standard_pc(record.epc)
    body = pc + record.xpc + record.epc
    crc = gen2_crc16(body) if record.tag_crc is None else record.tag_crc
    out += struct.pack('>H', (len(body) + 2) * 8) + body + struct.pack('>H', crc)
    return bytes(out)


def encode_stream_tag(record: TagRecord, metadata: int, *, multiselect: bool = False,
                      crc: bool = True) -> bytes:
    """A whole streamed tag reply (opcode 0x22, status 0) as the module sends it."""
    header = struct.pack('>BHHB', STREAM_OPTION, SEARCH_FLAGS_STREAMING, metadata, RECORD_TAG)
    lead = bytes((MULTISELECT_MARKER,)) if multiselect else b''
    data = lead + header + encode_tag_record(record, metadata)
    return encode_reply(Opcode.READ_TAG_MULTIPLE, STATUS_OK, data, crc=crc)
