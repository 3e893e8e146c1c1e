"""``rf-annotate evaluate OUTPUT_DIR...``: score annotation outputs against ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rf_annotate_core.errors import ConfigError, OutputError

HELP = ("score annotation outputs against the simulator's ground truth "
        "(the paper's Tables I and II, and where the objects' pixels went)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rf-annotate evaluate``."""
    parser.add_argument('outputs', nargs='+', type=Path, metavar='OUTPUT_DIR',
                        help='directories written by `rf-annotate annotate`')
    parser.add_argument('--bag', action='append', type=Path, default=None, metavar='BAG',
                        help='recording of each OUTPUT_DIR, in the same order (repeat it once '
                             'per output); default: the "bag" recorded in assignments.json')
    parser.add_argument('--ground-truth-root', type=Path, default=None, metavar='DIR',
                        help='look for DIR/<bag name>/ground_truth first (for bags that moved)')
    parser.add_argument('--json', type=Path, default=None, metavar='FILE',
                        help='write every score (per scene, per object, per level) as JSON')
    parser.add_argument('--min-gt-pixels', type=int, default=100, metavar='N',
                        help='an object counts as visible in a frame from N mask pixels on')
    parser.add_argument('--boundary-tolerance', type=float, default=None, metavar='PX',
                        help='boundary match distance (px); default 0.008 of the diagonal')
    parser.add_argument('--per-scene', action='store_true', help='also print one line per scene')
    parser.add_argument('--figure', type=Path, default=None, metavar='PNG',
                        help="draw Table III (where the tagged objects' pixels went) as bars, "
                             'one per scene and one per level')


def _bags(args: argparse.Namespace, recorded: list[Path | None]) -> list[Path]:
    if args.bag:
        if len(args.bag) != len(args.outputs):
            msg = (f'--bag was given {len(args.bag)} times for {len(args.outputs)} outputs; '
                   'give one --bag per OUTPUT_DIR, in the same order, or none')
            raise ConfigError(msg)
        return list(args.bag)
    bags = []
    for out, bag in zip(args.outputs, recorded, strict=True):
        if bag is None:
            msg = f'{out}/assignments.json records no "bag"; pass --bag BAG for it'
            raise ConfigError(msg)
        bags.append(bag)
    return bags


def run(args: argparse.Namespace) -> int:
    """Score each output, print Tables I and II beside the paper's numbers, and Table III."""
    from rf_annotate_core import evaluation as ev

    config = ev.EvaluationConfig(min_gt_pixels=args.min_gt_pixels,
                                 boundary_tolerance_px=args.boundary_tolerance)
    outputs = [ev.load_output(p) for p in args.outputs]
    bags = _bags(args, [o.bag for o in outputs])
    scenes = []
    for out, bag in zip(outputs, bags, strict=True):
        truth = ev.find_ground_truth(bag, args.ground_truth_root)
        scenes.append(ev.evaluate_scene(out, truth, bag=bag, config=config))
    levels = ev.aggregate(scenes)
    if args.per_scene:
        print(ev.format_scenes(scenes))
        print()
    print(ev.format_table_i(levels))
    print(ev.format_table_ii(levels))
    print(ev.format_table_iii(levels))
    if args.figure is not None:
        from rf_annotate_core.report import write_pixel_figure

        print(f'figure written to {write_pixel_figure(args.figure, ev.pixel_rows(scenes))}')
    if args.json is not None:
        try:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(ev.report_json(scenes, config), indent=1) + '\n',
                                 encoding='utf-8')
        except OSError as err:
            msg = f'--json {args.json}: cannot be written ({err.strerror})'
            raise OutputError(msg) from err
        print(f'scores written to {args.json}')
    return 0
