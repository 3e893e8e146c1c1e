"""Driver of a ThingMagic Mercury6e reader over a serial port (pyserial), continuous reading.

Typical use::

    with M6eReader('/dev/ttyUSB0', region='NA', power_dbm=27.0) as reader:
        for read in reader.reads(duration_s=10.0):
            print(read.epc, read.rssi, read.phase)

The reader is not thread-safe: use one instance from one thread.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol

import serial

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.m6e import protocol as proto
from rf_annotate_core.m6e.errors import (
    FrameError,
    M6eError,
    PortError,
    ReaderNotFoundError,
    ReplyTimeoutError,
    StatusError,
    UnsupportedError,
)
from rf_annotate_core.m6e.protocol import Meta, Opcode, Reply
from rf_annotate_core.types import TagReads

log = logging.getLogger(__name__)

DEFAULT_METADATA = (Meta.READ_COUNT | Meta.RSSI | Meta.ANTENNA | Meta.FREQUENCY | Meta.TIMESTAMP
                    | Meta.PHASE | Meta.PROTOCOL)
"""0x007F: read count, RSSI, antenna, frequency, timestamp, phase, protocol."""
REQUIRED_METADATA = Meta.RSSI | Meta.ANTENNA | Meta.FREQUENCY | Meta.TIMESTAMP | Meta.PHASE
"""Fields an :class:`M6eTagRead` needs (0x003E)."""
FALLBACK_BAUDS = (115200, 9600, 921600, 19200, 38400, 57600, 230400, 460800)
"""Rates tried, in this order, after the configured one (which is tried twice)."""
IDLE_S = 0.03
"""Serial read timeout (s): a read that returns nothing for this long means the line is idle."""
WAKE_PREAMBLE = b'\xff' * 8
"""Sent before a command when the line was quiet for :data:`WAKE_AFTER_S` (wakes a sleeping
module; the frame parser skips FF bytes whose 'length' exceeds 0xF8)."""
WAKE_AFTER_S = 1.0
PHASE_PERIOD = math.pi
"""Period of the published phase (rad): the M6e reports phase with a 180 degree ambiguity."""


class SerialPort(Protocol):
    """The part of :class:`serial.Serial` the driver uses."""

    baudrate: int
    timeout: float | None

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


SerialFactory = Callable[..., SerialPort]


@dataclass(frozen=True)
class M6eTagRead:
    """One tag reply as the driver publishes it.

    Attributes:
        epc: EPC, upper-case hex without separators.
        antenna: Receive antenna port, 1-based.
        rssi: Signal strength (dBm).
        phase: Phase (rad) in [0, phase_period).
        phase_period: Period of the phase (rad): pi for the M6e.
        frequency: Carrier frequency (kHz).
        stamp_ns: Host clock (ns) at the start of the search cycle plus the record's timestamp.
        read_count: Times the module read the tag for this record.
    """

    epc: str
    antenna: int
    rssi: float
    phase: float
    phase_period: float
    frequency: int
    stamp_ns: int
    read_count: int = 1


@dataclass(frozen=True)
class M6eStats:
    """Counters of one :class:`M6eReader` since it was created.

    Attributes:
        frames: Valid replies received.
        tags: Tag records decoded into reads.
        bad_crc: Frames rejected for a CRC mismatch.
        resyncs: Times the parser regained frame sync after skipping bytes.
        reconnects: Successful reconnections after an unplug, a reboot or a stall.
        status_errors: Replies with an error status.
        decode_errors: Valid frames whose tag record could not be decoded.
        skipped_bytes: Bytes discarded while resynchronising.
    """

    frames: int = 0
    tags: int = 0
    bad_crc: int = 0
    resyncs: int = 0
    reconnects: int = 0
    status_errors: int = 0
    decode_errors: int = 0
    skipped_bytes: int = 0

    @property
    def errors(self) -> int:
        """Bad CRCs, status errors and undecodable records together."""
        return self.bad_crc + self.status_errors + self.decode_errors


@dataclass(frozen=True)
class M6eSettings:
    """Settings of an :class:`M6eReader` (see its arguments); checked on creation."""

    baud: int = 115200
    region: str = 'NA'
    power_dbm: float = 30.0
    antennas: tuple[int, ...] = (1,)
    session: int = 1
    target: str = 'A'
    q: int | None = None
    on_time_ms: int = 250
    metadata: int = DEFAULT_METADATA
    timeout_s: float = 1.0
    crc: bool = True
    probe_timeout_s: float = 0.1
    boot_timeout_s: float = 2.0
    reconnect_tries: int = 5
    backoff_s: float = 0.2
    backoff_max_s: float = 3.0
    stall_timeout_s: float = 3.0

    def __post_init__(self) -> None:
        proto.region_code(self.region)
        proto.set_antennas(self.antennas)
        proto.set_gen2_session(self.session)
        proto.set_gen2_target(self.target)
        proto.set_gen2_q(self.q)
        proto.start_continuous(self.on_time_ms, self.metadata)
        if not 0.0 <= self.power_dbm <= 31.5:
            msg = f'Read power {self.power_dbm} dBm is out of the M6e range 0..31.5 dBm'
            raise ConfigError(msg)
        if self.metadata & REQUIRED_METADATA != REQUIRED_METADATA:
            msg = (f'Metadata 0x{self.metadata:04X} lacks fields a read needs; include '
                   f'0x{REQUIRED_METADATA:04X} (RSSI, antenna, frequency, timestamp, phase)')
            raise ConfigError(msg)
        if self.baud <= 0 or self.reconnect_tries < 1 or min(
                self.timeout_s, self.probe_timeout_s, self.boot_timeout_s, self.backoff_s,
                self.backoff_max_s, self.stall_timeout_s) <= 0:
            msg = f'Baud, timeouts, back-off and tries must be positive, got {self}'
            raise ConfigError(msg)

    @property
    def probe_bauds(self) -> tuple[int, ...]:
        """Rates to probe, in order: the configured one twice, then the fallbacks."""
        return (self.baud, self.baud, *(b for b in FALLBACK_BAUDS if b != self.baud))

    @property
    def stall_s(self) -> float:
        """Seconds without any frame while streaming after which the link counts as lost."""
        return max(self.stall_timeout_s, 4.0 * self.on_time_ms / 1000.0)


class M6eReader:
    """A ThingMagic M6e on a serial port, reading Gen2 tags continuously.

    Args:
        port: Serial port (``/dev/ttyUSB0``, ``COM3``, or any pyserial URL).
        baud: Rate tried first; if the module does not answer, the others are probed.
        region: Regulatory region (see :data:`~rf_annotate_core.m6e.protocol.REGIONS`).
        power_dbm: Read power (dBm), 0..31.5.
        antennas: Antenna ports to search (1-based), each used for transmit and receive.
        session: Gen2 session 0..3.
        target: Gen2 inventory target 'A', 'B', 'AB' or 'BA'.
        q: Static Gen2 Q 0..15, or None for the module's dynamic Q.
        on_time_ms: Length of one search cycle (ms); the module sends a keep-alive after each.
        metadata: Metadata flags every record carries; must include 0x003E.
        timeout_s: Time to wait for the reply to a command (s).
        crc: Turn on the CRC of replies at connect (then frames without CRC are rejected);
            False leaves the module's setting alone and accepts replies with or without CRC.
        frequency_khz: Fixed carrier frequency: not supported (raises UnsupportedError).
        probe_timeout_s: Time to wait for Get Version at each probed rate (s).
        boot_timeout_s: Time to wait for the firmware to boot from the bootloader (s).
        reconnect_tries: Attempts to get the reader back after it was lost.
        backoff_s: Wait before the first attempt (s); doubled after each failure.
        backoff_max_s: Longest wait between attempts (s).
        stall_timeout_s: Streaming without any frame for this long (s) counts as a lost link.
        serial_factory: Opens the port: called as ``factory(port, baudrate=..., timeout=...)``.
        clock_ns: Host clock for stamps (ns).
    """

    def __init__(self, port: str, *, baud: int = 115200, region: str = 'NA',
                 power_dbm: float = 30.0, antennas: Sequence[int] = (1,), session: int = 1,
                 target: str = 'A', q: int | None = None, on_time_ms: int = 250,
                 metadata: int = DEFAULT_METADATA, timeout_s: float = 1.0, crc: bool = True,
                 frequency_khz: int | None = None, probe_timeout_s: float = 0.1,
                 boot_timeout_s: float = 2.0, reconnect_tries: int = 5, backoff_s: float = 0.2,
                 backoff_max_s: float = 3.0, stall_timeout_s: float = 3.0,
                 serial_factory: SerialFactory = serial.serial_for_url,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        if frequency_khz is not None:
            msg = (f'A fixed carrier frequency ({frequency_khz} kHz) is not supported by this '
                   'driver: the M6e protocol notes give no command for a one-channel hop table. '
                   'Leave frequency_khz unset; the module hops over the channels of its region')
            raise UnsupportedError(msg)
        self.port = port
        self.settings = M6eSettings(
            baud=baud, region=region, power_dbm=power_dbm, antennas=tuple(antennas),
            session=session, target=target, q=q, on_time_ms=on_time_ms, metadata=metadata,
            timeout_s=timeout_s, crc=crc, probe_timeout_s=probe_timeout_s,
            boot_timeout_s=boot_timeout_s, reconnect_tries=reconnect_tries, backoff_s=backoff_s,
            backoff_max_s=backoff_max_s, stall_timeout_s=stall_timeout_s)
        self.version: proto.VersionInfo | None = None
        self._factory = serial_factory
        self._clock_ns = clock_ns
        self._ser: SerialPort | None = None
        self._parser = proto.FrameParser()
        self._backlog: deque[Reply] = deque()
        self._pending: deque[M6eTagRead] = deque()
        self._streaming = False
        self._stale_frames = 0
        self._rebooted = False
        self._stopping = False
        self._cycle_base_ns = 0
        self._last_io = 0.0
        self._last_frame = 0.0
        self._counts = {'tags': 0, 'reconnects': 0, 'status_errors': 0, 'decode_errors': 0}

    # --- public ---------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Whether the port is open and the module configured."""
        return self._ser is not None and self.version is not None

    @property
    def streaming(self) -> bool:
        """Whether continuous reading is on."""
        return self._streaming

    @property
    def stats(self) -> M6eStats:
        """A snapshot of the counters."""
        p = self._parser
        return M6eStats(frames=p.frames, bad_crc=p.bad_crc, resyncs=p.resyncs,
                        skipped_bytes=p.skipped_bytes, **self._counts)

    def connect(self) -> proto.VersionInfo:
        """Open the port, find the module's baud rate, boot its firmware, configure it.

        Returns:
            What the module said about its versions.

        Raises:
            PortError: The port cannot be opened.
            ReaderNotFoundError: Nothing answers like an M6e at any probed rate.
            StatusError: The module refused a setting.
        """
        self.close()
        self._open()
        try:
            version = self._probe()
            version = self._boot_if_needed(version)
            self._configure()
        except BaseException:
            self.close()
            raise
        self.version = version
        log.debug('%s: %s, firmware %s', self.port, version.model, version.firmware)
        return version

    def start(self) -> None:
        """Start continuous reading (connects first when needed)."""
        if not self.connected:
            self.connect()
        self._transact(proto.clear_tag_buffer(), Opcode.CLEAR_TAG_BUFFER)
        reply = self._transact(proto.start_continuous(self.settings.on_time_ms,
                                                      self.settings.metadata),
                               Opcode.MULTI_PROTOCOL_TAG_OP)
        if reply.data[:1] != bytes((proto.CONTINUOUS_START,)):
            log.debug('%s: start acknowledged with data %s', self.port, reply.data.hex())
        self._streaming = True
        self._cycle_base_ns = self._clock_ns()
        self._last_frame = time.monotonic()

    def reads(self, duration_s: float | None = None) -> Iterator[M6eTagRead]:
        """Tag reads as they arrive; starts reading when needed.

        Recovers on its own from garbage, bad CRCs, a module reboot, a stall and an unplugged
        cable (reconnecting with exponential back-off).

        Args:
            duration_s: Stop yielding after this long (s); None: until the caller stops.

        Yields:
            One :class:`M6eTagRead` per tag record, in arrival order.

        Raises:
            PortError: The reader was lost and did not come back.
        """
        if not self._streaming:
            self.start()
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while True:
            while self._pending:
                yield self._pending.popleft()
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return
            try:
                replies = self._poll()
            except PortError as err:
                self._recover(str(err))
                continue
            if not replies and now - self._last_frame > self.settings.stall_s:
                self._recover(f'no data for {now - self._last_frame:.1f} s')
                continue
            for reply in replies:
                self._on_stream(reply)
            if self._rebooted:
                self._recover('the module rebooted')
            elif not self._streaming:
                log.warning('%s: the module ended the stream; restarting it', self.port)
                self.start()

    def stop(self) -> list[M6eTagRead]:
        """Stop continuous reading.

        Returns:
            The reads that arrived while the module finished its cycle (not yet yielded).
        """
        if self._streaming and self._ser is not None:
            self._stopping = True
            try:
                self._write(proto.stop_continuous())
                done = self._await(self._is_stop_done, self.settings.timeout_s)
                if done is None:
                    log.warning('%s: no stop confirmation within %.1f s', self.port,
                                self.settings.timeout_s)
            finally:
                self._stopping = False
                self._streaming = False
        pending = list(self._pending)
        self._pending.clear()
        return pending

    def close(self) -> None:
        """Close the port (does not stop reading; see :meth:`stop`)."""
        ser, self._ser = self._ser, None
        self.version = None
        self._streaming = False
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError) as err:
                log.debug('%s: closing failed: %s', self.port, err)

    def __enter__(self) -> M6eReader:
        if not self.connected:
            self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            self.stop()
        except M6eError as err:
            log.warning('%s: stop failed: %s', self.port, err)
        finally:
            self.close()

    # --- connection ---------------------------------------------------------------------

    def _open(self) -> None:
        try:
            self._ser = self._factory(self.port, baudrate=self.settings.baud, timeout=IDLE_S)
        except (serial.SerialException, OSError, ValueError) as err:
            msg = (f'Cannot open serial port {self.port}: {err}. Check the device path '
                   '(ls /dev/ttyUSB* /dev/ttyACM*) and permissions (group dialout)')
            raise PortError(msg) from None
        self._parser.reset(crc=None)
        self._backlog.clear()
        self._last_io = 0.0

    def _serial(self) -> SerialPort:
        if self._ser is None:
            msg = f'Serial port {self.port} is not open; call connect() first'
            raise PortError(msg)
        return self._ser

    def _probe(self) -> proto.VersionInfo:
        ser = self._serial()
        bauds = self.settings.probe_bauds
        for baud in bauds:
            try:
                ser.baudrate = baud
                ser.reset_input_buffer()
            except (serial.SerialException, OSError, ValueError) as err:
                log.debug('%s: cannot use %d baud: %s', self.port, baud, err)
                continue
            self._parser.reset(crc=None)
            self._backlog.clear()
            self._last_io = 0.0
            self._write(proto.get_version())
            reply = self._await(_opcode_is(Opcode.GET_VERSION), self.settings.probe_timeout_s)
            if reply is not None:
                self._check(reply)
                log.debug('%s: module answers at %d baud', self.port, baud)
                return proto.decode_version(reply.data)
        rates = ', '.join(str(b) for b in dict.fromkeys(bauds))
        msg = (f'No M6e reader answers on {self.port} (tried {rates} baud); check that the '
               'port is the reader, the cable, and that the module is powered')
        raise ReaderNotFoundError(msg)

    def _stop_stale_stream(self) -> None:
        """Stop a stream that a previous session may have left running.

        A stop is sent whatever the state: the reply (or its absence) is not an error, and tag
        records that arrive before it are dropped.
        """
        self._stale_frames = 0
        self._write(proto.stop_continuous())
        wait_s = max(0.3, 2.0 * self.settings.on_time_ms / 1000.0)
        self._await(_opcode_is(Opcode.MULTI_PROTOCOL_TAG_OP), wait_s)
        if self._stale_frames:
            log.info('%s: stopped a stream left running (%d frames dropped)', self.port,
                     self._stale_frames)

    def _boot_if_needed(self, version: proto.VersionInfo) -> proto.VersionInfo:
        reply = self._transact(proto.get_current_program(), Opcode.GET_CURRENT_PROGRAM)
        if not proto.in_bootloader(reply.data):
            self._stop_stale_stream()
            return version
        log.info('%s: module is in its bootloader; booting the firmware', self.port)
        self._transact(proto.boot_firmware(), Opcode.BOOT_FIRMWARE,
                       timeout_s=self.settings.boot_timeout_s)
        reply = self._transact(proto.get_version(), Opcode.GET_VERSION)
        return proto.decode_version(reply.data)

    def _configure(self) -> None:
        s = self.settings
        if s.crc:
            try:
                self._transact(proto.set_reply_crc(True), Opcode.SET_READER_CONFIG)
                self._parser.crc = True
            except StatusError as err:
                log.warning('%s: cannot turn on reply CRC (%s); accepting replies without it',
                            self.port, err.name)
        self._transact(proto.set_region(s.region), Opcode.SET_REGION)
        self._transact(proto.set_protocol_gen2(), Opcode.SET_PROTOCOL)
        self._transact(proto.set_antennas(s.antennas), Opcode.SET_ANTENNA)
        self._transact(proto.set_read_power(s.power_dbm), Opcode.SET_READ_POWER)
        self._transact(proto.set_read_filter(False), Opcode.SET_READER_CONFIG)
        self._transact(proto.set_gen2_session(s.session), Opcode.SET_PROTOCOL_PARAM)
        self._transact(proto.set_gen2_target(s.target), Opcode.SET_PROTOCOL_PARAM)
        self._transact(proto.set_gen2_q(s.q), Opcode.SET_PROTOCOL_PARAM)

    def _recover(self, reason: str) -> None:
        """Reopen, reconnect and restart streaming after the reader was lost."""
        was_streaming = self._streaming or self._rebooted
        self._rebooted = False
        log.warning('%s: reader lost (%s); reconnecting', self.port, reason)
        self.close()
        s = self.settings
        delay = s.backoff_s
        last: M6eError | None = None
        for attempt in range(1, s.reconnect_tries + 1):
            time.sleep(delay)
            try:
                self.connect()
                if was_streaming:
                    self.start()
            except (PortError, ReaderNotFoundError, ReplyTimeoutError, FrameError) as err:
                last = err
                log.info('%s: reconnect attempt %d/%d failed: %s', self.port, attempt,
                         s.reconnect_tries, err)
                self.close()
                delay = min(2.0 * delay, s.backoff_max_s)
                continue
            self._counts['reconnects'] += 1
            log.info('%s: reader back after %d attempt(s)', self.port, attempt)
            return
        msg = (f'Lost the M6e reader on {self.port} ({reason}) and it did not come back after '
               f'{s.reconnect_tries} attempts: {last}')
        raise PortError(msg)

    # --- I/O ------------------------------------------------------------------------------

    def _write(self, frame: bytes) -> None:
        ser = self._serial()
        now = time.monotonic()
        data = WAKE_PREAMBLE + frame if now - self._last_io > WAKE_AFTER_S else frame
        try:
            ser.write(data)
        except (serial.SerialException, OSError) as err:
            msg = f'Writing to {self.port} failed: {err} (unplugged?)'
            raise PortError(msg) from None
        self._last_io = now

    def _poll(self) -> list[Reply]:
        """Read what arrives within :data:`IDLE_S`; return the completed replies."""
        if self._backlog:
            replies = list(self._backlog)
            self._backlog.clear()
            return replies
        ser = self._serial()
        try:
            chunk = ser.read(ser.in_waiting or 1)
        except (serial.SerialException, OSError) as err:
            msg = f'Reading from {self.port} failed: {err} (unplugged?)'
            raise PortError(msg) from None
        replies = self._parser.feed(chunk) if chunk else self._parser.flush()
        if chunk:
            self._last_io = time.monotonic()
        if replies:
            self._last_frame = time.monotonic()
        return replies

    def _await(self, wanted: Callable[[Reply], bool], timeout_s: float) -> Reply | None:
        """The first reply ``wanted`` accepts within ``timeout_s``; others are handled."""
        deadline = time.monotonic() + timeout_s
        while True:
            replies = self._poll()
            for i, reply in enumerate(replies):
                if wanted(reply):
                    self._backlog.extend(replies[i + 1:])
                    return reply
                self._on_other(reply)
            if time.monotonic() >= deadline:
                return None

    def _transact(self, frame: bytes, opcode: int, *, timeout_s: float | None = None) -> Reply:
        """Send a command and return its successful reply."""
        self._write(frame)
        timeout = self.settings.timeout_s if timeout_s is None else timeout_s
        reply = self._await(_opcode_is(opcode), timeout)
        if reply is None:
            msg = (f'M6e reader on {self.port} did not answer opcode 0x{opcode:02X} within '
                   f'{timeout:.1f} s')
            raise ReplyTimeoutError(msg)
        return self._check(reply)

    def _check(self, reply: Reply) -> Reply:
        if reply.status != proto.STATUS_OK:
            self._counts['status_errors'] += 1
            raise StatusError(reply.status, opcode=reply.opcode, data=reply.data, port=self.port)
        return reply

    # --- stream ---------------------------------------------------------------------------

    def _is_stop_done(self, reply: Reply) -> bool:
        return reply.opcode == Opcode.MULTI_PROTOCOL_TAG_OP and (
            reply.status != proto.STATUS_OK or reply.data[:1] == bytes((proto.CONTINUOUS_STOP,)))

    def _on_other(self, reply: Reply) -> None:
        """A reply that is not the one awaited."""
        if self._streaming:
            self._on_stream(reply)
        elif reply.opcode == Opcode.READ_TAG_MULTIPLE:
            self._stale_frames += 1
        else:
            log.debug('%s: ignoring reply to opcode 0x%02X', self.port, reply.opcode)

    def _on_stream(self, reply: Reply) -> None:
        op, status = reply.opcode, reply.status
        if op == Opcode.READ_TAG_MULTIPLE:
            if status == proto.STATUS_OK:
                self._on_record(reply.data)
            elif status == proto.STATUS_NO_TAGS:
                self._cycle_base_ns = self._clock_ns()
            else:
                self._status_warning(reply)
        elif op == Opcode.MULTI_PROTOCOL_TAG_OP:
            if status != proto.STATUS_OK:
                self._status_warning(reply)
            elif reply.data[:1] == bytes((proto.CONTINUOUS_STOP,)) and not self._stopping:
                self._streaming = False
        elif op == Opcode.BOOT_FIRMWARE:
            self._rebooted = True
        else:
            log.debug('%s: ignoring reply to opcode 0x%02X while streaming', self.port, op)

    def _status_warning(self, reply: Reply) -> None:
        self._counts['status_errors'] += 1
        err = StatusError(reply.status, opcode=reply.opcode, data=reply.data, port=self.port)
        log.warning('%s', err)

    def _on_record(self, data: bytes) -> None:
        try:
            header = proto.decode_stream_header(data)
            if header.kind == proto.RECORD_END:
                if not self._stopping:
                    self._streaming = False
                return
            if header.kind != proto.RECORD_TAG:
                return
            record, _ = proto.decode_tag_record(data, header.offset, header.metadata)
            read = self._to_read(record)
        except FrameError as err:
            self._counts['decode_errors'] += 1
            log.debug('%s: undecodable record: %s', self.port, err)
            return
        self._counts['tags'] += 1
        self._pending.append(read)

    def _to_read(self, record: proto.TagRecord) -> M6eTagRead:
        if (record.rssi_dbm is None or record.rx_port is None or record.frequency_khz is None
                or record.timestamp_ms is None or record.phase_raw is None):
            msg = 'record lacks RSSI, antenna, frequency, timestamp or phase'
            raise FrameError(msg)
        return M6eTagRead(
            epc=record.epc_hex, antenna=record.rx_port, rssi=float(record.rssi_dbm),
            phase=proto.phase_radians(record.phase_raw), phase_period=PHASE_PERIOD,
            frequency=record.frequency_khz,
            stamp_ns=self._cycle_base_ns + record.timestamp_ms * 1_000_000,
            read_count=1 if record.read_count is None else record.read_count)


def _opcode_is(opcode: int) -> Callable[[Reply], bool]:
    def wanted(reply: Reply) -> bool:
        return reply.opcode == opcode
    return wanted


def to_tag_reads(reads: Sequence[M6eTagRead]) -> TagReads:
    """Column-wise :class:`~rf_annotate_core.types.TagReads` of driver reads, sorted by stamp."""
    return TagReads.of_reads(reads)
