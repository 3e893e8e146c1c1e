"""Side-by-side matcher suite on simulated scenes (RF only, ideal tracks).

Ideal tracks are samples of each object's true surface, so the numbers isolate matching
from instance registration. For every clutter level x channel plan x number of distractor
tags, each matcher is run on the same scenes and the script prints matching precision
(correct pairs / pairs made), recall (correct pairs / tagged objects), distractor tags that
took a track, and the time per scene; then a reliability table of the stated confidence
against observed correctness.

No image is rendered, but the look still shapes the scenes: textured ones (the default)
hold bowls, mugs and bottles (sampled on their meshes); ``--plain`` ones, on which the
published numbers were measured, only cuboids and cylinders.

Usage:
    python benchmarks/matcher_suite.py --seeds 8 --matchers paper,paper-unweighted,coherent
        [--plain]
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from rf_annotate_core.matching import MatchConfig, MatchInputs, build_match_inputs, get_matcher
from rf_annotate_core.simulation import SceneConfig, SimObject, simulate_scene
from rf_annotate_core.simulation.shapes import NEW_KINDS, sample_surface, shape_mesh
from rf_annotate_core.types import FloatArray


def surface_samples(obj: SimObject, rng: np.random.Generator, n: int = 1500) -> FloatArray:
    """(n, 3) points uniformly on the object's faces (cuboid), side (cylinder) or whole mesh
    (bowl, mug, bottle), world (m)."""
    if obj.kind in NEW_KINDS:
        p = sample_surface(shape_mesh(obj.kind, obj.size), n, rng)
    elif obj.kind == 'cuboid':
        size = np.asarray(obj.size, dtype=np.float64)
        p = rng.uniform(-0.5, 0.5, (n, 3)) * size
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = rng.choice([-0.5, 0.5], n) * size[axis]
    else:
        radius, height = obj.size
        a = rng.uniform(0, 2 * np.pi, n)
        p = np.stack([radius * np.cos(a), radius * np.sin(a),
                      rng.uniform(-height / 2, height / 2, n)], axis=1)
    t = obj.t_world_object
    return np.asarray(p @ t[:3, :3].T + t[:3, 3], dtype=np.float64)


def scene_inputs(*, seed: int, clutter: str, hopping: bool, distractors: int,
                 n_frames: int = 200, boresight: bool = True,
                 plain: bool = False) -> tuple[MatchInputs, dict[str, int]]:
    """Match inputs of one simulated scene with ideal tracks, and the true track of each EPC
    (``boresight``: the inputs carry the antenna's boresight, its +x axis, per frame;
    ``plain``: a plain scene)."""
    scene = simulate_scene(SceneConfig(clutter=clutter, seed=seed, hopping=hopping,
                                       n_frames=n_frames, n_distractor_tags=distractors,
                                       width=64, height=48,
                                       appearance='plain' if plain else 'textured'))
    rng = np.random.default_rng(seed)
    objs = list(scene.layout.objects)
    inputs = build_match_inputs(
        track_ids=[o.id for o in objs], track_centroids=[o.t_world_object[:3, 3] for o in objs],
        track_points=[surface_samples(o, rng) for o in objs], reads=scene.reads,
        epcs=scene.reads.epcs, frame_stamps_ns=scene.frame_stamps_ns,
        antenna_positions=scene.antenna_poses[:, :3, 3],
        antenna_axes=scene.antenna_poses[:, :3, 0] if boresight else None)
    return inputs, {o.epc: i for i, o in enumerate(objs) if o.epc is not None}


@dataclass
class Tally:
    """Counts of one matcher on one condition."""

    correct: int = 0
    made: int = 0
    possible: int = 0
    stolen: int = 0
    seconds: float = 0.0
    scenes: int = 0
    confidences: list[tuple[float, bool]] = field(default_factory=list)

    def row(self) -> str:
        """Precision, recall, distractor matches and time as table cells."""
        p = self.correct / self.made if self.made else float('nan')
        r = self.correct / self.possible if self.possible else float('nan')
        return (f'{p:5.3f} ({self.correct}/{self.made}) | {r:5.3f} | {self.stolen} | '
                f'{self.seconds / max(self.scenes, 1):5.2f}')


def run_condition(names: Sequence[str], seeds: Sequence[int], *, clutter: str, hopping: bool,
                  distractors: int, n_frames: int = 200, boresight: bool = True,
                  plain: bool = False) -> dict[str, Tally]:
    """Run every matcher on the same scenes of one condition."""
    tallies = {n: Tally() for n in names}
    for seed in seeds:
        inputs, truth = scene_inputs(seed=seed, clutter=clutter, hopping=hopping,
                                     distractors=distractors, n_frames=n_frames,
                                     boresight=boresight, plain=plain)
        for name in names:
            t0 = time.perf_counter()
            result = get_matcher(name).match(inputs, MatchConfig())
            tally = tallies[name]
            tally.seconds += time.perf_counter() - t0
            tally.scenes += 1
            tally.possible += len(truth)
            for pair in result.pairs:
                epc = inputs.epcs[pair.tag_index]
                ok = truth.get(epc) == pair.track_index
                tally.correct += ok
                tally.made += 1
                tally.stolen += epc not in truth
                tally.confidences.append((pair.confidence, ok))
    return tallies


def reliability_table(confidences: Sequence[tuple[float, bool]], bins: int = 5) -> list[str]:
    """Markdown rows: confidence bin, pairs, mean stated confidence, observed correctness."""
    rows = ['| confidence | pairs | mean stated | observed correct |', '|---|---|---|---|']
    if not confidences:
        return rows
    conf = np.array([c for c, _ in confidences])
    ok = np.array([o for _, o in confidences], dtype=np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    for a, b in itertools.pairwise(edges):
        sel = (conf >= a) & ((conf < b) if b < 1.0 else (conf <= b))
        if sel.any():
            rows.append(f'| {a:.1f}-{b:.1f} | {int(sel.sum())} | {conf[sel].mean():.3f} | '
                        f'{ok[sel].mean():.3f} |')
        else:
            rows.append(f'| {a:.1f}-{b:.1f} | 0 | - | - |')
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Print the side-by-side tables and the reliability tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', type=int, default=8, help='scenes per condition')
    parser.add_argument('--first-seed', type=int, default=100)
    parser.add_argument('--matchers', default='paper,paper-unweighted,coherent')
    parser.add_argument('--clutter', default='free,touching,stacked')
    parser.add_argument('--hopping', default='1,0', help='1 hopping, 0 fixed channel')
    parser.add_argument('--distractors', default='0,1')
    parser.add_argument('--frames', type=int, default=200,
                        help='frames per recording at 15 fps (200: 13.3 s)')
    parser.add_argument('--no-boresight', action='store_true',
                        help="leave the antenna's boresight out of the inputs (the RSSI beam "
                             'model then assumes it aims at the tracks)')
    parser.add_argument('--plain', action='store_true',
                        help='plain scenes (cuboids and cylinders) instead of textured ones')
    args = parser.parse_args(argv)
    names = args.matchers.split(',')
    if args.frames < 30:
        parser.error(f'--frames must be at least 30 (2 s at 15 fps), got {args.frames}')
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    pooled: dict[str, list[tuple[float, bool]]] = {n: [] for n in names}
    print('| clutter | channels | distractors | matcher | precision | recall | distractor '
          'pairs | s/scene |')
    print('|---|---|---|---|---|---|---|---|')
    for clutter in args.clutter.split(','):
        for hop in (h == '1' for h in args.hopping.split(',')):
            for n_d in (int(d) for d in args.distractors.split(',')):
                tallies = run_condition(names, seeds, clutter=clutter, hopping=hop,
                                        distractors=n_d, n_frames=args.frames,
                                        boresight=not args.no_boresight, plain=args.plain)
                for name, tally in tallies.items():
                    pooled[name] += tally.confidences
                    print(f'| {clutter} | {"hopping" if hop else "fixed"} | {n_d} | {name} | '
                          f'{tally.row()} |', flush=True)
    for name in names:
        print(f'\nReliability of {name} (all conditions pooled)')
        print('\n'.join(reliability_table(pooled[name])))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
