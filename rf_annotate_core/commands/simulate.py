"""``rf-annotate simulate``: write a simulated tagged-scene recording with ground truth."""

from __future__ import annotations

import argparse
import signal
import threading
from types import FrameType

HELP = 'simulate a tagged tabletop scene and write a rosbag2 recording with ground truth'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the simulate command."""
    parser.add_argument('--out', required=True, help='bag directory to create (must not exist)')
    parser.add_argument('--clutter', default='free', help='free, touching or stacked')
    parser.add_argument('--seed', type=int, default=0, help='seed of every random choice')
    parser.add_argument('--objects', type=int, default=4, help='tagged objects')
    parser.add_argument('--untagged', type=int, default=0, help='objects without a tag')
    parser.add_argument('--distractors', type=int, default=0,
                        help='tags on no visible object (under the table, beside the path)')
    parser.add_argument('--frames', type=int, default=200, help='colour frames')
    parser.add_argument('--fps', type=float, default=15.0, help='camera rate (Hz)')
    parser.add_argument('--width', type=int, default=640, help='image width (px)')
    parser.add_argument('--height', type=int, default=480, help='image height (px)')
    parser.add_argument('--fixed-channel', action='store_true',
                        help='no frequency hopping: the reader stays on 915.25 MHz')
    parser.add_argument('--plain', action='store_true',
                        help='plain look: flat-coloured cuboids and cylinders on a plain table, '
                             'exactly as the first simulator drew them (default: printed '
                             'packaging, bowls, mugs and bottles, a furnished room, depth '
                             'faults on dark and glossy surfaces)')
    parser.add_argument('--storage', default='mcap', help='mcap (zstd chunks) or sqlite3')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def _terminate(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


def run(args: argparse.Namespace) -> int:
    """Simulate and write the recording; print a one-line summary.

    SIGTERM ends the command like Ctrl-C does: the partial bag directory is removed.
    """
    from rf_annotate_core.simulation import SceneConfig, write_recording

    config = SceneConfig(clutter=args.clutter, n_objects=args.objects, n_untagged=args.untagged,
                         n_distractor_tags=args.distractors, n_frames=args.frames, fps=args.fps,
                         width=args.width, height=args.height, hopping=not args.fixed_channel,
                         seed=args.seed, appearance='plain' if args.plain else 'textured')
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        summary = write_recording(config, args.out, storage=args.storage,
                                  progress=not args.no_progress)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    print(summary.line())
    return 0
