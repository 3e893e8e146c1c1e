"""``rf-annotate play BAG``: publish a recording's messages with their recorded timing.

Messages go out as recorded (serialized CDR, nothing is decoded) through rclpy, in bag-time
order, at ``--rate`` times the recorded speed. /tf_static, and any topic recorded as
transient local, is published transient local with room for every one of its messages, so
nodes that start later still get the static transforms. rclpy is imported inside
:func:`run` only: the core package never needs ROS.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rf_annotate_core.errors import BagError, ConfigError

HELP = 'publish a recording over ROS 2 with its recorded timing (like ros2 bag play)'

LATCHED_TOPICS = ('/tf_static',)
MATCH_SETTLE_S = 0.5
"""Wait after the subscribers matched, so that their side has matched this writer too (s)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the command."""
    parser.add_argument('bag', type=Path, metavar='BAG', help='rosbag2 recording')
    parser.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1)')
    parser.add_argument('--loop', action='store_true', help='start again at the end')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC',
                        help='publish only these topics (default: every topic)')
    parser.add_argument('--exclude', nargs='+', metavar='TOPIC', default=[],
                        help='do not publish these topics')
    parser.add_argument('--start-paused', action='store_true',
                        help='wait for Enter before the first message')
    parser.add_argument('--wait-for-subscribers', action='store_true',
                        help='before starting, wait until every volatile topic has a subscriber')
    parser.add_argument('--wait-timeout', type=float, default=10.0, metavar='S',
                        help='longest wait for subscribers (s, default 10)')
    parser.add_argument('--delay', type=float, default=0.0, metavar='S',
                        help='wait this long after setting up, before the first message (s)')
    parser.add_argument('--linger', type=float, default=0.0, metavar='S',
                        help='stay up this long after the end (latched topics stay available)')
    parser.add_argument('--queue-depth', type=int, default=100,
                        help='publisher queue of the volatile topics (reliable, default 100)')
    parser.add_argument('--quiet', action='store_true', help='no progress lines')


@dataclass(frozen=True)
class PlayOptions:
    """Checked options of one playback."""

    rate: float
    loop: bool
    topics: tuple[str, ...] | None
    exclude: tuple[str, ...]
    queue_depth: int

    def __post_init__(self) -> None:
        if not self.rate > 0:
            msg = f'--rate must be > 0, got {self.rate}'
            raise ConfigError(msg)
        if self.queue_depth < 1:
            msg = f'--queue-depth must be >= 1, got {self.queue_depth}'
            raise ConfigError(msg)


def select_connections(connections: list[Any], options: PlayOptions) -> list[Any]:
    """The bag connections to publish, per ``--topics`` and ``--exclude``.

    Raises:
        BagError: A topic asked for is not in the bag, or nothing is left to publish.
    """
    present = sorted({c.topic for c in connections})
    if options.topics is not None:
        missing = [t for t in options.topics if t not in present]
        if missing:
            msg = f'topic(s) {", ".join(missing)} not in the bag (topics: {", ".join(present)})'
            raise BagError(msg)
    chosen = [c for c in connections
              if (options.topics is None or c.topic in options.topics)
              and c.topic not in options.exclude]
    if not chosen:
        msg = f'nothing to publish: every topic was excluded (topics: {", ".join(present)})'
        raise BagError(msg)
    return chosen


def is_latched(conn: Any) -> bool:
    """Whether a connection is published transient local (/tf_static or recorded so)."""
    if conn.topic in LATCHED_TOPICS:
        return True
    profiles = getattr(getattr(conn, 'ext', None), 'offered_qos_profiles', None) or []
    return any(getattr(getattr(q, 'durability', None), 'name', '') == 'TRANSIENT_LOCAL'
               for q in profiles)


class _Progress:
    """Prints ``play: 12.3/20.0 s, 615 messages`` about once a second."""

    def __init__(self, duration_s: float, quiet: bool) -> None:
        self.duration_s = duration_s
        self.quiet = quiet
        self.last = 0.0

    def update(self, elapsed_s: float, sent: int, force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not force and now - self.last < 1.0):
            return
        self.last = now
        print(f'play: {elapsed_s:6.1f}/{self.duration_s:.1f} s, {sent} messages', flush=True)


def _publishers(node: Any, conns: list[Any], depth: int) -> dict[int, Any]:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from rf_annotate_core.conversions import rclpy_factory

    factory = rclpy_factory()
    pubs: dict[str, Any] = {}
    by_conn: dict[int, Any] = {}
    for conn in conns:
        if conn.topic not in pubs:
            try:
                cls = factory(conn.msgtype)
            except (ImportError, AttributeError):
                print(f'play: skipping {conn.topic}: message type {conn.msgtype} is not '
                      'installed', file=sys.stderr)
                continue
            latched = is_latched(conn)
            count = sum(c.msgcount for c in conns if c.topic == conn.topic)
            profile = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=max(1, count) if latched else depth,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                else DurabilityPolicy.VOLATILE)
            pubs[conn.topic] = node.create_publisher(cls, conn.topic, profile)
        by_conn[conn.id] = pubs[conn.topic]
    if not by_conn:
        msg = 'no topic of the bag has an installed message type; nothing to publish'
        raise BagError(msg)
    return by_conn


def _wait_for_subscribers(pubs: list[Any], timeout_s: float) -> None:
    volatile = [p for p in pubs if p.qos_profile.durability.name != 'TRANSIENT_LOCAL']
    deadline = time.monotonic() + timeout_s
    while any(p.get_subscription_count() == 0 for p in volatile):
        if time.monotonic() > deadline:
            lonely = sorted(p.topic_name for p in volatile if p.get_subscription_count() == 0)
            print(f'play: no subscriber on {", ".join(lonely)} after {timeout_s} s; '
                  'playing anyway', file=sys.stderr)
            return
        time.sleep(0.02)
    time.sleep(MATCH_SETTLE_S)


def _play_once(reader: Any, conns: list[Any], pubs: dict[int, Any], options: PlayOptions,
               progress: _Progress) -> int:
    start = time.monotonic()
    messages = reader.messages(connections=conns)
    sent = 0
    first: int | None = None
    for conn, t_ns, raw in messages:
        first = t_ns if first is None else first
        pub = pubs.get(conn.id)
        delay = start + (t_ns - first) * 1e-9 / options.rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if pub is None:
            continue
        pub.publish(bytes(raw))
        sent += 1
        progress.update((t_ns - first) * 1e-9, sent)
    return sent


def _settle(pubs: list[Any], linger_s: float) -> None:
    from rclpy.duration import Duration

    for pub in pubs:
        pub.wait_for_all_acked(Duration(seconds=5))
    if linger_s > 0:
        time.sleep(linger_s)


def run(args: argparse.Namespace) -> int:
    """Publish the bag; returns 0 when every message was sent."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rosbags.highlevel import AnyReader

    from rf_annotate_core.typestore import typestore

    options = PlayOptions(rate=args.rate, loop=args.loop,
                          topics=tuple(args.topics) if args.topics else None,
                          exclude=tuple(args.exclude), queue_depth=args.queue_depth)
    if not args.bag.exists():
        msg = f'{args.bag}: no such recording'
        raise BagError(msg)
    try:
        reader = AnyReader([args.bag], default_typestore=typestore())
        reader.open()
    except Exception as err:
        msg = f'{args.bag}: not a readable rosbag2 recording ({type(err).__name__}: {err})'
        raise BagError(msg) from None
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        conns = select_connections(list(reader.connections), options)
        node = rclpy.create_node('rf_annotate_play', context=context)
        pubs = _publishers(node, conns, options.queue_depth)
        unique = list({id(p): p for p in pubs.values()}.values())
        if args.wait_for_subscribers:
            _wait_for_subscribers(unique, args.wait_timeout)
        if args.start_paused:
            input('play: paused, press Enter to start ')
        time.sleep(max(0.0, args.delay))
        progress = _Progress((reader.end_time - reader.start_time) * 1e-9, args.quiet)
        total = 0
        while True:
            total += _play_once(reader, conns, pubs, options, progress)
            if not options.loop:
                break
        progress.update(progress.duration_s, total, force=True)
        _settle(unique, args.linger)
        print(f'play: published {total} messages on {len(unique)} topics of {args.bag}')
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()
        reader.close()
