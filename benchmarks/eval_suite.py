"""Quality suite: simulate scenes per clutter level, annotate, score like the paper.

Scenes: ``--per-level`` per clutter level (free, touching, stacked) from seeds the pipeline was
never tuned on (``--seed-base``), alternating hopping and fixed-channel readers, with a
distractor tag in every other scene and an untagged object in some. Each scene is segmented and
registered once, then matched with every ``--matchers`` entry (the w(t) ablation is
``paper-unweighted``), written in the output format and scored with ``rf-annotate evaluate``'s
code. Recordings are cached under ``ROOT/bags``; outputs go to ``ROOT/out/<matcher>/<scene>``.
Scenes have the simulator's textured look (printed packaging, bowls, mugs and bottles, a
furnished room, depth faults; their names end in ``-textured``) unless ``--plain`` asks for
the flat-coloured cuboids and cylinders the published numbers were measured on.

    .venv/bin/python benchmarks/eval_suite.py --root /tmp/suite --per-level 5 [--plain]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rf_annotate_core.registration import RegistrationConfig

LEVELS = ('free', 'touching', 'stacked')


def scene_specs(per_level: int, seed_base: int, frames: int, width: int, height: int,
                *, plain: bool = False) -> list[tuple[str, dict[str, Any]]]:
    """(name, SceneConfig keyword arguments) of every scene of the suite (``plain``: the
    plain look; textured scenes' names end in ``-textured``)."""
    specs = []
    for li, level in enumerate(LEVELS):
        for i in range(per_level):
            hopping = i % 2 == 0
            kw = {'clutter': level, 'seed': seed_base + 100 * li + i, 'n_frames': frames,
                  'width': width, 'height': height, 'hopping': hopping,
                  'n_objects': 3 + (i % 3), 'n_distractor_tags': i % 2,
                  'n_untagged': 1 if i % 3 == 2 else 0,
                  'appearance': 'plain' if plain else 'textured'}
            name = f'{level}-{i}-{"hop" if hopping else "fixed"}{"" if plain else "-textured"}'
            specs.append((name, kw))
    return specs


def simulate(bag: Path, kw: dict[str, Any]) -> None:
    """Write one recording unless it exists."""
    from rf_annotate_core.simulation import SceneConfig, write_recording

    if not bag.exists():
        write_recording(SceneConfig(**kw), bag, progress=False)


def annotate(bag: Path, out_root: Path, matchers: list[str],
             segmenter_options: dict[str, object] | None = None,
             segmenter: str | None = None,
             registration: RegistrationConfig | None = None) -> dict[str, float]:
    """Register once (``registration``: None for the defaults), match with every matcher,
    write one output per matcher."""
    from rf_annotate_core.annotate import AnnotateOptions, write_output
    from rf_annotate_core.bagio import Recording
    from rf_annotate_core.pipeline import PipelineConfig, SceneAnnotator

    t0 = time.perf_counter()
    from rf_annotate_core.registration import RegistrationConfig
    from rf_annotate_core.segmentation import DEFAULT_SEGMENTER

    annotator = SceneAnnotator(PipelineConfig(
        segmenter=segmenter or DEFAULT_SEGMENTER, segmenter_options=segmenter_options or {},
        registration=registration or RegistrationConfig()))
    with Recording(bag) as rec:
        annotator.add_reads(rec.static_scene().reads)
        for frame in rec.frames():
            annotator.add_frame(frame)
    options = AnnotateOptions(overlays=False, progress=False)
    for m in matchers:
        out = out_root / m / bag.name
        if out.exists():
            shutil.rmtree(out)
        write_output(out, bag, annotator, annotator.solve(m), options)
    return {'seconds': time.perf_counter() - t0, **annotator.timings}


def main(argv: list[str] | None = None) -> int:
    """Run the suite and print Table I and II per matcher."""
    from rf_annotate_core.commands.annotate import (
        add_registration_arguments,
        key_values,
        registration_config,
    )

    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--root', type=Path, required=True)
    p.add_argument('--per-level', type=int, default=5)
    p.add_argument('--seed-base', type=int, default=7000)
    p.add_argument('--frames', type=int, default=200)
    p.add_argument('--width', type=int, default=320)
    p.add_argument('--height', type=int, default=240)
    p.add_argument('--matchers', default='paper,paper-unweighted,coherent')
    p.add_argument('--jobs', type=int, default=2)
    p.add_argument('--plain', action='store_true',
                   help='plain scenes (flat-coloured cuboids and cylinders) instead of textured')
    p.add_argument('--segmenter', default=None, help='segmenter name (default: the default)')
    add_registration_arguments(p)
    p.add_argument('--segmenter-option', action='append', default=[], metavar='KEY=VALUE',
                   help='segmenter option, repeatable (e.g. max_rows=240)')
    args = p.parse_args(argv)
    from rf_annotate_core.errors import ConfigError

    try:
        seg_options = key_values(args.segmenter_option, '--segmenter-option')
    except ConfigError as err:
        p.error(str(err))
    from rf_annotate_core import evaluation as ev
    from rf_annotate_core.report import write_pixel_figure

    matchers = args.matchers.split(',')
    specs = scene_specs(args.per_level, args.seed_base, args.frames, args.width, args.height,
                        plain=args.plain)
    bags = [args.root / 'bags' / name for name, _ in specs]
    (args.root / 'bags').mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        list(pool.map(simulate, bags, [kw for _, kw in specs]))
        print(f'simulated {len(bags)} scenes in {time.perf_counter() - t0:.0f} s', flush=True)
        t1 = time.perf_counter()
        timings = list(pool.map(annotate, bags, [args.root / 'out'] * len(bags),
                                [matchers] * len(bags), [seg_options] * len(bags),
                                [args.segmenter] * len(bags),
                                [registration_config(args)] * len(bags)))
    print(f'annotated in {time.perf_counter() - t1:.0f} s '
          f'({sum(t["seconds"] for t in timings) / len(bags):.1f} s per scene)', flush=True)
    report: dict[str, Any] = {'scenes': [n for n, _ in specs], 'matchers': {}}
    for m in matchers:
        scenes = [ev.evaluate_scene(ev.load_output(args.root / 'out' / m / b.name),
                                    ev.find_ground_truth(b), bag=b) for b in bags]
        levels = ev.aggregate(scenes)
        print(f'\n=== matcher {m}')
        print(ev.format_scenes(scenes))
        print(ev.format_table_i(levels))
        print(ev.format_table_ii(levels))
        print(ev.format_table_iii(levels))
        report['matchers'][m] = ev.report_json(scenes, ev.EvaluationConfig())
        figure = write_pixel_figure(args.root / f'pixels-{m}.png', ev.pixel_rows(scenes),
                                    title=f'Where the pixels of the tagged objects went ({m})')
        print(f'figure: {figure}')
    (args.root / 'suite.json').write_text(json.dumps(report, indent=1) + '\n')
    print(f'\nscores written to {args.root / "suite.json"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
