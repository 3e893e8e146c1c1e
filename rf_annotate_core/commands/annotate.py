"""``rf-annotate annotate BAG... --out DIR | --out-root DIR``: recordings to labelled masks."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rf_annotate_core.errors import ConfigError

HELP = 'annotate recordings: EPC-labelled masks (COCO), overlays and assignments'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the command."""
    parser.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 recording(s)')
    dest = parser.add_mutually_exclusive_group(required=True)
    dest.add_argument('--out', type=Path, help='output directory (one bag)')
    dest.add_argument('--out-root', type=Path,
                      help='one output directory per bag under this folder (many bags)')
    parser.add_argument('--jobs', type=int, default=1, help='bags annotated at once (processes)')
    add_pipeline_arguments(parser)


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of one recording's annotation (segmenter, matcher, outputs, topics), shared
    by ``annotate`` and ``batch``; :func:`pipeline_settings` reads them back."""
    parser.add_argument('--labels', type=Path, help='label map: JSON/YAML {EPC or prefix: class}')
    parser.add_argument('--threads', type=int, default=None, metavar='N',
                        help='cores for one recording: with 2 or more, segmentation and the '
                             'other per-frame work run in N worker processes ahead of the '
                             'registration (same outputs); default: the cores available for '
                             'one recording (--out), 1 per recording for several or with '
                             '--segmenter onnx')
    parser.add_argument('--segmenter', default=None,
                        help='segmenter name (default: the pipeline default; classical, surface, '
                             'onnx)')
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
    add_registration_arguments(parser)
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


def add_registration_arguments(parser: argparse.ArgumentParser) -> None:
    """The registration's options (``--join-pieces``, ``--exclusive-clouds``,
    ``--one-instance-while-young``), shared by ``annotate``, ``batch`` and the benchmarks;
    :func:`registration_config` reads them back."""
    parser.add_argument('--join-pieces', action=argparse.BooleanOptionalAction, default=True,
                        help='after the first matching, merge tracks that meet on one smooth '
                             'convex surface in 30 %% or more of the views where both are seen '
                             '(pieces of a printed object), never two that each carry a tag '
                             '(default: on; see docs/segmentation.md)')
    parser.add_argument('--exclusive-clouds', action=argparse.BooleanOptionalAction,
                        default=False,
                        help="a track's cloud takes in only the points of its segments that lie "
                             'on no other established track: where the segmenter joined two '
                             'objects in a frame, the other one does not become part of it '
                             '(default: off; see docs/segmentation.md, Tracks that keep to '
                             'their object)')
    parser.add_argument('--one-instance-while-young', action=argparse.BooleanOptionalAction,
                        default=True,
                        help='a track seen in fewer than 3 frames takes one segment a frame; '
                             'another segment lying on it starts a track of its own (two '
                             'objects joined in the first frames, parted after; default: on; '
                             'see docs/segmentation.md)')


def registration_config(args: argparse.Namespace) -> Any:
    """The :class:`~rf_annotate_core.registration.RegistrationConfig` of
    :func:`add_registration_arguments`'s options."""
    from rf_annotate_core.registration import RegistrationConfig

    return RegistrationConfig(join_pieces=args.join_pieces,
                              exclusive_clouds=args.exclusive_clouds,
                              one_instance_while_young=args.one_instance_while_young)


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
                          registration=registration_config(args),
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


def _options(args: argparse.Namespace, progress: bool, threads: int) -> Any:
    from rf_annotate_core.annotate import AnnotateOptions
    from rf_annotate_core.bagio import SyncConfig
    from rf_annotate_core.output import LabelMap
    from rf_annotate_core.parallel import check_threads

    topics = topic_config(args)
    if args.sync_tolerance_ms < 0 or args.overlay_stride < 1:
        msg = '--sync-tolerance-ms must be >= 0 and --overlay-stride >= 1'
        raise ConfigError(msg)
    return AnnotateOptions(
        topics=topics, sync=SyncConfig(tolerance_ns=int(args.sync_tolerance_ms * 1e6)),
        label_map=LabelMap.load(args.labels) if args.labels else None,
        overlays=not args.no_overlays, overlay_stride=args.overlay_stride,
        report=not args.no_report, progress=progress, strict=args.strict,
        threads=check_threads(threads if args.threads is None else args.threads))


def pipeline_settings(args: argparse.Namespace, *, progress: bool,
                      threads: int = 1) -> tuple[Any, Any]:
    """The :class:`~rf_annotate_core.pipeline.PipelineConfig` and
    :class:`~rf_annotate_core.annotate.AnnotateOptions` of :func:`add_pipeline_arguments`'s
    options; ``progress`` says whether one recording shows its own progress bar, ``threads``
    is the default of ``--threads``."""
    return _config(args), _options(args, progress, threads)


def run(args: argparse.Namespace) -> int:
    """Annotate each bag; with several, report a failing bag and finish the others."""
    from rf_annotate_core.parallel import available_cores

    one = args.out is not None
    # an ONNX segmenter runs its own threads (or a GPU) in one session: one process by default
    cores = available_cores() if one and args.segmenter != 'onnx' else 1
    config, options = pipeline_settings(args, progress=one and not args.no_progress,
                                        threads=cores)
    if one:
        if len(args.bags) != 1:
            msg = f'--out takes one bag, got {len(args.bags)}; use --out-root DIR for many'
            raise ConfigError(msg)
        from rf_annotate_core.annotate import annotate_bag

        for line in annotate_bag(args.bags[0], args.out, config, options).lines():
            print(line)
        return 0
    return _run_many(args, config, options)


def _run_many(args: argparse.Namespace, config: Any, options: Any) -> int:
    """Several bags into ``--out-root`` on ``--jobs`` worker processes (the batch scheduler's
    local engine, without retries; outputs must not exist yet: ``rf-annotate batch`` skips
    or redoes them)."""
    from rf_annotate_core.batch import LocalEngine, TaskSpec, plan_batch, run_batch
    from rf_annotate_core.batch.task import DONE
    from rf_annotate_core.output import check_output_dir

    items = plan_batch(args.bags, args.out_root)
    for item in items:
        check_output_dir(item.out)
    engine = LocalEngine(TaskSpec(config, options, score=False), jobs=max(1, args.jobs))
    report = run_batch(items, engine, retries=0, progress=not args.no_progress)
    for item in items:
        for line in report.outcomes[item].lines:
            print(line)
    done = report.count(DONE)
    print(f'{done}/{len(items)} bags annotated into {args.out_root}')
    return 0 if done == len(items) else 2
