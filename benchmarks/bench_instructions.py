"""Instructions executed by the segmenter and by a whole one-core ``annotate``, counted by
valgrind's callgrind: a measure of work that is the same in every run, for changes of a few per
cent that a shared machine's timings (which wander by a quarter from run to run) cannot show.

Instructions are not time: memory traffic and cache misses count for nothing here. Confirm a
change that this counts as faster with alternating timed pairs (``bench_speed.py``) before
claiming time.

It prints, for this checkout and (``--compare DIR``) another one side by side:

- segmentation: instructions a frame of the default segmenter (or ``--segmenter``) on
  ``--frames`` frames spread over the recording, as the difference of a run of 1 + ``--passes``
  passes and one of 1 pass (so imports, loading and the warm-up cancel), divided by
  ``--passes`` x frames;
- annotate (``--annotate``): the instructions of ``rf-annotate annotate --threads 1`` on the whole
  recording (imports, the report and matching included), in all and a frame;
- with ``--top N``: the N functions (at C level: NumPy's, SciPy's, the interpreter's) that
  take most of this checkout's segmentation instructions (``callgrind_annotate``'s table of
  both runs, one subtracted from the other), to show where a change could pay.

Without ``--bag`` the benchmark scene of ``bench_speed.py`` is simulated once at 40 frames
(touching clutter, seed 11, 5 objects, 640x480, textured) under ``--cache``. valgrind must be
installed (``apt-get install valgrind``); a run takes about 50 times as long as without it, and
the counts of two runs go in parallel.

Usage::

    .venv/bin/python benchmarks/bench_instructions.py [--bag BAG] [--frames 10] [--passes 2]
        [--annotate] [--compare DIR] [--top N] [--segmenter NAME] [--cache DIR]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CHILD_FLAG = '--child-segment'
SCENE = ('--clutter', 'touching', '--seed', '11', '--objects', '5', '--frames', '40',
         '--width', '640', '--height', '480')
SCENE_NAME = 'touching-seed11-5obj-40f-640x480-textured'
_COLLECTED = re.compile(r'Collected\s*:\s*([\d,]+)')
_ROW = re.compile(r'\s*([\d,]+) \(\s*[\d.]+%\)\s+(.*)$')


@dataclass(frozen=True)
class Counts:
    """Instructions of one checkout (None: not measured)."""

    segment_per_frame: float | None = None
    annotate_total: float | None = None
    frames: int = 0

    @property
    def annotate_per_frame(self) -> float | None:
        if self.annotate_total is None or self.frames == 0:
            return None
        return self.annotate_total / self.frames


def collected(stderr: str) -> int:
    """The instruction count callgrind reports on ``stderr`` (the last "Collected : N")."""
    found = _COLLECTED.findall(stderr)
    if not found:
        msg = 'callgrind reported no instruction count (did valgrind run?)'
        raise RuntimeError(msg)
    return int(found[-1].replace(',', ''))


def callgrind(argv: Sequence[str], root: Path, out_dir: Path | None = None) -> int:
    """Instructions executed by ``argv`` run under callgrind with ``root`` on the path (with
    ``out_dir``, callgrind's profiles are kept there, one file a process)."""
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS='1', OPENBLAS_NUM_THREADS='1',
               MKL_NUM_THREADS='1')
    target = '/dev/null' if out_dir is None else str(out_dir / 'callgrind.%p')
    cmd = ['valgrind', '--tool=callgrind', '--trace-children=yes',
           f'--callgrind-out-file={target}', *argv]
    done = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = '\n'.join(done.stderr.strip().splitlines()[-5:])
        msg = f'{" ".join(argv[:4])} ... failed under valgrind (exit {done.returncode}):\n{tail}'
        raise RuntimeError(msg)
    return collected(done.stderr)


def segment_counts(root: Path, bag: Path, frames: int, passes: int, segmenter: str | None,
                   top: int = 0) -> tuple[float, list[tuple[str, float]]]:
    """Instructions a frame of segmentation with the checkout at ``root``; with ``top``, also
    the ``top`` functions (C level: NumPy's, SciPy's, the interpreter's) that take most of
    them, with their instructions a frame."""
    base = [sys.executable, str(Path(__file__).resolve()), CHILD_FLAG, str(bag), str(frames)]
    extra = [segmenter] if segmenter else []
    per = passes * frames
    with tempfile.TemporaryDirectory(prefix='rf-annotate-callgrind-') as tmp:
        one_dir, more_dir = Path(tmp) / 'one', Path(tmp) / 'more'
        one_dir.mkdir()
        more_dir.mkdir()
        keep = (one_dir, more_dir) if top else (None, None)
        with ThreadPoolExecutor(2) as pool:
            one = pool.submit(callgrind, [*base, '1', *extra], root, keep[0])
            more = pool.submit(callgrind, [*base, str(1 + passes), *extra], root, keep[1])
            total = (more.result() - one.result()) / per
        if not top:
            return total, []
        a, b = function_counts(more_dir), function_counts(one_dir)
    diff = {name: (a.get(name, 0) - b.get(name, 0)) / per for name in set(a) | set(b)}
    return total, sorted(diff.items(), key=lambda kv: -kv[1])[:top]


def function_counts(out_dir: Path) -> dict[str, int]:
    """Instructions of each function over the callgrind profiles in ``out_dir``
    (``callgrind_annotate``'s table, the object file left out of each name)."""
    counts: dict[str, int] = {}
    for path in sorted(out_dir.glob('callgrind.*')):
        text = subprocess.run(['callgrind_annotate', '--threshold=100', str(path)],
                              capture_output=True, text=True, check=True).stdout
        for name, n in annotate_rows(text):
            counts[name] = counts.get(name, 0) + n
    return counts


def annotate_rows(text: str) -> list[tuple[str, int]]:
    """(function, instructions) rows of ``callgrind_annotate`` output ("1,234 (5.6%)  file:fn
    [object]"), the program total left out."""
    rows = []
    for line in text.splitlines():
        m = _ROW.match(line)
        if m and 'PROGRAM TOTALS' not in line:
            rows.append((re.sub(r'\s*\[[^\]]*\]\s*$', '', m.group(2)).strip(),
                         int(m.group(1).replace(',', ''))))
    return rows


def annotate_count(root: Path, bag: Path) -> tuple[int, int]:
    """Instructions of a one-core annotate of ``bag`` with the checkout at ``root``, and the
    frames it annotated."""
    import json

    with tempfile.TemporaryDirectory(prefix='rf-annotate-count-') as tmp:
        out = Path(tmp) / 'out'
        total = callgrind([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate', str(bag),
                           '--out', str(out), '--threads', '1', '--no-progress'], root)
        frames = int(json.loads((out / 'assignments.json').read_text())['frames'])
    return total, frames


def child_segment(bag: str, frames: int, passes: int, segmenter: str | None) -> int:
    """Child: segment ``frames`` frames spread over ``bag`` ``passes`` times after a warm-up."""
    from rf_annotate_core.bagio import Recording
    from rf_annotate_core.segmentation import DEFAULT_SEGMENTER, make_segmenter

    with Recording(bag, tag_reads=False) as rec:
        every = list(rec.frames())
    picked = every[::max(1, len(every) // frames)][:frames]
    seg = make_segmenter(segmenter or DEFAULT_SEGMENTER)
    seg.segment(picked[0])
    for _ in range(passes - 1):
        for frame in picked:
            seg.segment(frame)
    return 0


def default_bag(cache: Path) -> Path:
    """The 40-frame benchmark scene, simulated into ``cache`` once."""
    out = cache / 'bags' / SCENE_NAME
    if (out / 'metadata.yaml').exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f'simulating {SCENE_NAME} into {out} ...', flush=True)
    subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'simulate', '--out', str(out),
                    *SCENE, '--no-progress'], cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return out


def measure(root: Path, bag: Path, args: argparse.Namespace, top: int = 0,
            ) -> tuple[Counts, list[tuple[str, float]]]:
    seg, functions = segment_counts(root, bag, args.frames, args.passes, args.segmenter, top)
    if not args.annotate:
        return Counts(seg), functions
    total, frames = annotate_count(root, bag)
    return Counts(seg, total, frames), functions


def top_table(functions: list[tuple[str, float]], per_frame: float) -> str:
    """The functions taking most of segmentation's instructions, a frame and a share."""
    lines = [f'{"M a frame":>10}  {"share":>6}  function']
    for name, n in functions:
        share = n / per_frame if per_frame else 0.0
        lines.append(f'{n / 1e6:>10.1f}  {share:>6.1%}  {name[-100:]}')
    return '\n'.join(lines)


def _fmt(value: float | None, scale: float, digits: int = 1) -> str:
    return '-' if value is None else f'{value / scale:.{digits}f}'


def report(rows: list[tuple[str, Counts]]) -> str:
    """The table of counts, with the ratio of the first row to the second when there are two."""
    lines = [f'{"code":<40}  {"segmentation M/frame":>20}  {"annotate G":>10}  '
             f'{"annotate M/frame":>16}']
    for name, c in rows:
        lines.append(f'{name[-40:]:<40}  {_fmt(c.segment_per_frame, 1e6):>20}  '
                     f'{_fmt(c.annotate_total, 1e9, 2):>10}  '
                     f'{_fmt(c.annotate_per_frame, 1e6):>16}')
    if len(rows) == 2:
        (_, a), (_, b) = rows

        def ratio(x: float | None, y: float | None) -> str:
            return '-' if x is None or y is None or y == 0 else f'{x / y:.3f}'

        lines.append(f'{"ratio (this / compared)":<40}  '
                     f'{ratio(a.segment_per_frame, b.segment_per_frame):>20}  '
                     f'{ratio(a.annotate_total, b.annotate_total):>10}  '
                     f'{ratio(a.annotate_per_frame, b.annotate_per_frame):>16}')
    return '\n'.join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--bag', type=Path, default=None, help='recording (default: simulated)')
    p.add_argument('--cache', type=Path, default=Path('/tmp/rf_annotate_bench'),
                   help='where the default recording is simulated once')
    p.add_argument('--frames', type=int, default=10, help='frames segmented (spread out)')
    p.add_argument('--passes', type=int, default=2, help='passes counted over those frames')
    p.add_argument('--segmenter', default=None, help='segmenter name (default: the default)')
    p.add_argument('--annotate', action='store_true', help='also count a whole annotate')
    p.add_argument('--compare', type=Path, default=None,
                   help='another checkout of the project to count side by side')
    p.add_argument('--top', type=int, default=0, metavar='N',
                   help="also list the N functions taking most of this checkout's "
                        'segmentation instructions')
    args = p.parse_args(argv)
    if args.frames < 1 or args.passes < 1 or args.top < 0:
        p.error('--frames and --passes must be at least 1, --top at least 0')
    if args.compare is not None and not (args.compare / 'rf_annotate_core').is_dir():
        p.error(f'--compare {args.compare}: no rf_annotate_core there')
    return args


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == [CHILD_FLAG]:
        return child_segment(argv[1], int(argv[2]), int(argv[3]),
                             argv[4] if len(argv) > 4 else None)
    args = parse_args(argv)
    if shutil.which('valgrind') is None:
        print('ERROR: valgrind is not installed (apt-get install valgrind)', file=sys.stderr)
        return 2
    bag = args.bag if args.bag is not None else default_bag(args.cache)
    if not bag.exists():
        print(f'ERROR: recording {bag} does not exist', file=sys.stderr)
        return 2
    roots = [('this checkout', REPO)]
    if args.compare is not None:
        roots.append((str(args.compare), args.compare.resolve()))
    rows = []
    functions: list[tuple[str, float]] = []
    for k, (name, root) in enumerate(roots):
        print(f'counting {name} on {bag.name} ...', flush=True)
        try:
            counts, found = measure(root, bag, args, args.top if k == 0 else 0)
        except (RuntimeError, subprocess.CalledProcessError) as err:
            print(f'ERROR: {name}: {err}', file=sys.stderr)
            return 2
        rows.append((name, counts))
        functions = functions or found
    print(report(rows))
    if functions:
        print(f"\nwhere this checkout's segmentation instructions go (top {args.top}):")
        print(top_table(functions, rows[0][1].segment_per_frame or 0.0))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
