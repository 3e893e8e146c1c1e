"""Each node alone, as its installed executable over real DDS: inputs in, outputs checked.

Malformed input must be dropped, counted and logged while the node keeps running.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import json
import math
import re
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from bagtools import CAMERA, INTR, T0, TOPICS, write_bag
from ros_harness import VENV, drop_summary, graph, ros_test

from rf_annotate_core import conversions as cv
from rf_annotate_core.geometry import transform_from
from rf_annotate_core.types import TagReads

WORLD = 'odom'
TRACKER = 'camera_pose_frame'
ANTENNA = 'rfid_antenna'
T_TRACKER_CAMERA = transform_from([0.03, 0.0, 0.02], [-0.5, 0.5, -0.5, 0.5])
T_TRACKER_ANTENNA = transform_from([0.0, 0.05, -0.1], [0.0, 0.0, 0.0, 1.0])
POSE_PERIOD_NS = 5_000_000
FRAME_PERIOD_NS = 66_666_667
REPO_ROOT = Path(__file__).resolve().parent.parent
RF_ANNOTATE = str(VENV / 'bin' / 'rf-annotate')


def tracker_pose(stamp_ns: int) -> np.ndarray:
    """Known tracker trajectory: constant velocity and yaw rate (interpolates exactly)."""
    t = (stamp_ns - T0) * 1e-9
    yaw = 0.2 * t
    return transform_from([0.1 * t, 0.02 * t, 0.3], [0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])


def _qos():
    from rf_annotate_ros import qos

    return qos


def _ros_types():
    from nav_msgs.msg import Odometry
    from rf_annotate_msgs.msg import RGBDFrame, TagReadArray
    from sensor_msgs.msg import CameraInfo, Image
    from tf2_msgs.msg import TFMessage

    return Odometry, RGBDFrame, TagReadArray, CameraInfo, Image, TFMessage


# --- camera_pose_bridge ----------------------------------------------------------------------

@ros_test
def test_bridge_publishes_frames_with_world_poses_and_drops_malformed_input(tmp_path):
    qos, f = _qos(), cv.rclpy_factory()
    with graph(tmp_path, 'bridge') as g:
        Odometry, RGBDFrame, TagReadArray, CameraInfo, Image, TFMessage = _ros_types()
        bridge = g.start_node('camera_pose_bridge', {'max_pose_gap_ms': 100.0})
        frames = g.collect(RGBDFrame, '/rf_annotate/frame', qos.internal())
        pubs = {name: g.publisher(typ, topic, qos.sensor())
                for name, typ, topic in (('color', Image, TOPICS.color),
                                         ('depth', Image, TOPICS.depth),
                                         ('info', CameraInfo, TOPICS.camera_info),
                                         ('pose', Odometry, TOPICS.pose))}
        tf = g.publisher(TFMessage, '/tf_static', qos.tf_static())
        reads = g.publisher(TagReadArray, '/rfid/tag_reads', qos.internal())
        for pub in [*pubs.values(), reads]:
            g.wait_for_subscribers(pub)  # and waits until the far end has matched too
        tf.publish(cv.tf_message([(TRACKER, 'camera_link', np.eye(4)),
                                  ('camera_link', CAMERA, T_TRACKER_CAMERA),
                                  (TRACKER, ANTENNA, T_TRACKER_ANTENNA)], T0, f))
        reads.publish(cv.reads_to_tag_read_array(TagReads.empty(), T0, ANTENNA, f))

        gap = (T0 + 400_000_000, T0 + 550_000_000)  # no poses in here: over max_pose_gap_ms
        frame_stamps = [T0 + 20_000_000 + k * FRAME_PERIOD_NS for k in range(10)]
        bad = {2: 'size', 5: 'encoding'}
        in_gap = [k for k, s in enumerate(frame_stamps) if gap[0] < s < gap[1]]
        assert in_gap, 'the test needs a frame inside the pose gap'
        pose_stamp = T0
        rgb = np.random.default_rng(1).integers(0, 255, (INTR.height, INTR.width, 3), np.uint8)
        for k, stamp in enumerate(frame_stamps):
            color = cv.rgb_to_image(rgb, stamp, CAMERA, f)
            if bad.get(k) == 'size':
                color.data = bytes(color.data)[:-3]
            elif bad.get(k) == 'encoding':
                color.encoding = 'yuv422'
            images_first = k % 2 == 0  # frames must wait for the pose after their stamp
            if images_first:
                _publish_images(pubs, color, stamp, f)
            while pose_stamp <= stamp + 2 * POSE_PERIOD_NS:
                if not gap[0] < pose_stamp < gap[1]:
                    pose = tracker_pose(pose_stamp)
                    if pose_stamp == T0 + 40 * POSE_PERIOD_NS:
                        pose = pose.copy()
                        pose[0, 3] = np.nan
                    odom = cv.odometry_msg(pose, pose_stamp, WORLD, TRACKER, f)
                    if pose_stamp == T0 + 60 * POSE_PERIOD_NS:
                        q = odom.pose.pose.orientation
                        q.x = q.y = q.z = q.w = 0.0  # no rotation at all
                    pubs['pose'].publish(odom)
                pose_stamp += POSE_PERIOD_NS
            if not images_first:
                _publish_images(pubs, color, stamp, f)
            time.sleep(0.01)
        good = [k for k in range(len(frame_stamps)) if k not in bad and k not in in_gap]
        if not frames.wait_for(len(good), 20.0):
            g.fail(f'{len(frames.messages)} of {len(good)} frames arrived')
        frames.wait_quiet(0.5, 5.0)
        assert bridge.alive, 'the bridge must survive malformed input'
        log = g.stop(bridge)

    got = frames.messages
    assert [cv.stamp_to_ns(m.header.stamp) for m in got] == [frame_stamps[k] for k in good]
    assert [m.frame_index for m in got] == list(range(len(good)))
    for m, k in zip(got, good):
        t_world_tracker = tracker_pose(frame_stamps[k])
        np.testing.assert_allclose(cv.pose_to_matrix(m.camera_pose),
                                   t_world_tracker @ T_TRACKER_CAMERA, atol=1e-9)
        np.testing.assert_allclose(cv.pose_to_matrix(m.antenna_pose),
                                   t_world_tracker @ T_TRACKER_ANTENNA, atol=1e-9)
        assert m.world_frame == WORLD
        assert m.header.frame_id == CAMERA
        np.testing.assert_array_equal(cv.image_to_rgb(m.color), rgb)
        assert m.depth.encoding == '16UC1'
    summary = drop_summary(log)
    assert f'dropped {len(bad) + len(in_gap) + 2}:' in summary, summary
    assert 'pose with NaN x1' in summary
    assert 'has no rotation (zero or NaN norm) x1' in summary
    assert 'no pose at the image stamp' in summary
    assert "encoding 'yuv422' is not supported" in summary
    assert 'expected height*step' in summary


def _publish_images(pubs, color, stamp, f):
    pubs['color'].publish(color)
    pubs['depth'].publish(cv.depth_to_image(np.full((INTR.height, INTR.width), 0.8), stamp,
                                            CAMERA, f))
    pubs['info'].publish(cv.intrinsics_to_camera_info(INTR, stamp, CAMERA, f))


@ros_test
def test_bridge_frames_from_a_played_bag_equal_the_offline_reader(tmp_path):
    from rf_annotate_core.bagio import Recording

    qos = _qos()
    bag = write_bag(tmp_path / 'small', frames=8)
    with Recording(bag) as rec:
        offline = list(rec.frames())
    with graph(tmp_path, 'bridge_bag') as g:
        _O, RGBDFrame, *_ = _ros_types()
        bridge = g.start_node('camera_pose_bridge')
        frames = g.collect(RGBDFrame, '/rf_annotate/frame', qos.internal())
        g.wait_for_publishers('/rf_annotate/frame')
        play = g.start_command('play', [RF_ANNOTATE, 'play', str(bag), '--wait-for-subscribers',
                                        '--rate', '2', '--quiet'])
        if play.wait(60) != 0:
            g.fail('rf-annotate play failed')
        if not frames.wait_for(len(offline), 20.0):
            g.fail(f'{len(frames.messages)} of {len(offline)} frames arrived')
        frames.wait_quiet(0.5, 5.0)
        log = g.stop(bridge)

    online = [cv.rgbd_frame_from_msg(m) for m in frames.messages]
    assert [fr.stamp_ns for fr in online] == [fr.stamp_ns for fr in offline]
    assert [fr.index for fr in online] == [fr.index for fr in offline]
    for a, b in zip(online, offline):
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert a.intrinsics == b.intrinsics
        np.testing.assert_allclose(a.t_world_camera, b.t_world_camera, atol=1e-12)
        np.testing.assert_allclose(a.t_world_antenna, b.t_world_antenna, atol=1e-12)
    assert 'dropped 0' in drop_summary(log)


def _assert_paced(arrivals_s, stamps_ns, rate):
    """Messages arrived over the recorded span divided by ``rate``: not at once, not slower.

    Loose bounds: on a loaded machine delivery comes in bursts of up to a few 100 ms.
    """
    arrived = arrivals_s[-1] - arrivals_s[0]
    expected = (stamps_ns[-1] - stamps_ns[0]) * 1e-9 / rate
    assert 0.6 * expected <= arrived <= expected + 1.5, (arrived, expected)


# --- rfid_reader -----------------------------------------------------------------------------

@ros_test
def test_reader_replays_a_bags_tag_reads_with_their_timing_and_drops_reads_without_phase(
        tmp_path):
    qos = _qos()

    def no_phase_in_third(topic, msg, stamp):
        if topic == TOPICS.tag_reads and stamp == T0 + 10_000_000 + 2 * FRAME_PERIOD_NS:
            msg.reads[0].phase = float('nan')
        return msg

    frames = 16
    bag = write_bag(tmp_path / 'reads', frames=frames, edit=no_phase_in_third)
    rate = 2.0
    with graph(tmp_path, 'reader') as g:
        _O, _F, TagReadArray, *_ = _ros_types()
        reads = g.collect(TagReadArray, '/rfid/tag_reads', qos.internal())
        reader = g.start_node('rfid_reader', {'source': 'replay', 'bag': str(bag), 'rate': rate})
        if not reads.wait_for(frames - 1, 30.0):
            g.fail(f'{len(reads.messages)} of {frames - 1} tag read messages arrived')
        reads.wait_quiet(0.5, 5.0)
        assert reader.alive
        log = g.stop(reader)
    got = reads.messages
    assert len(got) == frames - 1
    assert all(m.header.frame_id == ANTENNA for m in got)
    stamps = [cv.stamp_to_ns(m.header.stamp) for m in got]
    assert stamps == sorted(stamps)
    assert all(len(m.reads) == 1 and math.isfinite(m.reads[0].phase) for m in got)
    _assert_paced(reads.stamps, stamps, rate)
    assert 'dropped 1: /rfid/tag_reads: tag read without phase or frequency x1' in log


@ros_test
def test_reader_publishes_m6e_reads_and_survives_an_unplugged_reader(tmp_path):
    from rf_annotate_core.m6e.emulator import M6eEmulator, demo_tags

    qos = _qos()
    link = tmp_path / 'ttyM6e'
    tags = demo_tags()
    with M6eEmulator(tags, link=link) as emulator, graph(tmp_path, 'reader_m6e') as g:
        _O, _F, TagReadArray, *_ = _ros_types()
        reads = g.collect(TagReadArray, '/rfid/tag_reads', qos.internal())
        reader = g.start_node('rfid_reader', {'source': 'm6e', 'port': str(link),
                                              'antenna_frame': ANTENNA,
                                              'retry_backoff_s': 0.2,
                                              'retry_backoff_max_s': 0.5})
        if not reads.wait_for(5, 30.0):
            g.fail(f'{len(reads.messages)} tag read messages arrived from the emulated M6e')
        emulator.unplug()
        time.sleep(1.5)
        assert reader.alive, 'an unplugged reader must not end the node'
        before = len(reads.messages)
        emulator.replug()
        if not reads.wait_for(before + 5, 30.0):
            g.fail('no reads after the reader was plugged in again')
        assert reader.alive
        g.stop(reader)
    epcs = {r.epc for m in reads.messages for r in m.reads}
    assert epcs == {t.epc for t in tags}
    read = reads.messages[-1].reads[0]
    assert 0.0 <= read.phase < read.phase_period == pytest.approx(math.pi)
    assert read.frequency > 900_000
    assert reads.messages[-1].header.frame_id == ANTENNA


@ros_test
def test_reader_publishes_llrp_reads_through_faults(tmp_path):
    """The llrp source against the emulator over TCP: every read the reader sent arrives once,
    with its EPC, antenna, RSSI, phase, frequency and stamp, through a dropped connection, a
    reboot and malformed reports (dropped and counted)."""
    from rf_annotate_core.llrp import LlrpEmulator

    qos = _qos()
    with LlrpEmulator(clock_offset_s=-3.0, clock_drift_ppm=40.0) as em, \
            graph(tmp_path, 'reader_llrp') as g:
        _O, _F, TagReadArray, *_ = _ros_types()
        reads = g.collect(TagReadArray, '/rfid/tag_reads', qos.internal())
        reader = g.start_node('rfid_reader', {'source': 'llrp', 'host': f'127.0.0.1:{em.port}',
                                              'antennas': [1, 2], 'antenna_frame': ANTENNA,
                                              'keepalive_ms': 300, 'retry_backoff_s': 0.2,
                                              'retry_backoff_max_s': 0.5})
        if not reads.wait_for(20, 30.0):
            g.fail(f'{len(reads.messages)} tag read messages arrived from the emulated reader')
        # each fault once the node is back from the last, and reads for a while after it (a
        # loaded machine reconnects later)
        fault = time.monotonic()
        em.disconnect()
        em.malform('cut')
        em.malform('short_rssi')
        assert _wait_until(lambda: em.connections == 2 and len(em.malformed_sent) >= 2, 20.0)
        time.sleep(max(0.0, fault + 1.5 - time.monotonic()))
        fault = time.monotonic()
        em.reboot(0.5)
        assert _wait_until(lambda: em.connections == 3, 20.0)
        time.sleep(max(0.0, fault + 2.0 - time.monotonic()))

        def sent_since_subscribed() -> int:
            first = min(cv.stamp_to_ns(r.stamp) for m in list(reads.messages) for r in m.reads)
            return sum(s.host_ns > first + 10_000_000 for s in list(em.sent))

        # enough reads to judge the stamps by (a loaded machine sends fewer in that time)
        assert _wait_until(lambda: sent_since_subscribed() > 520, 20.0)
        assert em.connections == 3
        assert reader.alive
        sent = list(em.sent)
        reads.wait_quiet(0.3, 5.0)
        log = g.stop(reader)
    published = [r for m in reads.messages for r in m.reads]
    assert len(em.malformed_sent) == 2
    by_epc: dict[str, list] = {}
    for r in published:
        by_epc.setdefault(r.epc, []).append(r)
    # reads published before the collector's subscription matched are not counted. A sent read
    # is found by its content (tag, antenna, channel, RSSI, phase) and then the nearest stamp.
    # Its stamp may be late by a report's delay just after the clock estimate was reset, which
    # on a loaded machine can reach tens of ms: every read within 25 ms, 95 % of them within
    # 8 ms (the reader's clock is 3 s off the host's: a missed alignment fails both)
    first = min(cv.stamp_to_ns(r.stamp) for r in published)
    sent = [s for s in sent if s.host_ns > first + 10_000_000]
    assert len(sent) > 500
    by_key: dict[tuple, list] = {}
    for r in published:
        steps = round(r.phase * 4096 / (2 * math.pi))
        key = (r.epc, r.antenna, r.frequency, round(r.rssi * 100), steps)
        by_key.setdefault(key, []).append(r)
    matched = set()
    errors_ns = []
    for s in sent:
        key = (s.epc, s.antenna, s.frequency_khz, s.rssi_cdbm, s.phase_steps % 2048)
        same = by_key.get(key, [])
        assert same, f'read {s} did not arrive with its antenna, channel, RSSI and phase'
        r = min(same, key=lambda r: abs(cv.stamp_to_ns(r.stamp) - s.host_ns))
        errors_ns.append(abs(cv.stamp_to_ns(r.stamp) - s.host_ns))
        assert errors_ns[-1] < 25_000_000, f'read {s} arrived with the stamp {r.stamp}'
        matched.add(id(r))
        assert r.rssi == pytest.approx(s.rssi_cdbm / 100, abs=1e-4)
        assert r.phase == pytest.approx((s.phase_steps * 2 * math.pi / 4096) % math.pi, abs=1e-5)
        assert r.phase_period == pytest.approx(math.pi)
    assert len(matched) == len(sent), 'two sent reads matched one published read'
    assert sorted(errors_ns)[int(0.95 * len(errors_ns))] < 8_000_000, sorted(errors_ns)[-20:]
    assert all(m.header.frame_id == ANTENNA for m in reads.messages)
    assert 'malformed report (lengths do not add up) x2' in log
    assert 'retrying in' in log


# --- instance_registrar and matcher ------------------------------------------------------------

SHIPPED = REPO_ROOT / 'bags' / 'free'
REGISTRAR_FRAMES = 8
MATCHER_FRAMES = 40


@pytest.fixture(scope='module')
def offline_scene():
    """The pipeline run offline on the first frames of a shipped bag, with its inputs kept."""
    from rf_annotate_core.bagio import Recording
    from rf_annotate_core.pipeline import SceneAnnotator

    if not SHIPPED.is_dir():
        pytest.skip(f'shipped recording {SHIPPED} missing')
    annotator = SceneAnnotator()
    frames, labels, tracks_at = [], [], {}
    with Recording(SHIPPED) as rec:
        reads = rec.static_scene().reads
        for frame in rec.frames():
            seg = annotator.segmenter.segment(frame)
            annotator.add_frame(frame, labels=seg)
            frames.append(frame)
            labels.append(seg)
            if len(frames) in (REGISTRAR_FRAMES, MATCHER_FRAMES):
                tracks_at[len(frames)] = annotator.registrar.tracks()
            if len(frames) == MATCHER_FRAMES:
                break
    last = frames[-1].stamp_ns
    annotator.add_reads(reads.select(reads.stamp_ns <= last))
    return {'annotator': annotator, 'frames': frames, 'labels': labels, 'tracks': tracks_at,
            'reads': reads.select(reads.stamp_ns <= last), 'result': annotator.solve()}


def _frame_msg(frame, f):

    return cv.rgbd_frame_msg(
        color=cv.rgb_to_image(frame.color, frame.stamp_ns, CAMERA, f),
        depth=cv.depth_to_image(frame.depth, frame.stamp_ns, CAMERA, f),
        camera_info=cv.intrinsics_to_camera_info(frame.intrinsics, frame.stamp_ns, CAMERA, f),
        t_world_camera=frame.t_world_camera, t_world_antenna=frame.t_world_antenna,
        world_frame=WORLD, frame_index=frame.index, factory=f)


@ros_test
def test_registrar_segments_and_registers_frames_like_the_offline_pipeline(
        tmp_path, offline_scene):
    qos, f = _qos(), cv.rclpy_factory()
    frames = offline_scene['frames'][:REGISTRAR_FRAMES]
    with graph(tmp_path, 'registrar') as g:
        from rf_annotate_msgs.msg import FrameInstances, RGBDFrame, TrackArray


        node = g.start_node('instance_registrar', {'tracks_period_s': 0.2})
        out = g.collect(FrameInstances, '/rf_annotate/frame_instances', qos.internal())
        pub = g.publisher(RGBDFrame, '/rf_annotate/frame', qos.internal())
        g.wait_for_subscribers(pub)
        g.wait_for_publishers('/rf_annotate/frame_instances')
        for k, frame in enumerate(frames):
            msg = _frame_msg(frame, f)
            if k == 3:
                broken = _frame_msg(frame, f)
                broken.depth.data = bytes(broken.depth.data)[:-2]
                pub.publish(broken)
            if k == 5:
                msg.frame_index += 1  # one frame "lost" before this one
            pub.publish(msg)
        if not out.wait_for(len(frames), 60.0):
            g.fail(f'{len(out.messages)} of {len(frames)} frame instances arrived')
        time.sleep(0.6)
        tracks = g.collect(TrackArray, '/rf_annotate/tracks', qos.latched())
        if not tracks.wait_for(1, 30.0):
            g.fail('no latched TrackArray')
        assert node.alive
        log = g.stop(node)

    for k, (msg, seg) in enumerate(zip(out.messages, offline_scene['labels'])):
        record = cv.frame_record_from_msg(msg, k)
        np.testing.assert_array_equal(record.labels(), seg)
        offline = offline_scene['annotator'].records[k]
        assert [i.label for i in record.instances] == [i.label for i in offline.instances]
        for a, b in zip(record.instances, offline.instances):
            np.testing.assert_allclose(a.points_world, b.points_world, atol=1e-9)
        mask = cv.image_to_labels(msg.track_mask, 'track_mask')
        for inst in msg.instances:
            assert inst.candidate_id >= 1
            assert np.all(mask[seg == inst.label] == inst.candidate_id)
    latest = tracks.messages[-1]
    want = offline_scene['tracks'][REGISTRAR_FRAMES]
    assert latest.frames == len(frames)
    assert [t.track_id for t in latest.tracks] == [t.track_id for t in want]
    for a, b in zip(latest.tracks, want):
        np.testing.assert_allclose(np.frombuffer(a.points).reshape(-1, 3), b.points, atol=1e-9)
    summary = drop_summary(log)
    assert summary.startswith('dropped 2:'), summary
    assert 'expected height*step' in summary
    assert 'frame lost upstream' in summary


@ros_test
@pytest.mark.parametrize(('executor', 'worker'), [('events', 'process'), ('single', 'thread')])
def test_matcher_solves_like_the_offline_pipeline_and_drops_malformed_input(
        tmp_path, offline_scene, executor, worker, monkeypatch):
    from rf_annotate_core.types import TagReads
    from rf_annotate_ros._node_utils import EXECUTOR_ENV

    monkeypatch.setenv(EXECUTOR_ENV, executor)  # the node's executor (timer, service, threads)

    qos, f = _qos(), cv.rclpy_factory()
    annotator, result = offline_scene['annotator'], offline_scene['result']
    frames, labels = offline_scene['frames'], offline_scene['labels']
    reads = offline_scene['reads']
    with graph(tmp_path, 'matcher') as g:
        from rf_annotate_msgs.msg import AssignmentArray, FrameInstances, TagReadArray, TrackArray
        from rf_annotate_msgs.srv import Finalize
        from sensor_msgs.msg import Image

        node = g.start_node('matcher', {'republish_final': True, 'finalize_after_idle_s': 0.0,
                                        'solve_every_frames': 15, 'live_solve_worker': worker})
        live = g.collect(Image, '/rf_annotate/labelled_mask', qos.output(300))
        solves = g.collect(AssignmentArray, '/rf_annotate/assignments', qos.latched())
        final = g.collect(Image, '/rf_annotate/final/labelled_mask', qos.output(300))
        pub_tracks = g.publisher(TrackArray, '/rf_annotate/tracks', qos.latched())
        pub_reads = g.publisher(TagReadArray, '/rfid/tag_reads', qos.internal())
        pub_inst = g.publisher(FrameInstances, '/rf_annotate/frame_instances', qos.internal(300))
        for pub in (pub_reads, pub_inst):
            g.wait_for_subscribers(pub)
        g.wait_for_publishers('/rf_annotate/final/labelled_mask')
        pub_tracks.publish(cv.tracks_msg(offline_scene['tracks'][MATCHER_FRAMES],
                                         stamp_ns=frames[-1].stamp_ns, world_frame=WORLD,
                                         frames=len(frames), candidates=0, factory=f))
        for start in range(0, len(reads), 40):
            chunk = reads.select(np.arange(len(reads)) // 40 == start // 40)
            pub_reads.publish(cv.reads_to_tag_read_array(chunk, int(chunk.stamp_ns[-1]),
                                                         ANTENNA, f))
        no_phase = TagReads(np.array([reads.stamp_ns[0]]), np.array([reads.epc[0]]),
                            np.array([1]), np.array([-60.0]), np.array([np.nan]),
                            np.array([np.pi]), np.array([915250]))
        pub_reads.publish(cv.reads_to_tag_read_array(no_phase, int(reads.stamp_ns[0]), ANTENNA,
                                                     f))
        for k, (frame, seg) in enumerate(zip(frames, labels)):
            matched = [(inst, 1) for inst in annotator.records[k].instances]
            msg = cv.frame_instances_msg(header=cv.make_header(frame.stamp_ns, CAMERA, f),
                                         frame_index=k, world_frame=WORLD, frame=frame,
                                         labels=seg, matched=matched, factory=f)
            if k == 7:
                broken = cv.frame_instances_msg(
                    header=cv.make_header(frame.stamp_ns, CAMERA, f), frame_index=k,
                    world_frame=WORLD, frame=frame, labels=seg, matched=matched, factory=f)
                broken.labels.encoding = '8UC1'
                pub_inst.publish(broken)
            pub_inst.publish(msg)
        if not live.wait_for(len(frames), 60.0):
            g.fail(f'{len(live.messages)} of {len(frames)} live masks arrived')
        if not _wait_until(lambda: any(m.frames > 1 for m in solves.messages), 30.0):
            g.fail(f'no live solve on more than one frame came back from the {worker} worker')
        # a reset may not be sent twice: one request, sent once the server has settled
        response = g.call(Finalize, '/rf_annotate/finalize', Finalize.Request(reset=True),
                          timeout_s=30.0)
        if not final.wait_for(len(frames), 30.0):
            g.fail(f'{len(final.messages)} of {len(frames)} final masks arrived')
        assert node.alive
        log = g.stop(node)

    assert response.success, response.message
    assert 'reset for the next scene' in response.message
    live_solves = [m for m in solves.messages if not m.is_final]
    assert all(0 < m.frames <= len(frames) for m in live_solves)
    assert [m.frames for m in live_solves] == sorted(m.frames for m in live_solves)
    want = {result.epcs[p.tag_index]: result.tracks[p.track_index].track_id
            for p in result.match.pairs}
    assert want, 'the offline solve should match some tags on these frames'
    got = {a.epc: a.track_id for a in response.assignments.assignments if a.matched}
    assert got == want
    assert response.assignments.is_final
    assert response.assignments.frames == len(frames)
    for k, msg in enumerate(final.messages):
        np.testing.assert_array_equal(cv.image_to_labels(msg, 'final'),
                                      annotator.labelled_mask(annotator.records[k], result))
    summary = drop_summary(log)
    assert summary.startswith('dropped 2:'), summary
    assert 'tag read without phase or frequency x1' in summary
    assert "label encoding '8UC1' is not supported" in summary


def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


@ros_test
def test_matcher_takes_colour_frames_and_draws_overlays_only_while_the_overlay_is_watched(
        tmp_path, offline_scene):
    qos, f = _qos(), cv.rclpy_factory()
    frames, labels = offline_scene['frames'][:4], offline_scene['labels'][:4]
    records = offline_scene['annotator'].records
    with graph(tmp_path, 'overlay') as g:
        from rf_annotate_msgs.msg import FrameInstances, RGBDFrame
        from sensor_msgs.msg import Image

        node = g.start_node('matcher', {'finalize_after_idle_s': 0.0})
        g.wait_for_publishers('/rf_annotate/overlay')
        time.sleep(1.0)  # several checks of the matcher's timer
        subscribed_unwatched = g.node.count_subscribers('/rf_annotate/frame')
        overlays = []
        watcher = g.node.create_subscription(Image, '/rf_annotate/overlay', overlays.append,
                                             qos.output(300))
        if not _wait_until(lambda: g.node.count_subscribers('/rf_annotate/frame') == 1, 10.0):
            g.fail('the matcher did not subscribe to /rf_annotate/frame for a watched overlay')
        pub_frame = g.publisher(RGBDFrame, '/rf_annotate/frame', qos.internal(300))
        pub_inst = g.publisher(FrameInstances, '/rf_annotate/frame_instances', qos.internal(300))
        for pub in (pub_frame, pub_inst):
            g.wait_for_subscribers(pub)
        for k, (frame, seg) in enumerate(zip(frames, labels)):
            pub_frame.publish(_frame_msg(frame, f))
            time.sleep(0.2)  # the colour must be there when the frame's instances come
            pub_inst.publish(cv.frame_instances_msg(
                header=cv.make_header(frame.stamp_ns, CAMERA, f), frame_index=k,
                world_frame=WORLD, frame=frame, labels=seg,
                matched=[(inst, 1) for inst in records[k].instances], factory=f))
        got_overlays = _wait_until(lambda: len(overlays) == len(frames), 60.0)
        g.node.destroy_subscription(watcher)
        unsubscribed = _wait_until(
            lambda: g.node.count_subscribers('/rf_annotate/frame') == 0, 10.0)
        assert node.alive

    assert subscribed_unwatched == 0
    assert got_overlays, f'{len(overlays)} of {len(frames)} overlays'
    assert [(m.encoding, m.height, m.width) for m in overlays] == \
        [('rgb8', *fr.depth.shape) for fr in frames]
    assert [cv.stamp_to_ns(m.header.stamp) for m in overlays] == [fr.stamp_ns for fr in frames]
    assert unsubscribed, 'the matcher kept /rf_annotate/frame after the overlay lost its watcher'


# --- rf-annotate play ------------------------------------------------------------------------

@ros_test
def test_play_publishes_recorded_messages_with_their_timing_and_latches_tf_static(tmp_path):
    qos = _qos()
    frames = 16
    bag = write_bag(tmp_path / 'play', frames=frames)
    rate = 2.0
    with graph(tmp_path, 'play') as g:
        _O, _F, _T, _C, Image, TFMessage = _ros_types()
        colors = g.collect(Image, TOPICS.color, qos.sensor())
        play = g.start_command('play', [RF_ANNOTATE, 'play', str(bag), '--rate', str(rate),
                                        '--topics', TOPICS.color, '/tf_static',
                                        '--wait-for-subscribers', '--linger', '5'])
        if not colors.wait_for(frames, 30.0):
            g.fail(f'{len(colors.messages)} of {frames} colour images arrived')
        late_tf = g.collect(TFMessage, '/tf_static', qos.tf_static())
        if not late_tf.wait_for(1, 30.0):
            g.fail('a late /tf_static subscriber got nothing: not transient local')
        status = play.wait(90)  # rclpy shutdown is slow on a loaded machine
        log = play.log()
    assert status == 0, log
    assert f'play: published {frames + 1} messages on 2 topics' in log
    stamps = [cv.stamp_to_ns(m.header.stamp) for m in colors.messages]
    assert stamps == [T0 + 10_000_000 + k * FRAME_PERIOD_NS for k in range(frames)]
    _assert_paced(colors.stamps, stamps, rate)
    assert {t.child_frame_id for t in late_tf.messages[0].transforms} == {
        'camera_link', CAMERA, ANTENNA}


@ros_test
def test_matcher_node_refuses_a_misspelled_matcher_option_and_names_it(tmp_path):
    with graph(tmp_path, 'matcher_options', print_logs=False) as g:
        bad = g.start_node('matcher', {'pipeline.matcher_options': '{"temprature": 2}'})
        assert bad.wait(60.0) == 2, bad.log()
        log = bad.log()
        assert "matcher 'coherent': unknown option 'temprature'; the options are:" in log, log
        assert 'temperature' in log
        assert 'Traceback' not in log
        good = g.start_node('matcher', {'pipeline.matcher_options': '{"temperature": 2}'},
                            name='matcher_ok')
        assert good.wait_for_log("matcher 'coherent': labelled masks on", 60.0), good.log()
        assert good.alive, good.log()


def _parameters(g, node: str, names: list[str]) -> list:
    """Values of ``names`` as the running ``node`` holds them (its get_parameters service)."""
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    response = g.call(GetParameters, f'/{node}/get_parameters',
                      GetParameters.Request(names=names), resend_after_s=5.0)
    return [parameter_value_to_python(v) for v in response.values]


@ros_test
def test_command_line_parameters_win_over_the_shipped_parameter_files(tmp_path):
    from ros_harness import executable

    files = ['--params-file', str(CONFIG / 'pipeline.yaml'),
             '--params-file', str(CONFIG / 'matcher.yaml')]
    names = ['republish_final', 'pipeline.matcher', 'labelled_mask_topic']
    with graph(tmp_path, 'params_precedence') as g:
        argv = [str(executable('matcher')), '--ros-args', *files,
                '-p', 'republish_final:=true', '-p', 'pipeline.matcher:=paper']
        given = g.start_command('matcher', argv)
        assert given.wait_for_log('labelled masks on', 60.0), given.log()
        assert _parameters(g, 'matcher', names) == [True, 'paper', '/rf_annotate/labelled_mask']
        g.stop(given)
        # the files alone give their own values (the test above can tell the two apart)
        plain = g.start_command('matcher_files', [str(executable('matcher')), '--ros-args',
                                                  *files])
        assert plain.wait_for_log('labelled masks on', 60.0), plain.log()
        assert _parameters(g, 'matcher', names) == [False, 'coherent',
                                                    '/rf_annotate/labelled_mask']


def test_play_rejects_topics_that_are_not_in_the_bag(tmp_path):
    from rf_annotate_core.commands.play import PlayOptions, select_connections
    from rf_annotate_core.errors import BagError

    class Conn:
        def __init__(self, topic):
            self.topic = topic

    conns = [Conn('/a'), Conn('/b')]
    with pytest.raises(BagError, match=r'/c not in the bag \(topics: /a, /b\)'):
        select_connections(conns, PlayOptions(1.0, False, ('/c',), (), 10))
    with pytest.raises(BagError, match='every topic was excluded'):
        select_connections(conns, PlayOptions(1.0, False, None, ('/a', '/b'), 10))
    chosen = select_connections(conns, PlayOptions(1.0, False, None, ('/a',), 10))
    assert [c.topic for c in chosen] == ['/b']


# --- launch file, parameter files, helpers (no DDS) ------------------------------------------

REPO = REPO_ROOT
CONFIG = REPO / 'rf_annotate_ros' / 'config'
LAUNCH = REPO / 'rf_annotate_ros' / 'launch' / 'rf_annotate.launch.py'


def _launch_nodes():
    """(executable, name, parameter files) of every launch_ros Node in the launch file."""
    tree = ast.parse(LAUNCH.read_text())
    names = {t.id: ast.literal_eval(n.value.args[-1]) for n in ast.walk(tree)
             if isinstance(n, ast.Assign) and isinstance(n.value, ast.Call)
             and getattr(n.value.func, 'attr', '') == 'join'
             for t in n.targets if isinstance(t, ast.Name)}
    nodes = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', '') == 'Node':
            kw = {k.arg: k.value for k in call.keywords}
            files = []
            for item in kw['parameters'].elts:
                if isinstance(item, ast.Name):
                    files.append(names[item.id])
                elif isinstance(item, ast.Call):
                    files.append(ast.literal_eval(item.args[-1]))
            nodes.append((ast.literal_eval(kw['executable']), ast.literal_eval(kw['name']),
                          files))
    return nodes


def _entry_points():
    text = (REPO / 'setup.py').read_text()
    return dict(re.findall(r"'(\w+) = rf_annotate_ros\.(\w+):main'", text))


def test_launch_file_starts_the_four_node_executables_with_their_parameter_files():
    from ros_harness import NODES

    nodes = _launch_nodes()
    assert sorted(exe for exe, _n, _f in nodes) == sorted(NODES)
    entry = _entry_points()
    for exe, name, files in nodes:
        assert entry.get(exe) == exe, f'setup.py has no console script {exe}'
        assert name == exe
        assert f'{exe}.yaml' in files
        for f in files:
            assert (CONFIG / f).is_file(), f'{LAUNCH.name} names missing config/{f}'
    shared = {exe for exe, _n, files in nodes if 'pipeline.yaml' in files}
    assert shared == {'instance_registrar', 'matcher'}
    assert 'fastdds_localhost.xml' in LAUNCH.read_text()


def test_launched_registrar_segments_at_half_resolution_by_a_launch_argument():
    from rf_annotate_core.segmentation import ClassicalConfig

    tree = ast.parse(LAUNCH.read_text())
    defaults = {ast.literal_eval(c.args[0]): ast.literal_eval(k.value)
                for c in ast.walk(tree) if isinstance(c, ast.Call)
                and getattr(c.func, 'id', '') == 'DeclareLaunchArgument'
                for k in c.keywords if k.arg == 'default_value'
                and isinstance(k.value, ast.Constant)}
    options = json.loads(defaults['segmenter_options'])
    assert options == {'max_rows': 240}
    assert ClassicalConfig(**options).max_rows == 240
    given = {}
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, 'id', '') == 'Node':
            kw = {k.arg: k.value for k in call.keywords}
            for item in kw['parameters'].elts:
                if isinstance(item, ast.Dict):
                    for key, value in zip(item.keys, item.values):
                        given.setdefault(ast.literal_eval(kw['name']), {})[
                            ast.literal_eval(key)] = ast.unparse(value)
    assert given['instance_registrar']['pipeline.segmenter_options'] == \
        "arg('segmenter_options')"


def _flat(d, prefix=''):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def _defaults(cls, prefix=''):
    out = {}
    for f in dataclasses.fields(cls):
        v = getattr(cls(), f.name)
        if dataclasses.is_dataclass(v):
            out.update(_defaults(type(v), f'{prefix}{f.name}.'))
        elif isinstance(v, Mapping):
            out[f'{prefix}{f.name}'] = json.dumps(dict(v))
        else:
            out[f'{prefix}{f.name}'] = list(v) if isinstance(v, tuple) else v
    return out


@pytest.mark.parametrize('node', ['rfid_reader', 'camera_pose_bridge', 'instance_registrar',
                                  'matcher', 'pipeline'])
def test_parameter_files_hold_every_parameter_with_its_default(node):
    import importlib

    import yaml

    from rf_annotate_core.pipeline import PipelineConfig

    classes = {'rfid_reader': 'ReaderConfig', 'camera_pose_bridge': 'BridgeConfig',
               'instance_registrar': 'RegistrarConfig', 'matcher': 'MatcherConfig'}
    doc = yaml.safe_load((CONFIG / f'{node}.yaml').read_text())
    assert list(doc) == ['/**'], 'a node-named section would outrank -p on the command line'
    params = _flat(doc['/**']['ros__parameters'])
    if node == 'pipeline':
        want = _defaults(PipelineConfig, 'pipeline.')
    else:
        module = importlib.import_module(f'rf_annotate_ros.{node}')
        want = _defaults(getattr(module, classes[node]))
    assert params == want, f'config/{node}.yaml differs from the defaults in the code'


def test_node_executor_is_chosen_by_environment_and_a_bad_choice_is_named(monkeypatch):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from rf_annotate_core.errors import ConfigError
    from rf_annotate_ros._node_utils import EXECUTOR_ENV, make_executor

    rclpy.init()  # a context, no DDS participant (that comes with a node)
    try:
        monkeypatch.setenv(EXECUTOR_ENV, 'single')
        assert type(make_executor()) is SingleThreadedExecutor
        monkeypatch.delenv(EXECUTOR_ENV)
        assert type(make_executor()).__name__ == 'EventsExecutor'  # this rclpy has it
    finally:
        rclpy.shutdown()
    with pytest.raises(ConfigError, match="RF_ANNOTATE_EXECUTOR='multi': use events or single"):
        make_executor('multi')


@pytest.mark.parametrize('mode', ['process', 'thread'])
def test_background_worker_runs_one_job_at_a_time_and_reports_failures(mode):
    import os

    from rf_annotate_core.errors import WorkerError
    from rf_annotate_ros._node_utils import BackgroundWorker

    worker = BackgroundWorker('test job', mode, nice=3)
    try:
        assert not worker.busy
        assert worker.take() is None
        assert worker.submit('a', divmod, 17, 5)
        assert worker.busy
        assert not worker.submit('b', divmod, 1, 1), 'a second job while one is running'
        assert worker.take(wait=True) == ('a', (3, 2))
        assert not worker.busy
        assert worker.submit('nice', os.nice, 0)
        niceness = worker.take(wait=True)[1]
        assert niceness == (os.nice(0) + 3 if mode == 'process' else os.nice(0))
        assert worker.submit('bad', math.sqrt, -1.0)
        with pytest.raises(WorkerError, match='test job: ValueError: math domain error'):
            worker.take(wait=True)
        assert worker.submit('again', divmod, 9, 4)  # usable after a failed job
        assert worker.take(wait=True) == ('again', (2, 1))
        assert worker.submit('dropped', math.sqrt, -1.0)
        worker.discard()  # waits, and drops the error with the job
        assert not worker.busy
        assert worker.take() is None
    finally:
        worker.close()


def test_background_worker_replaces_a_worker_process_that_died():
    import os
    import signal

    from rf_annotate_core.errors import WorkerError
    from rf_annotate_ros._node_utils import BackgroundWorker

    worker = BackgroundWorker('test job', 'process')
    try:
        assert worker.submit('pid', os.getpid)
        pid = worker.take(wait=True)[1]
        assert pid != os.getpid()
        assert worker.submit('sleep', time.sleep, 30)
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(WorkerError, match='test job: the worker process ended'):
            worker.take(wait=True)
        assert worker.submit('pid', os.getpid)
        assert worker.take(wait=True)[1] not in (pid, os.getpid())
    finally:
        worker.close()


def test_a_solve_and_the_final_tracks_made_in_a_worker_process_equal_the_in_process_ones(
        offline_scene):
    from rf_annotate_core.pipeline import match_scene
    from rf_annotate_core.registration import final_tracks
    from rf_annotate_ros._node_utils import BackgroundWorker

    annotator, result = offline_scene['annotator'], offline_scene['result']
    registrar = annotator.registrar
    stamps, antenna = annotator.frame_geometry()
    worker = BackgroundWorker('test solve', 'process')
    try:
        solve = functools.partial(match_scene, antenna_axes=annotator.antenna_axes())
        assert worker.submit('solve', solve, annotator.config, result.tracks,
                             annotator.reads, stamps, antenna)
        solved = worker.take(wait=True)[1]
        assert worker.submit('tracks', final_tracks, registrar.established(), registrar.config)
        tracks = worker.take(wait=True)[1]
    finally:
        worker.close()
    assert solved.frame_tracks == ()  # the live solve leaves the reprojection to the node
    assert solved.epc_of_track, 'the offline solve should match some tags on these frames'
    assert solved.epc_of_track == result.epc_of_track
    assert solved.confidence_of_track == result.confidence_of_track
    np.testing.assert_array_equal(solved.match.reward_matrix, result.match.reward_matrix)
    want = registrar.tracks()
    assert [t.track_id for t in tracks] == [t.track_id for t in want]
    for a, b in zip(tracks, want):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.frame_centroids, b.frame_centroids)


def test_background_worker_names_a_bad_mode():
    from rf_annotate_core.errors import ConfigError
    from rf_annotate_ros._node_utils import BackgroundWorker

    with pytest.raises(ConfigError, match="tracks: worker mode 'fork': use process or thread"):
        BackgroundWorker('tracks', 'fork')


def test_probe_reads_the_stamp_of_a_serialized_message_without_decoding_it():
    from rclpy.serialization import serialize_message

    from rf_annotate_core.errors import MessageError

    f = cv.rclpy_factory()
    stamp = 1_700_000_123_456_789_012
    image = cv.labels_to_image(np.ones((3, 5), np.uint16), stamp, CAMERA, f)
    assert cv.cdr_stamp_ns(serialize_message(image)) == stamp
    frame = cv.make_header(stamp + 1, WORLD, f)
    assert cv.cdr_stamp_ns(serialize_message(frame)) == stamp + 1
    with pytest.raises(MessageError, match=r'/cam: malformed message \(8 bytes'):
        cv.cdr_stamp_ns(serialize_message(frame)[:8], '/cam')
    with pytest.raises(MessageError, match='/cam: not a CDR message'):
        cv.cdr_stamp_ns(b'\x05' * 20, '/cam')


class _FakeNode:
    """Enough of rclpy.Node for declare_config: parameter overrides from a dict."""

    def __init__(self, overrides):
        self.overrides = overrides
        self.declared = {}

    def declare_parameter(self, name, default, descriptor):
        self.declared[name] = (default, descriptor.description)
        value = self.overrides.get(name, default)
        return type('P', (), {'value': value})()


def test_declare_config_reads_nested_typed_parameters_and_names_bad_ones():
    from rf_annotate_core.errors import ConfigError
    from rf_annotate_core.pipeline import PipelineConfig
    from rf_annotate_ros._node_utils import declare_config

    node = _FakeNode({'pipeline.profiles.sigma': 0, 'pipeline.registration.min_seen_frames': 5,
                      'pipeline.segmenter_options': '{"model": "m.onnx"}'})
    cfg = declare_config(node, PipelineConfig, 'pipeline.')
    assert cfg.profiles.sigma == 0.0
    assert isinstance(cfg.profiles.sigma, float)
    assert cfg.registration.min_seen_frames == 5
    assert cfg.segmenter_options == {'model': 'm.onnx'}
    assert node.declared['pipeline.profiles.sigma'][1].startswith("The paper's threshold sigma")
    with pytest.raises(ConfigError, match=r"'pipeline.match.weighted' = 'yes' has the wrong type"):
        declare_config(_FakeNode({'pipeline.match.weighted': 'yes'}), PipelineConfig,
                       'pipeline.')
    with pytest.raises(ConfigError, match=r"'pipeline.segmenter_options' = '\{' is not JSON"):
        declare_config(_FakeNode({'pipeline.segmenter_options': '{'}), PipelineConfig,
                       'pipeline.')
    with pytest.raises(ConfigError, match='sigma must be in'):
        declare_config(_FakeNode({'pipeline.profiles.sigma': 2.0}), PipelineConfig,
                       'pipeline.')
    tuned = declare_config(_FakeNode({'pipeline.matcher_options': '{"temperature": 2}'}),
                           PipelineConfig, 'pipeline.')
    assert tuned.matcher_options == {'temperature': 2}
    with pytest.raises(ConfigError, match="unknown option 'temprature'"):
        declare_config(_FakeNode({'pipeline.matcher_options': '{"temprature": 2}'}),
                       PipelineConfig, 'pipeline.')


def test_drop_counter_counts_every_drop_but_warns_once_per_period_and_reason():
    from rf_annotate_ros._node_utils import DropCounter

    class Log:
        def __init__(self):
            self.warnings = []

        def warning(self, text):
            self.warnings.append(text)

    log = Log()
    drops = DropCounter(log, period_s=60.0)
    for k in range(5):
        drops.drop('/camera/color', T0 + k, 'empty depth')
    drops.drop('/camera/color', None, 'colour stamp out of order')
    assert drops.total == 6
    assert len(log.warnings) == 2
    assert log.warnings[0].startswith('dropped /camera/color at 1700000000.000000 s: empty depth')
    assert drops.summary() == ('dropped 6: /camera/color: colour stamp out of order x1; '
                               '/camera/color: empty depth x5')
    assert DropCounter(log).summary() == 'dropped 0'


def _round_trip(store, msg, name):
    return store.deserialize_cdr(store.serialize_cdr(msg, name), name)


def test_frame_instances_and_tracks_round_trip_exactly_through_cdr(store):
    from rf_annotate_core.errors import MessageError
    from rf_annotate_core.registration import FrameInstance, Track
    from rf_annotate_core.types import RGBDFrame

    f = cv.rosbags_factory(store)
    rng = np.random.default_rng(3)
    labels = np.zeros((INTR.height, INTR.width), np.int32)
    labels[2:9, 3:12], labels[12:20, 15:30] = 1, 2
    insts = [FrameInstance(7, k, rng.normal(size=(40 + k, 3)), rng.normal(size=3), 60 + k)
             for k in (1, 2)]
    frame = RGBDFrame(7, T0, np.zeros((INTR.height, INTR.width, 3), np.uint8),
                      np.ones((INTR.height, INTR.width), np.float32), INTR,
                      tracker_pose(T0) @ T_TRACKER_CAMERA, tracker_pose(T0) @ T_TRACKER_ANTENNA)
    header = cv.make_header(T0, CAMERA, f)
    msg = cv.frame_instances_msg(header=header, frame_index=7, world_frame=WORLD, frame=frame,
                                 labels=labels, matched=list(zip(insts, [4, 9])), factory=f)
    back = _round_trip(store, msg, cv.FRAME_INSTANCES)
    record = cv.frame_record_from_msg(back, index=3)
    assert (record.index, record.stamp_ns, record.shape) == (3, T0, labels.shape)
    np.testing.assert_array_equal(record.labels(), labels)
    for a, b in zip(record.instances, insts):
        np.testing.assert_array_equal(a.points_world, b.points_world)
        np.testing.assert_array_equal(a.centroid, b.centroid)
        assert (a.label, a.pixel_count, a.frame_index) == (b.label, b.pixel_count, 7)
    np.testing.assert_allclose(record.t_world_antenna, frame.t_world_antenna, atol=1e-15)
    track_mask = cv.image_to_labels(back.track_mask, 'track_mask')
    assert set(np.unique(track_mask)) == {0, 4, 9}
    assert np.all(track_mask[labels == 2] == 9)

    tracks = [Track(k, rng.normal(size=(50, 3)), rng.normal(size=3), np.array([0, 2, 5]),
                    rng.normal(size=(3, 3)), 3, 4) for k in (1, 5)]
    msg = cv.tracks_msg(tracks, stamp_ns=T0, world_frame=WORLD, frames=6, candidates=3,
                        factory=f, joined={(1, 5): 3})
    back = _round_trip(store, msg, cv.TRACK_ARRAY)
    assert (back.frames, back.candidates, back.header.frame_id) == (6, 3, WORLD)
    assert cv.joined_from_msg(back) == {(1, 5): 3}
    back.joined = np.array([1, 5], dtype=np.uint32)
    with pytest.raises(MessageError, match='not triples'):
        cv.joined_from_msg(back)
    for a, b in zip(cv.tracks_from_msg(back), tracks):
        assert (a.track_id, a.seen_count, a.expected_count) == (b.track_id, 3, 4)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.frame_indices, b.frame_indices)
        np.testing.assert_array_equal(a.frame_centroids, b.frame_centroids)

    # the reprojection finds the track the registration matched an instance to from these
    # bits alone (the instance's centroid is the track's in its frame): the matcher node
    # labels as the offline tool does
    from rf_annotate_core.reprojection import Reprojector

    seen = Track(3, insts[1].points_world, insts[1].centroid, np.array([7]),
                 insts[1].centroid[None, :], 1, 1)
    msg = cv.tracks_msg([*tracks, seen], stamp_ns=T0, world_frame=WORLD, frames=8,
                        candidates=3, factory=f)
    got = cv.tracks_from_msg(_round_trip(store, msg, cv.TRACK_ARRAY))
    reproject = Reprojector(got, max_distance_m=0.03)
    assert [reproject.registered_track(i) for i in record.instances] == [None, 2]


def test_rgbd_frame_message_gives_back_the_frame_and_rejects_mismatched_sizes(store):
    from rf_annotate_core.errors import MessageError

    f = cv.rosbags_factory(store)
    rgb = np.random.default_rng(0).integers(0, 255, (INTR.height, INTR.width, 3), np.uint8)
    depth = np.full((INTR.height, INTR.width), 0.75)
    bgr = cv.rgb_to_image(rgb[..., ::-1].copy(), T0, CAMERA, f)
    bgr.encoding = 'bgr8'
    msg = cv.rgbd_frame_msg(color=cv.as_rgb8(bgr, 'color', f),
                            depth=cv.depth_to_image(depth, T0, CAMERA, f),
                            camera_info=cv.intrinsics_to_camera_info(INTR, T0, CAMERA, f),
                            t_world_camera=T_TRACKER_CAMERA, t_world_antenna=T_TRACKER_ANTENNA,
                            world_frame=WORLD, frame_index=4, factory=f)
    frame = cv.rgbd_frame_from_msg(_round_trip(store, msg, cv.RGBD_FRAME))
    assert (frame.index, frame.stamp_ns, frame.intrinsics) == (4, T0, INTR)
    np.testing.assert_array_equal(frame.color, rgb)
    np.testing.assert_allclose(frame.depth, depth, atol=5e-4)
    np.testing.assert_allclose(frame.t_world_camera, T_TRACKER_CAMERA, atol=1e-15)
    small = dataclasses.replace(INTR, width=INTR.width - 1)
    msg.camera_info = cv.intrinsics_to_camera_info(small, T0, CAMERA, f)
    with pytest.raises(MessageError, match='sizes differ'):
        cv.rgbd_frame_from_msg(msg)


@pytest.mark.parametrize('little_endian', [True, False])
def test_pose_read_from_cdr_bytes_equals_the_decoded_message(store, little_endian):
    from rf_annotate_core.errors import MessageError

    f = cv.rosbags_factory(store)
    rng = np.random.default_rng(23)
    for n in range(10):  # frame names of every length modulo the CDR alignments
        t = transform_from(rng.normal(size=3), rng.normal(size=4))
        stamp = T0 + n * POSE_PERIOD_NS + 7
        parent, child = 'w' * n, 'tracker_' + 'c' * (9 - n)
        odom = cv.odometry_msg(t, stamp, parent, child, f)
        raw = store.serialize_cdr(odom, 'nav_msgs/msg/Odometry', little_endian=little_endian)
        got = cv.pose_from_cdr(raw, True)
        want = cv.pose_message_to_matrix(odom)
        assert got[:3] == want[:3] == (stamp, parent, child)
        np.testing.assert_array_equal(got[3], want[3])
        stamped = f('geometry_msgs/msg/PoseStamped')(header=odom.header, pose=odom.pose.pose)
        raw = store.serialize_cdr(stamped, 'geometry_msgs/msg/PoseStamped',
                                  little_endian=little_endian)
        got = cv.pose_from_cdr(raw, False)
        assert got[:3] == (stamp, parent, '')
        np.testing.assert_array_equal(got[3], want[3])
    with pytest.raises(MessageError, match=r'/odom: malformed pose message \(40 bytes'):
        cv.pose_from_cdr(raw[:40], False, '/odom')
    with pytest.raises(MessageError, match='/odom: not a CDR message'):
        cv.pose_from_cdr(b'\x07' * 80, False, '/odom')
    zero = cv.odometry_msg(np.eye(4), T0, 'w', 'c', f)
    zero.pose.pose.orientation.w = 0.0
    with pytest.raises(MessageError, match=r'/odom: Quaternion .* has no rotation'):
        cv.pose_from_cdr(store.serialize_cdr(zero, 'nav_msgs/msg/Odometry'), True, '/odom')
