"""An emulated M6e module on a pseudo-terminal, for tests and for trying the tools without one.

The emulator owns the master side of a pty pair and serves the protocol from a thread; the
driver opens the slave path like a real ``/dev/ttyUSB0``. It answers only when the slave's
termios speed equals its :attr:`M6eEmulator.baud` (a real module cannot decode bytes sent at
another rate). Faults can be injected: garbage, CRC errors, a reboot mid-stream, an unplug,
error statuses.

POSIX only (``os.openpty``, ``termios``); importing the module works everywhere.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import TypeVar

from rf_annotate_core.m6e import protocol as proto
from rf_annotate_core.m6e.errors import M6eError
from rf_annotate_core.m6e.protocol import Command, Opcode

log = logging.getLogger(__name__)

_T = TypeVar('_T')

OUTBOX_LIMIT = 1 << 16
"""Bytes the emulator keeps queued for a reader that does not read; more are dropped."""

NA_CHANNELS_KHZ = tuple(range(902_750, 927_251, 500))
"""The 50 FCC channels (kHz)."""
EU3_CHANNELS_KHZ = (865_700, 866_300, 866_900, 867_500)
"""The four ETSI (EU3) channels (kHz)."""


@lru_cache(maxsize=1)
def _speeds() -> dict[int, int]:
    """termios speed constants -> baud rates."""
    import termios

    return {getattr(termios, f'B{b}'): b for b in (
        1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
        if hasattr(termios, f'B{b}')}


@dataclass(frozen=True)
class EmulatedTag:
    """A tag the emulator reports while streaming.

    Attributes:
        epc: EPC as hex (whole 16-bit words).
        rssi_dbm: Reported RSSI (dBm).
        phase_deg: Raw phase of the first read (degrees; negative values wrap as u16, like
            firmware that reports signed phases).
        phase_step_deg: Added to the phase at each read (degrees).
        frequency_khz: Reported carrier (kHz); None: hop over the region's channels.
        antenna: Reported port; None: the configured antennas in turn.
    """

    epc: str
    rssi_dbm: int = -60
    phase_deg: float = 0.0
    phase_step_deg: float = 0.0
    frequency_khz: int | None = None
    antenna: int | None = None


@dataclass
class ModuleState:
    """What the emulated module remembers until it reboots or loses power."""

    bootloader: bool
    crc: bool
    region: int | None = None
    protocol: int | None = None
    antennas: tuple[tuple[int, int], ...] = ()
    power_centi_dbm: int | None = None
    read_filter: int | None = None
    gen2: dict[int, bytes] = field(default_factory=dict)
    streaming: bool = False
    on_time_ms: int = 250
    metadata: int = proto.Meta.ALL


class M6eEmulator:
    """An M6e on a pty, serving commands and a continuous tag stream from a thread.

    Args:
        tags: Tags reported in each search cycle.
        baud: Rate the module listens at (the driver must set the slave to this speed).
        bootloader: Power up in the bootloader (needs Boot Firmware before configuration).
        crc: Whether replies carry a CRC at power-up (reader config key 0x1B changes it).
        link: Path of a symlink to the slave, re-pointed on :meth:`replug`; None: use the
            slave's own path (which changes on replug).
        reads_per_cycle: Reads of each tag per search cycle.
        multiselect: Put the 0x88 byte before the option byte of streamed records.
        model: First hardware byte of Get Version (0x18: M6e).
        boot_delay_s: Time Boot Firmware takes (s).
    """

    def __init__(self, tags: Sequence[EmulatedTag] = (), *, baud: int = 115200,
                 bootloader: bool = False, crc: bool = True, link: str | Path | None = None,
                 reads_per_cycle: int = 1, multiselect: bool = False, model: int = 0x18,
                 boot_delay_s: float = 0.05) -> None:
        self.tags = tuple(tags)
        self.baud = baud
        self.link = None if link is None else Path(link)
        self.reads_per_cycle = reads_per_cycle
        self.multiselect = multiselect
        self.model = model
        self.boot_delay_s = boot_delay_s
        self.commands: list[Command] = []
        self.ignored_bytes = 0
        self.dropped_bytes = 0
        self._power_on = (bootloader, crc)
        self.state = ModuleState(bootloader=bootloader, crc=crc)
        self._failures: dict[int, tuple[int, bytes]] = {}
        self._bad_crc_left = 0
        self._parser = proto.CommandParser()
        self._outbox = bytearray()
        self._schedule: deque[tuple[float, bytes]] = deque()
        self._cycle = 0
        self._reads_sent = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path = ''
        self._actions: deque[tuple[Callable[[], object], _Result]] = deque()
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._running = False

    # --- life cycle -----------------------------------------------------------------------

    @property
    def path(self) -> str:
        """Path the driver should open (the symlink when one was asked for)."""
        return str(self.link) if self.link is not None else self._slave_path

    @property
    def plugged(self) -> bool:
        """Whether the pty exists (False after :meth:`unplug`)."""
        return self._master is not None

    def start(self) -> M6eEmulator:
        """Create the pty and start serving; returns self."""
        if self._thread is not None:
            return self
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._plug()
        self._running = True
        self._thread = threading.Thread(target=self._serve, name='m6e-emulator', daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving, close the pty and remove the symlink."""
        if self._thread is None:
            return
        self._running = False
        self._wake()
        self._thread.join(timeout=2.0)
        self._thread = None
        self._unplug()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> M6eEmulator:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- fault injection (thread-safe) ----------------------------------------------------

    def inject_garbage(self, data: bytes) -> None:
        """Send raw bytes now, between frames."""
        self._call(lambda: self._send_raw(bytes(data)))

    def inject_bad_crc(self, count: int = 1) -> None:
        """Corrupt the CRC of the next ``count`` streamed tag frames."""
        def arm() -> None:
            self._bad_crc_left += count
        self._call(arm)

    def fail(self, opcode: int, status: int, data: bytes = b'') -> None:
        """Answer every command ``opcode`` with ``status`` (and ``data``) until cleared."""
        def arm() -> None:
            self._failures[opcode] = (status, bytes(data))
        self._call(arm)

    def clear_failures(self) -> None:
        """Answer every command normally again."""
        self._call(self._failures.clear)

    def reboot(self) -> None:
        """Reboot mid-stream: forget the configuration, announce it with an 0x04 reply."""
        self._call(self._reboot)

    def unplug(self) -> None:
        """Close the pty (the driver sees an I/O error) and remove the symlink."""
        self._call(self._unplug)

    def replug(self) -> None:
        """Create a new pty at power-up state; re-point the symlink to it."""
        self._call(self._plug)

    def start_streaming(self, on_time_ms: int = 250, metadata: int = proto.Meta.ALL) -> None:
        """Stream tags as if a previous session had left the module reading."""
        def begin() -> None:
            self.state.protocol = proto.PROTOCOL_GEN2
            self._begin_stream(on_time_ms, metadata)
        self._call(begin)

    def wait_until(self, predicate: Callable[[M6eEmulator], bool], timeout_s: float = 2.0) -> bool:
        """Poll ``predicate(self)`` until it holds or ``timeout_s`` passes; returns it."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    @property
    def reads_sent(self) -> int:
        """Tag frames sent so far."""
        return self._reads_sent

    # --- thread ---------------------------------------------------------------------------

    def _call(self, action: Callable[[], _T]) -> _T:
        if self._thread is None or not self._running:
            return action()
        result = _Result()
        self._actions.append((action, result))
        self._wake()
        if not result.done.wait(timeout=2.0):
            msg = 'The emulator thread did not run the action within 2 s'
            raise M6eError(msg)
        if result.error is not None:
            raise result.error
        return result.value  # type: ignore[return-value]

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b'!')

    def _serve(self) -> None:
        while self._running:
            self._run_actions()
            master = self._master
            rlist = [self._wake_r] + ([master] if master is not None else [])
            wlist = [master] if master is not None and self._outbox else []
            ready_r, _, _ = select.select(rlist, wlist, [], self._wait_s())
            if self._wake_r in ready_r:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            if master is not None and master in ready_r and master == self._master:
                self._receive(master)
            self._emit_due()
            self._flush_outbox()
        self._run_actions()

    def _run_actions(self) -> None:
        while self._actions:
            action, result = self._actions.popleft()
            try:
                result.value = action()
            except Exception as err:  # handed to the caller's thread
                result.error = err
            result.done.set()

    def _wait_s(self) -> float:
        if not self._schedule:
            return 0.2
        return max(0.0, min(0.2, self._schedule[0][0] - time.monotonic()))

    def _receive(self, master: int) -> None:
        try:
            data = os.read(master, 4096)
        except OSError:
            return
        if not data:
            return
        if self._listening_speed() != self.baud:
            self.ignored_bytes += len(data)
            self._parser.reset(crc=True)
            return
        for command in self._parser.feed(data):
            self.commands.append(command)
            self._handle(command)

    def _listening_speed(self) -> int:
        import termios

        if self._slave is None:
            return 0
        try:
            attrs = termios.tcgetattr(self._slave)
        except termios.error:
            return 0
        return _speeds().get(attrs[4], 0)

    def _send_raw(self, data: bytes) -> None:
        if self._master is None:
            return
        room = OUTBOX_LIMIT - len(self._outbox)
        if len(data) > room:
            self.dropped_bytes += len(data) - max(room, 0)
            data = data[:max(room, 0)]
        self._outbox += data
        self._flush_outbox()

    def _flush_outbox(self) -> None:
        if self._master is None or not self._outbox:
            return
        try:
            written = os.write(self._master, self._outbox)
        except BlockingIOError:
            return
        except OSError:
            self._outbox.clear()
            return
        del self._outbox[:written]

    def _reply(self, opcode: int, status: int = proto.STATUS_OK, data: bytes = b'') -> None:
        self._send_raw(proto.encode_reply(opcode, status, data, crc=self.state.crc))

    # --- pty ------------------------------------------------------------------------------

    def _plug(self) -> None:
        import tty

        if self._master is not None:
            return
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_path = os.ttyname(slave)
        self.state = ModuleState(bootloader=self._power_on[0], crc=self._power_on[1])
        self._parser.reset(crc=True)
        self._outbox.clear()
        self._schedule.clear()
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + '.tmp')
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self._slave_path)
            tmp.replace(self.link)

    def _unplug(self) -> None:
        master, slave = self._master, self._slave
        self._master = self._slave = None
        self.state.streaming = False
        self._schedule.clear()
        self._outbox.clear()
        for fd in (master, slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def _reboot(self) -> None:
        self._schedule.clear()
        self._outbox.clear()
        self.state = ModuleState(bootloader=self._power_on[0], crc=self._power_on[1])
        self._parser.reset(crc=True)
        self._reply(Opcode.BOOT_FIRMWARE)

    # --- commands -------------------------------------------------------------------------

    def _handle(self, command: Command) -> None:
        op, data = command.opcode, command.data
        failure = self._failures.get(op)
        if failure is not None:
            self._reply(op, failure[0], failure[1])
            return
        if op == Opcode.GET_VERSION:
            self._reply(op, data=self._version().encode())
        elif op == Opcode.GET_CURRENT_PROGRAM:
            self._reply(op, data=bytes((0x01 if self.state.bootloader else 0x02,)))
        elif op == Opcode.BOOT_FIRMWARE:
            time.sleep(self.boot_delay_s)
            self.state.bootloader = False
            self._reply(op)
        elif self.state.bootloader:
            self._reply(op, 0x0101)
        else:
            self._reply_application(op, data)

    def _reply_application(self, op: int, data: bytes) -> None:
        handlers: dict[int, Callable[[bytes], _Answer]] = {
            Opcode.SET_REGION: self._set_region, Opcode.SET_PROTOCOL: self._set_protocol,
            Opcode.SET_ANTENNA: self._set_antennas, Opcode.SET_READ_POWER: self._set_power,
            Opcode.SET_READER_CONFIG: self._set_reader_config,
            Opcode.SET_PROTOCOL_PARAM: self._set_gen2, Opcode.CLEAR_TAG_BUFFER: _accept,
            Opcode.MULTI_PROTOCOL_TAG_OP: self._continuous,
        }
        handler = handlers.get(op)
        if handler is None:
            self._reply(op, 0x0101)
            return
        status, reply_data = handler(data)
        if status is not None:
            self._reply(op, status, reply_data)

    def _version(self) -> proto.VersionInfo:
        firmware = b'\x01\x23\x00\x15' if self.multiselect else b'\x01\x21\x01\x02'
        return proto.VersionInfo(bootloader=b'\x12\x01\x06\x00',
                                 hardware=bytes((self.model, 0x00, 0x00, 0x01)),
                                 firmware_date=b'\x20\x14\x04\x08', firmware_version=firmware,
                                 protocols=1 << (proto.PROTOCOL_GEN2 - 1))

    def _set_region(self, data: bytes) -> _Answer:
        if len(data) != 1:
            return 0x0100, b''
        if data[0] not in proto.REGIONS.values():
            return 0x010B, b''
        self.state.region = data[0]
        return proto.STATUS_OK, b''

    def _set_protocol(self, data: bytes) -> _Answer:
        if data != struct.pack('>H', proto.PROTOCOL_GEN2):
            return 0x0105, b''
        self.state.protocol = proto.PROTOCOL_GEN2
        return proto.STATUS_OK, b''

    def _set_antennas(self, data: bytes) -> _Answer:
        if len(data) < 3 or data[0] != 0x02 or len(data) % 2 == 0:
            return 0x0105, b''
        self.state.antennas = tuple((data[i], data[i + 1]) for i in range(1, len(data), 2))
        return proto.STATUS_OK, b''

    def _set_power(self, data: bytes) -> _Answer:
        if len(data) != 2:
            return 0x0100, b''
        (centi,) = struct.unpack('>h', data)
        if not 0 <= centi <= 3150:
            return 0x0105, b''
        self.state.power_centi_dbm = centi
        return proto.STATUS_OK, b''

    def _set_reader_config(self, data: bytes) -> _Answer:
        if len(data) != 3 or data[0] != 0x01:
            return 0x0105, b''
        if data[1] == proto.REPLY_CRC_KEY:
            self.state.crc = bool(data[2])
        elif data[1] == proto.READ_FILTER_KEY:
            self.state.read_filter = data[2]
        else:
            return 0x0105, b''
        return proto.STATUS_OK, b''

    def _set_gen2(self, data: bytes) -> _Answer:
        if len(data) < 3 or data[0] != proto.PROTOCOL_GEN2:
            return 0x0105, b''
        self.state.gen2[data[1]] = bytes(data[2:])
        return proto.STATUS_OK, b''

    def _continuous(self, data: bytes) -> _Answer:
        if len(data) >= 3 and data[2] == proto.CONTINUOUS_STOP:
            self.state.streaming = False
            self._schedule.clear()
            return proto.STATUS_OK, bytes((proto.CONTINUOUS_STOP,))
        if len(data) != 16 or data[2] != proto.CONTINUOUS_START:
            return 0x0105, b''
        if self.state.protocol != proto.PROTOCOL_GEN2:
            return 0x0401, b''
        on_time_ms, metadata = struct.unpack_from('>HH', data, 12)
        self._reply(Opcode.MULTI_PROTOCOL_TAG_OP, data=bytes((proto.CONTINUOUS_START,)))
        self._begin_stream(on_time_ms, metadata)
        return None, b''

    # --- stream ---------------------------------------------------------------------------

    def _begin_stream(self, on_time_ms: int, metadata: int) -> None:
        self.state.streaming = True
        self.state.on_time_ms = max(1, on_time_ms)
        self.state.metadata = metadata
        self._schedule.clear()
        self._plan_cycle(time.monotonic())

    def _plan_cycle(self, t0: float) -> None:
        """Queue one search cycle: tag frames spread over the on-time, then the keep-alive."""
        on_s = self.state.on_time_ms / 1000.0
        slots = [(tag, k) for k in range(self.reads_per_cycle) for tag in self.tags]
        for i, (tag, k) in enumerate(slots):
            offset_s = on_s * (i + 0.5) / len(slots)
            self._schedule.append((t0 + offset_s, self._tag_frame(tag, k, offset_s)))
        keep_alive = proto.encode_reply(Opcode.READ_TAG_MULTIPLE, proto.STATUS_NO_TAGS,
                                        crc=self.state.crc)
        self._schedule.append((t0 + on_s, keep_alive))
        self._cycle += 1

    def _tag_frame(self, tag: EmulatedTag, k: int, offset_s: float) -> bytes:
        antennas = self.state.antennas or ((1, 1),)
        tx, rx = antennas[self._cycle % len(antennas)]
        if tag.antenna is not None:
            tx = rx = tag.antenna
        n = self._cycle * self.reads_per_cycle + k
        record = proto.TagRecord(
            epc=bytes.fromhex(tag.epc), read_count=1, rssi_dbm=tag.rssi_dbm, tx_port=tx,
            rx_port=rx, frequency_khz=tag.frequency_khz or self._channel_khz(),
            timestamp_ms=round(offset_s * 1000.0),
            phase_raw=round(tag.phase_deg + n * tag.phase_step_deg) & 0xFFFF,
            protocol_id=proto.PROTOCOL_GEN2)
        return proto.encode_stream_tag(record, self.state.metadata, multiselect=self.multiselect,
                                       crc=self.state.crc)

    def _channel_khz(self) -> int:
        channels = EU3_CHANNELS_KHZ if self.state.region == proto.REGIONS['EU3'] else (
            NA_CHANNELS_KHZ)
        return channels[(self._cycle * 7) % len(channels)]

    def _emit_due(self) -> None:
        now = time.monotonic()
        while self._schedule and self._schedule[0][0] <= now and self.state.streaming:
            _, frame = self._schedule.popleft()
            if frame[2] == Opcode.READ_TAG_MULTIPLE and frame[3:5] == b'\x00\x00':
                frame = self._maybe_corrupt(frame)
                self._reads_sent += 1
            self._send_raw(frame)
            if not self._schedule:
                self._plan_cycle(now)

    def _maybe_corrupt(self, frame: bytes) -> bytes:
        if self._bad_crc_left <= 0 or not self.state.crc:
            return frame
        self._bad_crc_left -= 1
        return frame[:-1] + bytes((frame[-1] ^ 0x5A,))


_Answer = tuple[int | None, bytes]
"""Status to answer with (None: the handler answered itself) and reply data."""


def _accept(data: bytes) -> _Answer:
    return proto.STATUS_OK, b''


class _Result:
    """Outcome of an action run on the emulator thread."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.value: object = None
        self.error: Exception | None = None


def demo_tags() -> tuple[EmulatedTag, ...]:
    """A few scripted tags for trying ``rf-annotate reader --emulate``."""
    return (
        EmulatedTag('E2801160600002084E5D1545', rssi_dbm=-52, phase_deg=12.0, phase_step_deg=3.0),
        EmulatedTag('E2801160600002084E5D2A7B', rssi_dbm=-61, phase_deg=95.0, phase_step_deg=-2.0),
        EmulatedTag('300833B2DDD9014000000001', rssi_dbm=-67, phase_deg=170.0,
                    phase_step_deg=5.0),
    )
