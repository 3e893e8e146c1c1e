"""Throughput of the M6e reply parser and tag-record decoder on one core.

Builds streamed tag frames like those of an M6e in continuous mode (metadata 0x007F, 96-bit
EPCs, a keep-alive after every 20 records), feeds them in chunks as a serial port would deliver
them, and prints frames per second for parsing alone and for parsing plus decoding.

Usage: ``.venv/bin/python benchmarks/bench_m6e_parser.py [--frames 50000] [--chunk 4096]``.
The target is at least 10,000 frames/s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rf_annotate_core.m6e import protocol as proto
from rf_annotate_core.m6e.driver import DEFAULT_METADATA

TARGET_FRAMES_PER_S = 10_000


def build_stream(frames: int, *, seed: int = 0) -> tuple[bytes, int]:
    """Concatenated tag frames (and keep-alives); returns the bytes and the tag-frame count."""
    rng = np.random.default_rng(seed)
    epcs = [rng.integers(0, 256, 12, dtype=np.uint8).tobytes() for _ in range(32)]
    keep_alive = proto.encode_reply(proto.Opcode.READ_TAG_MULTIPLE, proto.STATUS_NO_TAGS)
    parts: list[bytes] = []
    for i in range(frames):
        record = proto.TagRecord(
            epc=epcs[i % len(epcs)], read_count=1, rssi_dbm=int(rng.integers(-80, -40)),
            tx_port=1, rx_port=1, frequency_khz=902_750 + 500 * int(rng.integers(0, 50)),
            timestamp_ms=int(rng.integers(0, 250)), phase_raw=int(rng.integers(0, 180)),
            protocol_id=proto.PROTOCOL_GEN2)
        parts.append(proto.encode_stream_tag(record, DEFAULT_METADATA))
        if i % 20 == 19:
            parts.append(keep_alive)
    return b''.join(parts), frames


def parse(stream: bytes, chunk: int) -> int:
    """Feed ``stream`` in chunks; returns the number of replies."""
    parser = proto.FrameParser(crc=True)
    count = 0
    view = memoryview(stream)
    for start in range(0, len(stream), chunk):
        count += len(parser.feed(view[start:start + chunk]))
    return count


def parse_and_decode(stream: bytes, chunk: int) -> int:
    """Feed ``stream`` in chunks and decode every tag record; returns the number of records."""
    parser = proto.FrameParser(crc=True)
    count = 0
    view = memoryview(stream)
    for start in range(0, len(stream), chunk):
        for reply in parser.feed(view[start:start + chunk]):
            if reply.status == proto.STATUS_OK:
                header = proto.decode_stream_header(reply.data)
                proto.decode_tag_record(reply.data, header.offset, header.metadata)
                count += 1
    return count


def main() -> None:
    """Run the benchmark and print the rates."""
    cli = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cli.add_argument('--frames', type=int, default=50_000, help='tag frames (default 50000)')
    cli.add_argument('--chunk', type=int, default=4096, help='bytes per feed (default 4096)')
    args = cli.parse_args()
    stream, tags = build_stream(args.frames)
    replies = tags + tags // 20
    print(f'{tags} tag frames + {tags // 20} keep-alives, {len(stream)} bytes, '
          f'chunks of {args.chunk} bytes')
    for name, func, expected in (('parse', parse, replies),
                                 ('parse + decode', parse_and_decode, tags)):
        t0 = time.perf_counter()
        got = func(stream, args.chunk)
        elapsed = time.perf_counter() - t0
        if got != expected:
            msg = f'{name}: recovered {got} frames, expected {expected}'
            raise SystemExit(msg)
        rate = got / elapsed
        verdict = 'ok' if rate >= TARGET_FRAMES_PER_S else 'BELOW TARGET'
        print(f'{name:>15}: {rate:10,.0f} frames/s ({elapsed:.3f} s)  '
              f'[target {TARGET_FRAMES_PER_S:,}: {verdict}]')


if __name__ == '__main__':
    main()
