"""Simulated recordings as rosbag2 bags: message round trips, readers, determinism, errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rf_annotate_core import cli
from rf_annotate_core.conversions import (
    camera_info_to_intrinsics,
    depth_to_image,
    image_to_depth,
    image_to_rgb,
    intrinsics_to_camera_info,
    odometry_msg,
    pose_message_to_matrix,
    reads_to_tag_read_array,
    rgb_to_image,
    rosbags_factory,
    stamp_to_ns,
    tag_read_array_to_reads,
    tf_message,
    tf_message_to_edges,
)
from rf_annotate_core.errors import ConfigError, GroundTruthError, OutputError
from rf_annotate_core.geometry import interpolate_poses, transform_from
from rf_annotate_core.ground_truth import load_ground_truth, write_ground_truth
from rf_annotate_core.simulation import SceneConfig, simulate_scene, write_recording
from rf_annotate_core.simulation.recording import (
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_INFO,
    TOPIC_POSE,
    TOPIC_TAG_READS,
    TOPIC_TF_STATIC,
    TOPIC_TYPES,
    scene_ground_truth,
)
from rf_annotate_core.types import CameraIntrinsics, TagReads
from rf_annotate_core.typestore import typestore

CONFIG = SceneConfig(clutter='touching', n_objects=3, n_untagged=1, n_distractor_tags=1,
                     n_frames=12, width=160, height=120, seed=21)


def _messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


def _decoded(bag: Path) -> dict[str, list[tuple[int, Any]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


@pytest.fixture(scope='module')
def bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('sim') / 'touching'
    write_recording(CONFIG, path, progress=False)
    return path


@pytest.fixture(scope='module')
def decoded(bag):
    return _decoded(bag)


# --- message round trips ---------------------------------------------------------------------

def test_every_message_type_round_trips_through_a_rosbags_bag(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin

    store = typestore()
    f = rosbags_factory(store)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    depth = np.round(rng.uniform(0.2, 3.0, (6, 8)), 3).astype(np.float32)
    depth[0, 0] = 0.0
    intr = CameraIntrinsics(610.5, 611.25, 321.5, 238.75, 640, 480)
    pose = transform_from([0.1, -0.2, 1.3], [0.1, 0.2, -0.3, 0.9])
    edges = [('a', 'b', pose), ('b', 'c', transform_from([0, 0.015, 0], [0.5, -0.5, 0.5, -0.5]))]
    reads = TagReads(np.array([5, 7], np.int64), np.array(['30' + 'A' * 22, '30' + 'B' * 22]),
                     np.array([1, 1], np.int64), np.array([-50.0, -61.0]),
                     np.array([0.5, 3.0]), np.full(2, np.pi), np.array([902750, 927250]))
    stamp = 1_700_000_000_123_456_789
    msgs = {TOPIC_COLOR: rgb_to_image(rgb, stamp, 'cam', f),
            TOPIC_DEPTH: depth_to_image(depth, stamp, 'cam', f),
            TOPIC_INFO: intrinsics_to_camera_info(intr, stamp, 'cam', f),
            TOPIC_POSE: odometry_msg(pose, stamp, 'odom', 'pose', f),
            TOPIC_TF_STATIC: tf_message(edges, stamp, f),
            TOPIC_TAG_READS: reads_to_tag_read_array(reads, stamp, 'rfid_antenna', f)}
    path = tmp_path / 'roundtrip'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, msg in msgs.items():
            conn = writer.add_connection(topic, TOPIC_TYPES[topic], typestore=store)
            writer.write(conn, stamp, store.serialize_cdr(msg, TOPIC_TYPES[topic]))
    with AnyReader([path], default_typestore=store) as reader:
        back: dict[str, Any] = {c.topic: reader.deserialize(raw, c.msgtype)
                                for c, _, raw in reader.messages()}
    assert np.array_equal(image_to_rgb(back[TOPIC_COLOR]), rgb)
    assert np.allclose(image_to_depth(back[TOPIC_DEPTH]), depth, atol=1e-6)
    assert camera_info_to_intrinsics(back[TOPIC_INFO]) == intr
    s, parent, child, t = pose_message_to_matrix(back[TOPIC_POSE])
    assert (s, parent, child) == (stamp, 'odom', 'pose')
    assert np.allclose(t, pose, atol=1e-12)
    got_edges = tf_message_to_edges(back[TOPIC_TF_STATIC])
    assert [(p, c) for p, c, _ in got_edges] == [('a', 'b'), ('b', 'c')]
    assert all(np.allclose(g[2], e[2], atol=1e-12) for g, e in zip(got_edges, edges))
    got = tag_read_array_to_reads(back[TOPIC_TAG_READS])
    assert back[TOPIC_TAG_READS].header.frame_id == 'rfid_antenna'
    assert got.epc.tolist() == reads.epc.tolist()
    assert np.array_equal(got.stamp_ns, reads.stamp_ns)
    assert np.array_equal(got.frequency_khz, reads.frequency_khz)
    assert np.allclose(got.phase, reads.phase, atol=1e-6)
    assert np.allclose(got.rssi, reads.rssi)
    assert all(stamp_to_ns(m.header.stamp) == stamp for k, m in back.items()
               if k != TOPIC_TF_STATIC)


# --- the simulated bag -----------------------------------------------------------------------

def test_simulated_bag_has_every_topic_of_the_input_contract(bag):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag], default_typestore=typestore()) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert types == TOPIC_TYPES
    assert counts[TOPIC_COLOR] == counts[TOPIC_DEPTH] == counts[TOPIC_INFO] == 12
    assert counts[TOPIC_TF_STATIC] == 1
    seconds = 11 / 15 + 0.4
    assert counts[TOPIC_POSE] == pytest.approx(200 * seconds, rel=0.05)
    assert counts[TOPIC_TAG_READS] == pytest.approx(20 * seconds, rel=0.1)


def test_images_are_rgb8_and_16uc1_with_equal_stamps_in_the_colour_frame(decoded):
    colors, depths, infos = (decoded[t] for t in (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_INFO))
    for (tc, c), (_td, d), (_ti, i) in zip(colors, depths, infos):
        assert (c.encoding, d.encoding) == ('rgb8', '16UC1')
        assert c.header.frame_id == d.header.frame_id == i.header.frame_id
        assert c.header.frame_id == 'camera_color_optical_frame'
        assert stamp_to_ns(c.header.stamp) == stamp_to_ns(d.header.stamp)
        assert stamp_to_ns(i.header.stamp) == stamp_to_ns(d.header.stamp)
        assert 0 < tc - stamp_to_ns(c.header.stamp) < 50_000_000
        assert (c.width, c.height, d.width, d.height, i.width, i.height) == (160, 120) * 3
        depth = image_to_depth(d)
        assert 0.001 < (depth == 0).mean() < 0.5
        assert depth.max() <= 3.0


def test_poses_stream_at_200_hz_between_the_frames_with_odometry_frames(decoded):
    poses = decoded[TOPIC_POSE]
    stamps = np.array([stamp_to_ns(m.header.stamp) for _, m in poses])
    frames = {stamp_to_ns(m.header.stamp) for _, m in decoded[TOPIC_COLOR]}
    assert np.allclose(np.diff(stamps) * 1e-9, 0.005, atol=5e-4)
    assert not frames & set(stamps.tolist())
    assert {(m.header.frame_id, m.child_frame_id) for _, m in poses} == {
        ('camera_odom_frame', 'camera_pose_frame')}
    assert all(t >= s for (t, _), s in zip(poses, stamps))


def test_tf_static_chains_the_tracker_to_the_camera_and_the_antenna(bag, decoded):
    edges = tf_message_to_edges(decoded[TOPIC_TF_STATIC][0][1])
    assert [(p, c) for p, c, _ in edges] == [
        ('camera_pose_frame', 'camera_link'), ('camera_link', 'camera_color_optical_frame'),
        ('camera_pose_frame', 'rfid_antenna')]
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability

    with AnyReader([bag], default_typestore=typestore()) as reader:
        qos: dict[str, Any] = {c.topic: getattr(c.ext, 'offered_qos_profiles', None)
                               for c in reader.connections}
    assert [q.durability for q in qos[TOPIC_TF_STATIC]] == [QosDurability.TRANSIENT_LOCAL]
    assert [q.durability for q in qos[TOPIC_COLOR]] == [QosDurability.VOLATILE]


def test_tracker_poses_and_tf_static_reproduce_the_ground_truth_poses(bag, decoded):
    gt = load_ground_truth(bag)
    tf = {(p, c): t for p, c, t in tf_message_to_edges(decoded[TOPIC_TF_STATIC][0][1])}
    t_tracker_cam = tf['camera_pose_frame', 'camera_link'] @ tf[
        'camera_link', 'camera_color_optical_frame']
    t_tracker_ant = tf['camera_pose_frame', 'rfid_antenna']
    pose = [pose_message_to_matrix(m) for _, m in decoded[TOPIC_POSE]]
    stamps = np.array([p[0] for p in pose])
    tracker = interpolate_poses(stamps, np.stack([p[3] for p in pose]), gt.frame_stamps_ns)
    assert np.allclose(tracker @ t_tracker_cam, gt.t_world_camera, atol=2e-3)
    assert np.allclose(tracker @ t_tracker_ant, gt.t_world_antenna, atol=2e-3)


def test_tag_read_batches_come_at_20_hz_from_the_antenna_frame(bag, decoded):
    gt = load_ground_truth(bag)
    batches = decoded[TOPIC_TAG_READS]
    stamps = np.array([stamp_to_ns(m.header.stamp) for _, m in batches])
    assert np.allclose(np.diff(stamps) * 1e-9, 0.05, atol=1e-6)
    assert {m.header.frame_id for _, m in batches} == {'rfid_antenna'}
    reads = TagReads.concatenate([tag_read_array_to_reads(m) for _, m in batches])
    assert len(reads) > 100
    assert set(reads.epcs) <= set(gt.all_epcs)
    assert len(set(gt.epcs) & set(reads.epcs)) >= 2
    assert np.all(reads.phase_period == np.float32(np.pi))
    assert np.all((reads.phase >= 0) & (reads.phase < reads.phase_period))
    assert set(reads.antenna.tolist()) == {1}
    assert np.all((reads.frequency_khz >= 902_750) & (reads.frequency_khz <= 927_250))
    for _, m in batches:
        header = stamp_to_ns(m.header.stamp)
        assert all(header - 50_000_000 < stamp_to_ns(r.stamp) <= header for r in m.reads)


def test_independent_mcap_reader_decodes_a_colour_image_and_tag_reads(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with (bag / f'{bag.name}.mcap').open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
        image = reads = None
        for _, channel, _, msg in reader.iter_decoded_messages(
                topics=[TOPIC_COLOR, TOPIC_TAG_READS]):
            if channel.topic == TOPIC_COLOR and image is None:
                image = msg
            if channel.topic == TOPIC_TAG_READS and msg.reads and reads is None:
                reads = msg
    assert image is not None
    assert reads is not None
    assert (image.encoding, image.width, image.height) == ('rgb8', 160, 120)
    assert len(image.data) == 160 * 120 * 3
    assert len(reads.reads[0].epc) == 24
    assert reads.reads[0].frequency >= 902_750


def test_ground_truth_masks_and_scene_describe_the_bag(bag, decoded):
    gt = load_ground_truth(bag)
    doc = json.loads((bag / 'ground_truth' / 'scene.json').read_text())
    assert doc['format'] == 'rf-annotate-ground-truth/1'
    assert (doc['seed'], doc['clutter'], doc['hopping']) == (21, 'touching', True)
    assert doc['config']['n_frames'] == 12
    assert doc['world_frame'] == 'camera_odom_frame'
    assert len(gt.objects) == 4
    assert sum(o.tagged for o in gt.objects) == 3
    assert len(gt.distractor_tags) == 1
    color_stamps = [stamp_to_ns(m.header.stamp) for _, m in decoded[TOPIC_COLOR]]
    assert gt.frame_stamps_ns.tolist() == color_stamps
    masks = gt.masks()
    assert masks.shape == (12, 120, 160)
    assert masks.dtype == np.uint8
    assert set(np.unique(masks)) <= {0, 1, 2, 3, 4}
    assert np.array_equal(gt.mask_at(color_stamps[3]), masks[3])
    depth = image_to_depth(decoded[TOPIC_DEPTH][3][1])
    on_objects = masks[3] > 0
    assert np.median(depth[on_objects & (depth > 0)]) < np.median(depth[~on_objects & (depth > 0)])
    tagged = next(o for o in gt.objects if o.tagged)
    assert tagged.epc is not None
    assert gt.object_of(tagged.epc) == tagged
    assert gt.epc_of(tagged.id) == tagged.epc
    assert gt.object_of(gt.distractor_tags[0].epc) is None
    with pytest.raises(GroundTruthError, match='No object with id 99'):
        gt.epc_of(99)
    with pytest.raises(GroundTruthError, match='No colour frame has stamp'):
        gt.mask_at(color_stamps[3] + 1)


def test_ground_truth_round_trips_and_names_missing_or_bad_files(tmp_path):
    scene = simulate_scene(SceneConfig(n_frames=3, width=32, height=24, n_distractor_tags=1))
    gt = scene_ground_truth(scene)
    masks = np.random.default_rng(0).integers(0, 5, (3, 24, 32), dtype=np.uint8)
    write_ground_truth(tmp_path / 'b', gt, masks)
    back = load_ground_truth(tmp_path / 'b')
    assert back.epcs == gt.epcs
    assert back.intrinsics == gt.intrinsics
    assert np.allclose(back.t_world_camera, gt.t_world_camera)
    assert np.array_equal(back.mask(2), masks[2])
    with pytest.raises(GroundTruthError, match='Masks must be'):
        write_ground_truth(tmp_path / 'c', gt, masks[:2])
    with pytest.raises(GroundTruthError, match=r'scene\.json is missing'):
        load_ground_truth(tmp_path / 'nothing')
    (tmp_path / 'b' / 'ground_truth' / 'masks.npz').unlink()
    with pytest.raises(GroundTruthError, match=r'masks\.npz are missing'):
        load_ground_truth(tmp_path / 'b')
    (tmp_path / 'b' / 'ground_truth' / 'scene.json').write_text('{"format": "other"}')
    np.savez_compressed(tmp_path / 'b' / 'ground_truth' / 'masks.npz', masks=masks,
                        stamp_ns=gt.frame_stamps_ns)
    with pytest.raises(GroundTruthError, match='format is'):
        load_ground_truth(tmp_path / 'b')


def test_sqlite3_storage_opens_with_rosbags(tmp_path):
    path = tmp_path / 'sql'
    summary = write_recording(SceneConfig(n_frames=3, width=32, height=24), path,
                              storage='sqlite3', progress=False)
    assert (path / 'sql.db3').is_file()
    msgs = _messages(path)
    assert len(msgs[TOPIC_COLOR]) == 3
    assert summary.n_messages == sum(map(len, msgs.values()))


def test_same_seed_gives_byte_identical_messages_and_another_seed_differs(tmp_path, bag):
    cfg = SceneConfig(n_frames=3, width=48, height=36, seed=5, n_distractor_tags=1)
    write_recording(cfg, tmp_path / 'a', progress=False)
    write_recording(cfg, tmp_path / 'b', progress=False)
    write_recording(SceneConfig(n_frames=3, width=48, height=36, seed=6, n_distractor_tags=1),
                    tmp_path / 'c', progress=False)
    a, b, c = (_messages(tmp_path / n) for n in 'abc')
    assert a == b
    for topic in (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_POSE, TOPIC_TAG_READS):
        assert [m for _, m in a[topic]] != [m for _, m in c[topic]]


def test_summary_reports_what_was_written(tmp_path):
    summary = write_recording(SceneConfig(n_frames=2, width=32, height=24), tmp_path / 's',
                              progress=False)
    assert summary.path == tmp_path / 's'
    assert summary.n_frames == 2
    assert summary.size_bytes > 0
    assert summary.n_reads >= 0
    assert f'{summary.n_frames} frames' in summary.line()


# --- bad parameters ---------------------------------------------------------------------------

@pytest.mark.parametrize(('args', 'match'), [
    (['--objects', '0'], 'at least 1'),
    (['--frames', '1'], 'at least 2'),
    (['--clutter', 'messy'], 'unknown clutter level'),
    (['--storage', 'rosbag1'], 'Unknown storage'),
    (['--objects', '1', '--clutter', 'stacked'], 'stacked needs at least 2'),
])
def test_cli_rejects_impossible_parameters_in_one_line_leaving_nothing(tmp_path, capsys, args,
                                                                        match):
    out = tmp_path / 'bag'
    status = cli.main(['simulate', '--out', str(out), '--no-progress', '--frames', '2',
                       '--width', '32', '--height', '24', *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1
    assert err[0].startswith('ERROR: ')
    assert match in err[0]
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_an_existing_output_and_leaves_it_untouched(tmp_path, capsys):
    out = tmp_path / 'bag'
    out.mkdir()
    (out / 'keep.txt').write_text('x')
    status = cli.main(['simulate', '--out', str(out), '--no-progress'])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1
    assert 'exists already' in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag']
    assert [p.name for p in out.iterdir()] == ['keep.txt']


def test_cli_writes_a_bag_and_prints_one_summary_line(tmp_path, capsys):
    out = tmp_path / 'ok'
    status = cli.main(['simulate', '--out', str(out), '--frames', '2', '--width', '32',
                       '--height', '24', '--fixed-channel', '--no-progress', '--seed', '3'])
    lines = capsys.readouterr().out.strip().splitlines()
    assert status == 0
    assert len(lines) == 1
    assert str(out) in lines[0]
    gt = load_ground_truth(out)
    assert gt.hopping is False
    assert gt.seed == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ['ok']


@pytest.mark.parametrize('error', [KeyboardInterrupt, RuntimeError])
def test_interrupted_writing_leaves_no_directory_behind(tmp_path, monkeypatch, error):
    from rf_annotate_core.simulation import render

    calls = []

    def failing(self, t_world_camera, rng, *args):
        calls.append(1)
        if len(calls) == 2:
            raise error('stop')
        return original(self, t_world_camera, rng, *args)

    original = render.Renderer.render
    monkeypatch.setattr(render.Renderer, 'render', failing)
    with pytest.raises(error):
        write_recording(SceneConfig(n_frames=4, width=32, height=24), tmp_path / 'x',
                        progress=False)
    assert list(tmp_path.iterdir()) == []


def test_write_recording_raises_library_errors_for_bad_outputs(tmp_path):
    with pytest.raises(OutputError, match='does not exist'):
        write_recording(SceneConfig(n_frames=2, width=32, height=24), tmp_path / 'no' / 'bag',
                        progress=False)
    with pytest.raises(ConfigError, match='Unknown storage'):
        write_recording(SceneConfig(n_frames=2, width=32, height=24), tmp_path / 'bag',
                        storage='bag1', progress=False)


def test_bag_time_is_the_header_stamp_plus_a_small_delay_in_order(bag, decoded):
    from rosbags.highlevel import AnyReader

    for topic, items in decoded.items():
        for t, msg in items:
            header = msg.transforms[0].header if topic == TOPIC_TF_STATIC else msg.header
            delay = t - stamp_to_ns(header.stamp)
            assert 0 <= delay < 50_000_000, topic
    with AnyReader([bag], default_typestore=typestore()) as reader:
        times = [t for _, t, _ in reader.messages()]
        first = next(iter(reader.messages()))[0].topic
    assert times == sorted(times)
    assert first == TOPIC_TF_STATIC


def test_sigterm_while_writing_leaves_no_directory_behind(tmp_path, repo_root):
    import subprocess
    import sys
    import time

    cmd = [sys.executable, '-m', 'rf_annotate_core.cli', 'simulate', '--out',
           str(tmp_path / 'bag'), '--frames', '400', '--width', '64', '--height', '48',
           '--no-progress']
    proc = subprocess.Popen(cmd, cwd=repo_root, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob('.bag.*.partial/bag/*.mcap')) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.glob('.bag.*.partial'))
    proc.terminate()
    proc.communicate(timeout=60)
    assert proc.returncode == 128 + 15
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('name', ['free', 'touching', 'stacked'])
def test_shipped_bags_follow_the_contract_and_re_simulate_from_their_parameters(repo_root,
                                                                                name):
    from rosbags.highlevel import AnyReader

    bag = repo_root / 'bags' / name
    gt = load_ground_truth(bag)
    assert gt.clutter == name
    cfg = gt.config
    scene = simulate_scene(SceneConfig(
        clutter=cfg['clutter'], n_objects=cfg['n_objects'], n_untagged=cfg['n_untagged'],
        n_distractor_tags=cfg['n_distractor_tags'], n_frames=cfg['n_frames'], fps=cfg['fps'],
        width=cfg['width'], height=cfg['height'], hopping=cfg['hopping'], seed=cfg['seed'],
        appearance=cfg.get('appearance', 'plain')))
    assert 'appearance' not in cfg  # made with the plain simulator, which writes no such key
    assert [t.epc for t in scene.layout.tags] == gt.all_epcs
    assert np.array_equal(scene.frame_stamps_ns, gt.frame_stamps_ns)
    with AnyReader([bag], default_typestore=typestore()) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPIC_TYPES
        conns = [c for c in reader.connections if c.topic == TOPIC_TAG_READS]
        msgs: list[Any] = [reader.deserialize(raw, c.msgtype)
                           for c, _, raw in reader.messages(connections=conns)]
    n_reads = sum(len(m.reads) for m in msgs)
    assert n_reads == len(scene.reads)
    assert gt.masks().shape == (gt.n_frames, gt.intrinsics.height, gt.intrinsics.width)


def test_shipped_bags_stay_under_40_mb(repo_root):
    size = sum(p.stat().st_size for p in (repo_root / 'bags').rglob('*') if p.is_file())
    assert size < 40e6
