"""``rf-annotate batch RECORDINGS... --out-root DIR``: many recordings, locally or on Ray."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from rf_annotate_core.commands.annotate import add_pipeline_arguments, pipeline_settings
from rf_annotate_core.errors import ConfigError

HELP = ('annotate many recordings (paths, globs, list files) on local processes or a Ray '
        'cluster; resumable, with batch.json')


def cores() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rf-annotate batch``."""
    parser.add_argument('recordings', nargs='+', metavar='RECORDING',
                        help='rosbag2 recordings: paths, glob patterns (quoted), or list files '
                             '(@FILE, or a .txt / .list file: one path per line)')
    parser.add_argument('--out-root', type=Path, required=True,
                        help='one output directory per recording under this folder, and '
                             'batch.json')
    parser.add_argument('--engine', choices=('local', 'ray'), default='local',
                        help='local: worker processes on this machine (default); ray: one Ray '
                             'task per recording')
    parser.add_argument('--address', default=None,
                        help='Ray cluster to join (auto: the running one; HOST:PORT); default: '
                             'start a local one for this batch')
    parser.add_argument('--jobs', type=int, default=None,
                        help='recordings at once: local worker processes, or tasks of a Ray '
                             'cluster started for the batch (it gets JOBS x --cpus-per-task '
                             'cores); default: the cores available')
    parser.add_argument('--retries', type=int, default=2,
                        help='further attempts for a recording whose task crashed or whose '
                             'worker died (default 2; an unreadable recording is not retried)')
    parser.add_argument('--timeout', type=float, default=0.0, metavar='S',
                        help='stop an attempt that runs longer than S seconds (a stalled file '
                             'system, a hung worker) and retry it (default 0: no limit)')
    parser.add_argument('--force', action='store_true',
                        help='redo recordings whose output is complete (default: skip them)')
    parser.add_argument('--no-scores', action='store_true',
                        help='do not score recordings that carry ground truth')
    res = parser.add_argument_group('Ray task resources')
    res.add_argument('--cpus-per-task', type=float, default=1.0, metavar='N')
    res.add_argument('--memory-per-task', type=float, default=1.0, metavar='GIB',
                     help='memory a task declares (GiB; a scheduling figure, not a limit; '
                          'default 1; batch.json reports each peak_rss_mb)')
    res.add_argument('--gpus-per-task', type=float, default=None, metavar='N',
                     help='default: 1 for --segmenter onnx with a CUDA provider, else 0')
    add_pipeline_arguments(parser)


def _stop_on_sigterm() -> None:
    """SIGTERM (a cluster scheduler, ``kill``, systemd) ends the batch as Ctrl-C does: workers
    stopped, their half-written outputs removed, ``batch.json`` saying what is pending."""
    import signal

    def stop(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, stop)


def _gpus(args: argparse.Namespace, config: Any) -> float:
    if args.gpus_per_task is not None:
        return float(args.gpus_per_task)
    providers = str(config.segmenter_options.get('providers', '')).lower()
    return 1.0 if config.segmenter == 'onnx' and 'cuda' in providers else 0.0


def _engine(args: argparse.Namespace, spec: Any, config: Any) -> Any:
    from rf_annotate_core.batch import LocalEngine, RayEngine, TaskResources

    if args.jobs is not None and args.jobs < 1:
        msg = f'--jobs must be >= 1 (got {args.jobs})'
        raise ConfigError(msg)
    if args.engine == 'local':
        if args.address:
            msg = '--address is for --engine ray'
            raise ConfigError(msg)
        return LocalEngine(spec, jobs=args.jobs or cores())
    resources = TaskResources(cpus=args.cpus_per_task,
                              memory_bytes=int(args.memory_per_task * (1 << 30)),
                              gpus=_gpus(args, config))
    local_cpus = None
    if not args.address:
        local_cpus = max(1, round((args.jobs or cores()) * args.cpus_per_task))
    elif args.jobs is not None:
        msg = '--jobs sizes a local Ray cluster; a running one (--address) has its own size'
        raise ConfigError(msg)
    return RayEngine(spec, resources, address=args.address, local_cpus=local_cpus)


def run(args: argparse.Namespace) -> int:
    """Plan the batch, run it, print the table; exit status 2 when a recording failed."""
    from rf_annotate_core.batch import (
        JOURNAL,
        TaskSpec,
        expand_recordings,
        format_table,
        plan_batch,
        run_batch,
    )
    from rf_annotate_core.segmentation import make_segmenter

    items = plan_batch(expand_recordings(args.recordings), args.out_root)
    config, options = pipeline_settings(args, progress=False)
    make_segmenter(config.segmenter, **dict(config.segmenter_options))  # refuse before work
    spec = TaskSpec(config, options, force=args.force, score=not args.no_scores)
    engine = _engine(args, spec, config)
    journal = args.out_root / JOURNAL
    _stop_on_sigterm()
    if hasattr(engine, 'describe'):
        print(engine.describe(), file=sys.stderr)
    report = run_batch(items, engine, retries=args.retries, force=args.force,
                       progress=not args.no_progress, journal=journal,
                       timeout_s=args.timeout)
    print(format_table(report))
    print(f'per recording: {journal}')
    return 0 if report.ok else 2
