"""Instance counts and speed of a segmenter on the nine real RealSense frames of ``ucn-demo``.

Reads ``../shared/data/real-rgbd/ucn-demo/`` (relative to the repository root; ``--data DIR``
elsewhere), never copying it: nine 640x480 tabletop frames (``NNNNNN-color.png``,
``NNNNNN-depth.png``, ``camera_params.json``) and ``counts.json``, the objects on the table in
each frame counted by eye (``strict``: unambiguous; two crowded frames are approximate). The
frames are read with the ``rf-annotate segment`` command's own loaders
(:mod:`rf_annotate_core.commands.segment`), so ``--up`` means what it means there.

It prints, per frame, the instance count against the objects counted, whether it is within
one, and the segmentation time (ms, the median of ``--repeats`` runs, one core: BLAS thread
pools pinned to one thread before NumPy is imported and the process pinned to ``--cpu``, after
one untimed warm-up frame), then a summary: strict frames within one of the count (x of 7),
total instances against total objects on the strict frames, and the median ms. Overlays (each
instance tinted and numbered) go to ``--out`` (default ``out/real_frames/<segmenter>``) for a
person to look at; there are no masks, so the count and the pictures are the measure.

Usage::

    .venv/bin/python benchmarks/real_frames.py [--segmenter NAME] [--segmenter-option K=V]...
        [--up X Y Z] [--data DIR] [--out DIR] [--repeats 3] [--cpu N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
DATA = REPO.parent / 'shared' / 'data' / 'real-rgbd' / 'ucn-demo'
THREAD_VARS = ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS', 'BLIS_NUM_THREADS',
               'VECLIB_MAXIMUM_THREADS', 'NUMEXPR_NUM_THREADS')


def _one_core(cpu: int | None) -> str:
    """Pin the BLAS pools to one thread (before NumPy is imported) and the process to one core.

    Returns:
        Which core, in words.
    """
    for var in THREAD_VARS:
        os.environ[var] = '1'
    if 'numpy' in sys.modules:
        print('warning: NumPy was imported before the thread pools were pinned', file=sys.stderr)
    if not hasattr(os, 'sched_setaffinity'):
        return 'any core (no sched_setaffinity here)'
    allowed = sorted(os.sched_getaffinity(0))
    core = allowed[-1] if cpu is None else cpu
    os.sched_setaffinity(0, {core})
    return f'core {core}'


@dataclass(frozen=True)
class Row:
    """One frame's outcome.

    Attributes:
        name: Frame name (``NNNNNN``).
        objects: Objects counted by eye, or None where ``counts.json`` has none.
        strict: Whether the count is unambiguous.
        instances: Instances the segmenter found.
        ms: Segmentation time (ms, median of the repeats).
    """

    name: str
    objects: int | None
    strict: bool
    instances: int
    ms: float

    @property
    def within_one(self) -> bool | None:
        """Whether the instance count is within one of the objects counted."""
        return None if self.objects is None else abs(self.instances - self.objects) <= 1

    def line(self) -> str:
        """The table row."""
        objects = '-' if self.objects is None else str(self.objects)
        diff = '-' if self.objects is None else f'{self.instances - self.objects:+d}'
        ok = {None: '-', True: 'yes', False: 'no'}[self.within_one]
        return (f'{self.name}  {objects:>7}  {"yes" if self.strict else "no":>6}  '
                f'{self.instances:>9}  {diff:>4}  {ok:>10}  {self.ms:>7.1f}')


HEADER = 'frame   objects  strict  instances  diff  within one       ms'


def _counts(data: Path) -> dict[str, dict[str, Any]]:
    path = data / 'counts.json'
    try:
        counts = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, ValueError) as err:
        sys.exit(f'ERROR: {path}: cannot be read as JSON ({err}); is --data the ucn-demo folder?')
    return {k: v for k, v in counts.items() if not k.startswith('_') and isinstance(v, dict)}


def _time_frame(segmenter: Any, item: Any, repeats: int) -> tuple[Any, Any]:
    """Labels and result of the run of median time (segmentation alone) of ``repeats``."""
    from rf_annotate_core.commands.segment import segment_frame

    runs = [segment_frame(segmenter, item) for _ in range(repeats)]
    runs.sort(key=lambda r: r[1].ms)
    return runs[len(runs) // 2]


def run(args: argparse.Namespace) -> int:
    """Segment every frame, write the overlays, print the table and the summary."""
    from PIL import Image

    from rf_annotate_core.commands.annotate import key_values
    from rf_annotate_core.commands.segment import (
        folder_pairs,
        image_frames,
        overlay,
        read_intrinsics,
    )
    from rf_annotate_core.errors import RFAnnotateError
    from rf_annotate_core.segmentation import DEFAULT_SEGMENTER, make_segmenter

    name = args.segmenter or DEFAULT_SEGMENTER
    out = args.out or REPO / 'out' / 'real_frames' / name
    try:
        options = key_values(args.segmenter_option, '--segmenter-option')
        segmenter = make_segmenter(name, **options)
        pairs, params = folder_pairs(args.data)
        frames = list(image_frames(pairs, read_intrinsics(params), 0.001,
                                   tuple(args.up) if args.up else None))
    except RFAnnotateError as err:
        print(f'ERROR: {err}', file=sys.stderr)
        return 2
    counts = _counts(args.data)
    out.mkdir(parents=True, exist_ok=True)
    segmenter.segment(frames[0].frame)  # warm-up: first-use imports and caches
    rows = []
    shown = f'{name} {options}' if options else name
    up = list(args.up) if args.up else 'the largest plane of each frame'
    print(f'segmenter {shown}; up {up}; {args.where}')
    print(HEADER)
    for item in frames:
        labels, result = _time_frame(segmenter, item, args.repeats)
        Image.fromarray(overlay(item.frame, labels)).save(out / f'{item.name}.png')
        count = counts.get(item.name, {})
        rows.append(Row(item.name, count.get('objects'), bool(count.get('strict')),
                        len(result.areas), result.ms))
        print(rows[-1].line(), flush=True)
    print(_summary(rows))
    print(f'overlays: {out}')
    return 0


def _summary(rows: list[Row]) -> str:
    strict = [r for r in rows if r.strict and r.objects is not None]
    within = sum(bool(r.within_one) for r in strict)
    found = sum(r.instances for r in strict)
    objects = sum(r.objects or 0 for r in strict)
    median = statistics.median(r.ms for r in rows)
    return (f'strict frames within one of the count: {within} of {len(strict)}; instances on '
            f'strict frames: {found} vs {objects} objects; median {median:.1f} ms a frame')


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, pin one core, run."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--segmenter', default=None, help='segmenter name (default: the default)')
    parser.add_argument('--segmenter-option', action='append', default=[], metavar='KEY=VALUE',
                        help='segmenter option, repeatable')
    parser.add_argument('--up', type=float, nargs=3, default=None, metavar=('X', 'Y', 'Z'),
                        help="the world's up in the camera's optical frame (default: the "
                             'normal of the largest plane of each frame)')
    parser.add_argument('--data', type=Path, default=DATA, help=f'the frames (default {DATA})')
    parser.add_argument('--out', type=Path, default=None,
                        help='overlay folder (default out/real_frames/<segmenter>)')
    parser.add_argument('--repeats', type=int, default=3, help='timed runs per frame (median)')
    parser.add_argument('--cpu', type=int, default=None, help='core to run on (default: last)')
    args = parser.parse_args(argv)
    if not (args.data / 'camera_params.json').is_file():
        print(f'ERROR: the real frames are not at {args.data} (the ucn-demo folder of '
              '../shared/data/real-rgbd beside the repository); give --data DIR',
              file=sys.stderr)
        return 2
    if args.repeats < 1:
        parser.error('--repeats must be >= 1')
    args.where = _one_core(args.cpu)
    t0 = time.perf_counter()
    status = run(args)
    print(f'{time.perf_counter() - t0:.1f} s in all')
    return status


if __name__ == '__main__':
    sys.exit(main())
