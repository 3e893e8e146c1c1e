"""Latency of the ROS node graph: a colour frame's publication -> its labelled mask.

Simulates a 640x480 recording with ``rf-annotate simulate`` (kept in build/bench/; sqlite3
storage by default: the player then costs about what a camera driver does), then for
each rate plays it with ``rf-annotate play`` into the four installed nodes (rfid_reader
replays the tag reads) and measures, per colour frame, the time from its publication to the
arrival of the labelled mask with the same stamp. Publication time is when a probe on the
same host receives the colour image over shared memory (well under a millisecond later). The
probe takes both topics as serialized bytes and reads only their stamps, so that measuring
costs the two cores almost nothing.
Prints the median, 95th percentile and largest latency, the colour frames that got no mask
(dropped), and the time the colour frames took to arrive (the playback's span).

    .venv/bin/python benchmarks/bench_ros_latency.py [--frames 60] [--rates 1 2]

Every process runs in a private network namespace with only loopback (the script re-runs
itself inside ``unshare -n`` when needed).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / 'test'))

import numpy as np  # noqa: E402
import ros_harness as rh  # noqa: E402

from rf_annotate_core.commands.annotate import key_values  # noqa: E402
from rf_annotate_core.errors import ConfigError  # noqa: E402

COLOR = '/camera/camera/color/image_raw'
MASK = '/rf_annotate/labelled_mask'


def simulate(frames: int, width: int, height: int, storage: str = 'mcap') -> Path:
    """A cached simulated recording of ``frames`` colour frames at ``width`` x ``height``.

    ``storage`` is the rosbag2 storage: ``mcap`` (zstd chunks) or ``sqlite3`` (uncompressed).
    """
    suffix = '' if storage == 'mcap' else f'_{storage}'
    bag = REPO / 'build' / 'bench' / f'touching_{width}x{height}_{frames}{suffix}'
    if not (bag / 'metadata.yaml').exists():
        bag.parent.mkdir(parents=True, exist_ok=True)
        print(f'simulating {bag.name} ...', flush=True)
        subprocess.run([str(rh.VENV / 'bin' / 'rf-annotate'), 'simulate', '--out', str(bag),
                        '--clutter', 'touching', '--seed', '2', '--frames', str(frames),
                        '--width', str(width), '--height', str(height), '--storage', storage,
                        '--no-progress'],
                       check=True)
    return bag


def run_rate(bag: Path, rate: float, tmp: Path, max_rows: int = 0,
             matcher_params: dict[str, object] | None = None,
             registrar_params: dict[str, object] | None = None,
             stages: bool = False) -> dict[str, float]:
    """Play ``bag`` at ``rate`` through the graph; latency figures (s) and drop counts.

    ``max_rows`` > 0 has the registrar segment frames taller than that at a fraction of their
    resolution (``ClassicalConfig.max_rows``); ``matcher_params`` and ``registrar_params``
    are given to the matcher and to the registrar. ``stages`` also times the arrival of each
    frame's synchronised frame and instances (``*_stage_s``: medians from the colour frame).
    """
    from rf_annotate_core import conversions as cv
    from rf_annotate_ros import qos

    with rh.graph(tmp / f'rate{rate:g}', f'bench{rate:g}', print_logs=False) as g:
        from sensor_msgs.msg import Image

        colours = g.collect_stamps(Image, COLOR, qos.sensor())
        masks = g.collect_stamps(Image, MASK, qos.output())
        factory = cv.rclpy_factory()
        probes = ({name: g.collect_stamps(factory(kind), topic, qos.internal(300))
                   for name, kind, topic in STAGES} if stages else {})
        g.start_node('matcher', {'finalize_after_idle_s': 0.0, **(matcher_params or {})})
        segmenter = {'pipeline.segmenter_options': json.dumps({'max_rows': max_rows})}
        g.start_node('instance_registrar',
                     {**(segmenter if max_rows else {}), **(registrar_params or {})})
        g.start_node('camera_pose_bridge')
        g.start_node('rfid_reader', {'source': 'replay', 'bag': str(bag), 'rate': rate,
                                     'wait_for_subscribers': 2})
        g.wait_for_publishers(MASK)
        play = g.start_command('play', [str(rh.VENV / 'bin' / 'rf-annotate'), 'play', str(bag),
                                        '--rate', str(rate), '--exclude', '/rfid/tag_reads',
                                        '--wait-for-subscribers', '--delay', '1', '--quiet'])
        if play.wait(600) != 0:
            g.fail('rf-annotate play failed')
        while len(masks.messages) < len(colours.messages):
            before = len(masks.messages)
            masks.wait_for(before + 1, 30.0)
            if len(masks.messages) == before:
                break
        sent = dict(zip(colours.messages, colours.stamps))
        got = dict(zip(masks.messages, masks.stamps))
        reached = {name: dict(zip(c.messages, c.stamps)) for name, c in probes.items()}
    lat = np.array([got[s] - sent[s] for s in sent if s in got])
    played_s = colours.stamps[-1] - colours.stamps[0] if colours.stamps else float('nan')
    out = {'frames': len(sent), 'masks': len(lat), 'dropped': len(sent) - len(lat),
           'played_s': played_s,
           'median_s': float(np.median(lat)) if lat.size else float('nan'),
           'p95_s': float(np.percentile(lat, 95)) if lat.size else float('nan'),
           'max_s': float(lat.max()) if lat.size else float('nan')}
    for name, at in reached.items():
        gaps = [at[s] - sent[s] for s in sent if s in at]
        out[f'{name}_stage_s'] = float(np.median(gaps)) if gaps else float('nan')
    return out


# the graph's intermediate topics, timed with --stages (from the colour frame's arrival)
STAGES = (('frame', 'rf_annotate_msgs/msg/RGBDFrame', '/rf_annotate/frame'),
          ('instances', 'rf_annotate_msgs/msg/FrameInstances', '/rf_annotate/frame_instances'))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--frames', type=int, default=60, help='colour frames to simulate')
    parser.add_argument('--width', type=int, default=640)
    parser.add_argument('--height', type=int, default=480)
    parser.add_argument('--rates', type=float, nargs='+', default=[1.0, 2.0])
    parser.add_argument('--max-rows', type=int, default=240,
                        help='segment frames taller than this at a fraction of their resolution, '
                             'as the launch file does (default 240); 0: full resolution, the '
                             'default of the nodes and of rf-annotate annotate')
    parser.add_argument('--storage', choices=['sqlite3', 'mcap'], default='sqlite3',
                        help='storage of the simulated recording: sqlite3 (uncompressed, the '
                             'default: the player then costs about what a camera driver does) '
                             'or mcap (zstd chunks: the player decompresses every frame)')
    parser.add_argument('--matcher-param', action='append', default=[], metavar='KEY=VALUE',
                        help='matcher parameter, repeatable (e.g. solve_every_frames=30)')
    parser.add_argument('--registrar-param', action='append', default=[], metavar='KEY=VALUE',
                        help='instance_registrar parameter, repeatable (e.g. '
                             'tracks_worker=thread)')
    parser.add_argument('--stages', action='store_true',
                        help='also time when each frame reaches /rf_annotate/frame and '
                             '/rf_annotate/frame_instances (the probe then takes the frames '
                             'too, about 1.5 MB each)')
    args = parser.parse_args()
    try:
        matcher_params = key_values(args.matcher_param, '--matcher-param')
        registrar_params = key_values(args.registrar_param, '--registrar-param')
    except ConfigError as err:
        parser.error(str(err))
    if not rh.private_netns():
        reason = rh.unshare_problem()
        if reason:
            print(f'cannot run: {reason}', file=sys.stderr)
            return 2
        inner = 'ip link set lo up && exec "$0" "$@"'
        return subprocess.call(['unshare', '-n', 'sh', '-c', inner, sys.executable,
                                *sys.argv], env=dict(os.environ))
    rh.ensure_built()
    bag = simulate(args.frames, args.width, args.height, args.storage)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rate in args.rates:
            print(f'playing {bag.name} at {rate:g}x ...', flush=True)
            rows.append((rate, run_rate(bag, rate, Path(tmp), args.max_rows, matcher_params,
                                           registrar_params, args.stages)))
    load = ', '.join(f'{x:.1f}' for x in os.getloadavg())
    seg = (f'segmentation at <= {args.max_rows} rows' if args.max_rows
           else 'full-resolution segmentation')
    extra = ''.join(f', matcher {k}={v}' for k, v in matcher_params.items())
    extra += ''.join(f', registrar {k}={v}' for k, v in registrar_params.items())
    print(f'\nlatency colour -> labelled mask, {args.width}x{args.height}, {args.frames} frames '
          f'at 15 Hz, {seg}{extra}, {args.storage} recording; {os.cpu_count()} cores, '
          f'load average {load}')
    print(f'{"rate":>5} {"colour s":>9} {"masks":>7} {"dropped":>8} {"median s":>9} '
          f'{"p95 s":>8} {"max s":>8}')
    for rate, r in rows:
        print(f'{rate:>4g}x {r["played_s"]:>9.1f} {r["masks"]:>3}/{r["frames"]:<3} '
              f'{r["dropped"]:>8} {r["median_s"]:>9.3f} {r["p95_s"]:>8.3f} {r["max_s"]:>8.3f}')
    if args.stages:
        print('median time from the colour frame to (s): ' + '; '.join(
            f'{rate:g}x: ' + ', '.join(f'{name} {r[f"{name}_stage_s"]:.3f}'
                                       for name, _k, _t in STAGES) + f', mask {r["median_s"]:.3f}'
            for rate, r in rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())
