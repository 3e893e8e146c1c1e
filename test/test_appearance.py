"""Known answers of the textured look: artwork, new shapes, room, depth faults, plain identity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_erosion, binary_fill_holes

from rf_annotate_core import cli
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import apply, invert, look_at, project
from rf_annotate_core.ground_truth import load_ground_truth
from rf_annotate_core.simulation import SceneConfig, SimObject, simulate_scene, write_recording
from rf_annotate_core.simulation.artwork import Artwork, ArtworkConfig, draw_artwork
from rf_annotate_core.simulation.recording import render_frames
from rf_annotate_core.simulation.render import (
    DepthFaultConfig,
    DepthNoiseConfig,
    Renderer,
    TexturedLook,
)
from rf_annotate_core.simulation.scene import Slab
from rf_annotate_core.simulation.sequence import TEXTURED_FIELDS
from rf_annotate_core.simulation.shapes import (
    BOWL_FLOOR_M,
    NEW_KINDS,
    ShapeConfig,
    mug_handle,
    revolve,
    shape_mesh,
    tag_on_outer,
)
from rf_annotate_core.types import CameraIntrinsics

INTR = CameraIntrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
LOOK = TexturedLook()
QUIET = DepthNoiseConfig(random_dropout=0.0, edge_dropout=0.0, edge_flying=0.0)
"""Depth noise without holes of its own, so that holes are the textured look's faults."""


def _pose(centre, yaw=0.0):
    t = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = centre
    return t


def _flat(rgb, gloss=0.0, shininess=40.0) -> Artwork:
    """An unprinted look of one colour."""
    return Artwork('plain', rgb, (rgb,) * 8, gloss=gloss, shininess=shininess)


def _messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.highlevel import AnyReader

    from rf_annotate_core.typestore import typestore

    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


def _files(bag: Path) -> dict[str, bytes]:
    return {str(p.relative_to(bag)): p.read_bytes() for p in sorted(bag.rglob('*'))
            if p.is_file()}


# --- plain stays plain ----------------------------------------------------------------------

def test_cli_plain_writes_exactly_what_an_explicit_plain_config_writes(tmp_path):
    args = ['--clutter', 'stacked', '--seed', '3', '--objects', '4', '--distractors', '1',
            '--frames', '3', '--width', '64', '--height', '48', '--no-progress']
    assert cli.main(['simulate', '--out', str(tmp_path / 'cli'), '--plain', *args]) == 0
    cfg = SceneConfig(clutter='stacked', seed=3, n_objects=4, n_distractor_tags=1, n_frames=3,
                      width=64, height=48, appearance='plain')
    write_recording(cfg, tmp_path / 'api', progress=False)
    # Textured parameters must not reach a plain scene: extreme ones change nothing.
    odd = SceneConfig(clutter='stacked', seed=3, n_objects=4, n_distractor_tags=1, n_frames=3,
                      width=64, height=48, appearance='plain',
                      shapes=ShapeConfig(cylinder_to_new=1.0, cuboid_to_new=1.0),
                      artwork=ArtworkConfig(printed_share=0.0, dark_share=1.0),
                      depth_faults=DepthFaultConfig(dark_albedo=1.0, dark_dropout=1.0))
    write_recording(odd, tmp_path / 'odd', progress=False)
    assert cli.main(['simulate', '--out', str(tmp_path / 'tex'), *args]) == 0
    plain, api, other = (_files(tmp_path / n) for n in ('cli', 'api', 'odd'))
    a, b, c, t = (_messages(tmp_path / n) for n in ('cli', 'api', 'odd', 'tex'))
    assert a == b == c
    assert (tmp_path / 'cli' / 'ground_truth' / 'masks.npz').read_bytes() == (
        tmp_path / 'odd' / 'ground_truth' / 'masks.npz').read_bytes()
    assert plain['ground_truth/scene.json'] == api['ground_truth/scene.json'] == other[
        'ground_truth/scene.json']
    gt = load_ground_truth(tmp_path / 'cli')
    assert not set(TEXTURED_FIELDS) & set(gt.config)
    assert {o.kind for o in gt.objects} <= {'cuboid', 'cylinder'}
    textured = load_ground_truth(tmp_path / 'tex')
    assert textured.config['appearance'] == 'textured'
    assert [m for _, m in t['/camera/camera/color/image_raw']] != [
        m for _, m in a['/camera/camera/color/image_raw']]


def test_a_plain_scene_has_no_artwork_finishes_or_chairs_and_textured_draws_do_not_move_it():
    plain = simulate_scene(SceneConfig(clutter='free', seed=8, n_objects=5, n_frames=3,
                                       width=64, height=48, appearance='plain'))
    again = simulate_scene(SceneConfig(clutter='free', seed=8, n_objects=5, n_frames=3,
                                       width=64, height=48, appearance='plain',
                                       artwork=ArtworkConfig(colours=(6, 6))))
    assert all(o.artwork is None for o in plain.layout.objects)
    assert all(s.finish == '' for s in plain.layout.slabs)
    assert {s.name for s in plain.layout.slabs} == {'table', 'leg', 'floor', 'wall'}
    assert [o.epc for o in plain.layout.objects] == [o.epc for o in again.layout.objects]
    assert np.array_equal(plain.camera_poses, again.camera_poses)


# --- configuration --------------------------------------------------------------------------

@pytest.mark.parametrize(('build', 'match'), [
    (lambda: SceneConfig(appearance='shiny'), "unknown appearance 'shiny'"),
    (lambda: ShapeConfig(bowl_height_m=(0.09, 0.05)), 'bowl_height_m'),
    (lambda: ShapeConfig(new_weights=(0.0, 0.0, 0.0)), 'new_weights'),
    (lambda: ShapeConfig(chairs=(2, 1)), 'chairs'),
    (lambda: ArtworkConfig(printed_share=1.5), 'printed_share = 1.5'),
    (lambda: ArtworkConfig(colours=(1, 3)), 'colours'),
    (lambda: DepthFaultConfig(patch_px=0.0), 'patch_px'),
    (lambda: DepthFaultConfig(grazing_deg=95.0), 'grazing_deg'),
])
def test_textured_configs_refuse_impossible_values_naming_them(build, match):
    with pytest.raises(ConfigError, match=match):
        build()


# --- artwork --------------------------------------------------------------------------------

def _face_on_box(art: Artwork | None, seed: int = 0):
    """A 20 cm box whose +x face fills the middle of the view, 0.6 m away, face-on."""
    obj = SimObject(1, 'cuboid', (0.2, 0.2, 0.2), _pose((0.0, 0.0, 0.0)), (170, 120, 60),
                    artwork=art)
    renderer = Renderer([obj], [], INTR, textured=LOOK if art is not None else None)
    cam = look_at(np.array([0.7, 0.0, 0.0]), np.zeros(3))
    frame = renderer.render(cam, np.random.default_rng(seed), np.random.default_rng(seed + 1))
    inner = binary_erosion(frame.ids == 1, iterations=4)
    return frame, inner


def _colour_clusters(rgb: np.ndarray, min_share: float = 0.02) -> int:
    """Colours (32 levels per channel) holding ``min_share`` of the pixels."""
    q = (rgb.astype(np.int64) // 32) @ np.array([64, 8, 1])
    counts = np.bincount(q, minlength=512)
    return int((counts >= min_share * rgb.shape[0]).sum())


def _strong_edges(img: np.ndarray, inner: np.ndarray, jump: float = 60.0) -> float:
    """Share of ``inner`` pixels with a colour step of more than ``jump`` levels to a
    neighbour (max over channels)."""
    f = img.astype(np.float64)
    dx = np.abs(np.diff(f, axis=1)).max(axis=2)[:-1, :]
    dy = np.abs(np.diff(f, axis=0)).max(axis=2)[:, :-1]
    step = np.maximum(dx, dy) > jump
    return float(step[inner[:-1, :-1]].mean())


def test_printed_faces_show_several_colours_and_strong_inner_edges_plain_faces_do_not():
    cfg = ArtworkConfig(printed_share=1.0, dark_share=0.0, glossy_share=0.0)
    clusters, edges = [], []
    for seed in range(10):
        art = draw_artwork(np.random.default_rng([seed, 99]), 'cuboid', cfg)
        assert art.finish == 'printed'
        frame, inner = _face_on_box(art)
        clusters.append(_colour_clusters(frame.color[inner]))
        edges.append(_strong_edges(frame.color, inner))
    plain, inner = _face_on_box(None)
    flat, flat_inner = _face_on_box(_flat((170, 120, 60)))
    # Printed: at least 3 colours and 1 % of strong steps inside one face in 8 of 10 designs.
    assert sum(c >= 3 for c in clusters) >= 8, clusters
    assert sum(e >= 0.01 for e in edges) >= 8, edges
    for frame, mask in ((plain, inner), (flat, flat_inner)):
        assert _colour_clusters(frame.color[mask]) <= 2
        assert _strong_edges(frame.color, mask) < 0.002


def test_textured_scenes_print_most_objects_with_some_dark_glossy_and_new_shapes():
    objects = [o for seed in range(30) for o in simulate_scene(SceneConfig(
        clutter='free', seed=seed, n_objects=4, n_untagged=1, n_frames=2, width=32,
        height=24)).layout.objects]
    printed = np.mean([o.artwork.finish == 'printed' for o in objects])
    assert 0.7 <= printed <= 0.9
    dark = [o for o in objects if o.artwork.dark]
    assert 0.05 <= len(dark) / len(objects) <= 0.3
    assert all(o.color == o.artwork.base for o in objects)
    assert all(max(o.color) / 255 < 0.12 for o in dark)
    assert 0.15 <= np.mean([o.artwork.gloss > 0 for o in objects]) <= 0.6
    kinds = {o.kind for o in objects}
    assert kinds == {'cuboid', 'cylinder', 'bowl', 'mug', 'bottle'}
    for o in objects:
        if o.artwork.finish == 'printed':
            assert len({c for e in o.artwork.main for c in e.colors} | {o.artwork.base}) >= 2


# --- shapes ---------------------------------------------------------------------------------

def _o3d_mesh(data):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(data.vertices),
                                     o3d.utility.Vector3iVector(data.triangles))


def test_revolve_closes_a_profile_that_starts_and_ends_on_the_axis():
    r, h = 0.05, 0.1
    closed = revolve(np.array([[0.0, 0.0], [r, 0.0], [r, h], [0.0, h]]), segments=64)
    mesh = _o3d_mesh(closed)
    assert mesh.is_watertight()
    polygon = 0.5 * 64 * r * r * np.sin(2 * np.pi / 64)
    assert mesh.get_volume() == pytest.approx(polygon * h, rel=1e-9)
    tube = revolve(np.array([[r, 0.0], [r, h]]), segments=32)
    assert tube.triangles.shape == (64, 3)
    assert not _o3d_mesh(tube).is_watertight()
    with pytest.raises(ConfigError, match='profile'):
        revolve(np.array([[0.0, 0.0]]))


@pytest.mark.parametrize('kind', NEW_KINDS)
def test_new_shapes_are_closed_outward_meshes_of_their_drawn_sizes(kind):
    from rf_annotate_core.simulation.shapes import draw_new_shape

    cfg = ShapeConfig(new_weights={'bowl': (1, 0, 0), 'mug': (0, 1, 0),
                                   'bottle': (0, 0, 1)}[kind])
    rng = np.random.default_rng(3)
    for _ in range(5):
        got, size = draw_new_shape(rng, cfg)
        assert got == kind
        diameter, height = 2 * size[0], size[1]
        data = shape_mesh(kind, size)
        lo, hi = data.vertices.min(axis=0), data.vertices.max(axis=0)
        assert hi[2] - lo[2] == pytest.approx(height, abs=1e-9)
        assert np.hypot(*data.vertices[:, :2].T).max() <= (
            mug_handle(*size).reach + 1e-9 if kind == 'mug' else size[0] + 1e-9)
        if kind == 'bowl':
            assert 0.12 <= diameter <= 0.18
            assert 0.05 <= height <= 0.08
        elif kind == 'mug':
            assert 0.07 <= diameter <= 0.09
            assert 0.08 <= height <= 0.10
            assert 0.025 <= hi[0] - size[0] <= 0.05  # the handle sticks out 2.5-5 cm
        else:
            assert 0.18 <= height <= 0.26
        if kind != 'mug':
            mesh = _o3d_mesh(data)
            assert mesh.is_watertight()
            assert mesh.get_volume() > 0  # outward triangles


@pytest.mark.parametrize('kind', NEW_KINDS)
def test_tags_of_new_shapes_lie_on_their_outer_surface(kind):
    import open3d as o3d

    rng = np.random.default_rng(11)
    for size in ((0.07, 0.065), (0.04, 0.09), (0.035, 0.22)):
        data = shape_mesh(kind, size)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(_o3d_mesh(data)))
        for _ in range(20):
            point, normal = tag_on_outer(kind, size, rng)
            dist = scene.compute_distance(o3d.core.Tensor(point[None].astype(np.float32)))
            assert float(dist.numpy()[0]) < 0.002
            assert np.dot(normal[:2], point[:2]) > 0  # facing away from the axis
            # From 2 cm out along the normal the first surface met is the tag's.
            start = point + 0.02 * normal
            ray = np.concatenate([start, -normal])[None].astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(ray))['t_hit'].numpy()[0]
            assert hit == pytest.approx(0.02, abs=0.002)
            if kind == 'mug':
                assert abs(np.arctan2(point[1], point[0])) > np.radians(55)  # not the handle


def test_tags_of_a_textured_scene_lie_on_their_objects_outer_surface():
    import open3d as o3d

    checked = 0
    for seed in range(12):
        scene = simulate_scene(SceneConfig(clutter='free', seed=seed, n_objects=5, n_frames=2,
                                           width=32, height=24))
        for o in scene.layout.objects:
            if o.kind not in NEW_KINDS or o.tag_position is None:
                continue
            local = apply(invert(o.t_world_object), o.tag_position[None])[0]
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
                _o3d_mesh(shape_mesh(o.kind, o.size))))
            d = rc.compute_distance(o3d.core.Tensor(local[None].astype(np.float32)))
            assert float(d.numpy()[0]) < 0.002
            checked += 1
    assert checked >= 5


# --- masks of the new shapes ----------------------------------------------------------------

def _floor_slab() -> Slab:
    return Slab('floor', (3.0, 3.0, 0.02), _pose((0.0, 0.0, -0.01)), (120, 120, 120),
                'concrete', 1)


def test_a_bowls_mask_has_a_hole_free_outline_and_its_inside_is_the_bowl():
    size = (0.08, 0.065)
    bowl = SimObject(1, 'bowl', size, _pose((0.0, 0.0, size[1] / 2)), (200, 60, 40),
                     artwork=_flat((200, 60, 40)))
    renderer = Renderer([bowl], [_floor_slab()], INTR, textured=LOOK)
    cam = look_at(np.array([-0.35, 0.05, 0.45]), np.array([0.0, 0.0, 0.03]))
    frame = renderer.render(cam, np.random.default_rng(0))
    mask = frame.ids == 1
    assert mask.sum() > 3000
    assert np.array_equal(binary_fill_holes(mask), mask)
    floor_centre = np.array([[0.0, 0.0, BOWL_FLOOR_M]])
    uv, _ = project(apply(invert(cam), floor_centre), INTR)
    u, v = np.rint(uv[0]).astype(int)
    assert frame.ids[v, u] == 1
    expected = apply(invert(cam), floor_centre)[0, 2]
    assert frame.depth_true[v, u] == pytest.approx(expected, abs=0.003)  # sees the inner floor
    rim = np.array([[0.08 * np.cos(a), 0.08 * np.sin(a), 0.0645] for a in np.linspace(
        0, 2 * np.pi, 24, endpoint=False)])
    uv_rim, _ = project(apply(invert(cam), rim), INTR)
    for u, v in np.rint(uv_rim).astype(int):
        assert mask[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].any()


def test_a_mugs_handle_pixels_carry_the_mugs_id_and_its_loop_shows_what_lies_behind():
    size = (0.04, 0.09)
    mug = SimObject(1, 'mug', size, _pose((0.0, 0.0, size[1] / 2)), (40, 90, 200),
                    artwork=_flat((40, 90, 200)))
    wall = Slab('wall', (0.02, 3.0, 3.0), _pose((0.0, 1.0, 0.0), np.pi / 2), (220, 220, 210),
                'paint', 2)
    renderer = Renderer([mug], [wall, _floor_slab()], INTR, textured=LOOK)
    cam = look_at(np.array([0.02, -0.45, 0.06]), np.array([0.02, 0.0, 0.05]))
    frame = renderer.render(cam, np.random.default_rng(0))
    h = mug_handle(*size)
    outer = np.array([[h.centre_x + h.major + 0.5 * h.thickness, 0.0, h.centre_z],
                      [h.centre_x + h.major * np.cos(0.7), 0.0,
                       h.centre_z + h.major * np.sin(0.7)]])
    hole = np.array([[h.centre_x + 0.45 * h.major, 0.0, h.centre_z]])
    to_cam = invert(cam)
    for p in outer:
        (u, v), = np.rint(project(apply(to_cam, p[None]), INTR)[0])
        assert frame.ids[int(v), int(u)] == 1, 'handle pixel without the mug id'
    (u, v), = np.rint(project(apply(to_cam, hole), INTR)[0])
    assert frame.ids[int(v), int(u)] == 0  # the wall through the handle
    assert frame.depth_true[int(v), int(u)] > 0.9
    # Every handle triangle's pixels are the mug's: ray-cast ids agree with the part lookup.
    _, ids, _, geom = renderer.geometry(cam)
    assert np.all(ids[geom == 0] == 1)


def test_a_stacked_scene_holds_a_can_in_a_bowl_as_two_objects():
    scene = simulate_scene(SceneConfig(clutter='stacked', seed=4, n_objects=5, n_frames=2,
                                       width=320, height=240))
    objects = scene.layout.objects
    bowl = next(o for o in objects if o.kind == 'bowl')
    bottom = bowl.t_world_object[2, 3] - bowl.height / 2
    inside = [o for o in objects if o is not bowl and abs(
        o.t_world_object[2, 3] - o.height / 2 - bottom - BOWL_FLOOR_M) < 1e-9]
    assert len(inside) == 1
    can = inside[0]
    assert np.hypot(*(can.t_world_object[:2, 3] - bowl.t_world_object[:2, 3])) < bowl.size[0]
    frame = next(render_frames(scene))
    assert (frame.ids == bowl.id).sum() > 200
    assert (frame.ids == can.id).sum() > 200


# --- room -----------------------------------------------------------------------------------

def test_textured_rooms_have_a_floor_a_wall_and_chairs_standing_on_the_floor_as_background():
    seen_chair = 0
    for seed in range(4):
        scene = simulate_scene(SceneConfig(clutter='free', seed=seed, n_objects=3, n_frames=40,
                                           width=160, height=120))
        slabs = scene.layout.slabs
        names = [s.name for s in slabs]
        assert {'table', 'leg', 'floor', 'wall', 'skirting'} <= set(names)
        assert names.count('chair') in (6, 12)  # 4 legs, seat and back rail per chair
        room = invert(scene.layout.t_world_room)
        for s in slabs:
            assert s.finish in ('wood', 'carpet', 'concrete', 'paint', 'metal')
        legs = [s for s in slabs if s.name == 'chair' and s.size[0] < 0.05 and s.size[1] < 0.05]
        assert len(legs) in (4, 8)
        for leg in legs:
            z = (room @ leg.t_world_box)[2, 3] - leg.size[2] / 2
            assert z == pytest.approx(0.0, abs=1e-9)
        renderer = Renderer(scene.layout.objects, slabs, scene.intrinsics, textured=LOOK)
        chair_geoms = [len(scene.layout.objects) + i for i, n in enumerate(names) if n == 'chair']
        for cam in scene.camera_poses[::4]:
            _, ids, _, geom = renderer.geometry(cam)
            on_chair = np.isin(geom, chair_geoms)
            assert np.all(ids[on_chair] == 0)
            seen_chair += int(on_chair.sum() > 20)
    assert seen_chair >= 3


def test_floor_and_table_textures_vary_where_the_plain_room_is_flat():
    def spread(appearance):
        scene = simulate_scene(SceneConfig(clutter='free', seed=2, n_objects=2, n_frames=2,
                                           width=160, height=120, appearance=appearance))
        frame = next(render_frames(scene))
        table = binary_erosion(frame.ids == 0, iterations=3) & (frame.depth_true > 0)
        g = frame.color[table].astype(np.float64).mean(axis=1)
        return float(np.std(np.abs(np.diff(g))))

    assert spread('textured') > 2 * spread('plain')


# --- depth faults ---------------------------------------------------------------------------

def _two_boxes(albedos, seed):
    """Boxes of the given grey albedos side by side, their front faces 0.8 m away, seen
    face-on; the share of each front face's inner pixels without depth."""
    objects = [SimObject(i + 1, 'cuboid', (0.1, 0.12, 0.2), _pose((0.0, 0.14 * i - 0.07 * (
        len(albedos) - 1), 0.0)), (g, g, g), artwork=_flat((g, g, g)))
        for i, g in enumerate(round(255 * a) for a in albedos)]
    renderer = Renderer(objects, [], INTR, depth_noise=QUIET, textured=LOOK)
    cam = look_at(np.array([-0.85, 0.0, 0.0]), np.zeros(3))
    frame = renderer.render(cam, np.random.default_rng(seed), np.random.default_rng(seed + 50))
    front = np.abs(frame.depth_true - 0.8) < 0.002
    return [float((frame.depth[binary_erosion((frame.ids == i + 1) & front, iterations=2)]
                   == 0).mean()) for i in range(len(albedos))]


def test_dark_objects_lose_more_depth_than_bright_ones_at_the_same_distance():
    losses = np.array([_two_boxes((0.03, 0.08, 0.14, 0.6), seed) for seed in range(8)])
    mean = losses.mean(axis=0)
    # Expected (defaults): 0.64, 0.45, 0.23, 0 of the pixels; margins of 0.08 between steps.
    assert mean[0] > mean[1] + 0.08 > mean[2] + 0.16 > mean[3] + 0.24
    assert mean[3] < 0.01
    assert mean[0] == pytest.approx(0.75 * (0.2 - 0.03) / 0.2, abs=0.12)


def _cylinder_view(gloss, azimuth_deg, seed=0):
    art = _flat((90, 140, 200), gloss=gloss, shininess=60.0)
    can = SimObject(1, 'cylinder', (0.05, 0.2), _pose((0.0, 0.0, 0.0)), (90, 140, 200),
                    artwork=art)
    renderer = Renderer([can], [], INTR, depth_noise=QUIET, textured=LOOK)
    a = np.radians(180.0 + azimuth_deg)
    eye = np.array([0.6 * np.cos(a), 0.6 * np.sin(a), 0.1])
    cam = look_at(eye, np.zeros(3))
    frame = renderer.render(cam, np.random.default_rng(seed), np.random.default_rng(seed + 9))
    return frame, cam


def _azimuth(frame, cam, sel):
    """Circular mean object azimuth (deg) of the selected pixels, from their true depth."""
    v, u = np.nonzero(sel)
    z = frame.depth_true[v, u]
    pts = np.stack([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z], axis=1)
    world = apply(cam, pts)
    a = np.arctan2(world[:, 1], world[:, 0])
    return float(np.degrees(np.arctan2(np.sin(a).mean(), np.cos(a).mean())))


def test_glossy_highlights_move_with_the_view_and_blind_the_depth_camera():
    peaks = []
    for azimuth in (0.0, 40.0):
        glossy, cam = _cylinder_view(0.8, azimuth)
        matte, _ = _cylinder_view(0.0, azimuth)
        body = binary_erosion(glossy.ids == 1, iterations=2)
        excess = glossy.color.astype(float).mean(axis=2) - matte.color.astype(float).mean(axis=2)
        excess[~body] = -1e9
        top = body & (excess >= np.percentile(excess[body], 97))
        assert excess[top].mean() > 40  # a highlight, not a tint
        peaks.append(_azimuth(glossy, cam, top))
        brightest = body & (excess >= np.percentile(excess[body], 99))
        assert (glossy.depth[brightest] == 0).mean() > 0.7
        assert (matte.depth[brightest] == 0).mean() < 0.05
    # The highlight follows the camera, which moved 40 degrees round the can.
    assert np.mod(peaks[1] - peaks[0], 360) == pytest.approx(40, abs=12)


def test_grazing_surfaces_lose_depth_in_patches_and_facing_ones_do_not():
    board = SimObject(1, 'cuboid', (0.02, 2.0, 2.0), _pose((0.0, 0.0, 0.0)), (180, 180, 180),
                      artwork=_flat((180, 180, 180)))
    renderer = Renderer([board], [], INTR, depth_noise=QUIET, textured=LOOK)
    facing = renderer.render(look_at(np.array([-0.8, 0.0, 0.0]), np.zeros(3)),
                             np.random.default_rng(0), np.random.default_rng(1))
    a = np.radians(82.0)
    eye = np.array([-0.8 * np.cos(a), -0.8 * np.sin(a), 0.0])
    grazing = renderer.render(look_at(eye, np.zeros(3)), np.random.default_rng(0),
                              np.random.default_rng(1))
    f_mask = binary_erosion(facing.ids == 1, iterations=3)
    g_mask = binary_erosion(grazing.ids == 1, iterations=3)
    assert (facing.depth[f_mask] == 0).mean() < 0.01
    holes = (grazing.depth == 0) & g_mask
    rate = holes[g_mask].mean()
    assert rate > 0.2
    # Patches: a hole's right-hand neighbour is a hole far more often than chance.
    both = holes[:, :-1] & holes[:, 1:] & g_mask[:, 1:]
    assert both.sum() / max(holes[:, :-1].sum(), 1) > min(0.95, 2 * rate)
