"""An LLRP reader (Impinj Speedway/R700 and compatible) through sllurp: set-up, reports, faults.

sllurp runs the set-up: the connection event, Impinj extensions, capabilities (antennas, power
table, mode table, hop tables), reader configuration with keep-alives, and the ROSpec with the
Impinj RF phase angle and peak RSSI enabled. This module takes the byte stream before sllurp's
decoder does (:class:`_Client`): it frames messages itself, decodes RO_ACCESS_REPORTs strictly
(:mod:`rf_annotate_core.llrp.reports`: a report whose lengths do not add up is dropped and
counted, never published) and hands every other message to sllurp inside a guard, so that no
bad byte can end sllurp's reader thread silently. A link that stays silent for longer than
the keep-alive period allows (the reader sends a KEEPALIVE every ``keepalive_ms``) counts as
lost; so does a connection whose reader thread ended.

Typical use::

    with LlrpReader(LlrpSettings('192.168.1.20', antennas=(1, 2))) as reader:
        reader.connect()
        for read in reader.reads(duration_s=10.0):
            print(read.epc, read.rssi, read.phase, read.frequency)

:func:`stream` keeps reading across dropped connections and reader reboots, reconnecting
with exponential back-off.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import math
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.llrp import clock as clk
from rf_annotate_core.llrp import reports, wire
from rf_annotate_core.llrp.errors import (
    ConnectError,
    ExtensionError,
    FramingError,
    LlrpConfigError,
    LlrpError,
    ReaderBusyError,
    SetupError,
    SilenceError,
)
from rf_annotate_core.llrp.reports import ChannelPlan, LlrpTagRead
from rf_annotate_core.llrp.wire import Msg, Par

log = logging.getLogger(__name__)

DEFAULT_PORT = 5084
SILENCE_KEEPALIVES = 3.0
"""Keep-alive periods without any byte after which the link counts as lost."""
MIN_SILENCE_S = 2.0


@dataclass(frozen=True)
class LlrpSettings:
    """Settings of an :class:`LlrpReader`; checked on creation.

    Attributes:
        host: Reader's host name or address.
        port: LLRP port (5084).
        antennas: Antenna ports to inventory, 1-based.
        tx_power_dbm: Transmit power (dBm), the nearest entry of the reader's power table;
            None: the reader's highest.
        mode_identifier: Reader (RF) mode from the reader's mode table; None: its default.
        session: Gen2 session 0..3.
        tag_population: Expected tags in view (sets the initial Q).
        hop_table_id: Hop table of a hopping reader; None: the first the reader lists.
        channels: Empty: hop over the table (or the first fixed frequency); one channel on a
            fixed-frequency (ETSI) reader; two or more: Impinj's fixed frequency list.
        phase_period: Period of the published phase (rad); pi folds the 180-degree ambiguity
            of the reported phase (see docs/llrp.md), 2 pi keeps it.
        clock: How read stamps are made (:data:`~rf_annotate_core.llrp.clock.CLOCKS`).
        clock_window_s: Window of the clock offset estimate (s).
        report_every_n_tags: The reader sends a report every this many reads.
        report_timeout_ms: ... or when this long passed with reads pending (ms).
        keepalive_ms: Reader's keep-alive period (ms).
        silence_s: Silence after which the link counts as lost (s); 0: three keep-alives.
        connect_timeout_s: Longest TCP connect (s).
        setup_timeout_s: Longest set-up, from connect to inventorying (s).
    """

    host: str
    port: int = DEFAULT_PORT
    antennas: tuple[int, ...] = (1,)
    tx_power_dbm: float | None = None
    mode_identifier: int | None = None
    session: int = 2
    tag_population: int = 4
    hop_table_id: int | None = None
    channels: tuple[int, ...] = ()
    phase_period: float = math.pi
    clock: str = 'aligned'
    clock_window_s: float = 10.0
    report_every_n_tags: int = 1
    report_timeout_ms: int = 50
    keepalive_ms: int = 1000
    silence_s: float = 0.0
    connect_timeout_s: float = 3.0
    setup_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        problems = []
        if not self.host:
            problems.append('host is empty')
        if not 0 < self.port < 65536:
            problems.append(f'port {self.port} is not a TCP port')
        if not self.antennas or min(self.antennas) < 1:
            problems.append(f'antennas {self.antennas} must be 1-based ports')
        if not 0 <= self.session <= 3:
            problems.append(f'session {self.session} is not 0..3')
        if self.tag_population < 1 or self.report_every_n_tags < 1:
            problems.append('tag_population and report_every_n_tags must be >= 1')
        if any(c < 1 for c in self.channels):
            problems.append(f'channels {self.channels} must be 1-based channel indices')
        if not (math.isclose(self.phase_period, math.pi)
                or math.isclose(self.phase_period, 2 * math.pi)):
            problems.append(f'phase_period {self.phase_period} must be pi or 2 pi')
        if self.clock not in clk.CLOCKS:
            problems.append(f'clock {self.clock!r} is not one of {", ".join(clk.CLOCKS)}')
        if min(self.clock_window_s, self.connect_timeout_s, self.setup_timeout_s) <= 0 \
                or self.keepalive_ms < 1 or self.silence_s < 0 or self.report_timeout_ms < 0:
            problems.append('timeouts, windows and keepalive_ms must be positive')
        if problems:
            raise LlrpConfigError('LLRP settings: ' + '; '.join(problems))

    @property
    def address(self) -> str:
        """``host:port``."""
        return f'{self.host}:{self.port}'

    @property
    def silence_timeout_s(self) -> float:
        """Silence after which the link counts as lost (s)."""
        if self.silence_s > 0:
            return self.silence_s
        return max(MIN_SILENCE_S, SILENCE_KEEPALIVES * self.keepalive_ms / 1000.0)


@dataclass
class LlrpStats:
    """Counters of one :class:`LlrpReader` (every connection it made).

    Attributes:
        connections: Connections that reached inventorying.
        reports: RO_ACCESS_REPORTs decoded.
        reads: Reads decoded (usable or not).
        malformed: Reads dropped because their bytes did not add up.
        keepalives: Keep-alives answered.
        bytes: Bytes received.
        silences: Links given up after silence.
        clock_offset_ns: Last estimate of host - reader clock (ns), 0 before any.
        malformed_reasons: Why the first malformed reads were dropped (at most about 20).
    """

    connections: int = 0
    reports: int = 0
    reads: int = 0
    malformed: int = 0
    keepalives: int = 0
    bytes: int = 0
    silences: int = 0
    clock_offset_ns: int = 0
    malformed_reasons: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ReaderInfo:
    """What the reader said about itself during set-up."""

    manufacturer: int
    model: int
    firmware: str
    antennas: int
    plan: ChannelPlan
    power_dbm: tuple[float, ...]
    mode: int | None

    def describe(self) -> str:
        """One line: firmware, antennas and channel plan."""
        p = self.plan
        plan = (f'{len(p.frequencies_khz)}-channel hop table {p.table_id}' if p.hopping
                else f'{len(p.frequencies_khz)} fixed frequencies')
        return f'firmware {self.firmware}, {self.antennas} antennas, {plan}'


class _Sink:
    """State shared between sllurp's reader thread and the caller."""

    def __init__(self, settings: LlrpSettings, stats: LlrpStats) -> None:
        self.settings = settings
        self.stats = stats
        self.queue: queue.SimpleQueue[LlrpTagRead] = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.failure: LlrpError | None = None
        self.closed = threading.Event()
        self.inventorying = threading.Event()
        self.last_rx = time.monotonic()
        self.received = 0
        self.plan: ChannelPlan | None = None
        self.aligner = clk.ClockAligner(settings.clock_window_s)

    def fail(self, err: LlrpError) -> None:
        with self.lock:
            if self.failure is None:
                self.failure = err

    def report(self, msg: wire.Message, host_ns: int) -> None:
        raw, malformed, errors = reports.raw_reads(msg.body)
        plan = self.plan or ChannelPlan(())
        stamps = clk.stamps(self.aligner, self.settings.clock, host_ns,
                            [r.reader_us for r in raw])
        reads = reports.finish(raw, plan, stamps, self.settings.phase_period)
        with self.lock:
            self.stats.reports += 1
            self.stats.reads += len(reads)
            self.stats.malformed += malformed
            if errors and len(self.stats.malformed_reasons) < 20:
                self.stats.malformed_reasons.extend(errors)
            if self.aligner.offset_ns is not None:
                self.stats.clock_offset_ns = self.aligner.offset_ns
        for r in reads:
            self.queue.put(r)


@functools.cache
def _client_class() -> type:
    """sllurp's client, with the byte stream taken over (built on first use: sllurp is lazy)."""
    from sllurp.llrp import LLRPMessage, LLRPReaderClient
    from sllurp.llrp_errors import ReaderConfigurationError

    sllurp_log = logging.getLogger('sllurp')
    if sllurp_log.level == logging.NOTSET:
        # sllurp logs its set-up at INFO and each refusal with a traceback; every one of those
        # reaches the caller as an LlrpError here. Set the level of 'sllurp' to see them.
        sllurp_log.setLevel(logging.CRITICAL)

    class _Client(LLRPReaderClient):  # type: ignore[misc]
        def __init__(self, sink: _Sink, config: Any) -> None:
            s = sink.settings
            super().__init__(s.host, s.port, config, timeout=s.connect_timeout_s)
            self.sink = sink
            self.framer = wire.Framer()

        def raw_data_received(self, data: bytes) -> None:
            sink = self.sink
            host_ns = time.time_ns()
            sink.last_rx = time.monotonic()
            with sink.lock:
                sink.stats.bytes += len(data)
                sink.received += len(data)
            try:
                messages = self.framer.feed(data)
            except FramingError as err:
                sink.fail(err)
                raise ReaderConfigurationError(str(err)) from None
            for m in messages:
                if m.type == Msg.RO_ACCESS_REPORT:
                    sink.report(m, host_ns)
                    continue
                problem = _refusal(m, sink.settings)
                if problem is not None:
                    sink.fail(problem)
                    raise ReaderConfigurationError(str(problem))
                if m.type == Msg.KEEPALIVE:
                    with sink.lock:
                        sink.stats.keepalives += 1
                try:
                    lmsg = LLRPMessage(msgbytes=m.raw)
                    self._on_llrp_message_received(lmsg)
                    self.llrp.handleMessage(lmsg)
                    if m.type == Msg.GET_READER_CAPABILITIES_RESPONSE:
                        sink.plan = _plan(sink.settings, self.llrp.capabilities)
                except LlrpConfigError as err:
                    sink.fail(err)
                    raise ReaderConfigurationError(str(err)) from None
                except ReaderConfigurationError as err:
                    sink.fail(SetupError(f'{sink.settings.address}: {err}'))
                    raise
                except Exception as err:  # sllurp's decoder on bytes it does not expect
                    sink.fail(SetupError(f'{sink.settings.address}: message type {m.type} '
                                         f'could not be handled ({type(err).__name__}: {err})'))
                    raise ReaderConfigurationError(str(err)) from None

    return _Client


def _refusal(m: wire.Message, s: LlrpSettings) -> LlrpError | None:
    """The error a set-up message carries, if any."""
    where = s.address
    if m.type == Msg.READER_EVENT_NOTIFICATION:
        data = wire.find(m.body, 0, len(m.body), Par.READER_EVENT_NOTIFICATION_DATA)
        event = None if data is None else wire.find(m.body, data.start, data.end,
                                                    Par.CONNECTION_ATTEMPT_EVENT)
        if event is not None and event.end - event.start >= 2:
            code = int.from_bytes(m.body[event.start:event.start + 2], 'big')
            if code != 0:
                text = wire.CONNECTION_STATUS.get(code, f'status {code}')
                return ReaderBusyError(f'reader at {where} refused the connection ({text}); '
                                       "close the other LLRP client (e.g. the vendor's web "
                                       'tool or ItemTest) and retry')
        return None
    if m.type == Msg.CUSTOM and m.subtype == wire.IMPINJ_ENABLE_EXTENSIONS_RESPONSE:
        st = wire.read_status(m.body)
        if st is not None and st[0] != 0:
            return ExtensionError(f'reader at {where} refused the Impinj extensions '
                                  f'({wire.status_name(st[0])}: {st[1]}); RF phase needs them')
        return None
    if m.type == Msg.ERROR_MESSAGE:
        st = wire.read_status(m.body) or (0, '')
        text = f'{wire.status_name(st[0])}: {st[1]}'.rstrip(': ')
        if st[0] == 109:
            return ExtensionError(f'reader at {where} does not support the Impinj extensions '
                                  f'({text}); the RF phase angle needs an Impinj reader '
                                  '(Speedway R420/R220, R700, xSpan/xArray)')
        return SetupError(f'reader at {where} answered with an error ({text})')
    if m.type in _RESPONSES:
        st = wire.read_status(m.body)
        if st is not None and st[0] != 0:
            return SetupError(f'reader at {where} refused {_RESPONSES[m.type]} '
                              f'({wire.status_name(st[0])}: {st[1]})')
    return None


_RESPONSES = {Msg.GET_READER_CAPABILITIES_RESPONSE: 'GET_READER_CAPABILITIES',
              Msg.SET_READER_CONFIG_RESPONSE: 'SET_READER_CONFIG',
              Msg.ADD_ROSPEC_RESPONSE: 'ADD_ROSPEC', Msg.ENABLE_ROSPEC_RESPONSE: 'ENABLE_ROSPEC'}


def sllurp_config(s: LlrpSettings) -> Any:
    """sllurp's reader configuration for the settings (phase and peak RSSI enabled)."""
    from sllurp.llrp import LLRPReaderConfig

    channels = list(s.channels) or [1]
    cfg: dict[str, Any] = {
        'antennas': list(s.antennas),
        'tx_power': 0,
        'tx_power_dbm': None if s.tx_power_dbm is None else float(s.tx_power_dbm),
        'mode_identifier': s.mode_identifier,
        'session': s.session,
        'tag_population': s.tag_population,
        'report_every_n_tags': s.report_every_n_tags,
        'report_timeout_ms': s.report_timeout_ms,
        'keepalive_interval': s.keepalive_ms,
        'reconnect': False,
        'start_inventory': True,
        'reset_on_connect': True,
        'tag_content_selector': {
            'EnableROSpecID': False, 'EnableSpecIndex': False,
            'EnableInventoryParameterSpecID': False, 'EnableAntennaID': True,
            'EnableChannelIndex': True, 'EnablePeakRSSI': True,
            'EnableFirstSeenTimestamp': True, 'EnableLastSeenTimestamp': True,
            'EnableTagSeenCount': True, 'EnableAccessSpecID': False,
        },
        'impinj_tag_content_selector': {'EnableRFPhaseAngle': True, 'EnablePeakRSSI': True,
                                        'EnableRFDopplerFrequency': False},
        'frequencies': {'HopTableId': s.hop_table_id or 1, 'ChannelList': channels,
                        'Channelist': channels, 'Automatic': False},
    }
    return LLRPReaderConfig(cfg)


class LlrpReader:
    """One LLRP connection at a time to a reader; not thread-safe (use from one thread).

    Args:
        settings: Reader and inventory settings.
    """

    def __init__(self, settings: LlrpSettings) -> None:
        self.settings = settings
        self.stats = LlrpStats()
        self._client: Any = None
        self._sink: _Sink | None = None
        self.info: ReaderInfo | None = None

    def __enter__(self) -> LlrpReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        """Whether a connection is up and inventorying."""
        return self._sink is not None and self._sink.inventorying.is_set() \
            and self._client is not None and self._client.is_alive()

    def connect(self, cancel: threading.Event | None = None) -> ReaderInfo:
        """Connect, set the reader up and start inventorying.

        Args:
            cancel: Set by another thread to give up a set-up in progress (a node closing).

        Raises:
            ConnectError: Unreachable, refused, or no answer.
            ReaderBusyError: Another client holds the reader.
            ExtensionError: No Impinj extensions (no RF phase).
            SetupError: Anything else the reader refused, set-up too slow, or cancelled.
            LlrpConfigError: Settings the reader cannot take (antennas, mode, hop table).
        """
        from sllurp.llrp import LLRPReaderState

        self.close()
        s = self.settings
        sink = _Sink(s, self.stats)
        client = _client_class()(sink, sllurp_config(s))
        client.add_state_callback(LLRPReaderState.STATE_INVENTORYING,
                                  lambda *_: sink.inventorying.set())
        client.add_disconnected_callback(lambda *_: sink.closed.set())
        self._client, self._sink = client, sink
        try:
            client.connect()
        except OSError as err:
            self._client = self._sink = None
            raise _connect_error(s, err) from None
        deadline = time.monotonic() + s.setup_timeout_s
        while not sink.inventorying.wait(0.02):
            failure = sink.failure or (None if client.is_alive() else SetupError(
                f'reader at {s.address} closed the connection during set-up'))
            if failure is None and time.monotonic() > deadline:
                failure = _setup_timeout(s, LLRPReaderState.getStateName(client.llrp.state),
                                         sink.received)
            if failure is None and cancel is not None and cancel.is_set():
                failure = SetupError(f'set-up of the reader at {s.address} cancelled')
            if failure is not None:
                self.close()
                raise _config_or(failure, s)
        self.info = self._reader_info(client.llrp, sink.plan)
        sink.last_rx = time.monotonic()
        self.stats.connections += 1
        return self.info

    def _reader_info(self, llrp: Any, plan: ChannelPlan | None) -> ReaderInfo:
        caps = llrp.capabilities
        plan = plan or _plan(self.settings, caps)
        gdc = caps.get('GeneralDeviceCapabilities', {})
        firmware = gdc.get('ReaderFirmwareVersion', b'')
        mode = llrp.reader_mode.get('ModeIdentifier') if llrp.reader_mode else None
        return ReaderInfo(int(gdc.get('DeviceManufacturerName', 0)), int(gdc.get('ModelName', 0)),
                          firmware.decode('ascii', 'replace') if isinstance(firmware, bytes)
                          else str(firmware), int(gdc.get('MaxNumberOfAntennaSupported', 0)),
                          plan, tuple(float(p) for p in llrp.tx_power_table[1:]), mode)

    def poll(self, timeout_s: float) -> list[LlrpTagRead]:
        """Reads that arrived within ``timeout_s`` (returns early once any are there).

        Raises:
            SilenceError: Nothing arrived for longer than the settings allow.
            LlrpError: The connection was lost (the reason when one is known).
        """
        sink = self._require()
        out = _drain(sink.queue, timeout_s)
        if not out:
            try:
                self._check(sink)
            except LlrpError:
                # reads queued just before the link went: hand them over, raise next time
                late = _drain(sink.queue, 0.0)
                if late:
                    return late
                raise
        return out

    def reads(self, duration_s: float | None = None) -> Iterator[LlrpTagRead]:
        """Reads as they arrive, for ``duration_s`` seconds (None: until an error)."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while end is None or time.monotonic() < end:
            left = 0.1 if end is None else min(0.1, max(0.0, end - time.monotonic()))
            yield from self.poll(left)

    def _require(self) -> _Sink:
        if self._sink is None:
            raise LlrpError(f'reader at {self.settings.address} is not connected')
        return self._sink

    def _check(self, sink: _Sink) -> None:
        s = self.settings
        if sink.failure is not None:
            raise sink.failure
        if sink.closed.is_set() or not self._client.is_alive():
            raise ConnectError(f'reader at {s.address} closed the connection')
        quiet = time.monotonic() - sink.last_rx
        if quiet > s.silence_timeout_s:
            self.stats.silences += 1
            raise SilenceError(f'reader at {s.address} sent nothing for {quiet:.1f} s '
                               f'(keep-alive every {s.keepalive_ms} ms)')

    def stop(self) -> list[LlrpTagRead]:
        """Stop inventorying, close, and return the reads that arrived before the reader stopped."""
        sink = self._sink
        self.close()
        return [] if sink is None else _drain(sink.queue, 0.0)

    def close(self) -> None:
        """Stop inventorying politely when the link is up, then close the socket."""
        client, self._client, self._sink = self._client, None, None
        if client is None:
            return
        try:
            if client.is_alive() and self.stats.connections:
                client.disconnect(timeout=1.0)
        except Exception as err:  # sllurp on a half-dead socket
            log.debug('polite LLRP disconnect failed: %s', err)
        finally:
            client.hard_disconnect()
            client.join(1.0)


def _drain(q: queue.SimpleQueue[LlrpTagRead], timeout_s: float) -> list[LlrpTagRead]:
    """What the queue holds, waiting up to ``timeout_s`` for the first item."""
    out: list[LlrpTagRead] = []
    with contextlib.suppress(queue.Empty):
        out.append(q.get(timeout=timeout_s) if timeout_s > 0 else q.get_nowait())
        while True:
            out.append(q.get_nowait())
    return out


def _plan(s: LlrpSettings, capabilities: Any) -> ChannelPlan:
    """The channel plan the ROSpec will use, from the reader's capabilities.

    Raises:
        LlrpConfigError: No such hop table, or channels beyond the reader's.
    """
    try:
        plan = reports.plan_from_capabilities(capabilities, s.hop_table_id)
    except LlrpError as err:
        raise LlrpConfigError(f'reader at {s.address}: {err}') from None
    if s.channels and max(s.channels) > len(plan.frequencies_khz):
        msg = (f'reader at {s.address}: channels {list(s.channels)} exceed its '
               f'{len(plan.frequencies_khz)} channels')
        raise LlrpConfigError(msg)
    return plan


def _connect_error(s: LlrpSettings, err: OSError) -> ConnectError:
    if isinstance(err, socket.timeout | TimeoutError):
        return ConnectError(f'no LLRP reader answered at {s.address} within '
                            f'{s.connect_timeout_s:g} s (host down or filtered?)')
    if err.errno == errno.ECONNREFUSED:
        return ConnectError(f'connection to {s.address} refused: nothing listens on port '
                            f'{s.port} (reader booting, or LLRP disabled on it?)')
    if err.errno in (errno.EHOSTUNREACH, errno.ENETUNREACH):
        return ConnectError(f'host {s.host} is unreachable ({err.strerror}); check the '
                            "robot's network set-up (docs/llrp.md)")
    if isinstance(err, socket.gaierror):
        return ConnectError(f'host name {s.host!r} does not resolve ({err})')
    return ConnectError(f'cannot connect to {s.address}: {err}')


def _setup_timeout(s: LlrpSettings, state: str, received: int) -> SetupError:
    if not received:
        return SetupError(f'{s.address} accepted the connection but sent nothing in '
                          f'{s.setup_timeout_s:g} s: not an LLRP reader, or not its LLRP port '
                          f'({DEFAULT_PORT})?')
    return SetupError(f'reader at {s.address} did not finish the set-up in '
                      f'{s.setup_timeout_s:g} s (stuck in {state})')


def _config_or(err: LlrpError, s: LlrpSettings) -> LlrpError:
    """sllurp reports antennas or modes the reader lacks as set-up errors: make them config."""
    text = str(err)
    antennas = re.search(r'available=([\d,]*)', text)
    if 'Invalid antenna set' in text and antennas:
        return LlrpConfigError(f'reader at {s.address} has antennas {antennas.group(1)}; '
                               f'asked for {",".join(map(str, s.antennas))}')
    modes = re.search(r'valid mode_identifiers are (\[.*\])', text)
    if 'Invalid mode_identifier' in text and modes:
        return LlrpConfigError(f'reader at {s.address} has no mode {s.mode_identifier}; its '
                               f'modes are {modes.group(1)}')
    return err


def stream(settings: LlrpSettings, stop: threading.Event,
           sink: Callable[[list[LlrpTagRead]], None], *, period_s: float = 0.05,
           on_connect: Callable[[ReaderInfo], None] | None = None,
           on_error: Callable[[LlrpError, float], None] | None = None,
           on_poll: Callable[[LlrpStats], None] | None = None,
           backoff_s: float = 0.5, backoff_max_s: float = 10.0,
           reader: LlrpReader | None = None, retry_first: bool = True) -> LlrpStats:
    """Read until ``stop`` is set, across dropped connections and reboots.

    Reads go to ``sink`` in batches every ``period_s``. After an error, ``on_error(err, wait)``
    is called and the reader is reconnected after ``wait`` seconds (doubling up to
    ``backoff_max_s``, back to ``backoff_s`` after a connection that reached inventorying).
    ``on_poll(stats)`` is called after every poll (counters such as malformed reads).
    Settings the reader cannot take (:class:`LlrpConfigError`) end the stream: retrying would
    not help. With ``retry_first`` false, an error before the first connection reached
    inventorying is raised too (a check of a reader that is not there).
    """
    reader = reader or LlrpReader(settings)
    wait = backoff_s
    try:
        while not stop.is_set():
            try:
                info = reader.connect(cancel=stop)
                wait = backoff_s
                if on_connect is not None:
                    on_connect(info)
                while not stop.is_set():
                    batch = reader.poll(period_s)
                    if batch:
                        sink(batch)
                    if on_poll is not None:
                        on_poll(reader.stats)
                rest = reader.stop()
                if rest:
                    sink(rest)
            except ConfigError:
                raise
            except LlrpError as err:
                if stop.is_set():
                    break
                if not retry_first and reader.stats.connections == 0:
                    raise
                if on_error is not None:
                    on_error(err, wait)
                rest = reader.stop()  # what arrived before the reader stopped
                if rest:
                    sink(rest)
                if stop.wait(wait):
                    break
                wait = min(2.0 * wait, backoff_max_s)
    finally:
        reader.close()
    return reader.stats


def split_address(address: str, default_port: int = DEFAULT_PORT) -> tuple[str, int]:
    """``HOST``, ``HOST:PORT`` or ``[IPv6]:PORT`` as (host, port).

    Raises:
        LlrpConfigError: A port that is not a number.
    """
    host, port = address.strip(), default_port
    if host.startswith('['):
        inner, _, rest = host[1:].partition(']')
        host, text = inner, rest.lstrip(':')
    elif host.count(':') == 1:
        host, text = host.split(':')
    else:
        text = ''
    if text:
        if not text.isdigit():
            raise LlrpConfigError(f'LLRP address {address!r}: port {text!r} is not a number')
        port = int(text)
    return host, port
