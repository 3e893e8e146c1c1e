"""``rf-annotate reader``: check a ThingMagic M6e reader and print its live tag reads."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import TYPE_CHECKING, TextIO

from rf_annotate_core.errors import ConfigError, RFAnnotateError

if TYPE_CHECKING:
    from rf_annotate_core.m6e import M6eReader, M6eStats, M6eTagRead

HELP = 'print live tag reads of a ThingMagic M6e reader (or of an emulated one)'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ``reader`` command."""
    parser.add_argument('--port', help='serial port of the reader, e.g. /dev/ttyUSB0')
    parser.add_argument('--baud', type=int, default=115200,
                        help='baud rate tried first; others are probed (default 115200)')
    parser.add_argument('--region', default='NA',
                        help='regulatory region: NA, NA2, NA3, EU3 or OPEN (default NA)')
    parser.add_argument('--power', type=float, default=30.0, metavar='DBM',
                        help='read power in dBm, 0..31.5 (default 30)')
    parser.add_argument('--antenna', type=int, nargs='+', default=[1], metavar='PORT',
                        help='antenna ports to read on (default 1)')
    parser.add_argument('--duration', type=float, default=None, metavar='S',
                        help='stop after S seconds (default: until Ctrl-C)')
    parser.add_argument('--json', action='store_true',
                        help='one JSON object per read on stdout instead of text lines')
    parser.add_argument('--emulate', action='store_true',
                        help='read from a built-in emulated reader with a few tags (no hardware)')


def run(args: argparse.Namespace) -> int:
    """Connect, stream reads to stdout until the duration ends or Ctrl-C, print a summary."""
    from rf_annotate_core.m6e import M6eEmulator, M6eReader, demo_tags

    if not args.emulate and not args.port:
        msg = 'Give the serial port of the reader with --port (e.g. /dev/ttyUSB0), or --emulate'
        raise ConfigError(msg)
    if args.duration is not None and args.duration <= 0:
        msg = f'--duration must be positive, got {args.duration}'
        raise ConfigError(msg)
    emulator = M6eEmulator(demo_tags(), baud=args.baud).start() if args.emulate else None
    port = emulator.path if emulator is not None else args.port
    try:
        reader = M6eReader(port, baud=args.baud, region=args.region, power_dbm=args.power,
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


def _print_read(read: M6eTagRead, as_json: bool, out: TextIO) -> None:
    if as_json:
        obj = {'epc': read.epc, 'antenna': read.antenna, 'rssi': read.rssi, 'phase': read.phase,
               'phase_period': read.phase_period, 'frequency': read.frequency,
               'stamp_ns': read.stamp_ns}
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
