"""An LLRP reader emulator on a TCP socket: an Impinj-like reader for tests and demos.

It answers the set-up an LLRP client sends (connection event, Impinj extensions, capabilities
with a power table, a mode table and an FCC-style hop table, reader configuration with
keep-alives, ROSpec add/enable/delete) and, while a ROSpec runs, streams RO_ACCESS_REPORTs of
its tags with EPC-96, antenna, channel index, first/last seen UTC stamps, tag seen count, peak
RSSI and Impinj's RF phase angle and peak RSSI (only the fields the ROSpec asked for).

Each tag's distance to the antenna varies slowly (a sine), so that its phase turns with the
carrier as a real one would: ``phase = 4 pi d f / c + offset (mod 2 pi)``, with Impinj's
180-degree ambiguity (a random extra pi on some reads) when ``pi_flips`` is set. The reader's
clock runs at ``clock_offset_s`` from the host's and drifts by ``clock_drift_ppm``.

Every read that went out whole is kept in :attr:`LlrpEmulator.sent` with the host time it was
made at, so that tests can check what a client published against what the reader sent.

Faults: :meth:`~LlrpEmulator.disconnect` (the reader closes the connection),
:meth:`~LlrpEmulator.reboot` (connection closed, port closed for a while, state lost),
:meth:`~LlrpEmulator.malform` (the next reports carry a parameter cut short),
:meth:`~LlrpEmulator.stall` (nothing sent, keep-alives included, socket left open),
``keepalive_slowdown`` (keep-alives later than asked), ``busy`` (another client holds the
reader), ``impinj=False`` (a reader without the Impinj extensions).
"""

from __future__ import annotations

import contextlib
import math
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from types import TracebackType

from rf_annotate_core.llrp import wire
from rf_annotate_core.llrp.wire import Impinj, Msg, Par

SPEED_OF_LIGHT = 299_792_458.0
FCC_HOP_TABLE_KHZ = tuple(902_750 + 500 * i for i in range(50))
"""The FCC plan: 50 channels, 902.75 to 927.25 MHz (a reader hops over them in its own order)."""
ETSI_CHANNELS_KHZ = (865_700, 866_300, 866_900, 867_500)
POWER_TABLE_CDBM = tuple(1000 + 25 * i for i in range(81))
"""Transmit power levels (0.01 dBm): 10.00 to 30.00 dBm in 0.25 dB steps."""
MODES = ((0, 640, 25000), (1, 640, 12500), (2, 274, 25000), (1002, 320, 25000))
"""(ModeIdentifier, BDR kbps, Tari ns) of the mode table."""
HOP_DWELL_S = 0.2
MANUFACTURER_IMPINJ = 25882
MODEL = 2001002


@dataclass(frozen=True)
class EmulatedTag:
    """A tag in view of the emulator's antennas.

    Attributes:
        epc: 96-bit EPC, 24 hex digits.
        distance_m: Mean distance to the antenna (m).
        swing_m: Amplitude of the distance's sine (m).
        period_s: Period of the sine (s).
        phase_offset: Tag and cable phase offset (rad).
        antennas: Antennas that see it (1-based); empty: all.
    """

    epc: str
    distance_m: float = 1.0
    swing_m: float = 0.3
    period_s: float = 6.0
    phase_offset: float = 0.0
    antennas: tuple[int, ...] = ()

    def distance(self, t: float) -> float:
        """Distance (m) at emulator time ``t`` (s)."""
        return self.distance_m + self.swing_m * math.sin(2 * math.pi * t / self.period_s)


def demo_tags() -> list[EmulatedTag]:
    """Four tags at different distances and speeds."""
    return [EmulatedTag('E28011606000020A1B2C3D01', 0.8, 0.25, 5.0, 0.3),
            EmulatedTag('E28011606000020A1B2C3D02', 1.2, 0.35, 7.0, 1.9),
            EmulatedTag('E28011606000020A1B2C3D03', 1.6, 0.20, 4.0, 4.0),
            EmulatedTag('E28011606000020A1B2C3D04', 2.1, 0.40, 9.0, 5.5)]


@dataclass(frozen=True)
class SentRead:
    """One read the emulator sent, as it made it.

    Attributes:
        epc: EPC.
        antenna: Antenna port.
        rssi_cdbm: Impinj peak RSSI (0.01 dBm).
        phase_steps: Impinj RF phase angle (0..4095).
        channel: Channel index (1-based).
        frequency_khz: Carrier frequency.
        reader_us: The reader's UTC stamp (us).
        host_ns: Host time the read was made at (ns).
    """

    epc: str
    antenna: int
    rssi_cdbm: int
    phase_steps: int
    channel: int
    frequency_khz: int
    reader_us: int
    host_ns: int


@dataclass
class _Spec:
    """What the client's ROSpec asked for."""

    rospec_id: int = 0
    antennas: tuple[int, ...] = (1,)
    power_index: int = 0
    rf_channel: int = 1
    fixed_list: tuple[int, ...] = ()
    hop_table: int = 1
    every_n: int = 1
    timeout_ms: int = 0
    selector: int = 0xFFFF
    phase: bool = False
    impinj_rssi: bool = False


@dataclass
class _Connection:
    sock: socket.socket
    lock: threading.Lock = field(default_factory=threading.Lock)
    spec: _Spec | None = None
    inventorying: bool = False
    keepalive_ms: int = 0
    alive: bool = True
    stalled_until: float = 0.0
    acks: int = 0
    msg_id: int = 1000


class LlrpEmulator:
    """The emulator: a listening socket on loopback and one client connection at a time.

    Args:
        tags: Tags in view.
        host: Address to listen on.
        port: Port; 0 picks a free one (see :attr:`port`).
        antennas: Antenna ports the reader has.
        hopping: FCC-style hop table (True) or ETSI fixed frequencies (False).
        impinj: Whether the Impinj extensions are there (no RF phase without them).
        busy: Refuse clients as if another one held the reader.
        read_rate_hz: Reads made per second while inventorying.
        clock_offset_s: Reader clock minus host clock at start (s).
        clock_drift_ppm: Reader clock rate error (ppm).
        pi_flips: Share of reads whose phase the reader reports with an extra pi.
        keepalive_slowdown: Keep-alives come this many times slower than the client asked
            (a slow keep-alive: above 3 the client counts the link as lost when no reads come).
        seed: Seed of the emulator's randomness.
    """

    def __init__(self, tags: list[EmulatedTag] | None = None, *, host: str = '127.0.0.1',
                 port: int = 0, antennas: int = 4, hopping: bool = True, impinj: bool = True,
                 busy: bool = False, read_rate_hz: float = 200.0, clock_offset_s: float = 0.0,
                 clock_drift_ppm: float = 0.0, pi_flips: float = 0.0,
                 keepalive_slowdown: float = 1.0, seed: int = 0) -> None:
        self.tags = list(tags if tags is not None else demo_tags())
        self.host = host
        self.port = port
        self.antennas = antennas
        self.hopping = hopping
        self.impinj = impinj
        self.busy = busy
        self.read_rate_hz = read_rate_hz
        self.clock_offset_s = clock_offset_s
        self.clock_drift_ppm = clock_drift_ppm
        self.pi_flips = pi_flips
        self.keepalive_slowdown = keepalive_slowdown
        self.rng = random.Random(seed)
        self.sent: list[SentRead] = []
        self.malformed_sent: list[SentRead] = []
        self.connections = 0
        self.keepalives_sent = 0
        self._malform: list[str] = []
        self._t0_ns = time.time_ns()
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._conn: _Connection | None = None
        self._stop = threading.Event()
        self._down_until = 0.0
        self._threads: list[threading.Thread] = []

    # --- life cycle ---------------------------------------------------------------------------

    def start(self) -> LlrpEmulator:
        """Listen and serve in background threads."""
        self._listen()
        for target, name in ((self._accept_loop, 'accept'), (self._inventory_loop, 'inventory'),
                             (self._keepalive_loop, 'keepalive')):
            t = threading.Thread(target=target, name=f'llrp-emulator-{name}', daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def __enter__(self) -> LlrpEmulator:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving and close every socket."""
        self._stop.set()
        self._drop_connection()
        self._unlisten()
        for t in self._threads:
            t.join(2.0)

    @property
    def frequencies_khz(self) -> tuple[int, ...]:
        """The channel plan: frequency of channel index i+1."""
        return FCC_HOP_TABLE_KHZ if self.hopping else ETSI_CHANNELS_KHZ

    @property
    def connected(self) -> bool:
        """Whether a client is connected."""
        return self._conn is not None

    @property
    def inventorying(self) -> bool:
        """Whether a ROSpec runs."""
        c = self._conn
        return c is not None and c.inventorying

    # --- faults -------------------------------------------------------------------------------

    def disconnect(self) -> None:
        """Close the client's connection (what was sent before still arrives)."""
        self._drop_connection()

    def reboot(self, down_s: float = 1.0) -> None:
        """Close the connection and the port; listen again after ``down_s``; state is lost."""
        self._drop_connection()
        self._unlisten()
        self._down_until = time.monotonic() + down_s

    def malform(self, kind: str = 'cut', count: int = 1) -> None:
        """Corrupt the next ``count`` reports.

        ``cut``: the message ends inside the read's LastSeenTimestampUTC (its TagReportData
        claims bytes that are not there); ``short_rssi``: the read's ImpinjPeakRSSI carries
        one byte instead of two (its own length says so); ``bad_phase``: an RF phase angle of
        4096 or more.
        """
        if kind not in ('cut', 'short_rssi', 'bad_phase'):
            raise ValueError(f'unknown malformation {kind!r}')
        with self._lock:
            self._malform.extend([kind] * count)

    def stall(self, seconds: float) -> None:
        """Send nothing on the current connection for ``seconds``, keep-alives included."""
        c = self._conn
        if c is not None:
            c.stalled_until = time.monotonic() + seconds

    def reader_us(self, host_ns: int) -> int:
        """The reader's clock (us) at a host time (ns)."""
        elapsed = host_ns - self._t0_ns
        reader_ns = self._t0_ns + self.clock_offset_s * 1e9 + elapsed * (
            1.0 + self.clock_drift_ppm * 1e-6)
        return int(reader_ns // 1000)

    # --- sockets ------------------------------------------------------------------------------

    def _listen(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(2)
        s.settimeout(0.05)
        self.port = s.getsockname()[1]
        self._listener = s

    def _unlisten(self) -> None:
        s, self._listener = self._listener, None
        if s is not None:
            s.close()

    def _drop_connection(self) -> None:
        """End the connection with a FIN after what was sent: the client still reads all of it
        (closing with unread bytes on our side would send a reset, which throws away what the
        client has not read yet). The connection's reader thread closes the socket once the
        client has closed its side, or the emulator stops."""
        c, self._conn = self._conn, None
        if c is None:
            return
        with c.lock:
            c.alive = False
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_WR)

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            if self._listener is None:
                if time.monotonic() >= self._down_until and not self._stop.is_set():
                    self._listen()
                else:
                    time.sleep(0.02)
                continue
            try:
                sock, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            self._serve(sock)

    def _serve(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.busy or self._conn is not None:
            _send_raw(sock, _connection_event(self.reader_us(time.time_ns()), 2))
            sock.close()
            return
        conn = _Connection(sock)
        self._conn = conn
        self.connections += 1
        self._send(conn, _connection_event(self.reader_us(time.time_ns()), 0))
        t = threading.Thread(target=self._read_loop, args=(conn,), name='llrp-emulator-conn',
                             daemon=True)
        t.start()

    def _read_loop(self, conn: _Connection) -> None:
        framer = wire.Framer()
        conn.sock.settimeout(0.1)
        closing_since = 0.0
        while not self._stop.is_set():
            if not conn.alive:  # dropped: read on until the client closes (at most 2 s)
                closing_since = closing_since or time.monotonic()
                if time.monotonic() - closing_since > 2.0:
                    break
            try:
                data = conn.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            if not conn.alive:
                continue
            try:
                messages = framer.feed(data)
            except wire.WireError:
                break
            for m in messages:
                if not self._handle(conn, m):
                    break
        if self._conn is conn:
            self._drop_connection()
        conn.sock.close()

    def _send(self, conn: _Connection, data: bytes, *, report: bool = False) -> bool:
        """Send whole or not at all; False when the connection is gone (or, for a ``report``,
        when the ROSpec was stopped meanwhile: a reader sends no report after that)."""
        with conn.lock:
            if not conn.alive or (report and not conn.inventorying):
                return False
            return _send_raw(conn.sock, data)

    # --- set-up -------------------------------------------------------------------------------

    def _handle(self, conn: _Connection, m: wire.Message) -> bool:
        reply = self._reply(conn, m)
        if reply is not None:
            self._send(conn, reply)
        if m.type == Msg.CLOSE_CONNECTION:
            self._drop_connection()
            return False
        return True

    def _reply(self, conn: _Connection, m: wire.Message) -> bytes | None:
        ok = wire.status()
        t = m.type
        if t == Msg.CUSTOM:
            if not self.impinj or m.subtype != wire.IMPINJ_ENABLE_EXTENSIONS:
                return _error_message(m.msg_id, 109, 'custom message not supported')
            return wire.custom_message(wire.VENDOR_IMPINJ, wire.IMPINJ_ENABLE_EXTENSIONS_RESPONSE,
                                       m.msg_id, ok)
        if t == Msg.GET_READER_CAPABILITIES:
            return wire.message(Msg.GET_READER_CAPABILITIES_RESPONSE, m.msg_id, ok,
                                self._capabilities())
        if t == Msg.GET_READER_CONFIG:
            return wire.message(Msg.GET_READER_CONFIG_RESPONSE, m.msg_id, ok)
        if t == Msg.SET_READER_CONFIG:
            conn.keepalive_ms = _keepalive_ms(m.body)
            return wire.message(Msg.SET_READER_CONFIG_RESPONSE, m.msg_id, ok)
        if t == Msg.ADD_ROSPEC:
            try:
                conn.spec = _parse_rospec(m.body)
            except (wire.WireError, struct.error) as err:
                return wire.message(Msg.ADD_ROSPEC_RESPONSE, m.msg_id,
                                    wire.status(100, f'ROSpec: {err}'))
            problem = self._check_spec(conn.spec)
            if problem:
                conn.spec = None
                return wire.message(Msg.ADD_ROSPEC_RESPONSE, m.msg_id, wire.status(101, problem))
            return wire.message(Msg.ADD_ROSPEC_RESPONSE, m.msg_id, ok)
        if t in (Msg.ENABLE_ROSPEC, Msg.START_ROSPEC):
            conn.inventorying = conn.spec is not None
            reply = Msg.ENABLE_ROSPEC_RESPONSE if t == Msg.ENABLE_ROSPEC else \
                Msg.START_ROSPEC_RESPONSE
            return wire.message(reply, m.msg_id, ok)
        if t in (Msg.DELETE_ROSPEC, Msg.STOP_ROSPEC, Msg.DISABLE_ROSPEC):
            with conn.lock:  # no report after this one's response
                conn.inventorying = False
            if t == Msg.DELETE_ROSPEC:
                conn.spec = None
            return wire.message(t + 10, m.msg_id, ok)
        if t == Msg.DELETE_ACCESSSPEC:
            return wire.message(Msg.DELETE_ACCESSSPEC_RESPONSE, m.msg_id, ok)
        if t == Msg.CLOSE_CONNECTION:
            conn.inventorying = False
            return wire.message(Msg.CLOSE_CONNECTION_RESPONSE, m.msg_id, ok)
        if t == Msg.KEEPALIVE_ACK:
            conn.acks += 1
            return None
        if t == Msg.ENABLE_EVENTS_AND_REPORTS:
            return None
        return _error_message(m.msg_id, 109, f'message type {t} not supported')

    def _check_spec(self, spec: _Spec) -> str:
        """What a real reader would refuse in the ROSpec, '' when nothing."""
        channels = len(self.frequencies_khz)
        if any(not 1 <= a <= self.antennas for a in spec.antennas) or not spec.antennas:
            return f'antennas {list(spec.antennas)} outside 1..{self.antennas}'
        if any(not 1 <= c <= channels for c in (spec.rf_channel, *spec.fixed_list)):
            return f'channel index outside 1..{channels}'
        if spec.fixed_list and self.hopping is False:
            return 'ImpinjFixedFrequencyList on a fixed-frequency reader'
        if spec.hop_table != 1 and self.hopping:
            return f'hop table {spec.hop_table} unknown'
        if spec.power_index > len(POWER_TABLE_CDBM):
            return f'transmit power index {spec.power_index} unknown'
        return ''

    def _capabilities(self) -> bytes:
        firmware = b'7.6.0.240'
        general = wire.tlv(Par.GENERAL_DEVICE_CAPABILITIES,
                           struct.pack('!HHIIH', self.antennas, 0xC000, MANUFACTURER_IMPINJ,
                                       MODEL, len(firmware)), firmware)
        llrp_caps = wire.tlv(Par.LLRP_CAPABILITIES, struct.pack('!BBHIIIII', 0, 0, 0, 1, 1, 1,
                                                                 1, 1))
        powers = b''.join(wire.tlv(Par.TRANSMIT_POWER_LEVEL, struct.pack('!HH', i + 1, p))
                          for i, p in enumerate(POWER_TABLE_CDBM))
        freqs = self.frequencies_khz
        if self.hopping:
            table = wire.tlv(Par.FREQUENCY_HOP_TABLE, struct.pack('!BBH', 1, 0, len(freqs)),
                             struct.pack(f'!{len(freqs)}I', *freqs))
            info = wire.tlv(Par.FREQUENCY_INFORMATION, b'\x80', table)
        else:
            table = wire.tlv(Par.FIXED_FREQUENCY_TABLE, struct.pack('!H', len(freqs)),
                             struct.pack(f'!{len(freqs)}I', *freqs))
            info = wire.tlv(Par.FREQUENCY_INFORMATION, b'\x00', table)
        modes = wire.tlv(Par.UHF_C1G2_RF_MODE_TABLE, *(
            wire.tlv(Par.UHF_C1G2_RF_MODE_ENTRY, struct.pack(
                '!IBBBBIIIII', ident, 0x80, 2, 0, 4, bdr * 1000, 1500, tari, tari, 0))
            for ident, bdr, tari in MODES))
        band = wire.tlv(Par.UHF_BAND_CAPABILITIES, powers, info, modes)
        regulatory = wire.tlv(Par.REGULATORY_CAPABILITIES, struct.pack('!HH', 840, 1), band)
        c1g2 = wire.tlv(Par.C1G2_LLRP_CAPABILITIES, struct.pack('!BH', 0, 2))
        return general + llrp_caps + regulatory + c1g2

    # --- streaming ----------------------------------------------------------------------------

    def _keepalive_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(0.01):
            c = self._conn
            if c is None or c.keepalive_ms <= 0:
                last = time.monotonic()
                continue
            now = time.monotonic()
            if now - last >= c.keepalive_ms * self.keepalive_slowdown / 1000.0:
                last = now
                if now >= c.stalled_until:
                    c.msg_id += 1
                    if self._send(c, wire.message(Msg.KEEPALIVE, c.msg_id)):
                        self.keepalives_sent += 1

    def _inventory_loop(self) -> None:
        pending: list[SentRead] = []
        first_pending = 0.0
        period = 1.0 / self.read_rate_hz
        next_due = time.monotonic()
        turn = 0
        conn_seen: _Connection | None = None
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_due:
                time.sleep(min(period, next_due - now))
                continue
            next_due = max(next_due + period, now - 10 * period)
            c = self._conn
            if c is not conn_seen:
                pending, conn_seen = [], c
            if c is None or not c.inventorying or c.spec is None:
                pending = []
                continue
            if now < c.stalled_until:
                pending = []  # a stalled reader sends nothing; these reads are never sent
                continue
            read = self._make_read(c.spec, turn)
            turn += 1
            if read is None:
                continue
            if not pending:
                first_pending = now
            pending.append(read)
            timed_out = c.spec.timeout_ms > 0 and (now - first_pending) * 1000 >= \
                c.spec.timeout_ms
            if len(pending) >= max(1, c.spec.every_n) or timed_out:
                self._send_report(c, pending)
                pending = []

    def _make_read(self, spec: _Spec, turn: int) -> SentRead | None:
        if not self.tags:
            return None
        tag = self.tags[turn % len(self.tags)]
        antenna = spec.antennas[(turn // len(self.tags)) % len(spec.antennas)]
        if tag.antennas and antenna not in tag.antennas:
            return None
        host_ns = time.time_ns()
        t = (host_ns - self._t0_ns) * 1e-9
        channel = self._channel(spec, t)
        freq = self.frequencies_khz[channel - 1]
        d = tag.distance(t)
        phase = (4 * math.pi * d * freq * 1e3 / SPEED_OF_LIGHT + tag.phase_offset)
        if self.pi_flips > 0 and self.rng.random() < self.pi_flips:
            phase += math.pi
        steps = round((phase % (2 * math.pi)) / (2 * math.pi) * 4096) % 4096
        power_db = POWER_TABLE_CDBM[spec.power_index - 1] / 100 if spec.power_index else 30.0
        rssi = power_db - 75.0 - 40.0 * math.log10(max(d, 0.1))
        return SentRead(tag.epc, antenna, round(rssi * 100), steps, channel, freq,
                        self.reader_us(host_ns), host_ns)

    def _channel(self, spec: _Spec, t: float) -> int:
        hop = int(t / HOP_DWELL_S)
        if spec.fixed_list:
            return spec.fixed_list[hop % len(spec.fixed_list)]
        if self.hopping:  # the reader's own pseudo-random order over the whole table
            return 1 + (hop * 17) % len(self.frequencies_khz)
        return spec.rf_channel

    def _send_report(self, conn: _Connection, reads: list[SentRead]) -> None:
        spec = conn.spec
        if spec is None:
            return
        with self._lock:
            kind = self._malform.pop(0) if self._malform else ''
        body = b''.join(_tag_report_data(r, spec, kind if i == 0 else '')
                        for i, r in enumerate(reads))
        if kind == 'cut':
            body = body[:_cut_point(reads[0], spec)]
        conn.msg_id += 1
        if self._send(conn, wire.message(Msg.RO_ACCESS_REPORT, conn.msg_id, body), report=True):
            if kind == 'cut':
                self.malformed_sent.extend(reads)  # the reads after the cut are gone too
            elif kind:
                self.malformed_sent.append(reads[0])
                self.sent.extend(reads[1:])
            else:
                self.sent.extend(reads)


def _send_raw(sock: socket.socket, data: bytes) -> bool:
    try:
        sock.sendall(data)
    except OSError:
        return False
    return True


def _connection_event(reader_us: int, status: int) -> bytes:
    data = wire.tlv(Par.READER_EVENT_NOTIFICATION_DATA,
                    wire.tlv(Par.UTC_TIMESTAMP, struct.pack('!Q', reader_us)),
                    wire.tlv(Par.CONNECTION_ATTEMPT_EVENT, struct.pack('!H', status)))
    return wire.message(Msg.READER_EVENT_NOTIFICATION, 0, data)


def _error_message(msg_id: int, code: int, text: str) -> bytes:
    return wire.message(Msg.ERROR_MESSAGE, msg_id, wire.status(code, text))


def _keepalive_ms(body: bytes) -> int:
    p = wire.find(body, 1, len(body), Par.KEEPALIVE_SPEC)  # after ResetToFactoryDefaults
    if p is None or p.end - p.start < 5:
        return 0
    trigger, interval = struct.unpack_from('!BI', body, p.start)
    return int(interval) if trigger == 1 else 0


def _tag_report_data(r: SentRead, spec: _Spec, kind: str) -> bytes:
    sel = spec.selector
    parts = [wire.tv(Par.EPC_96, bytes.fromhex(r.epc))]
    if sel & (1 << 12):
        parts.append(wire.tv(Par.ANTENNA_ID, struct.pack('!H', r.antenna)))
    if sel & (1 << 10):
        parts.append(wire.tv(Par.PEAK_RSSI, struct.pack('!b', max(-128, round(r.rssi_cdbm / 100)))))
    if sel & (1 << 11):
        parts.append(wire.tv(Par.CHANNEL_INDEX, struct.pack('!H', r.channel)))
    if sel & (1 << 9):
        parts.append(wire.tv(Par.FIRST_SEEN_UTC, struct.pack('!Q', r.reader_us)))
    if sel & (1 << 8):
        parts.append(wire.tv(Par.LAST_SEEN_UTC, struct.pack('!Q', r.reader_us)))
    if sel & (1 << 7):
        parts.append(wire.tv(Par.TAG_SEEN_COUNT, struct.pack('!H', 1)))
    if spec.phase:
        steps = 4096 + r.phase_steps if kind == 'bad_phase' else r.phase_steps
        parts.append(wire.custom(wire.VENDOR_IMPINJ, Impinj.RF_PHASE_ANGLE,
                                 struct.pack('!H', steps)))
    if spec.impinj_rssi:
        value = struct.pack('!h', r.rssi_cdbm)
        parts.append(wire.custom(wire.VENDOR_IMPINJ, Impinj.PEAK_RSSI,
                                 value[:1] if kind == 'short_rssi' else value))
    return wire.tlv(Par.TAG_REPORT_DATA, *parts)


def _cut_point(r: SentRead, spec: _Spec) -> int:
    """Bytes of the first TagReportData kept by a ``cut``: up to the middle of its last stamp."""
    whole = _tag_report_data(r, spec, '')
    for ptype, start, _end, _vendor, _subtype in wire.walk(whole, 4, len(whole)):
        if ptype == Par.LAST_SEEN_UTC:
            return start + 4
    return len(whole) // 2


def _parse_rospec(body: bytes) -> _Spec:
    """The parts of an ADD_ROSPEC the emulator honours."""
    spec = _Spec()
    rospec = wire.find(body, 0, len(body), Par.ROSPEC)
    if rospec is None:
        raise wire.WireError('ADD_ROSPEC without a ROSpec')
    spec.rospec_id = struct.unpack_from('!I', body, rospec.start)[0]
    for p in wire.params(body, rospec.start + 6, rospec.end):
        if p.type == Par.AISPEC:
            _parse_aispec(body, p, spec)
        elif p.type == Par.RO_REPORT_SPEC:
            _parse_report_spec(body, p, spec)
    return spec


def _parse_aispec(body: bytes, p: wire.Param, spec: _Spec) -> None:
    (count,) = struct.unpack_from('!H', body, p.start)
    spec.antennas = struct.unpack_from(f'!{count}H', body, p.start + 2)
    for q in wire.params(body, p.start + 2 + 2 * count, p.end):
        if q.type == Par.AISPEC_STOP_TRIGGER:
            obs = wire.find(body, q.start + 5, q.end, Par.TAG_OBSERVATION_TRIGGER)
            if obs is not None:
                _, _, n, _, _, timeout = struct.unpack_from('!BBHHHI', body, obs.start)
                spec.every_n, spec.timeout_ms = int(n), int(timeout)
        elif q.type == Par.INVENTORY_PARAMETER_SPEC:
            for a in wire.params(body, q.start + 3, q.end):
                if a.type == Par.ANTENNA_CONFIGURATION:
                    _parse_antenna_config(body, a, spec)


def _parse_antenna_config(body: bytes, a: wire.Param, spec: _Spec) -> None:
    for q in wire.params(body, a.start + 2, a.end):
        if q.type == Par.RF_TRANSMITTER:
            hop, channel, power = struct.unpack_from('!HHH', body, q.start)
            spec.hop_table, spec.power_index, spec.rf_channel = int(hop), int(power), int(channel)
        elif q.type == Par.C1G2_INVENTORY_COMMAND:
            for r in wire.params(body, q.start + 1, q.end):
                if r.type == Par.CUSTOM and r.subtype == 26:  # ImpinjFixedFrequencyList
                    _mode, _res, n = struct.unpack_from('!HHH', body, r.start)
                    listed = struct.unpack_from(f'!{n}H', body, r.start + 6)
                    spec.fixed_list = tuple(int(c) for c in listed)


def _parse_report_spec(body: bytes, p: wire.Param, spec: _Spec) -> None:
    for q in wire.params(body, p.start + 3, p.end):
        if q.type == Par.TAG_REPORT_CONTENT_SELECTOR:
            spec.selector = struct.unpack_from('!H', body, q.start)[0]
        elif q.type == Par.CUSTOM and q.subtype == Impinj.TAG_REPORT_CONTENT_SELECTOR:
            for r in wire.params(body, q.start, q.end):
                if r.subtype == Impinj.ENABLE_RF_PHASE_ANGLE:
                    spec.phase = struct.unpack_from('!H', body, r.start)[0] != 0
                elif r.subtype == Impinj.ENABLE_PEAK_RSSI:
                    spec.impinj_rssi = struct.unpack_from('!H', body, r.start)[0] != 0
