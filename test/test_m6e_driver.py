"""M6e driver against the emulated module over a real pty; the ``reader`` command."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rf_annotate_core.cli import main
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.m6e import (
    EmulatedTag,
    M6eEmulator,
    M6eReader,
    M6eTagRead,
    PortError,
    ReaderNotFoundError,
    StatusError,
    UnsupportedError,
    to_tag_reads,
)
from rf_annotate_core.m6e.protocol import REGIONS, Opcode

pytestmark = pytest.mark.skipif(not hasattr(os, 'openpty'), reason='needs a POSIX pty')

EPC_A = 'E2801160600002084E5D1545'
EPC_B = '300833B2DDD9014000000001'
TAGS = (EmulatedTag(EPC_A, rssi_dbm=-52, phase_deg=30.0, frequency_khz=915_250, antenna=1),
        EmulatedTag(EPC_B, rssi_dbm=-67, phase_deg=-3.0, frequency_khz=902_750, antenna=2))
ON_TIME_MS = 20
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def link(tmp_path: Path) -> Path:
    return tmp_path / 'ttyM6e'


@pytest.fixture
def emulator(link: Path) -> Iterator[M6eEmulator]:
    with M6eEmulator(TAGS, link=link) as emu:
        yield emu


def make_reader(port: str | Path, **kwargs: object) -> M6eReader:
    options: dict[str, object] = {'on_time_ms': ON_TIME_MS, 'timeout_s': 0.5,
                                  'probe_timeout_s': 0.05, 'backoff_s': 0.05,
                                  'backoff_max_s': 0.2, 'stall_timeout_s': 0.4,
                                  'antennas': (1, 2)}
    options.update(kwargs)
    return M6eReader(str(port), **options)  # type: ignore[arg-type]


def take(reader: M6eReader, count: int, timeout_s: float = 3.0) -> list[M6eTagRead]:
    """The next ``count`` reads (fails the test when they do not come in time)."""
    got: list[M6eTagRead] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < count and time.monotonic() < deadline:
        for read in reader.reads(duration_s=0.05):
            got.append(read)
            if len(got) == count:
                break
    assert len(got) == count, f'only {len(got)} of {count} reads in {timeout_s} s'
    return got


def take_after_reconnect(reader: M6eReader, count: int, timeout_s: float = 5.0,
                         ) -> list[M6eTagRead]:
    """Read until the reader has reconnected once, then return the next ``count`` reads."""
    deadline = time.monotonic() + timeout_s
    while reader.stats.reconnects == 0 and time.monotonic() < deadline:
        for _ in reader.reads(duration_s=0.05):
            pass
    assert reader.stats.reconnects == 1, 'the reader did not reconnect'
    return take(reader, count)


# --- connecting ----------------------------------------------------------------------------

def test_connect_probes_the_baud_boots_the_firmware_and_configures(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, baud=9600, bootloader=True) as emu:
        reader = make_reader(link, baud=115200)
        version = reader.connect()
        reader.close()
        assert version.model == 'M6e'
        assert emu.ignored_bytes > 0
        state = emu.state
        assert not state.bootloader
        assert state.crc
        assert state.region == REGIONS['NA']
        assert state.protocol == 5
        assert state.antennas == ((1, 1), (2, 2))
        assert state.power_centi_dbm == 3000
        assert state.read_filter == 0
        assert state.gen2 == {0x00: b'\x01', 0x01: b'\x01\x00', 0x12: b'\x00'}
        opcodes = [c.opcode for c in emu.commands]
        assert opcodes.index(Opcode.BOOT_FIRMWARE) < opcodes.index(Opcode.SET_REGION)


def test_connect_applies_region_power_session_target_and_q(emulator: M6eEmulator) -> None:
    reader = make_reader(emulator.path, region='EU3', power_dbm=27.5, antennas=(2,), session=2,
                         target='B', q=4)
    reader.connect()
    reader.close()
    state = emulator.state
    assert state.region == REGIONS['EU3']
    assert state.power_centi_dbm == 2750
    assert state.antennas == ((2, 2),)
    assert state.gen2 == {0x00: b'\x02', 0x01: b'\x01\x01', 0x12: b'\x01\x04'}


def test_connect_stops_a_stream_left_running_by_a_previous_session(
        emulator: M6eEmulator) -> None:
    emulator.start_streaming(on_time_ms=ON_TIME_MS)
    reader = make_reader(emulator.path)
    reader.connect()
    assert not emulator.state.streaming
    assert {r.epc for r in take(reader, 4)} == {EPC_A, EPC_B}
    reader.stop()
    reader.close()


def test_an_error_status_raises_status_error_naming_port_and_code(
        emulator: M6eEmulator) -> None:
    emulator.fail(Opcode.SET_REGION, 0x0105)
    reader = make_reader(emulator.path)
    with pytest.raises(StatusError, match=r'on .*ttyM6e answered opcode 0x97 with status '
                                          r'0x0105 \(invalid parameter\)') as info:
        reader.connect()
    assert info.value.status == 0x0105
    assert info.value.name == 'invalid parameter'
    assert not reader.connected


def test_a_firmware_assertion_reports_its_file_and_line(emulator: M6eEmulator) -> None:
    emulator.fail(Opcode.SET_PROTOCOL, 0x7F01, struct.pack('>I', 1234) + b'tm_reader.c\0')
    with pytest.raises(StatusError, match=r'firmware assertion\) at tm_reader.c line 1234'):
        make_reader(emulator.path).connect()


def test_a_port_where_nothing_answers_raises_reader_not_found(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, baud=1200):
        reader = make_reader(link, probe_timeout_s=0.02)
        with pytest.raises(ReaderNotFoundError, match=r'No M6e reader answers on .*ttyM6e'):
            reader.connect()


def test_a_missing_port_raises_port_error(tmp_path: Path) -> None:
    with pytest.raises(PortError, match=r'Cannot open serial port .*absent'):
        make_reader(tmp_path / 'absent').connect()


def test_settings_are_checked_before_anything_is_opened() -> None:
    with pytest.raises(UnsupportedError, match=r'fixed carrier frequency .* not supported'):
        M6eReader('/dev/null', frequency_khz=915_000)
    with pytest.raises(ConfigError, match="Unknown region 'MARS'"):
        M6eReader('/dev/null', region='MARS')
    with pytest.raises(ConfigError, match='lacks fields a read needs'):
        M6eReader('/dev/null', metadata=0x0001)
    with pytest.raises(ConfigError, match='out of the M6e range'):
        M6eReader('/dev/null', power_dbm=33.0)


# --- streaming -----------------------------------------------------------------------------

def fake_clock() -> tuple[list[int], object]:
    calls: list[int] = []

    def clock_ns() -> int:
        calls.append(len(calls))
        return len(calls) * 10**12
    return calls, clock_ns


def test_streamed_reads_carry_the_scripted_fields_and_cycle_stamps(
        emulator: M6eEmulator) -> None:
    calls, clock = fake_clock()
    reader = make_reader(emulator.path, clock_ns=clock)
    reads = take(reader, 12)
    reader.stop()
    reader.close()
    by_epc = {r.epc: r for r in reads}
    a, b = by_epc[EPC_A], by_epc[EPC_B]
    assert (a.antenna, a.rssi, a.frequency, a.read_count) == (1, -52.0, 915_250, 1)
    assert (b.antenna, b.rssi, b.frequency) == (2, -67.0, 902_750)
    assert a.phase == pytest.approx(math.radians(30.0), abs=1e-9)
    assert b.phase == pytest.approx(math.radians(177.0), abs=1e-9)
    assert all(r.phase_period == math.pi for r in reads)
    # two tags spread over a 20 ms cycle: records at 5 ms and 15 ms after each cycle base
    offsets = {r.stamp_ns % 10**12 for r in reads}
    assert offsets == {5_000_000, 15_000_000}
    bases = [r.stamp_ns // 10**12 for r in reads]
    assert bases == sorted(bases)
    assert set(bases) <= set(range(1, len(calls) + 1))
    assert len(set(bases)) >= 5


def test_stop_ends_the_stream_and_accounts_for_every_read(emulator: M6eEmulator) -> None:
    reader = make_reader(emulator.path)
    got = take(reader, 10)
    got += reader.stop()
    assert not reader.streaming
    assert emulator.wait_until(lambda e: not e.state.streaming)
    sent = emulator.reads_sent
    reader.close()
    assert len(got) == sent
    assert reader.stats.tags == sent


def test_replies_without_crc_are_accepted_when_the_module_sends_none(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, crc=False) as emu:
        reader = make_reader(link, crc=False)
        reads = take(reader, 8)
        reader.stop()
        reader.close()
        assert not emu.state.crc
    assert {r.epc for r in reads} == {EPC_A, EPC_B}
    assert reader.stats.bad_crc == 0


def test_connect_turns_the_reply_crc_on(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, crc=False) as emu:
        reader = make_reader(link)
        reader.connect()
        reader.close()
        assert emu.state.crc


def test_records_with_the_0x88_lead_byte_decode_like_plain_ones(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, multiselect=True) as emu:
        reader = make_reader(link)
        reads = take(reader, 6)
        reader.stop()
        reader.close()
        assert emu.reads_sent >= 6
    assert {r.epc for r in reads} == {EPC_A, EPC_B}
    assert reader.stats.decode_errors == 0


# --- recovery ------------------------------------------------------------------------------

def test_garbage_between_frames_is_skipped_with_one_resync(emulator: M6eEmulator) -> None:
    reader = make_reader(emulator.path)
    take(reader, 4)
    garbage = bytes(range(0x20, 0x60))
    emulator.inject_garbage(garbage)
    reads = take(reader, 8)
    reader.stop()
    reader.close()
    assert {r.epc for r in reads} == {EPC_A, EPC_B}
    assert reader.stats.resyncs == 1
    assert reader.stats.skipped_bytes == len(garbage)


def test_garbage_with_ff_bytes_does_not_stop_the_stream(emulator: M6eEmulator) -> None:
    rng = np.random.default_rng(7)
    reader = make_reader(emulator.path)
    take(reader, 2)
    for _ in range(3):
        emulator.inject_garbage(rng.integers(0, 256, 64, dtype=np.uint8).tobytes() + b'\xff\x80')
        take(reader, 4)
    reader.stop()
    reader.close()
    assert reader.stats.resyncs >= 1
    assert reader.stats.decode_errors == 0


def test_frames_with_bad_crc_are_dropped_and_counted(emulator: M6eEmulator) -> None:
    reader = make_reader(emulator.path)
    got = take(reader, 4)
    emulator.inject_bad_crc(3)
    got += take(reader, 10)
    got += reader.stop()
    sent = emulator.reads_sent
    reader.close()
    assert len(got) == sent - 3
    assert reader.stats.bad_crc >= 3


def test_a_reboot_mid_stream_is_followed_by_reconfiguration_and_more_reads(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, bootloader=True) as emu:
        reader = make_reader(link)
        take(reader, 4)
        emu.reboot()
        assert emu.state.region is None
        reads = take_after_reconnect(reader, 6)
        reader.stop()
        reader.close()
        assert emu.state.region == REGIONS['NA']
        assert not emu.state.bootloader
    assert {r.epc for r in reads} == {EPC_A, EPC_B}
    assert reader.stats.reconnects == 1


def test_a_reboot_notice_without_crc_is_caught_by_the_stall_watchdog(link: Path) -> None:
    with M6eEmulator(TAGS, link=link, crc=False) as emu:
        reader = make_reader(link, stall_timeout_s=0.3)
        take(reader, 4)
        emu.reboot()
        take_after_reconnect(reader, 4)
        reader.stop()
        reader.close()
        assert emu.state.crc
    assert reader.stats.reconnects == 1


def test_unplug_and_replug_at_the_same_path_resumes_reading(emulator: M6eEmulator) -> None:
    reader = make_reader(emulator.path)
    take(reader, 4)
    emulator.unplug()
    assert not os.path.lexists(emulator.path)
    timer = threading.Timer(0.3, emulator.replug)
    timer.start()
    try:
        reads = take_after_reconnect(reader, 6)
    finally:
        timer.join()
    reader.stop()
    reader.close()
    assert {r.epc for r in reads} == {EPC_A, EPC_B}
    assert reader.stats.reconnects == 1


def test_a_reader_that_stays_unplugged_raises_port_error(emulator: M6eEmulator) -> None:
    reader = make_reader(emulator.path, reconnect_tries=2)
    take(reader, 2)
    emulator.unplug()
    with pytest.raises(PortError, match='did not come back after 2 attempts'):
        take(reader, 100)
    reader.close()


def test_context_manager_connects_and_stops(emulator: M6eEmulator) -> None:
    with make_reader(emulator.path) as reader:
        assert reader.connected
        reads = list(itertools.islice(reader.reads(), 3))
    assert len(reads) == 3
    assert not reader.connected
    assert emulator.wait_until(lambda e: not e.state.streaming)


def test_to_tag_reads_builds_columns_sorted_by_stamp() -> None:
    reads = [M6eTagRead(EPC_B, 2, -60.0, 1.0, math.pi, 902_750, 30),
             M6eTagRead(EPC_A, 1, -50.0, 0.5, math.pi, 915_250, 10)]
    columns = to_tag_reads(reads)
    assert list(columns.stamp_ns) == [10, 30]
    assert list(columns.epc) == [EPC_A, EPC_B]
    assert list(columns.antenna) == [1, 2]
    np.testing.assert_allclose(columns.phase, [0.5, 1.0])
    assert list(columns.frequency_khz) == [915_250, 902_750]
    assert len(to_tag_reads([])) == 0


# --- the reader command --------------------------------------------------------------------

def test_reader_command_prints_one_json_object_per_read(
        emulator: M6eEmulator, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(['reader', '--port', emulator.path, '--antenna', '1', '2', '--duration', '0.6',
                 '--json'])
    out, err = capsys.readouterr()
    assert code == 0
    objects = [json.loads(line) for line in out.splitlines()]
    assert len(objects) >= 2
    assert all(set(o) == {'epc', 'antenna', 'rssi', 'phase', 'phase_period', 'frequency',
                          'stamp_ns'} for o in objects)
    a = next(o for o in objects if o['epc'] == EPC_A)
    assert (a['antenna'], a['rssi'], a['frequency']) == (1, -52.0, 915_250)
    assert a['phase'] == pytest.approx(math.radians(30.0))
    summary = err.strip().splitlines()[-1]
    assert summary.startswith(f'{len(objects)} reads, 2 tags, 0 errors')


def test_reader_command_on_a_missing_port_exits_2_with_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = tmp_path / 'ttyUSB9'
    assert main(['reader', '--port', str(port)]) == 2
    out, err = capsys.readouterr()
    assert out == ''
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith('ERROR: Cannot open serial port ')
    assert str(port) in lines[0]


def test_reader_command_reports_an_error_status_with_port_and_code(
        emulator: M6eEmulator, capsys: pytest.CaptureFixture[str]) -> None:
    emulator.fail(Opcode.SET_REGION, 0x010B)
    assert main(['reader', '--port', emulator.path, '--region', 'NA2']) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1
    assert emulator.path in lines[0]
    assert 'status 0x010B (invalid region)' in lines[0]


def test_reader_command_without_a_port_asks_for_one(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['reader']) == 2
    assert '--port' in capsys.readouterr().err


def test_reader_command_stops_cleanly_on_ctrl_c() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    # A test run started in the background inherits an ignored SIGINT, and Python then
    # installs no KeyboardInterrupt handler: give the child the default disposition.
    proc = subprocess.Popen([sys.executable, '-m', 'rf_annotate_core.cli', 'reader', '--emulate',
                             '--json'], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=REPO,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout is not None
    first = proc.stdout.readline()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert 'epc' in json.loads(first)
    assert err.strip().splitlines()[-1].split(' reads, ')[0].isdigit()
