"""Known answers of the tagged-scene simulator: layout, path, rendering, depth noise, reader."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from rf_annotate_core import cli
from rf_annotate_core.conversions import tag_read_array_to_reads
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import apply, invert, look_at, project
from rf_annotate_core.ground_truth import load_ground_truth
from rf_annotate_core.simulation import (
    DepthNoiseConfig,
    ReaderConfig,
    Renderer,
    SceneConfig,
    SimObject,
    phase_model,
    read_probability,
    render_frames,
    simulate_scene,
    write_recording,
)
from rf_annotate_core.simulation.recording import TOPIC_TAG_READS
from rf_annotate_core.simulation.render import depth_sigma
from rf_annotate_core.simulation.rfid import hop_schedule, simulate_reads
from rf_annotate_core.simulation.scene import TagSpec, _Placed, polygon_gap
from rf_annotate_core.simulation.shapes import (
    BOWL_FLOOR_M,
    NEW_KINDS,
    bowl_inner_floor,
    shape_mesh,
)
from rf_annotate_core.simulation.trajectory import NS_PER_S, make_path, with_pan
from rf_annotate_core.types import CameraIntrinsics, wavelength

INTR = CameraIntrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)


def _small(**kwargs: Any) -> SceneConfig:
    """A scene config with small images and few frames (fast to simulate)."""
    return SceneConfig(**{'width': 160, 'height': 120, 'n_frames': 12, **kwargs})


def _box(size=(0.2, 0.2, 0.2), centre=(0.0, 0.0, 0.1), object_id=1) -> SimObject:
    t = np.eye(4)
    t[:3, 3] = centre
    return SimObject(object_id, 'cuboid', size, t, (200, 100, 50))


def _static_poses(t_world_antenna):
    def poses_at(stamps):
        return np.broadcast_to(t_world_antenna, (len(stamps), 4, 4)).copy()
    return poses_at


def _antenna_facing(position, target):
    """Antenna at ``position`` with its boresight (+x) pointing at ``target``."""
    optical = look_at(np.asarray(position, float), np.asarray(target, float))
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2] = optical[:3, 2], -optical[:3, 0], -optical[:3, 1]
    t[:3, 3] = position
    return t


def _footprints(scene):
    out = []
    for o in scene.layout.objects:
        t = o.t_world_object
        yaw = float(np.arctan2(t[1, 0], t[0, 0]))
        out.append(_Placed(o.kind, o.size, t[0, 3], t[1, 3], yaw, t[2, 3] - o.height / 2))
    return out


# --- configuration ---------------------------------------------------------------------------

@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'n_objects': 0}, 'at least 1'),
    ({'n_frames': 1}, 'at least 2'),
    ({'clutter': 'messy'}, 'unknown clutter level'),
    ({'seed': -1}, 'seed'),
    ({'n_objects': 15, 'n_untagged': 6}, 'at most 20 fit on the table'),
    ({'n_objects': 21}, '21 objects, tagged and untagged'),
])
def test_scene_config_rejects_impossible_parameters(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SceneConfig(**kwargs)


def test_scene_config_takes_20_objects_tagged_and_untagged():
    assert SceneConfig(n_objects=20).n_objects == 20
    assert SceneConfig(n_objects=14, n_untagged=6).n_untagged == 6


def test_cli_refuses_21_objects_in_one_line(tmp_path, capsys):
    status = cli.main(['simulate', '--out', str(tmp_path / 'bag'), '--objects', '21',
                       '--frames', '2', '--width', '32', '--height', '24', '--no-progress'])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1
    assert err[0].startswith('ERROR: ')
    assert 'at most 20 fit on the table' in err[0]
    assert list(tmp_path.iterdir()) == []


def test_intrinsics_scale_with_the_image_height():
    full, small = SceneConfig().intrinsics, SceneConfig(width=320, height=240).intrinsics
    assert full.fx == pytest.approx(615.0)
    assert small.fx == pytest.approx(307.5)
    assert abs(full.cx - 319.5) < 3
    assert abs(full.cy - 239.5) < 3


# --- layout ----------------------------------------------------------------------------------

def test_polygon_gap_of_two_squares_is_their_distance():
    a = _Placed('cuboid', (0.1, 0.1, 0.1), 0.0, 0.0, 0.0, 0.0).footprint()
    b = _Placed('cuboid', (0.1, 0.1, 0.1), 0.13, 0.0, 0.0, 0.0).footprint()
    c = _Placed('cuboid', (0.1, 0.1, 0.1), 0.05, 0.05, 0.3, 0.0).footprint()
    assert polygon_gap(a, b) == pytest.approx(0.03, abs=1e-9)
    assert polygon_gap(a, c) < 0


@pytest.mark.parametrize('n_objects', [5, 20])
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_free_scenes_keep_gaps_of_at_least_4_cm(seed, n_objects):
    scene = simulate_scene(_small(clutter='free', n_objects=n_objects, seed=seed))
    fps = [p.footprint() for p in _footprints(scene)]
    gaps = [polygon_gap(a, b) for i, a in enumerate(fps) for b in fps[i + 1:]]
    assert min(gaps) >= 0.04 - 1e-6


@pytest.mark.parametrize('n_objects', [5, 20])
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_touching_objects_each_touch_a_neighbour_without_overlap(seed, n_objects):
    scene = simulate_scene(_small(clutter='touching', n_objects=n_objects, seed=seed))
    fps = [p.footprint() for p in _footprints(scene)]
    for i, a in enumerate(fps):
        gaps = [polygon_gap(a, b) for j, b in enumerate(fps) if j != i]
        assert min(gaps) >= 0.0
        assert min(gaps) <= 0.003 + 1e-6


def test_touching_scenes_put_some_cuboids_side_by_side():
    aligned = 0
    for seed in range(4):
        scene = simulate_scene(_small(clutter='touching', n_objects=5, seed=seed))
        placed = [p for p in _footprints(scene) if p.kind == 'cuboid']
        for i, a in enumerate(placed):
            for b in placed[i + 1:]:
                dyaw = np.mod(a.yaw - b.yaw, np.pi / 2)
                near = polygon_gap(a.footprint(), b.footprint()) <= 0.003
                aligned += int(near and min(dyaw, np.pi / 2 - dyaw) < 1e-6)
    assert aligned >= 2


def _in_bowl(top, placed):
    """The bowl whose flat inner floor ``top`` stands on, footprint inside the floor."""
    for p in placed:
        if p.kind == 'bowl' and abs(p.z_bottom + BOWL_FLOOR_M - top.z_bottom) < 1e-6:
            reach = np.linalg.norm(top.footprint() - [p.x, p.y], axis=1).max()
            if reach <= bowl_inner_floor(p.size[0]) + 1e-9:
                return p
    return None


@pytest.mark.parametrize('n_objects', [5, 20])
@pytest.mark.parametrize('seed', [0, 1, 2])
@pytest.mark.parametrize('appearance', ['plain', 'textured'])
def test_stacked_scenes_rest_objects_on_others_not_aligned(seed, n_objects, appearance):
    scene = simulate_scene(_small(clutter='stacked', n_objects=n_objects, seed=seed,
                                  appearance=appearance))
    placed = _footprints(scene)
    table = min(p.z_bottom for p in placed)
    tops = [p for p in placed if p.z_bottom > table + 1e-6]
    assert tops
    for top in tops:
        if _in_bowl(top, placed) is not None:
            continue
        supports = [p for p in placed if abs(p.z_top - top.z_bottom) < 1e-6
                    and polygon_gap(p.footprint(), top.footprint()) < 0]
        assert supports
        assert supports[0].kind in ('cuboid', 'cylinder')
        s = supports[0]
        offset = np.hypot(top.x - s.x, top.y - s.y)
        dyaw = np.mod(top.yaw - s.yaw, np.pi / 2)
        assert offset > 1e-4 or min(dyaw, np.pi / 2 - dyaw) > np.radians(5)


def test_each_tagged_object_has_one_tag_on_its_side_surface():
    scene = simulate_scene(_small(clutter='free', n_objects=4, n_untagged=2, seed=3,
                                  appearance='plain'))
    tagged = [o for o in scene.layout.objects if o.epc is not None]
    assert len(tagged) == 4
    assert sum(o.epc is None for o in scene.layout.objects) == 2
    for o in tagged:
        assert o.tag_position is not None
        assert o.tag_normal is not None
        local = apply(invert(o.t_world_object), o.tag_position[None])[0]
        n_local = o.t_world_object[:3, :3].T @ o.tag_normal
        assert abs(n_local[2]) < 1e-9
        assert np.linalg.norm(n_local) == pytest.approx(1.0)
        if o.kind == 'cuboid':
            axis = int(np.argmax(np.abs(n_local)))
            assert abs(local[axis]) == pytest.approx(o.size[axis] / 2, abs=1e-9)
        else:
            assert np.hypot(local[0], local[1]) == pytest.approx(o.size[0], abs=1e-9)
        assert abs(local[2]) < o.height / 2


def test_epcs_are_24_upper_hex_unique_and_fixed_by_the_seed():
    a = simulate_scene(_small(n_objects=5, n_distractor_tags=2, seed=11))
    b = simulate_scene(_small(n_objects=5, n_distractor_tags=2, seed=11))
    c = simulate_scene(_small(n_objects=5, n_distractor_tags=2, seed=12))
    epcs = [t.epc for t in a.layout.tags]
    assert len(epcs) == len(set(epcs)) == 7
    assert all(len(e) == 24 and e == e.upper() and int(e, 16) >= 0 for e in epcs)
    assert epcs == [t.epc for t in b.layout.tags]
    assert epcs != [t.epc for t in c.layout.tags]


def test_world_frame_starts_at_the_trackers_first_pose():
    scene = simulate_scene(_small(seed=5))
    first = scene.motion.tracker_poses(scene.pose_stamps_ns[:1])[0]
    assert np.linalg.norm(first[:3, 3]) < 0.01
    assert scene.layout.table_normal == pytest.approx([0.0, 0.0, 1.0])


# --- scenes of up to 20 objects ---------------------------------------------------------------

def _in_room(scene, t_world_x):
    """A world-frame pose expressed in the scene's room frame (table axes, z up)."""
    return invert(scene.layout.t_world_room) @ t_world_x


def _slab(scene, name):
    return next(s for s in scene.layout.slabs if s.name == name)


@pytest.mark.parametrize('clutter', ['free', 'touching', 'stacked'])
def test_twenty_objects_stand_on_a_table_grown_to_hold_them(clutter):
    scene = simulate_scene(_small(clutter=clutter, n_objects=14, n_untagged=6, seed=4))
    objects = scene.layout.objects
    assert [o.id for o in objects] == list(range(1, 21))
    assert sum(o.epc is not None for o in objects) == 14
    table = _slab(scene, 'table')
    t_table = _in_room(scene, table.t_world_box)
    top = t_table[2, 3] + table.size[2] / 2
    half = np.array(table.size[:2]) / 2
    assert np.all(half >= np.array(scene.config.layout.table_size_m) / 2 - 1e-12)
    for o in objects:
        t = _in_room(scene, o.t_world_object)
        placed = _Placed(o.kind, o.size, t[0, 3], t[1, 3], float(np.arctan2(t[1, 0], t[0, 0])),
                         t[2, 3] - o.height / 2)
        inside = np.abs(placed.footprint() - t_table[:2, 3]) <= half - 0.05 + 1e-9
        assert np.all(inside), f'object {o.id} leaves the table top'
        assert placed.z_bottom >= top - 1e-9
    wall = _in_room(scene, _slab(scene, 'wall').t_world_box)
    assert wall[0, 3] > t_table[0, 3] + half[0] + 0.3


def test_scenes_of_up_to_12_objects_keep_the_configured_table_and_path():
    scene = simulate_scene(_small(clutter='free', n_objects=9, n_untagged=3, seed=2,
                                  n_frames=200))
    assert _slab(scene, 'table').size[:2] == scene.config.layout.table_size_m
    dist = np.linalg.norm(scene.camera_poses[:, :3, 3] - scene.layout.centre, axis=1)
    assert dist.min() >= 0.5 - 0.01
    assert dist.max() <= 1.0 + 0.01


def test_scenes_of_up_to_12_objects_do_not_pan():
    scene = simulate_scene(_small(clutter='touching', n_objects=12, seed=3))
    assert scene.motion.path.pan is None


@pytest.mark.parametrize(('appearance', 'elongation'), [('plain', 1.5), ('textured', 1.4)])
def test_free_20_object_scenes_pack_objects_in_a_band_with_gaps_of_4_to_5_cm_short_in_front(
        appearance, elongation):
    # Tall bottles and short bowls spread a textured band's tiers further back and front.
    for seed in range(3):
        scene = simulate_scene(_small(clutter='free', n_objects=20, seed=seed,
                                      appearance=appearance))
        placed = _footprints(scene)
        fps = [p.footprint() for p in placed]
        nearest = [min(polygon_gap(a, b) for j, b in enumerate(fps) if j != i)
                   for i, a in enumerate(fps)]
        assert min(nearest) >= 0.04 - 1e-6
        assert max(nearest) <= 0.05 + 1e-6
        xy = np.array([_in_room(scene, o.t_world_object)[:2, 3] for o in scene.layout.objects])
        assert np.ptp(xy[:, 1]) > elongation * np.ptp(xy[:, 0])
        heights = np.array([p.height for p in placed])
        short = heights < np.median(heights)
        assert xy[short, 0].mean() < xy[~short, 0].mean() - 0.05


def _seen_by_the_camera(scene, min_pixels):
    """Per frame: (20,) bools, object shows ``min_pixels`` ground-truth pixels; (20,) bools,
    its centre projects into the image; (20,) distances of the centres from the camera (m)."""
    intr = scene.intrinsics
    renderer = Renderer(scene.layout.objects, scene.layout.slabs, intr)
    centres = np.array([o.t_world_object[:3, 3] for o in scene.layout.objects])
    shown, inside, dist = [], [], []
    for cam in scene.camera_poses:
        ids = renderer.geometry(cam)[1]
        shown.append(np.bincount(ids, minlength=21)[1:21] >= min_pixels)
        points = apply(invert(cam), centres)
        uv, front = project(points, intr)
        inside.append(front & np.all((uv >= 0) & (uv <= [intr.width - 1, intr.height - 1]),
                                     axis=1))
        dist.append(np.linalg.norm(points, axis=1))
    return np.array(shown), np.array(inside), np.array(dist)


@pytest.mark.parametrize('clutter', ['free', 'touching', 'stacked'])
def test_a_20_object_recording_shows_each_object_in_30_percent_of_frames_within_1_3_m(clutter):
    # 100 frames at 7.5 Hz span the time of 200 frames at 15 Hz; 13 pixels at 160x120 are
    # 50 pixels at 320x240.
    scene = simulate_scene(SceneConfig(clutter=clutter, n_objects=20, seed=3, width=160,
                                       height=120, n_frames=100, fps=7.5))
    shown, inside, dist = _seen_by_the_camera(scene, min_pixels=13)
    share = shown.mean(axis=0)
    assert share.min() >= 0.3, f'objects {np.flatnonzero(share < 0.3) + 1} are seen too rarely'
    assert inside.any(axis=0).all()
    assert dist[inside].max() <= 1.3
    nearest = dist.min(axis=1)
    assert nearest.min() >= 0.3
    assert 0.5 <= np.median(nearest) <= 0.9
    assert set(scene.reads.epcs) == {o.epc for o in scene.layout.objects}


def test_a_20_object_path_pans_along_the_band_and_turns_outwards_at_its_ends():
    scene = simulate_scene(SceneConfig(clutter='free', n_objects=20, seed=1, width=160,
                                       height=120, n_frames=100, fps=7.5))
    eye, target = scene.motion.path.eye_and_target(scene.frame_stamps_ns)
    room = invert(scene.layout.t_world_room)
    eye, target = apply(room, eye), apply(room, target)
    ys = np.array([_in_room(scene, o.t_world_object)[1, 3] for o in scene.layout.objects])
    assert np.ptp(target[:, 1]) > 0.6 * np.ptp(ys)
    assert np.ptp(eye[:, 1]) < np.ptp(target[:, 1])
    dist = np.linalg.norm(eye - target, axis=1)
    assert dist.min() >= 0.7 - 0.01
    assert dist.max() <= 1.0 + 0.01
    speed = np.linalg.norm(np.diff(scene.camera_poses[:, :3, 3], axis=0), axis=1) * 7.5
    assert speed.max() < 0.6


def test_a_20_object_recording_shows_every_object_and_reads_every_tag(tmp_path):
    from rosbags.highlevel import AnyReader

    from rf_annotate_core.typestore import typestore

    # 30 frames at 2.5 Hz span most of the pan (12 s).
    cfg = SceneConfig(clutter='touching', n_objects=20, seed=1, width=224, height=168,
                      n_frames=30, fps=2.5)
    summary = write_recording(cfg, tmp_path / 'twenty', progress=False)
    gt = load_ground_truth(tmp_path / 'twenty')
    assert [o.id for o in gt.objects] == list(range(1, 21))
    masks = gt.masks()
    assert masks.shape == (30, 168, 224)
    pixels = np.array([(masks == i).sum(axis=(1, 2)).max() for i in range(1, 21)])
    assert pixels.min() >= 20, f'objects {np.flatnonzero(pixels < 20) + 1} are hardly seen'
    read: set[str] = set()
    with AnyReader([tmp_path / 'twenty'], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC_TAG_READS]
        for conn, _, raw in reader.messages(connections=conns):
            read |= set(tag_read_array_to_reads(reader.deserialize(raw, conn.msgtype)).epcs)
    assert len(gt.epcs) == 20
    assert read == set(gt.epcs)
    assert summary.n_tags_read == 20


# --- path and stamps -------------------------------------------------------------------------

def test_path_keeps_distance_sweeps_sideways_and_looks_at_the_centre():
    scene = simulate_scene(SceneConfig(n_frames=200, width=64, height=48, seed=2))
    cams = scene.camera_poses
    rel = cams[:, :3, 3] - scene.layout.centre
    dist = np.linalg.norm(rel, axis=1)
    assert dist.min() >= 0.5 - 0.01
    assert dist.max() <= 1.0 + 0.01
    assert dist.max() - dist.min() > 0.1
    azimuth = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    assert np.degrees(azimuth.max() - azimuth.min()) > 35
    off_axis = np.degrees(np.arccos(np.einsum('nd,nd->n', cams[:, :3, 2], -rel / dist[:, None])))
    assert off_axis.max() < 5.0
    speed = np.linalg.norm(np.diff(cams[:, :3, 3], axis=0), axis=1) * scene.config.fps
    assert speed.max() < 0.6


def test_a_pan_moves_the_look_at_point_from_one_end_and_turns_the_camera_outwards():
    path = make_path(start_ns=0, centre=np.zeros(3), t_world_room=np.eye(4),
                     rng=np.random.default_rng(0))
    panned = with_pan(path, amplitude_m=(0.1, 0.3), centre_m=(-0.05, 0.0),
                      rng=np.random.default_rng(1))
    stamps = np.arange(0, 28 * NS_PER_S, NS_PER_S // 20)
    _, still = path.eye_and_target(stamps)
    eye, target = panned.eye_and_target(stamps)
    pan = target - still
    assert pan[:, 2] == pytest.approx(np.zeros(len(stamps)), abs=1e-12)
    assert abs(pan[0, 1]) == pytest.approx(0.3, abs=1e-9)
    assert pan[:, 1].min() == pytest.approx(-0.3, abs=1e-3)
    assert pan[:, 1].max() == pytest.approx(0.3, abs=1e-3)
    assert pan[:, 0].min() >= -0.15 - 1e-9
    assert pan[:, 0].max() <= 0.05 + 1e-9
    assert np.ptp(pan[:, 0]) > 0.15
    assert np.corrcoef(eye[:, 1] - target[:, 1], pan[:, 1])[0, 1] < -0.9


def test_stamps_run_at_their_rates_and_poses_are_not_frame_aligned():
    scene = simulate_scene(_small())
    frame_dt = np.diff(scene.frame_stamps_ns) * 1e-9
    pose_dt = np.diff(scene.pose_stamps_ns) * 1e-9
    assert np.all(frame_dt > 0)
    assert np.allclose(frame_dt, 1 / 15, atol=0.002)
    assert np.all(pose_dt > 0)
    assert np.allclose(pose_dt, 1 / 200, atol=0.0005)
    assert scene.pose_stamps_ns[0] < scene.frame_stamps_ns[0]
    assert scene.pose_stamps_ns[-1] > scene.frame_stamps_ns[-1]
    assert not set(scene.frame_stamps_ns.tolist()) & set(scene.pose_stamps_ns.tolist())


def test_antenna_rides_8_to_12_cm_from_the_camera():
    scene = simulate_scene(_small())
    gap = np.linalg.norm(scene.antenna_poses[:, :3, 3] - scene.camera_poses[:, :3, 3], axis=1)
    assert np.all((gap >= 0.08) & (gap <= 0.12))
    assert np.allclose(gap, gap[0], atol=1e-9)


# --- rendering -------------------------------------------------------------------------------

def test_depth_on_a_box_face_matches_the_analytic_distance_within_the_noise():
    cfg = DepthNoiseConfig()
    renderer = Renderer([_box()], [], INTR, depth_noise=cfg)
    cam = look_at(np.array([-0.9, 0.0, 0.1]), np.array([0.0, 0.0, 0.1]))
    frame = renderer.render(cam, np.random.default_rng(0))
    face = frame.depth_true[100:140, 140:180]
    assert np.allclose(face, 0.8, atol=1e-5)
    measured = frame.depth[100:140, 140:180]
    valid = measured > 0
    assert valid.mean() > 0.97
    bound = 4 * float(depth_sigma(0.8, cfg)) + 0.001
    assert np.all(np.abs(measured[valid] - 0.8) <= bound)
    assert np.allclose(np.round(measured[valid] * 1000), measured[valid] * 1000, atol=1e-3)
    assert np.std(measured[valid]) == pytest.approx(float(depth_sigma(0.8, cfg)), rel=0.3)
    assert np.all(frame.ids[100:140, 140:180] == 1)


def test_depth_noise_grows_with_the_square_of_depth():
    cfg = DepthNoiseConfig(quantum_m=1e-6, edge_dropout=0.0, random_dropout=0.0)
    renderer = Renderer([_box((0.05, 3.0, 3.0), (0.0, 0.0, 0.0))], [], INTR, depth_noise=cfg)
    sig = []
    for d in (0.6, 1.2):
        cam = look_at(np.array([-d - 0.025, 0.0, 0.0]), np.zeros(3))
        depth = renderer.render(cam, np.random.default_rng(1)).depth
        sig.append(np.std(depth[depth > 0] - d))
    assert sig[1] / sig[0] == pytest.approx(4.0, rel=0.15)
    assert sig[0] == pytest.approx(0.0015 * 0.36, rel=0.15)


def test_depth_is_missing_beyond_3_m_in_shadow_bands_and_at_random_pixels():
    wall = _box((0.05, 6.0, 6.0), (1.5, 0.0, 0.0), object_id=2)
    post = _box((0.1, 0.1, 2.0), (0.0, 0.0, 0.0), object_id=1)
    far = _box((0.05, 6.0, 6.0), (3.5, 0.0, 0.0), object_id=3)
    renderer = Renderer([post, wall], [], INTR)
    cam = look_at(np.array([-1.0, 0.0, 0.0]), np.zeros(3))
    frame = renderer.render(cam, np.random.default_rng(2))
    row_ids, row = frame.ids[120], frame.depth[120]
    post_cols = np.flatnonzero(row_ids == 1)
    left_edge, right_edge = int(post_cols[0]), int(post_cols[-1])
    assert (row[left_edge - 9:left_edge - 1] == 0).mean() > 0.8
    assert (row[right_edge + 3:right_edge + 11] > 0).mean() > 0.8
    wall_px = (frame.ids == 2) & (frame.depth_true > 0)
    wall_px[:, left_edge - 40:left_edge + 60] = False
    assert 0.001 < (frame.depth[wall_px] == 0).mean() < 0.03
    far_frame = Renderer([far], [], INTR).render(cam, np.random.default_rng(3))
    assert np.all(far_frame.depth_true > 3.0)
    assert np.all(far_frame.depth == 0)


def test_depth_at_an_edge_is_missing_or_lies_between_the_near_and_far_surface():
    wall = _box((0.05, 6.0, 6.0), (1.0, 0.0, 0.0), object_id=2)
    post = _box((0.1, 0.1, 2.0), (0.0, 0.0, 0.0), object_id=1)
    renderer = Renderer([post, wall], [], INTR)
    cam = look_at(np.array([-1.0, 0.0, 0.0]), np.zeros(3))
    flying = 0
    for seed in range(3):
        frame = renderer.render(cam, np.random.default_rng(seed))
        cols = np.flatnonzero(frame.ids[120] == 1)
        edge = frame.depth[60:180, cols[-1]:cols[-1] + 2]
        valid = edge[edge > 0]
        assert np.all((valid > 0.95 - 0.01) & (valid < 1.975 + 0.02))
        assert (edge == 0).mean() > 0.3
        flying += int(np.sum((valid > 0.97) & (valid < 1.95)))
    assert flying > 0


def test_ground_truth_masks_agree_with_the_projected_geometry():
    scene = simulate_scene(SceneConfig(clutter='free', n_objects=4, seed=4, width=320,
                                       height=240, n_frames=3))
    frame = next(render_frames(scene))
    cam, intr = scene.camera_poses[0], scene.intrinsics
    checked = 0
    for o in scene.layout.objects:
        top = apply(o.t_world_object, np.array([[0.0, 0.0, o.height / 2]]))
        cam_pt = apply(invert(cam), top)
        uv_top, _ = project(cam_pt, intr)
        u, v = uv_top[0]
        ui, vi = int(np.rint(u)), int(np.rint(v))
        if 0 <= ui < intr.width and 0 <= vi < intr.height and abs(
                frame.depth_true[vi, ui] - cam_pt[0, 2]) < 0.003:
            assert frame.ids[vi, ui] == o.id
            checked += 1
        if o.kind in NEW_KINDS:
            vertices = shape_mesh(o.kind, o.size).vertices
            half = np.abs(vertices).max(axis=0)
        else:
            half = (np.array(o.size) / 2 if o.kind == 'cuboid'
                    else np.array([o.size[0], o.size[0], o.size[1] / 2]))
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                            for sz in (-1, 1)]) * half
        uv, _ = project(apply(invert(cam), apply(o.t_world_object, corners)), intr)
        vs, us = np.nonzero(frame.ids == o.id)
        if us.size:
            assert us.min() >= uv[:, 0].min() - 1
            assert us.max() <= uv[:, 0].max() + 1
            assert vs.min() >= uv[:, 1].min() - 1
            assert vs.max() <= uv[:, 1].max() + 1
    assert checked >= 2
    assert set(np.unique(frame.ids)) <= {0} | {o.id for o in scene.layout.objects}


def test_rendering_is_deterministic_for_a_seed():
    scene = simulate_scene(SceneConfig(clutter='stacked', seed=9, width=96, height=72,
                                       n_frames=2))
    a, b = next(render_frames(scene)), next(render_frames(scene))
    assert np.array_equal(a.color, b.color)
    assert np.array_equal(a.depth, b.depth)


# --- reader ----------------------------------------------------------------------------------

def test_phase_model_wraps_at_pi_with_a_quarter_wavelength_period():
    f = 915_250
    lam = float(wavelength(f))
    d = np.array([0.5, 0.5 + lam / 4, 0.5 + lam / 8])
    p = phase_model(d, f, 0.3)
    assert p[0] == pytest.approx(p[1], abs=1e-9)
    assert np.mod(p[2] - p[0], np.pi) == pytest.approx(np.pi / 2, abs=1e-9)
    assert np.all((p >= 0) & (p < np.pi))


def test_phase_of_a_tag_follows_the_phase_model_on_a_fixed_channel():
    cfg = ReaderConfig(outlier_share=0.0, bump_rate_hz=0.0, dropout_rate_hz=0.0)
    tag = TagSpec('30' + 'A' * 22, np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    start, span = 10**18, 4 * 10**9

    def moving(stamps):
        x = 0.2 + 0.3 * (np.asarray(stamps) - start) / span
        poses = np.tile(_antenna_facing([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]), (len(stamps), 1, 1))
        poses[:, 0, 3] = x
        return poses

    reads, _ = simulate_reads([tag], start, start + span, moving, hopping=False,
                              rng=np.random.default_rng(0), config=cfg)
    assert len(reads) > 100
    assert set(reads.frequency_khz.tolist()) == {915_250}
    assert np.all((reads.phase >= 0) & (reads.phase < reads.phase_period))
    d = 1.0 - moving(reads.stamp_ns)[:, 0, 3]
    residual = np.mod(reads.phase - phase_model(d, reads.frequency_khz, 0.0), np.pi)
    offset = np.angle(np.mean(np.exp(2j * residual))) / 2
    circ = np.angle(np.exp(2j * (residual - offset))) / 2
    assert np.std(circ) == pytest.approx(0.1, abs=0.03)
    assert np.max(np.abs(circ)) < 0.5


def test_phase_with_multipath_still_follows_the_model_in_most_reads():
    tag = TagSpec('30' + 'B' * 22, np.array([0.8, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    antenna = _antenna_facing([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    reads, _ = simulate_reads([tag], 0, 10 * 10**9, _static_poses(antenna), hopping=False,
                              rng=np.random.default_rng(1))
    residual = np.mod(reads.phase - phase_model(0.8, 915_250, 0.0), np.pi)
    offset = np.angle(np.mean(np.exp(2j * residual))) / 2
    circ = np.abs(np.angle(np.exp(2j * (residual - offset))) / 2)
    assert np.median(circ) < 0.12
    assert 0.01 < np.mean(circ > 0.5) < 0.25


def test_hopping_covers_most_of_the_50_fcc_channels():
    cfg = ReaderConfig()
    schedule = hop_schedule(0, 20 * 10**9, hopping=True, config=cfg, rng=np.random.default_rng(0))
    dwell = np.diff(schedule.start_ns) * 1e-9
    assert np.all((dwell >= 0.2) & (dwell <= 0.4))
    assert len(set(schedule.frequency_khz.tolist())) >= 45
    assert set(schedule.frequency_khz.tolist()) <= set(range(902_750, 927_251, 500))
    assert np.any(np.abs(np.diff(schedule.channel[:50])) > 1)
    tag = TagSpec('30' + 'C' * 22, np.array([0.7, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    antenna = _antenna_facing([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    reads, _ = simulate_reads([tag], 0, 20 * 10**9, _static_poses(antenna), hopping=True,
                              rng=np.random.default_rng(0))
    assert len(set(reads.frequency_khz.tolist())) >= 40


def test_read_probability_drops_when_the_tag_faces_away_or_leaves_the_beam():
    antenna = _antenna_facing([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    pos = np.array([0.8, 0.0, 0.0])
    facing = read_probability(pos, np.array([-1.0, 0.0, 0.0]), antenna)[0]
    side = read_probability(pos, np.array([0.0, 1.0, 0.0]), antenna)[0]
    away = read_probability(pos, np.array([1.0, 0.0, 0.0]), antenna)[0]
    assert facing > 0.9
    assert away < 0.5 * facing
    assert away < side < facing
    behind = _antenna_facing([0.0, 0.0, 0.0], [-1.0, 0.0, 0.0])
    assert read_probability(pos, np.array([-1.0, 0.0, 0.0]), behind)[0] < 0.2
    far = read_probability(np.array([4.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), antenna)[0]
    assert far < facing


def test_reads_of_a_facing_tag_arrive_at_tens_to_150_per_second_and_away_fewer():
    antenna = _antenna_facing([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    tags = [TagSpec(f'30{i:022X}', np.array([0.7, 0.1 * i, 0.0]), np.array([-1.0, 0.0, 0.0]))
            for i in range(4)]
    tags.append(TagSpec('30' + 'F' * 22, np.array([0.7, -0.1, 0.0]), np.array([1.0, 0.0, 0.0])))
    reads, _ = simulate_reads(tags, 0, 10 * 10**9, _static_poses(antenna), hopping=True,
                              rng=np.random.default_rng(3))
    rate = {t.epc: np.sum(reads.epc == t.epc) / 10.0 for t in tags}
    facing = [rate[t.epc] for t in tags[:4]]
    assert all(10 <= r <= 160 for r in facing)
    assert rate[tags[4].epc] < 0.6 * np.mean(facing)
    assert np.all(np.diff(reads.stamp_ns) >= 0)
    assert set(reads.antenna.tolist()) == {1}
    assert np.all((reads.rssi <= -20) & (reads.rssi >= -100))


def test_dropouts_leave_gaps_of_half_a_second_or_more():
    tag = TagSpec('30' + 'D' * 22, np.array([0.7, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    antenna = _antenna_facing([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    reads, _ = simulate_reads([tag], 0, 60 * 10**9, _static_poses(antenna), hopping=True,
                              rng=np.random.default_rng(4))
    gaps = np.diff(reads.stamp_ns) * 1e-9
    assert np.sum(gaps > 0.45) >= 2
    assert gaps.max() < 4.5


def test_simulated_scene_reads_every_tagged_object():
    scene = simulate_scene(SceneConfig(n_objects=4, seed=1, width=64, height=48, n_frames=90))
    assert set(scene.reads.epcs) >= {o.epc for o in scene.layout.objects}
    seconds = (scene.batch_stamps_ns[-1] - scene.first_ns) * 1e-9
    assert 10 < len(scene.reads) / seconds / 4 < 160
