"""Throughput of batch annotation: recordings per hour on the local pool and on Ray, with 1 and
2 workers, and what each engine costs per task beyond the annotation itself.

Simulates ``--recordings`` scenes once (cached under ``--cache``; 640x480, 200 frames,
textured, by default), then annotates all of them with ``rf_annotate_core.batch.run_batch`` on
each engine and worker count, every run into a fresh output root, with
``OMP/OPENBLAS/MKL_NUM_THREADS=1`` so that a worker is one core. Per run it prints:

- wall: seconds from the engine's creation (Ray: starting a local cluster) to the last output;
  ``startup``: the engine's creation alone;
- recordings/h: recordings x 3600 / wall;
- task s: the mean time inside a task (reading, annotating, writing, scoring);
- peak MiB: the largest worker's peak resident memory (what ``--memory-per-task`` declares);
- overhead/task: with one worker, (wall - startup - sum of task seconds) / recordings: what the
  engine adds to each task (scheduling, process start, argument and result transfer), and the
  same as a share of the mean task (target for Ray: < 5 % of a 200-frame recording's time).

It checks that every run's outputs are byte-identical to the first run's.

Run it where Ray may bind 127.0.0.1 only (``unshare -n``, as the test suite does)::

    unshare -n sh -c 'ip link set lo up && exec .venv/bin/python benchmarks/bench_batch.py'
        [--recordings 4] [--frames 200] [--width 640 --height 480] [--plain]
        [--cache DIR] [--engines local,ray] [--workers 1,2] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ[_var] = '1'
os.environ.setdefault('RAY_USAGE_STATS_ENABLED', '0')

from rf_annotate_core.annotate import AnnotateOptions  # noqa: E402
from rf_annotate_core.batch import (  # noqa: E402
    DONE,
    LocalEngine,
    RayEngine,
    TaskSpec,
    plan_batch,
    run_batch,
)

CLUTTER = ('free', 'touching', 'stacked')


def simulate(cache: Path, args: argparse.Namespace) -> list[Path]:
    """The benchmark's recordings, simulated once (two at a time) and reused."""
    look = 'plain' if args.plain else 'textured'
    paths = [cache / f'batch-{args.width}x{args.height}-{args.frames}f-{i}-{look}'
             for i in range(args.recordings)]

    def one(i: int) -> None:
        p = paths[i]
        if (p / 'metadata.yaml').is_file():
            return
        shutil.rmtree(p, ignore_errors=True)
        cmd = [sys.executable, '-m', 'rf_annotate_core.cli', 'simulate', '--out', str(p),
               '--clutter', CLUTTER[i % 3], '--seed', str(100 + i), '--objects', '4',
               '--frames', str(args.frames), '--width', str(args.width),
               '--height', str(args.height), '--no-progress', *(['--plain'] if args.plain
                                                                 else [])]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        print(f'  simulated {p.name}', flush=True)

    missing = [i for i, p in enumerate(paths) if not (p / 'metadata.yaml').is_file()]
    if missing:
        print(f'simulating {len(missing)} recordings into {cache} (once)', flush=True)
    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(one, range(len(paths))))
    return paths


def engine_of(name: str, workers: int, spec: TaskSpec) -> Any:
    if name == 'local':
        return LocalEngine(spec, jobs=workers)
    return RayEngine(spec, local_cpus=workers)


def files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob('*')) if p.is_file()}


def run_one(name: str, workers: int, bags: list[Path], root: Path) -> dict[str, Any]:
    spec = TaskSpec(None, AnnotateOptions(progress=False))
    items = plan_batch(bags, root)
    t0 = time.perf_counter()
    engine = engine_of(name, workers, spec)
    startup = time.perf_counter() - t0
    report = run_batch(items, engine, progress=False)
    wall = time.perf_counter() - t0
    outcomes = [report.outcomes[i] for i in items]
    bad = [o.error for o in outcomes if o.status != DONE]
    if bad:
        raise SystemExit(f'{name} x{workers}: {bad}')
    task_s = sum(o.seconds for o in outcomes)
    return {'engine': name, 'workers': workers, 'wall_s': wall, 'startup_s': startup,
            'task_s_mean': task_s / len(items), 'task_s_sum': task_s,
            'recording_s_mean': sum(o.recording_s for o in outcomes) / len(items),
            'per_hour': len(items) * 3600 / wall,
            'peak_rss_mb': max(o.peak_rss_mb for o in outcomes),
            'overhead_per_task_s': (wall - startup - task_s) / len(items) if workers == 1
            else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--recordings', type=int, default=4)
    ap.add_argument('--frames', type=int, default=200)
    ap.add_argument('--width', type=int, default=640)
    ap.add_argument('--height', type=int, default=480)
    ap.add_argument('--plain', action='store_true')
    ap.add_argument('--cache', type=Path,
                    default=Path(tempfile.gettempdir()) / 'rf-annotate-bench')
    ap.add_argument('--engines', default='local,ray')
    ap.add_argument('--workers', default='1,2')
    ap.add_argument('--json', type=Path)
    args = ap.parse_args(argv)
    bags = simulate(args.cache, args)
    runs = []
    first: dict[str, dict[str, bytes]] | None = None
    with tempfile.TemporaryDirectory(prefix='bench-batch-') as tmp:
        for name in args.engines.split(','):
            for workers in (int(w) for w in args.workers.split(',')):
                root = Path(tmp) / f'{name}-{workers}'
                r = run_one(name, workers, bags, root)
                outs = {b.name: files(root / b.name) for b in bags}
                r['identical'] = first is None or outs == first
                first = first or outs
                runs.append(r)
                shutil.rmtree(root)
                print(f'  {name} x{workers}: {r["wall_s"]:.1f} s', flush=True)
    print(f'\n{len(bags)} recordings of {args.frames} frames, {args.width}x{args.height}, '
          f'{"plain" if args.plain else "textured"}, one core per worker')
    head = (f'{"engine":<8} {"workers":>7} {"wall s":>8} {"startup s":>9} {"rec/h":>7} '
            f'{"task s":>7} {"overhead/task":>14} {"of a task":>9} {"peak MiB":>8} {"same out":>8}')
    print(head)
    print('-' * len(head))
    for r in runs:
        ovh = r['overhead_per_task_s']
        share = f'{100 * ovh / r["task_s_mean"]:.1f} %' if ovh is not None else '-'
        print(f'{r["engine"]:<8} {r["workers"]:>7} {r["wall_s"]:>8.1f} {r["startup_s"]:>9.2f} '
              f'{r["per_hour"]:>7.0f} {r["task_s_mean"]:>7.1f} '
              f'{(f"{ovh:.2f} s" if ovh is not None else "-"):>14} {share:>9} '
              f'{r["peak_rss_mb"]:>8.0f} '
              f'{"yes" if r["identical"] else "NO":>8}')
    if args.json:
        args.json.write_text(json.dumps(runs, indent=1) + '\n', encoding='utf-8')
    return 0 if all(r['identical'] for r in runs) else 1


if __name__ == '__main__':
    sys.exit(main())
