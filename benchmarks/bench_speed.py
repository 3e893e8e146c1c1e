"""Speed of the whole ``annotate`` on one core: stage times, real-time factor, peak memory.

Simulates the scenes it needs once with ``rf-annotate simulate`` (cached under ``--cache``, one
directory per parameter set; a directory holding ``metadata.yaml`` is reused) and annotates each
in a fresh child process pinned to one core (``--cpu``, default the highest core this process
may use) with ``OMP/OPENBLAS/MKL_NUM_THREADS=1``, at the default :class:`PipelineConfig`
(``surface`` segmenter; ``--segmenter classical`` for the other) and the default annotate
options (overlays and report written). It prints:

1. For the base scene (640x480, 200 frames, 5 objects, touching clutter by default): seconds and
   ms per frame of every stage (bag decode, segmentation, registration, profiles, matching,
   reprojection, output writing), the total, the recording length, the real-time factor
   (processing s / recording s) and the child's peak resident memory (``ru_maxrss``).
2. With ``--reference`` (default): the same input annotated again with
   ``pipeline.reference_config()`` (full-resolution clouds, brute-force Chamfer), stage by
   stage side by side with the ratio, the overall speed-up, and whether both runs give the same
   labels (mean per-frame IoU of every EPC label's masks between the two output directories).
   ``--reference-frames N`` measures both paths on a separate N-frame scene instead.
2b. With ``--threads N`` (default 2): the base scene again with ``annotate --threads N``, not
   pinned, against the one-core run: seconds, real-time factor, speed-up, the largest
   process's peak memory, and whether the two outputs are byte-identical.
3. A scaling table (``--scaling axes``: frames 100/200/400/800 at the base object count and
   objects 3/5/10/20 at the base frame count; ``grid``: every combination; ``none``: skip).
   Object counts the simulator refuses are listed with its message.
4. Matching's share of the processing at the largest object count measured, for every
   matcher of ``--matchers`` (default all four; the default matcher's run is the one above,
   each other matcher annotates the same recording again on the same core).

Targets: real-time factor <= 0.5 on one core with the default segmenter at full quality,
<= 0.3 with two (``--threads 2``); peak memory at 800
frames <= 1.5 x that at 200 frames; matching (profiles + matching) below 5 % of the
processing at the largest object count, for every matcher.

Scenes have the simulator's textured look (printed packaging, bowls, mugs and bottles, a
furnished room, depth faults; cached as ``...-textured``) unless ``--plain`` asks for the
flat-coloured cuboids and cylinders the figures in ``docs/speed.md`` were measured on.

Usage (the defaults take a while: about 0.35 s per simulated 640x480 frame, once, 0.6 s
textured)::

    .venv/bin/python benchmarks/bench_speed.py [--cache DIR] [--width 640 --height 480]
        [--frames 200] [--objects 5] [--clutter touching] [--seed 11] [--plain]
        [--scaling axes|grid|none] [--scale-frames 100,200,400,800] [--scale-objects 3,5,10,20]
        [--reference|--no-reference] [--reference-frames N] [--cpu N] [--threads N]
        [--matchers coherent,paper,paper-unweighted,robust] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

STAGES = ('bag decode', 'segmentation', 'registration', 'profiles', 'matching', 'reprojection',
          'output writing', 'waiting for workers')
MATCHING_STAGES = ('profiles', 'matching', 'profiles+matching')
RTF_TARGET = 0.5
RTF_THREADS_TARGET = 0.3
"""Real-time factor targets: one core; ``--threads`` on two."""
MEMORY_TARGET = 1.5
MATCHING_TARGET = 0.05
"""Largest share of the processing that profiles and matching may take, every matcher."""
MATCHERS = ('coherent', 'paper', 'paper-unweighted', 'robust')
MEMORY_BASE_FRAMES = 200
SAME_LABELS_IOU = 0.9
"""Smallest mean per-frame IoU of an EPC's masks for two runs to count as giving the same labels."""
THREAD_VARS = ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS', 'BLIS_NUM_THREADS',
               'VECLIB_MAXIMUM_THREADS', 'NUMEXPR_NUM_THREADS')
CHILD_FLAG = '--child'
_T0 = time.perf_counter()


@dataclass(frozen=True)
class Scene:
    """Parameters of one simulated recording."""

    frames: int
    objects: int
    width: int
    height: int
    clutter: str
    seed: int
    plain: bool = False

    @property
    def name(self) -> str:
        """Cache directory name: every parameter of the recording (textured scenes end in
        ``-textured``, so that bags cached before the textured look are plain ones)."""
        return (f'{self.clutter}-seed{self.seed}-{self.objects}obj-{self.frames}f-'
                f'{self.width}x{self.height}{"" if self.plain else "-textured"}')

    def simulate_args(self, out: Path) -> list[str]:
        """Arguments of ``rf-annotate simulate`` writing this scene to ``out``."""
        return ['simulate', '--out', str(out), '--clutter', self.clutter, '--seed',
                str(self.seed), '--objects', str(self.objects), '--frames', str(self.frames),
                '--width', str(self.width), '--height', str(self.height), '--no-progress',
                *(['--plain'] if self.plain else [])]


@dataclass(frozen=True)
class Run:
    """Figures of one annotate child process.

    Attributes:
        timings: Stage name -> seconds, in the pipeline's order.
        seconds: Whole ``annotate_bag`` (s).
        recording_s: Length of the recording (s).
        frames: Frames annotated.
        tracks: Tracks registered.
        maxrss_kib: Peak resident memory of the child (KiB).
        assignments: EPC -> track id (None = unmatched).
        cpu: Core the child was pinned to (None = not pinned).
    """

    timings: dict[str, float]
    seconds: float
    recording_s: float
    frames: int
    tracks: int
    maxrss_kib: int
    assignments: dict[str, int | None] = field(default_factory=dict)
    cpu: int | None = None

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Run:
        """Build from the child's JSON line."""
        return cls(timings={str(k): float(v) for k, v in data['timings'].items()},
                   seconds=float(data['seconds']), recording_s=float(data['recording_s']),
                   frames=int(data['frames']), tracks=int(data['tracks']),
                   maxrss_kib=int(data['maxrss_kib']), assignments=dict(data['assignments']),
                   cpu=data.get('cpu'))

    @property
    def rtf(self) -> float:
        """Real-time factor: processing seconds / recording seconds."""
        return self.seconds / self.recording_s if self.recording_s > 0 else float('nan')

    @property
    def peak_mib(self) -> float:
        """Peak resident memory (MiB)."""
        return kib_to_mib(self.maxrss_kib)

    @property
    def matching_s(self) -> float:
        """Profiles and matching together (s)."""
        return sum(self.timings.get(k, 0.0) for k in MATCHING_STAGES)

    def ms_per_frame(self, seconds: float) -> float:
        """``seconds`` spread over the frames (ms)."""
        return 1e3 * seconds / self.frames if self.frames else float('nan')

    def to_json(self) -> dict[str, Any]:
        """Every figure, JSON-ready, with the derived ones."""
        return {**asdict(self), 'rtf': self.rtf, 'peak_mib': self.peak_mib,
                'matching_s': self.matching_s}


@dataclass(frozen=True)
class LabelAgreement:
    """How one EPC's masks agree between two output directories.

    Attributes:
        label: The EPC's 16-bit label value.
        mean_iou: Mean IoU over the frames where either run has the label (nan: in neither).
        frames: Frames where either run has the label.
        in_a: The label appears in some mask of the first run.
        in_b: The label appears in some mask of the second run.
    """

    label: int
    mean_iou: float
    frames: int
    in_a: bool
    in_b: bool


def log(message: str) -> None:
    """Progress line with the seconds since the benchmark started."""
    print(f'[{time.perf_counter() - _T0:7.1f} s] {message}', flush=True)


def kib_to_mib(kib: float) -> float:
    """``ru_maxrss`` on Linux (KiB) -> MiB."""
    return kib / 1024.0


def ordered_stages(timings: Iterable[str]) -> list[str]:
    """Stage names in the pipeline's order, unknown ones after them in their own order."""
    names = list(timings)
    known = [s for s in (*STAGES[:3], 'profiles+matching', *STAGES[3:]) if s in names]
    return known + [n for n in names if n not in known]


def format_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """Plain-text table, the first column left-aligned and the others right-aligned.

    A row with fewer cells than headers has its last cell written out unaligned (a message).
    """
    full = [r for r in rows if len(r) == len(headers)]
    widths = [max(len(str(r[i])) for r in [headers, *full]) for i in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        parts = [f'{c:<{widths[0]}}' if i == 0 else f'{c:>{widths[i]}}'
                 for i, c in enumerate(cells[:len(headers)])]
        if len(cells) < len(headers):
            parts[-1] = str(cells[-1])
        return '  '.join(parts).rstrip()

    return '\n'.join([line(headers), '  '.join('-' * w for w in widths),
                      *(line(r) for r in rows)])


def _fmt(value: float | None, digits: int = 2) -> str:
    if value is None or value != value:
        return '-'
    return f'{value:.{digits}f}'


def verdict(ok: bool) -> str:
    """PASS or MISS."""
    return 'PASS' if ok else 'MISS'


def simulate_scene(scene: Scene, cache: Path) -> tuple[Path | None, str]:
    """Simulate ``scene`` unless cached; the bag directory, or None and the simulator's message."""
    bag = cache / 'bags' / scene.name
    if (bag / 'metadata.yaml').exists():
        return bag, 'cached'
    if bag.exists():
        shutil.rmtree(bag)
    bag.parent.mkdir(parents=True, exist_ok=True)
    log(f'simulating {scene.name} ...')
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli',
                           *scene.simulate_args(bag)], capture_output=True, text=True,
                          check=False)
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines() or [f'exit {proc.returncode}']
        message = lines[-1].removeprefix('ERROR: ')
        log(f'simulate refused {scene.name}: {message}')
        return None, message
    log(f'simulated {scene.name} in {time.perf_counter() - t0:.1f} s')
    return bag, 'simulated'


def default_cpu() -> int | None:
    """Highest core this process may run on (None where affinity is not supported)."""
    if not hasattr(os, 'sched_getaffinity'):
        return None
    return max(os.sched_getaffinity(0))


def child_env() -> dict[str, str]:
    """Environment of an annotate child: one BLAS/OpenMP thread."""
    return {**os.environ, **dict.fromkeys(THREAD_VARS, '1')}


SEGMENTER: str | None = None
"""``--segmenter``: the segmenter of every annotate child (None: the pipeline's default)."""


def run_annotate(bag: Path, out: Path, *, path: str, cpu: int | None,
                 threads: int = 1, matcher: str | None = None) -> Run:
    """Annotate ``bag`` into ``out`` in a fresh child process pinned to ``cpu``.

    Args:
        bag: Recording directory.
        out: Output directory to create (must not exist).
        path: ``fast`` (default PipelineConfig) or ``reference`` (``reference_config()``).
        cpu: Core to pin the child to (None: no pinning).
        threads: ``AnnotateOptions.threads``; above 1 the child is not pinned (its workers
            use the other cores).
        matcher: ``PipelineConfig.matcher`` (None: the default).

    Raises:
        RuntimeError: The child failed; the message holds the end of its stderr.
    """
    spec = json.dumps({'bag': str(bag), 'out': str(out), 'path': path,
                       'cpu': cpu if threads == 1 else None, 'threads': threads,
                       'matcher': matcher, 'segmenter': SEGMENTER})
    log(f'annotating {bag.name} ({path} path, cpu {cpu}, threads {threads}'
        f'{f", matcher {matcher}" if matcher else ""}) ...')
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), CHILD_FLAG, spec],
                          capture_output=True, text=True, env=child_env(), check=False)
    data = parse_child_output(proc.stdout)
    if proc.returncode != 0 or data is None:
        tail = '\n'.join(proc.stderr.strip().splitlines()[-8:])
        msg = f'annotate child for {bag} ({path}) exited {proc.returncode}:\n{tail}'
        raise RuntimeError(msg)
    run = Run.from_json(data)
    log(f'annotated {bag.name} ({path}) in {run.seconds:.1f} s, peak {run.peak_mib:.0f} MiB')
    return run


def parse_child_output(stdout: str) -> dict[str, Any] | None:
    """The last JSON object line the child printed (None if there is none)."""
    for text in reversed(stdout.strip().splitlines()):
        if text.startswith('{'):
            try:
                data = json.loads(text)
            except json.JSONDecodeError:
                continue
            if isinstance(data, dict):
                return data
    return None


def child_main(spec_json: str) -> int:
    """Child process: pin, annotate one bag, print one JSON line of figures."""
    spec = json.loads(spec_json)
    if spec.get('cpu') is not None and hasattr(os, 'sched_setaffinity'):
        os.sched_setaffinity(0, {int(spec['cpu'])})
    import resource

    from rf_annotate_core import pipeline
    from rf_annotate_core.annotate import AnnotateOptions, annotate_bag
    from rf_annotate_core.pipeline import PipelineConfig

    reference: Any = getattr(pipeline, 'reference_config', None)
    config = PipelineConfig()
    if spec.get('segmenter'):
        config = dataclasses.replace(config, segmenter=str(spec['segmenter']))
    if spec['path'] == 'reference':
        config = reference(config)
    if spec.get('matcher'):
        config = dataclasses.replace(config, matcher=str(spec['matcher']))
    summary = annotate_bag(spec['bag'], spec['out'], config,
                           AnnotateOptions(progress=False, threads=int(spec.get('threads', 1))))
    maxrss = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                 resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    print(json.dumps({
        'timings': {k: float(v) for k, v in summary.timings.items()},
        'seconds': summary.seconds, 'recording_s': summary.recording_s,
        'frames': summary.frames, 'tracks': summary.tracks, 'maxrss_kib': int(maxrss),
        'assignments': {t.epc: t.track_id for t in summary.tags}, 'cpu': spec.get('cpu')}),
        flush=True)
    return 0


def reference_available() -> bool:
    """Whether the pipeline offers ``reference_config()``."""
    from rf_annotate_core import pipeline

    return callable(getattr(pipeline, 'reference_config', None))


def epc_labels(epcs: Iterable[str]) -> dict[str, int]:
    """EPC -> mask label: its 1-based position in the sorted EPC list."""
    return {e: i + 1 for i, e in enumerate(sorted(set(epcs)))}


def compare_masks(dir_a: Path, dir_b: Path, labels: Sequence[int]) -> list[LabelAgreement]:
    """Per-label mean per-frame IoU between the 16-bit label PNGs of two mask directories.

    Args:
        dir_a: ``masks/`` of the first output.
        dir_b: ``masks/`` of the second output (same file names; a missing frame is empty).
        labels: Label values to compare.
    """
    import numpy as np

    from rf_annotate_core.output import read_png16

    names = sorted({p.name for p in dir_a.glob('*.png')} | {p.name for p in dir_b.glob('*.png')})
    n = len(labels)
    iou_sum, count = np.zeros(n), np.zeros(n, dtype=np.int64)
    seen_a, seen_b = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    for name in names:
        a, b = _read_pair(dir_a / name, dir_b / name, read_png16)
        for k, value in enumerate(labels):
            in_a, in_b = a == value, b == value
            union = int(np.count_nonzero(in_a | in_b))
            if union:
                iou_sum[k] += np.count_nonzero(in_a & in_b) / union
                count[k] += 1
                seen_a[k] |= bool(in_a.any())
                seen_b[k] |= bool(in_b.any())
    return [LabelAgreement(label=int(v), mean_iou=float(iou_sum[k] / count[k]) if count[k]
                           else float('nan'), frames=int(count[k]), in_a=bool(seen_a[k]),
                           in_b=bool(seen_b[k])) for k, v in enumerate(labels)]


def _read_pair(a: Path, b: Path, reader: Any) -> tuple[Any, Any]:
    import numpy as np

    arr_a = reader(a) if a.exists() else None
    arr_b = reader(b) if b.exists() else None
    if arr_a is None:
        arr_a = np.zeros_like(arr_b)
    if arr_b is None:
        arr_b = np.zeros_like(arr_a)
    return arr_a, arr_b


def same_labels(agreement: Sequence[LabelAgreement]) -> bool:
    """Every EPC labelled in both runs or in neither, and every label's masks agree."""
    return all(a.in_a == a.in_b and (not a.in_a or a.mean_iou >= SAME_LABELS_IOU)
               for a in agreement)


class _Outputs:
    """Temporary annotate output directories under the cache, removed on request."""

    def __init__(self, cache: Path) -> None:
        self.root = cache / 'runs'
        self.root.mkdir(parents=True, exist_ok=True)

    def new(self, tag: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=f'{tag}-', dir=self.root)) / 'out'

    @staticmethod
    def remove(out: Path | None) -> None:
        if out is not None:
            shutil.rmtree(out.parent, ignore_errors=True)


def print_main(scene: Scene, run: Run) -> dict[str, Any]:
    """Stage table, real-time factor and peak memory of the base scene."""
    print(f'\n=== base scene {scene.name}: {run.frames} frames, {run.tracks} tracks, '
          f'fast path on cpu {run.cpu}', flush=True)
    rows = [[s, _fmt(run.timings[s], 3), _fmt(run.ms_per_frame(run.timings[s]), 1),
             _fmt(100 * run.timings[s] / run.seconds, 1)] for s in ordered_stages(run.timings)]
    other = run.seconds - sum(run.timings.values())
    rows.append(['(not in a stage)', _fmt(other, 3), _fmt(run.ms_per_frame(other), 1),
                 _fmt(100 * other / run.seconds, 1)])
    rows.append(['total', _fmt(run.seconds, 3), _fmt(run.ms_per_frame(run.seconds), 1),
                 '100.0'])
    print(format_table(['stage', 's', 'ms/frame', '%'], rows))
    ok = run.rtf <= RTF_TARGET
    print(f'recording {run.recording_s:.2f} s, processing {run.seconds:.2f} s: real-time factor '
          f'{run.rtf:.3f} (target <= {RTF_TARGET}): {verdict(ok)}')
    print(f'peak memory {run.peak_mib:.0f} MiB', flush=True)
    return {'scene': asdict(scene), 'run': run.to_json(), 'rtf_pass': ok}


def print_threads(scene: Scene, one: Run, many: Run, threads: int, identical: bool,
                  ) -> dict[str, Any]:
    """One process pinned to one core against ``--threads`` on the cores available."""
    print(f'\n=== one core against --threads {threads} on {scene.name}', flush=True)
    rows = [['total s', _fmt(one.seconds, 3), _fmt(many.seconds, 3),
             _fmt(one.seconds / many.seconds if many.seconds else None)],
            ['real-time factor', _fmt(one.rtf, 3), _fmt(many.rtf, 3), ''],
            ['peak MiB (largest process)', _fmt(one.peak_mib, 0), _fmt(many.peak_mib, 0), '']]
    print(format_table(['', '1 core', f'--threads {threads}', 'speed-up'], rows))
    ok = many.rtf <= RTF_THREADS_TARGET
    print(f'real-time factor with --threads {threads}: {many.rtf:.3f} (target <= '
          f'{RTF_THREADS_TARGET} on two cores): {verdict(ok)}')
    print(f'outputs byte-identical: {"yes" if identical else "NO"}', flush=True)
    return {'threads': threads, 'one': one.to_json(), 'many': many.to_json(),
            'identical': identical}


def same_files(a: Path, b: Path) -> bool:
    """Whether two output directories hold the same files with the same bytes."""
    import filecmp

    files_a = sorted(str(p.relative_to(a)) for p in a.rglob('*') if p.is_file())
    files_b = sorted(str(p.relative_to(b)) for p in b.rglob('*') if p.is_file())
    if files_a != files_b:
        return False
    _, mismatch, errors = filecmp.cmpfiles(a, b, files_a, shallow=False)
    return not mismatch and not errors


def print_comparison(scene: Scene, fast: Run, ref: Run,
                     agreement: Sequence[LabelAgreement]) -> dict[str, Any]:
    """Fast and reference path side by side, the speed-up and the label agreement."""
    print(f'\n=== fast vs reference path on {scene.name} (cpu {fast.cpu})', flush=True)
    rows = []
    for s in ordered_stages([*fast.timings, *(k for k in ref.timings if k not in fast.timings)]):
        f, r = fast.timings.get(s), ref.timings.get(s)
        rows.append([s, _fmt(f, 3), _fmt(r, 3), _fmt(r / f if f and r is not None else None)])
    rows.append(['total', _fmt(fast.seconds, 3), _fmt(ref.seconds, 3),
                 _fmt(ref.seconds / fast.seconds if fast.seconds else None)])
    rows.append(['peak MiB', _fmt(fast.peak_mib, 0), _fmt(ref.peak_mib, 0),
                 _fmt(ref.peak_mib / fast.peak_mib if fast.peak_mib else None)])
    print(format_table(['stage', 'fast s', 'reference s', 'ratio'], rows))
    speedup = ref.seconds / fast.seconds if fast.seconds else float('nan')
    print(f'speed-up (reference s / fast s): {speedup:.2f}x')
    labels = epc_labels([*fast.assignments, *ref.assignments])
    epc_of_label = {v: k for k, v in labels.items()}
    rows = [[str(a.label), epc_of_label[a.label], str(fast.assignments.get(epc_of_label[a.label])),
             str(ref.assignments.get(epc_of_label[a.label])), _fmt(a.mean_iou, 3), str(a.frames)]
            for a in agreement]
    print(format_table(['label', 'epc', 'fast track', 'ref track', 'mean IoU', 'frames'], rows))
    both = all(a.in_a and a.in_b for a in agreement)
    same = same_labels(agreement)
    n_fast, n_ref = sum(a.in_a for a in agreement), sum(a.in_b for a in agreement)
    n_both = sum(a.in_a and a.in_b for a in agreement)
    print(f'EPCs labelled: fast {n_fast}/{len(agreement)}, reference {n_ref}/{len(agreement)}, '
          f'in both {n_both}; every EPC labelled in both: {"yes" if both else "no"}')
    print(f'same labels (same EPCs labelled, every mean IoU >= {SAME_LABELS_IOU}): '
          f'{"yes" if same else "no"}', flush=True)
    return {'scene': asdict(scene), 'fast': fast.to_json(), 'reference': ref.to_json(),
            'speedup': speedup, 'every_epc_labelled_in_both': both, 'same_labels': same,
            'labels': [{**asdict(a), 'epc': epc_of_label[a.label]} for a in agreement]}


def scaling_scenes(base: Scene, mode: str, frames: Sequence[int],
                   objects: Sequence[int]) -> list[Scene]:
    """Scenes of the scaling table, without repeats, frames axis first."""
    def at(f: int, k: int) -> Scene:
        return Scene(f, k, base.width, base.height, base.clutter, base.seed, base.plain)

    if mode == 'none':
        pairs: list[tuple[int, int]] = []
    elif mode == 'grid':
        pairs = [(f, k) for k in objects for f in frames]
    else:
        pairs = [(f, base.objects) for f in frames] + [(base.frames, k) for k in objects]
    return list(dict.fromkeys(at(f, k) for f, k in pairs))


def memory_base_frames(frames: Sequence[int], base_frames: int) -> int:
    """Frame count the peak memory ratios refer to: 200 when measured, else the base count."""
    return MEMORY_BASE_FRAMES if MEMORY_BASE_FRAMES in frames else base_frames


def print_scaling(base: Scene, results: dict[Scene, Run | str],
                  frames: Sequence[int]) -> dict[str, Any]:
    """Scaling table, the peak memory ratio and the matching share."""
    ref_f = memory_base_frames(frames, base.frames)

    def ref_run(scene: Scene) -> Run | None:
        for k in (scene.objects, base.objects):
            r = results.get(Scene(ref_f, k, base.width, base.height, base.clutter, base.seed))
            if isinstance(r, Run):
                return r
        return None

    rows, out = [], []
    for scene, r in results.items():
        if isinstance(r, str):
            rows.append([str(scene.frames), str(scene.objects), f'not measured: {r}'])
            out.append({'frames': scene.frames, 'objects': scene.objects, 'error': r})
            continue
        ref = ref_run(scene)
        ratio = r.peak_mib / ref.peak_mib if ref is not None else None
        rows.append([str(scene.frames), str(scene.objects), _fmt(r.recording_s),
                     _fmt(r.seconds), _fmt(r.rtf, 3), _fmt(r.ms_per_frame(r.seconds), 1),
                     _fmt(r.ms_per_frame(r.timings.get('segmentation', 0.0)), 1),
                     _fmt(r.ms_per_frame(r.timings.get('registration', 0.0)), 1),
                     _fmt(r.matching_s, 3), _fmt(r.peak_mib, 0), _fmt(ratio)])
        out.append({'frames': scene.frames, 'objects': scene.objects, 'run': r.to_json(),
                    'peak_ratio': ratio})
    print(f'\n=== scaling ({base.width}x{base.height}, {base.clutter}, seed {base.seed}; '
          f'peak ratio vs the {ref_f}-frame row)', flush=True)
    print(format_table(['frames', 'objects', 'recording s', 'processing s', 'RTF', 'ms/frame',
                        'seg ms/frame', 'reg ms/frame', 'matching s', 'peak MiB',
                        'peak ratio'], rows))
    return {'rows': out, **_memory_line(base, results, frames, ref_f),
            **_matching_line(base, results)}


def _memory_line(base: Scene, results: dict[Scene, Run | str], frames: Sequence[int],
                 ref_f: int) -> dict[str, Any]:
    top = max(frames)
    runs = {s.frames: r for s, r in results.items()
            if s.objects == base.objects and isinstance(r, Run)}
    ratio = (runs[top].peak_mib / runs[ref_f].peak_mib
             if top in runs and ref_f in runs else None)
    ok = ratio is not None and ratio <= MEMORY_TARGET
    text = 'n/a' if ratio is None else f'{ratio:.2f}'
    print(f'peak memory {top} / {ref_f} frames = {text} (target <= {MEMORY_TARGET}): '
          f'{verdict(ok) if ratio is not None else "not measured"}')
    return {'memory_ratio': ratio, 'memory_ratio_frames': [top, ref_f], 'memory_pass': ok}


def _matching_line(base: Scene, results: dict[Scene, Run | str]) -> dict[str, Any]:
    runs = {s.objects: r for s, r in results.items()
            if s.frames == base.frames and isinstance(r, Run)}
    if not runs:
        return {}
    k = max(runs)
    r = runs[k]
    share = r.matching_s / r.seconds if r.seconds else float('nan')
    print(f'matching at {k} objects (largest measured): {r.matching_s:.3f} s = '
          f'{100 * share:.1f} % of processing (target < {100 * MATCHING_TARGET:.0f} %)',
          flush=True)
    return {'matching_objects': k, 'matching_s': r.matching_s, 'matching_share': share}


def largest_scene(base: Scene, scenes: Iterable[Scene]) -> Scene:
    """The scene with the most objects at the base scene's frame count (the base on a tie)."""
    same = [base, *(s for s in scenes if s.frames == base.frames)]
    return max(same, key=lambda s: s.objects)


def print_matchers(scene: Scene, runs: dict[str, Run | str]) -> dict[str, Any]:
    """Matching's share of the processing of one recording, per matcher."""
    print(f'\n=== matching share per matcher on {scene.name} (one core each, target < '
          f'{100 * MATCHING_TARGET:.0f} %)', flush=True)
    rows: list[list[str]] = []
    report: dict[str, Any] = {}
    for name, run in runs.items():
        if not isinstance(run, Run):
            rows.append([name, '-', '-', '-', run])
            report[name] = {'error': run}
            continue
        share = run.matching_s / run.seconds if run.seconds else float('nan')
        ok = share < MATCHING_TARGET
        rows.append([name, _fmt(run.seconds, 2), _fmt(run.matching_s, 3),
                     _fmt(100 * share, 1), verdict(ok)])
        report[name] = {'seconds': run.seconds, 'matching_s': run.matching_s,
                        'matching_share': share, 'pass': ok}
    print(format_table(['matcher', 'processing s', 'profiles+matching s', '%', 'target'], rows),
          flush=True)
    return report


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(',') if v.strip()]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Command line (see the module docs)."""
    p = argparse.ArgumentParser(description=(__doc__ or '').split('\n')[0])
    p.add_argument('--cache', type=Path, default=Path('/tmp/rf_annotate_bench'),
                   help='simulated recordings and temporary outputs')
    p.add_argument('--width', type=int, default=640, help='image width (px)')
    p.add_argument('--height', type=int, default=480, help='image height (px)')
    p.add_argument('--frames', type=int, default=200, help='frames of the base scene')
    p.add_argument('--objects', type=int, default=5, help='tagged objects of the base scene')
    p.add_argument('--clutter', default='touching', help='free, touching or stacked')
    p.add_argument('--seed', type=int, default=11, help='simulation seed')
    p.add_argument('--plain', action='store_true',
                   help='plain scenes (flat-coloured cuboids and cylinders; the speed figures '
                        'in docs/speed.md) instead of textured ones')
    p.add_argument('--scaling', choices=('axes', 'grid', 'none'), default='axes',
                   help='scaling table: frames and objects axes, every combination, or none')
    p.add_argument('--scale-frames', type=_ints, default=[100, 200, 400, 800],
                   help='frame counts of the scaling table (comma-separated)')
    p.add_argument('--scale-objects', type=_ints, default=[3, 5, 10, 20],
                   help='object counts of the scaling table (comma-separated)')
    p.add_argument('--reference', action=argparse.BooleanOptionalAction, default=True,
                   help='also run the reference path and compare')
    p.add_argument('--reference-frames', type=int, default=None,
                   help='compare both paths on a separate scene of this many frames')
    p.add_argument('--cpu', type=int, default=default_cpu(),
                   help='core the annotate children are pinned to')
    p.add_argument('--threads', type=int, default=2,
                   help='also annotate the base scene with annotate --threads N on the cores '
                        'available, and compare (1: skip)')
    p.add_argument('--matchers', type=_names, default=list(MATCHERS),
                   help='matchers whose share of the processing is measured at the largest '
                        'object count (comma-separated; empty: skip)')
    p.add_argument('--segmenter', default=None,
                   help='segmenter of every run (default: the pipeline default, surface)')
    p.add_argument('--json', type=Path, default=None, help='write every figure to this file')
    return p.parse_args(argv)


def _names(text: str) -> list[str]:
    return [n.strip() for n in text.split(',') if n.strip()]


def _matchers(args: argparse.Namespace, scene: Scene, default_run: Run | str,
              bags: dict[Scene, Path | str], outputs: _Outputs) -> dict[str, Any]:
    from rf_annotate_core.pipeline import PipelineConfig

    default = PipelineConfig().matcher
    runs: dict[str, Run | str] = {}
    bag = bags.get(scene)
    for name in args.matchers:
        if name == default:
            runs[name] = default_run
        elif not isinstance(bag, Path):
            runs[name] = f'no recording: {bag}'
        else:
            runs[name] = _scaling_run(bag, outputs, args.cpu, tag=f'matcher-{name}',
                                      matcher=name)
    return print_matchers(scene, runs)


def _simulate_all(scenes: Iterable[Scene], cache: Path) -> dict[Scene, Path | str]:
    out: dict[Scene, Path | str] = {}
    for scene in dict.fromkeys(scenes):
        bag, message = simulate_scene(scene, cache)
        out[scene] = bag if bag is not None else message
    return out


def _comparison(args: argparse.Namespace, scene: Scene, bag: Path, outputs: _Outputs,
                base: tuple[Run, Path] | None) -> dict[str, Any]:
    fast_out = ref_out = None
    try:
        if base is not None:
            fast, fast_out = base
        else:
            fast_out = outputs.new('fast')
            fast = run_annotate(bag, fast_out, path='fast', cpu=args.cpu)
        ref_out = outputs.new('reference')
        try:
            ref = run_annotate(bag, ref_out, path='reference', cpu=args.cpu)
        except RuntimeError as err:
            print(f'reference path failed: {err}', flush=True)
            return {'error': str(err)}
        from rf_annotate_core.output import MASKS

        labels = sorted(epc_labels([*fast.assignments, *ref.assignments]).values())
        agreement = compare_masks(fast_out / MASKS, ref_out / MASKS, labels)
        return print_comparison(scene, fast, ref, agreement)
    finally:
        outputs.remove(fast_out)
        outputs.remove(ref_out)


def _scaling_run(bag: Path, outputs: _Outputs, cpu: int | None, *, tag: str = 'scale',
                 matcher: str | None = None) -> Run | str:
    """One fast-path annotate of ``bag`` (output removed after), or why it failed."""
    out = outputs.new(tag)
    try:
        return run_annotate(bag, out, path='fast', cpu=cpu, matcher=matcher)
    except RuntimeError as err:
        log(str(err))
        return f'annotate failed: {str(err).splitlines()[-1]}'
    finally:
        outputs.remove(out)


def _scaling(args: argparse.Namespace, base: Scene, base_run: Run, scenes: Sequence[Scene],
             bags: dict[Scene, Path | str], outputs: _Outputs,
             results: dict[Scene, Run | str]) -> dict[str, Any]:
    for scene in scenes:
        bag = bags[scene]
        if scene == base:
            results[scene] = base_run
        elif isinstance(bag, Path):
            results[scene] = _scaling_run(bag, outputs, args.cpu)
        else:
            results[scene] = bag
    return print_scaling(base, results, args.scale_frames)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print its tables."""
    global SEGMENTER
    args = parse_args(argv)
    SEGMENTER = args.segmenter
    base = Scene(args.frames, args.objects, args.width, args.height, args.clutter, args.seed,
                 args.plain)
    use_ref = bool(args.reference) and reference_available()
    if args.reference and not use_ref:
        print('reference path not available (no pipeline.reference_config()); skipped',
              flush=True)
    compare = base
    if use_ref and args.reference_frames and args.reference_frames != args.frames:
        compare = Scene(args.reference_frames, args.objects, args.width, args.height,
                        args.clutter, args.seed, args.plain)
    scaling = scaling_scenes(base, args.scaling, args.scale_frames, args.scale_objects)
    bags = _simulate_all([base, *([compare] if use_ref else []), *scaling], args.cache)
    base_bag = bags[base]
    if not isinstance(base_bag, Path):
        print(f'ERROR: the base scene {base.name} could not be simulated: {base_bag}',
              file=sys.stderr)
        return 2
    outputs = _Outputs(args.cache)
    report: dict[str, Any] = {'args': {k: str(v) if isinstance(v, Path) else v
                                       for k, v in vars(args).items()},
                              'targets': {'rtf': RTF_TARGET, 'memory_ratio': MEMORY_TARGET}}
    keep = use_ref and compare == base
    out = outputs.new('base')
    run = run_annotate(base_bag, out, path='fast', cpu=args.cpu)
    report['base'] = print_main(base, run)
    if args.threads > 1:
        many_out = outputs.new('threads')
        many = run_annotate(base_bag, many_out, path='fast', cpu=args.cpu, threads=args.threads)
        report['threads'] = print_threads(base, run, many, args.threads,
                                          same_files(out, many_out))
        outputs.remove(many_out)
    if not keep:
        outputs.remove(out)
    if use_ref:
        bag = bags[compare]
        if isinstance(bag, Path):
            report['reference'] = _comparison(args, compare, bag, outputs,
                                              (run, out) if keep else None)
        else:
            print(f'reference comparison skipped: {bag}')
    results: dict[Scene, Run | str] = {base: run}
    if scaling:
        report['scaling'] = _scaling(args, base, run, scaling, bags, outputs, results)
    if args.matchers:
        largest = largest_scene(base, results)
        report['matchers'] = _matchers(args, largest, results[largest], bags, outputs)
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1) + '\n')
        print(f'\nfigures written to {args.json}')
    return 0


if __name__ == '__main__':
    if len(sys.argv) == 3 and sys.argv[1] == CHILD_FLAG:
        sys.exit(child_main(sys.argv[2]))
    sys.exit(main())
