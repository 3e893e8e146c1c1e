"""Frame-level segmentation quality on simulated scenes, against the renderer's object ids.

No bag and no RFID: each scene is laid out and the camera moved as ``rf-annotate simulate``
does (:func:`rf_annotate_core.simulation.simulate_scene`), but only every ``--every``-th of its
first ``--frames`` colour frames is rendered, and each is segmented on its own. Per object in
view (at least ``--min-pixels`` pixels), the best IoU of any instance with it; per frame, the
instances against the objects. It prints, per clutter level and over all:

- mean best IoU per object and frame, and R@.75 (share of objects whose best IoU >= 0.75);
- split objects (two instances each holding at least 20 % of the object) and merged
  instances (one instance holding at least 20 % of each of two objects);
- spurious instances (no object holds 20 % of them: the table, the room, a fault) and extra
  instances (all those that are no object's best match at IoU >= 0.5: fragments and
  spurious ones alike);
- the median ms a frame (one core, after one untimed warm-up frame).

Scenes are textured (printed packaging, bowls, mugs and bottles, a furnished room, depth
faults) unless ``--plain``. The default set: free, touching and stacked, seeds 41-43 each,
4 tagged + 1 untagged objects, 640x480, frames 0, 10, ..., 90.

Usage::

    .venv/bin/python benchmarks/seg_frames.py [--segmenter NAME] [--segmenter-option K=V]...
        [--clutter free,touching,stacked] [--seeds 41,42,43] [--frames 100] [--every 10]
        [--objects 4] [--untagged 1] [--width 640 --height 480] [--plain] [--cpu N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

THREAD_VARS = ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS', 'BLIS_NUM_THREADS',
               'VECLIB_MAXIMUM_THREADS', 'NUMEXPR_NUM_THREADS')
SHARE = 0.2
"""Share of an object (or of an instance) that counts as a piece of it."""
GOOD_IOU = 0.75


@dataclass
class Tally:
    """Counts of one clutter level (or of all)."""

    ious: list[float] = field(default_factory=list)
    splits: int = 0
    merges: int = 0
    spurious: int = 0
    extra: int = 0
    instances: int = 0
    objects: int = 0
    frames: int = 0
    ms: list[float] = field(default_factory=list)

    def add(self, other: Tally) -> None:
        """Fold ``other`` into this one."""
        self.ious += other.ious
        self.ms += other.ms
        for name in ('splits', 'merges', 'spurious', 'extra', 'instances', 'objects', 'frames'):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def row(self, name: str) -> str:
        """One line of the table."""
        n = max(len(self.ious), 1)
        mean = sum(self.ious) / n
        good = sum(i >= GOOD_IOU for i in self.ious) / n
        ms = statistics.median(self.ms) if self.ms else float('nan')
        return (f'{name:<10} {self.frames:>6} {self.objects:>7} {self.instances:>9} '
                f'{mean:>8.3f} {good:>6.3f} {self.splits:>6} {self.merges:>6} '
                f'{self.spurious:>8} {self.extra:>5} {ms:>8.1f}')


HEADER = ('clutter    frames objects instances mean IoU  R@.75 splits merges spurious extra '
          '  ms/frame')


def _one_core(cpu: int | None) -> str:
    """Pin the BLAS pools to one thread (before NumPy is imported) and the process to a core."""
    for var in THREAD_VARS:
        os.environ[var] = '1'
    if 'numpy' in sys.modules:
        print('warning: NumPy was imported before the thread pools were pinned', file=sys.stderr)
    if cpu is None or not hasattr(os, 'sched_setaffinity'):
        return 'not pinned'
    os.sched_setaffinity(0, {cpu})
    return f'core {cpu}'


def score_frame(labels: Any, ids: Any, min_pixels: int) -> Tally:
    """Best IoU per object, splits, merges and spurious instances of one segmented frame."""
    import numpy as np

    t = Tally(frames=1)
    n_inst = int(labels.max())
    t.instances = n_inst
    objs = [int(o) for o in np.unique(ids) if o and np.count_nonzero(ids == o) >= min_pixels]
    t.objects = len(objs)
    if n_inst == 0:
        t.ious += [0.0] * len(objs)
        return t
    n_obj = int(ids.max()) + 1
    joint = np.bincount(ids.astype(np.int64).ravel() * (n_inst + 1) + labels.ravel(),
                        minlength=n_obj * (n_inst + 1)).reshape(n_obj, n_inst + 1)
    obj_px = joint.sum(axis=1)
    inst_px = joint.sum(axis=0)
    matched = set()
    for o in objs:
        inter = joint[o, 1:]
        union = obj_px[o] + inst_px[1:] - inter
        iou = inter / np.maximum(union, 1)
        t.ious.append(float(iou.max()))
        if iou.max() >= 0.5:
            matched.add(int(np.argmax(iou)))
        t.splits += int(np.count_nonzero(inter >= SHARE * obj_px[o]) >= 2)
    on = joint[objs][:, 1:] >= SHARE * np.maximum(inst_px[1:], 1)[None, :]
    held = joint[objs][:, 1:] >= SHARE * np.maximum(obj_px[objs], 1)[:, None]
    t.merges += int(np.count_nonzero(held.sum(axis=0) >= 2))
    t.spurious += int(np.count_nonzero(~on.any(axis=0)))
    t.extra = n_inst - len(matched)
    return t


def run_scene(segmenter: Any, *, clutter: str, seed: int, args: argparse.Namespace,
              first: list[bool]) -> Tally:
    """Render, segment and score the chosen frames of one scene."""
    from rf_annotate_core.simulation import SceneConfig, simulate_scene
    from rf_annotate_core.simulation.recording import _render, _renderer
    from rf_annotate_core.types import RGBDFrame

    cfg = SceneConfig(clutter=clutter, seed=seed, n_objects=args.objects,
                      n_untagged=args.untagged, n_frames=args.frames, width=args.width,
                      height=args.height, appearance='plain' if args.plain else 'textured')
    scene = simulate_scene(cfg)
    renderer = _renderer(scene)
    poses = scene.camera_poses
    tally = Tally()
    for i in range(0, poses.shape[0], args.every):
        view = _render(renderer, cfg, poses[i], i)
        frame = RGBDFrame(i, int(scene.frame_stamps_ns[i]), view.color, view.depth,
                          scene.intrinsics, poses[i], poses[i])
        if first[0]:  # warm-up: first-use imports and caches
            segmenter.segment(frame)
            first[0] = False
        t0 = time.perf_counter()
        labels = segmenter.segment(frame)
        ms = (time.perf_counter() - t0) * 1e3
        one = score_frame(labels, view.ids, args.min_pixels)
        one.ms.append(ms)
        tally.add(one)
    return tally


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(',') if v.strip()]


def _names(text: str) -> list[str]:
    return [v.strip() for v in text.split(',') if v.strip()]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Command line (see the module docs)."""
    p = argparse.ArgumentParser(description=(__doc__ or '').split('\n')[0])
    p.add_argument('--segmenter', default=None, help='segmenter name (default: the default)')
    p.add_argument('--segmenter-option', action='append', default=[], metavar='KEY=VALUE',
                   help='segmenter option, repeatable')
    p.add_argument('--clutter', type=_names, default=['free', 'touching', 'stacked'])
    p.add_argument('--seeds', type=_ints, default=[41, 42, 43])
    p.add_argument('--frames', type=int, default=100, help='frames of each scene')
    p.add_argument('--every', type=int, default=10, help='segment every N-th frame')
    p.add_argument('--objects', type=int, default=4, help='tagged objects')
    p.add_argument('--untagged', type=int, default=1, help='objects without a tag')
    p.add_argument('--width', type=int, default=640)
    p.add_argument('--height', type=int, default=480)
    p.add_argument('--min-pixels', type=int, default=200,
                   help='objects with fewer pixels in a frame are not counted')
    p.add_argument('--plain', action='store_true', help='plain scenes instead of textured')
    p.add_argument('--cpu', type=int, default=None, help='core to pin to (default: none)')
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the set and print the table."""
    args = parse_args(argv)
    where = _one_core(args.cpu)
    from rf_annotate_core.commands.annotate import key_values
    from rf_annotate_core.errors import RFAnnotateError
    from rf_annotate_core.segmentation import DEFAULT_SEGMENTER, make_segmenter

    name = args.segmenter or DEFAULT_SEGMENTER
    try:
        options = key_values(args.segmenter_option, '--segmenter-option')
        segmenter = make_segmenter(name, **options)
    except RFAnnotateError as err:
        print(f'ERROR: {err}', file=sys.stderr)
        return 2
    look = 'plain' if args.plain else 'textured'
    print(f'segmenter {name} {options or ""}; {look} scenes {args.width}x{args.height}, seeds '
          f'{args.seeds}, frames 0-{args.frames - 1} every {args.every}; {where}', flush=True)
    print(HEADER)
    total = Tally()
    first = [True]
    for clutter in args.clutter:
        level = Tally()
        for seed in args.seeds:
            level.add(run_scene(segmenter, clutter=clutter, seed=seed, args=args, first=first))
        print(level.row(clutter), flush=True)
        total.add(level)
    print(total.row('all'))
    return 0


if __name__ == '__main__':
    sys.exit(main())
