"""``rf-annotate reader``: check an M6e (serial) or LLRP (network) reader, print its live reads."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from typing import TYPE_CHECKING, Any, TextIO

from rf_annotate_core.errors import ConfigError, RFAnnotateError

if TYPE_CHECKING:
    from rf_annotate_core.llrp import LlrpStats
    from rf_annotate_core.m6e import M6eReader, M6eStats

HELP = 'print live tag reads of an M6e or LLRP (Impinj) reader, or of an emulated one'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ``reader`` command."""
    parser.add_argument('--llrp', metavar='HOST[:PORT]', nargs='?', const='',
                        help='an LLRP reader (Impinj Speedway, R700) on the network, port 5084 '
                             'unless given; with --emulate and no HOST, a built-in emulated one')
    parser.add_argument('--port', help='serial port of an M6e reader, e.g. /dev/ttyUSB0')
    parser.add_argument('--baud', type=int, default=115200,
                        help='baud rate tried first; others are probed (default 115200)')
    parser.add_argument('--region', default='NA',
                        help='regulatory region: NA, NA2, NA3, EU3 or OPEN (default NA)')
    parser.add_argument('--power', type=float, default=None, metavar='DBM',
                        help='read power in dBm (M6e: 0..31.5, default 30; LLRP: the nearest '
                             "entry of the reader's table, default its highest)")
    parser.add_argument('--antenna', type=int, nargs='+', default=[1], metavar='PORT',
                        help='antenna ports to read on (default 1)')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='stop after S seconds (default: until Ctrl-C)')
    parser.add_argument('--json', action='store_true',
                        help='one JSON object per read on stdout instead of text lines')
    parser.add_argument('--emulate', action='store_true',
                        help='read from a built-in emulated reader with a few tags (no hardware)')
    llrp = parser.add_argument_group('LLRP readers')
    llrp.add_argument('--session', type=int, default=2, help='Gen2 session 0..3 (default 2)')
    llrp.add_argument('--mode', type=int, default=None, metavar='ID',
                      help='reader mode identifier from its mode table (default: its own)')
    llrp.add_argument('--hop-table', type=int, default=None, metavar='ID',
                      help='hop table of a hopping reader (default: the first it lists)')
    llrp.add_argument('--channel', type=int, nargs='+', default=[], metavar='INDEX',
                      help='channel indices: one on a fixed-frequency (ETSI) reader, two or '
                           'more for an Impinj fixed frequency list (default: hop)')
    llrp.add_argument('--phase-period', choices=('pi', '2pi'), default='pi',
                      help="pi folds the reader's 180-degree phase ambiguity (default), 2pi "
                           'keeps the phase as reported')
    llrp.add_argument('--clock', choices=('aligned', 'reader', 'host'), default='aligned',
                      help="read stamps: the reader's clock aligned with this host's "
                           '(default), its UTC as is, or the receipt time')


def run(args: argparse.Namespace) -> int:
    """Connect, stream reads to stdout until the duration ends or Ctrl-C, print a summary."""
    if args.duration is not None and args.duration <= 0:
        msg = f'--duration must be positive, got {args.duration}'
        raise ConfigError(msg)
    if args.llrp is not None:
        return _run_llrp(args)
    from rf_annotate_core.m6e import M6eEmulator, M6eReader, demo_tags

    if not args.emulate and not args.port:
        msg = ('Give the serial port of an M6e reader with --port (e.g. /dev/ttyUSB0), an LLRP '
               'reader with --llrp HOST, or --emulate')
        raise ConfigError(msg)
    emulator = M6eEmulator(demo_tags(), baud=args.baud).start() if args.emulate else None
    port = emulator.path if emulator is not None else args.port
    try:
        reader = M6eReader(port, baud=args.baud, region=args.region,
                           power_dbm=30.0 if args.power is None else args.power,
                           antennas=tuple(args.antenna))
        return _stream(reader, args.duration, as_json=args.json)
    finally:
        if emulator is not None:
            emulator.close()


def _stream(reader: M6eReader, duration_s: float | None, *, as_json: bool) -> int:
    version = reader.connect()
    print(f'{reader.port}: {version.model}, firmware {version.firmware}, '
          f'region {reader.settings.region}, {reader.settings.power_dbm:g} dBm', file=sys.stderr)
    epcs: set[str] = set()
    count = 0
    printing = True
    try:
        for read in reader.reads(duration_s):
            count += 1
            epcs.add(read.epc)
            _print_read(read, as_json, sys.stdout)
    except (KeyboardInterrupt, BrokenPipeError):
        printing = _silence_stdout()
    finally:
        try:
            for read in reader.stop():
                count += 1
                epcs.add(read.epc)
                if printing:
                    _print_read(read, as_json, sys.stdout)
        except RFAnnotateError as err:
            print(f'stopping failed: {err}', file=sys.stderr)
        reader.close()
        print(_summary(count, len(epcs), reader.stats), file=sys.stderr)
    return 0


def _run_llrp(args: argparse.Namespace) -> int:
    from rf_annotate_core.llrp import LlrpEmulator, LlrpSettings
    from rf_annotate_core.llrp.client import split_address

    if not args.llrp and not args.emulate:
        msg = "Give the LLRP reader's address with --llrp HOST[:PORT], or add --emulate"
        raise ConfigError(msg)
    emulator = LlrpEmulator().start() if args.emulate and not args.llrp else None
    try:
        host, port = ('127.0.0.1', emulator.port) if emulator is not None \
            else split_address(args.llrp)
        settings = LlrpSettings(host, port, antennas=tuple(args.antenna),
                                tx_power_dbm=args.power, mode_identifier=args.mode,
                                session=args.session, hop_table_id=args.hop_table,
                                channels=tuple(args.channel),
                                phase_period=math.pi if args.phase_period == 'pi' else 2 * math.pi,
                                clock=args.clock)
        return _stream_llrp(settings, args.duration, as_json=args.json)
    finally:
        if emulator is not None:
            emulator.close()


def _stream_llrp(settings: Any, duration_s: float | None, *, as_json: bool) -> int:
    from rf_annotate_core.llrp import LlrpReader, stream

    stop = threading.Event()
    reader = LlrpReader(settings)
    epcs: set[str] = set()
    count = 0

    def show(batch: list[Any]) -> None:
        nonlocal count
        for read in batch:
            count += 1
            epcs.add(read.epc)
            _print_read(read, as_json, sys.stdout, reader_us=read.reader_us)

    def connected(info: Any) -> None:
        print(f'{settings.address}: {info.describe()}', file=sys.stderr)

    def failed(err: Exception, wait: float) -> None:
        print(f'{err}; retrying in {wait:.1f} s', file=sys.stderr)

    timer = threading.Timer(duration_s, stop.set) if duration_s is not None else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        stream(settings, stop, show, on_connect=connected, on_error=failed, reader=reader,
               retry_first=False)
    except (KeyboardInterrupt, BrokenPipeError):
        _silence_stdout()
    finally:
        stop.set()
        reader.close()
        print(_llrp_summary(count, len(epcs), reader.stats), file=sys.stderr)
    return 0


def _llrp_summary(reads: int, tags: int, stats: LlrpStats) -> str:
    return (f'{reads} reads, {tags} tags, {stats.malformed} malformed, {stats.reports} reports, '
            f'{stats.connections} connections, {stats.silences} silent links, clock offset '
            f'{stats.clock_offset_ns / 1e6:.3f} ms')


def _print_read(read: Any, as_json: bool, out: TextIO, reader_us: int | None = None) -> None:
    if as_json:
        obj = {'epc': read.epc, 'antenna': read.antenna, 'rssi': read.rssi, 'phase': read.phase,
               'phase_period': read.phase_period, 'frequency': read.frequency,
               'stamp_ns': read.stamp_ns}
        if reader_us is not None:
            obj['reader_us'] = reader_us
        out.write(json.dumps(obj) + '\n')
    else:
        seconds, ns = divmod(read.stamp_ns, 1_000_000_000)
        clock = time.strftime('%H:%M:%S', time.localtime(seconds)) + f'.{ns // 1_000_000:03d}'
        out.write(f'{clock} {read.epc} ant {read.antenna} {read.rssi:5.0f} dBm '
                  f'phase {read.phase:5.3f} rad {read.frequency} kHz\n')
    out.flush()


def _summary(reads: int, tags: int, stats: M6eStats) -> str:
    return (f'{reads} reads, {tags} tags, {stats.errors} errors (bad CRC {stats.bad_crc}, '
            f'status {stats.status_errors}, undecodable {stats.decode_errors}; '
            f'resyncs {stats.resyncs}, reconnects {stats.reconnects})')


def _silence_stdout() -> bool:
    """After Ctrl-C or a closed pipe: whether stdout still works; if not, point it at /dev/null.

    Returns:
        True when stdout can still be written to.
    """
    try:
        sys.stdout.flush()
    except (BrokenPipeError, ValueError, OSError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        finally:
            os.close(devnull)
        return False
    return True
