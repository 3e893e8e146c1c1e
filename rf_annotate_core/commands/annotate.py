"""``rf-annotate annotate BAG... --out DIR | --out-root DIR``: recordings to labelled masks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rf_annotate_core.errors import ConfigError, RFAnnotateError

HELP = 'annotate recordings: EPC-labelled masks (COCO), overlays and assignments'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the command."""
    parser.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 recording(s)')
    dest = parser.add_mutually_exclusive_group(required=True)
    dest.add_argument('--out', type=Path, help='output directory (one bag)')
    dest.add_argument('--out-root', type=Path,
                      help='one output directory per bag under this folder (many bags)')
    parser.add_argument('--jobs', type=int, default=1, help='bags annotated at once (processes)')
    parser.add_argument('--labels', type=Path, help='label map: JSON/YAML {EPC or prefix: class}')
    parser.add_argument('--segmenter', default=None,
                        help='segmenter name (default: the pipeline default; classical, onnx)')
    parser.add_argument('--model', type=Path, help='ONNX model for --segmenter onnx')
    parser.add_argument('--segmenter-option', action='append', default=[], metavar='KEY=VALUE',
                        help='segmenter option, repeatable (e.g. providers=cuda, output=labels)')
    parser.add_argument('--matcher', default='coherent',
                        help='matcher name: coherent (default), paper, paper-unweighted, robust')
    parser.add_argument('--matcher-option', action='append', default=[], metavar='KEY=VALUE',
                        help='config option of the matcher, repeatable (e.g. temperature=2, '
                             'facing.weight=0 for coherent)')
    parser.add_argument('--antenna-boresight', type=float, nargs=3, default=(1.0, 0.0, 0.0),
                        metavar=('X', 'Y', 'Z'),
                        help="the antenna's boresight in its own frame (default +x, REP 103; "
                             '0 0 0: unknown, taken to aim at the scene)')
    parser.add_argument('--min-confidence', type=float, default=0.0, metavar='C',
                        help='leave tags and tracks unmatched where the assignment confidence is '
                             'below C (0-1; default 0 keeps every assignment)')
    parser.add_argument('--no-overlays', action='store_true', help='skip the overlay pictures')
    parser.add_argument('--overlay-stride', type=int, default=5, help='overlay every n-th frame')
    parser.add_argument('--no-report', action='store_true', help='skip report.png')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.add_argument('--strict', action='store_true',
                        help='refuse a recording that was not closed (no metadata.yaml, an mcap '
                             'file cut short) instead of reading it up to its last complete '
                             'chunk')
    add_topic_arguments(parser)


def add_topic_arguments(parser: argparse.ArgumentParser) -> None:
    """The input topic options (``--color-topic`` ... ``--tracker-frame``) and
    ``--sync-tolerance-ms``; :func:`topic_config` reads them back."""
    topics = parser.add_argument_group('topics (input contract)')
    for name in ('color', 'depth', 'camera_info', 'pose', 'tf_static', 'tag_reads'):
        topics.add_argument(f'--{name.replace("_", "-")}-topic', dest=f'topic_{name}')
    topics.add_argument('--tracker-frame', help='frame of a PoseStamped pose topic')
    parser.add_argument('--sync-tolerance-ms', type=float, default=20.0,
                        help='largest colour/depth/camera_info stamp difference (ms)')


def topic_config(args: argparse.Namespace) -> Any:
    """The :class:`~rf_annotate_core.bagio.TopicConfig` of :func:`add_topic_arguments`'s
    options (defaults where not given)."""
    from rf_annotate_core.bagio import TopicConfig

    return TopicConfig(**{k[len('topic_'):]: v for k, v in vars(args).items()
                          if k.startswith('topic_') and v},
                       **({'tracker_frame': args.tracker_frame} if args.tracker_frame else {}))


def _config(args: argparse.Namespace) -> Any:
    from rf_annotate_core.matching import MatchConfig
    from rf_annotate_core.pipeline import PipelineConfig

    options = key_values(args.segmenter_option, '--segmenter-option')
    if args.model is not None:
        options['model'] = str(args.model)
    from rf_annotate_core.segmentation import DEFAULT_SEGMENTER

    return PipelineConfig(segmenter=args.segmenter or DEFAULT_SEGMENTER,
                          segmenter_options=options,
                          matcher=args.matcher,
                          matcher_options=key_values(args.matcher_option, '--matcher-option'),
                          antenna_boresight=tuple(args.antenna_boresight),
                          match=MatchConfig(min_confidence=args.min_confidence))


def key_values(items: list[str], flag: str) -> dict[str, Any]:
    """``KEY=VALUE`` arguments of a repeatable ``flag`` as a dict; each value is JSON when it
    parses (numbers, true/false), else the text.

    Raises:
        ConfigError: An item without ``=`` or without a key.
    """
    import json

    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition('=')
        if not sep or not key:
            msg = f'{flag} {item!r}: expected KEY=VALUE'
            raise ConfigError(msg)
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text
    return out


def _options(args: argparse.Namespace) -> Any:
    from rf_annotate_core.annotate import AnnotateOptions
    from rf_annotate_core.bagio import SyncConfig
    from rf_annotate_core.output import LabelMap

    topics = topic_config(args)
    if args.sync_tolerance_ms < 0 or args.overlay_stride < 1:
        msg = '--sync-tolerance-ms must be >= 0 and --overlay-stride >= 1'
        raise ConfigError(msg)
    return AnnotateOptions(
        topics=topics, sync=SyncConfig(tolerance_ns=int(args.sync_tolerance_ms * 1e6)),
        label_map=LabelMap.load(args.labels) if args.labels else None,
        overlays=not args.no_overlays, overlay_stride=args.overlay_stride,
        report=not args.no_report, progress=not args.no_progress and args.jobs == 1,
        strict=args.strict)


def _one(bag: str, out: Path, config: Any, options: Any) -> tuple[bool, list[str]]:
    from rf_annotate_core.annotate import annotate_bag

    try:
        return True, annotate_bag(bag, out, config, options).lines()
    except RFAnnotateError as err:
        return False, [f'ERROR: {err}']


def run(args: argparse.Namespace) -> int:
    """Annotate each bag; with several, report a failing bag and finish the others."""
    from rf_annotate_core.output import check_output_dir

    config, options = _config(args), _options(args)
    if args.out is not None:
        if len(args.bags) != 1:
            msg = f'--out takes one bag, got {len(args.bags)}; use --out-root DIR for many'
            raise ConfigError(msg)
        from rf_annotate_core.annotate import annotate_bag

        for line in annotate_bag(args.bags[0], args.out, config, options).lines():
            print(line)
        return 0
    outs = [args.out_root / Path(b.rstrip('/')).name for b in args.bags]
    if len(set(outs)) != len(outs):
        msg = 'two bags share a name; annotate them into different --out-root folders'
        raise ConfigError(msg)
    for o in outs:
        check_output_dir(o)
    return _run_many(args.bags, outs, config, options, max(1, args.jobs), not args.no_progress)


def _run_many(bags: list[str], outs: list[Path], config: Any, options: Any, jobs: int,
              progress: bool) -> int:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    failed = 0
    bar = tqdm(total=len(bags), desc='bags', unit='bag', disable=not progress)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(_one, b, o, config, options): b for b, o in zip(bags, outs)}
        for fut in as_completed(futures):
            try:
                ok, lines = fut.result()
            except Exception as err:  # a crash in one bag must not stop the others
                ok, lines = False, [f'ERROR: {futures[fut]}: {type(err).__name__}: {err}']
            failed += not ok
            bar.write('\n'.join(lines), file=sys.stdout if ok else sys.stderr)
            bar.update(1)
    bar.close()
    print(f'{len(bags) - failed}/{len(bags)} bags annotated into {outs[0].parent}')
    return 0 if failed == 0 else 2
