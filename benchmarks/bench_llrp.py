"""LLRP source: tag reports decoded per second on one core, and the reader clock's alignment.

Part 1, decoding (target: >= 10,000 tag reports/s on one core). RO_ACCESS_REPORT bodies as
the emulator writes them (EPC-96, antenna, peak RSSI, channel, first/last seen UTC, seen count,
Impinj RF phase angle and peak RSSI), with 1, 10 and 100 TagReportData per report. For each it
times, best of ``--repeats``:

- ``ours``: the source's decoder (:func:`reports.raw_reads`, clock stamps, channel plan and
  phase in radians, :func:`reports.finish`): what the driver runs per report;
- ``sllurp``: sllurp 3.0.5's own decoder (``LLRPMessage(msgbytes=...)``) on the same message,
  side by side (it stops at dicts: no stamps, frequencies or radians).

Part 2, end to end: the client reading the emulator over loopback TCP at ``--rate`` reads/s
for ``--seconds`` (the emulator's clock offset 2.5 s, drift ``--drift-ppm``): reads/s
received, the offset estimate's error at the start and the end against the emulator's true
offset, and how late the published stamps are against the emulator's own read times
(median, 99th percentile, max; the estimate is late by the smallest report delay, see
rf_annotate_core/llrp/clock.py).

Run pinned to one core::

    taskset -c 0 .venv/bin/python benchmarks/bench_llrp.py [--repeats 5] [--seconds 10]
        [--rate 500] [--drift-ppm 50] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rf_annotate_core.llrp import LlrpEmulator, LlrpReader, LlrpSettings, reports, wire
from rf_annotate_core.llrp import clock as clk
from rf_annotate_core.llrp import emulator as emu


def _body(n: int) -> bytes:
    spec = emu._Spec(selector=0x1F80, phase=True, impinj_rssi=True)
    reads = [emu.SentRead(f'E2801160600002{i:010X}', 1 + i % 4, -5000 - i, (37 * i) % 4096,
                          1 + i % 50, 0, 1_700_000_000_000_000 + 5000 * i, 0) for i in range(n)]
    return b''.join(emu._tag_report_data(r, spec, '') for r in reads)


def _time(fn: Any, repeats: int, loops: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / loops


def decode_table(repeats: int) -> list[dict[str, Any]]:
    """Tag reports per second of both decoders, per report size."""
    from sllurp.llrp import LLRPMessage

    plan = reports.ChannelPlan(emu.FCC_HOP_TABLE_KHZ)
    rows = []
    for n in (1, 10, 100):
        body = _body(n)
        msg = wire.message(wire.Msg.RO_ACCESS_REPORT, 1, body)
        aligner = clk.ClockAligner()

        def ours(body: bytes = body, aligner: clk.ClockAligner = aligner) -> None:
            raw, _, _ = reports.raw_reads(body)
            stamps = clk.stamps(aligner, 'aligned', time.time_ns(), [r.reader_us for r in raw])
            reports.finish(raw, plan, stamps, math.pi)

        def theirs(msg: bytes = msg) -> None:
            LLRPMessage(msgbytes=msg)

        loops = max(1, 3000 // n)
        t_ours, t_theirs = _time(ours, repeats, loops), _time(theirs, repeats, loops)
        rows.append({'reads_per_report': n, 'ours_reads_per_s': n / t_ours,
                     'sllurp_reads_per_s': n / t_theirs, 'ratio': t_theirs / t_ours})
    return rows


def end_to_end(seconds: float, rate: float, drift_ppm: float) -> dict[str, Any]:
    """The client against the emulator over TCP: throughput and clock alignment."""
    offset_s = 2.5
    em = LlrpEmulator(read_rate_hz=rate, clock_offset_s=offset_s, clock_drift_ppm=drift_ppm)
    with em, LlrpReader(LlrpSettings('127.0.0.1', em.port)) as reader:
        reader.connect()
        got = []
        errors_at: list[tuple[float, float]] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            got += reader.poll(0.1)
            now_ns = time.time_ns()
            true_off = now_ns - em.reader_us(now_ns) * 1000
            error_ms = (reader.stats.clock_offset_ns - true_off) / 1e6
            errors_at.append((time.monotonic() - t0, error_ms))
        got += reader.stop()
        elapsed = time.monotonic() - t0
        sent = {(s.epc, s.reader_us): s.host_ns for s in em.sent}
    late = sorted((g.stamp_ns - sent[(g.epc, g.reader_us)]) / 1e6 for g in got
                  if (g.epc, g.reader_us) in sent)
    return {'reads': len(got), 'sent': len(sent), 'reads_per_s': len(got) / elapsed,
            'offset_error_start_ms': errors_at[min(5, len(errors_at) - 1)][1],
            'offset_error_end_ms': errors_at[-1][1], 'drift_ppm': drift_ppm,
            'stamp_late_median_ms': statistics.median(late),
            'stamp_late_p99_ms': late[int(0.99 * (len(late) - 1))], 'stamp_late_max_ms': late[-1],
            'malformed': reader.stats.malformed}


def main(argv: list[str] | None = None) -> int:
    """Print both tables."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--repeats', type=int, default=5)
    p.add_argument('--seconds', type=float, default=10.0)
    p.add_argument('--rate', type=float, default=500.0, help='emulated reads per second')
    p.add_argument('--drift-ppm', type=float, default=50.0)
    p.add_argument('--json', type=Path)
    args = p.parse_args(argv)
    rows = decode_table(args.repeats)
    print('decoding (best of', args.repeats, 'runs, one core)')
    print(f'{"reads/report":>12} {"ours reads/s":>14} {"sllurp reads/s":>15} {"sllurp/ours":>12}')
    for r in rows:
        print(f'{r["reads_per_report"]:>12} {r["ours_reads_per_s"]:>14,.0f} '
              f'{r["sllurp_reads_per_s"]:>15,.0f} {r["ratio"]:>11.2f}x')
    e2e = end_to_end(args.seconds, args.rate, args.drift_ppm)
    print(f'\nend to end over loopback TCP, {args.seconds:g} s at {args.rate:g} reads/s, '
          f'reader clock +2.5 s and {args.drift_ppm:g} ppm')
    print(f'  received {e2e["reads"]} of {e2e["sent"]} sent ({e2e["reads_per_s"]:.0f} reads/s), '
          f'{e2e["malformed"]} malformed')
    print(f'  offset estimate error: {e2e["offset_error_start_ms"]:+.3f} ms after 0.5 s, '
          f'{e2e["offset_error_end_ms"]:+.3f} ms at the end')
    print(f'  stamps late by: median {e2e["stamp_late_median_ms"]:.3f} ms, '
          f'p99 {e2e["stamp_late_p99_ms"]:.3f} ms, max {e2e["stamp_late_max_ms"]:.3f} ms')
    if args.json:
        args.json.write_text(json.dumps({'decode': rows, 'end_to_end': e2e}, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
