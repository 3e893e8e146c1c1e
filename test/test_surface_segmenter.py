"""Known answers for the ``surface`` segmenter on rendered textured tabletops.

Each scene is rendered by the simulator's textured renderer (printed artwork, D435-like
depth noise and dropouts) from fixed views; the answer is the number of instances that
cover each object and what else they cover. An object counts as found whole when one
instance covers at least ``WHOLE`` of its visible pixels and no other instance covers more
than ``PIECE`` of them; two objects are kept apart when no instance covers more than
``PIECE`` of both.
"""

from __future__ import annotations

import numpy as np
import pytest

from rf_annotate_core.geometry import look_at, transform_from
from rf_annotate_core.segmentation import make_segmenter
from rf_annotate_core.simulation.artwork import (
    N_PARTS,
    PART_CAP,
    PART_INNER,
    PART_RIM,
    PART_TOP,
    Artwork,
    ArtworkConfig,
    draw_artwork,
)
from rf_annotate_core.simulation.render import DepthNoiseConfig, Renderer, TexturedLook
from rf_annotate_core.simulation.scene import SimObject, Slab
from rf_annotate_core.types import CameraIntrinsics, RGBDFrame

WHOLE = 0.8
PIECE = 0.1
TABLE_Z = 0.75
INTR = CameraIntrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
PRINTED = ArtworkConfig(printed_share=1.0, dark_share=0.0, glossy_share=0.0)


def _standing(kind: str, size: tuple[float, ...], xy: tuple[float, float], base: float,
              yaw: float = 0.0) -> np.ndarray:
    """Pose of an object standing upright at ``xy`` on a surface at height ``base``."""
    height = size[2] if kind == 'cuboid' else size[1]
    return transform_from([xy[0], xy[1], base + height / 2],
                          [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])


def _object(oid: int, kind: str, size: tuple[float, ...], xy: tuple[float, float],
            base: float = TABLE_Z, yaw: float = 0.0, seed: int = 0) -> SimObject:
    pose = _standing(kind, size, xy, base, yaw)
    art = draw_artwork(np.random.default_rng([seed, oid]), kind, PRINTED)
    return SimObject(oid, kind, size, pose, (128, 128, 128), artwork=art)


def _plain(oid: int, kind: str, size: tuple[float, ...], xy: tuple[float, float],
           colour: tuple[int, int, int], base: float = TABLE_Z,
           parts: dict[int, tuple[int, int, int]] | None = None) -> SimObject:
    """An unprinted object of one colour (``parts``: part code -> another colour)."""
    colours = [colour] * N_PARTS
    for part, c in (parts or {}).items():
        colours[part] = c
    return SimObject(oid, kind, size, _standing(kind, size, xy, base), colour,
                     artwork=Artwork('plain', colour, tuple(colours)))


def _room() -> list[Slab]:
    table = Slab('table', (1.4, 1.0, 0.04), transform_from([0, 0, TABLE_Z - 0.02], [0, 0, 0, 1]),
                 (150, 105, 70), finish='wood', pattern_seed=3)
    floor = Slab('floor', (6.0, 6.0, 0.02), transform_from([0, 0, -0.01], [0, 0, 0, 1]),
                 (90, 90, 95), finish='carpet', pattern_seed=4)
    return [table, floor]


def _views(objects: list[SimObject], azimuths_deg: list[float], distance: float = 0.75,
           elevation_deg: float = 40.0, seed: int = 0) -> list[tuple[RGBDFrame, np.ndarray]]:
    renderer = Renderer(objects, _room(), INTR, depth_noise=DepthNoiseConfig(),
                        textured=TexturedLook(artwork=PRINTED))
    centre = np.mean([o.t_world_object[:3, 3] for o in objects], axis=0)
    centre[2] = TABLE_Z + 0.05
    out = []
    for k, az in enumerate(np.deg2rad(azimuths_deg)):
        el = np.deg2rad(elevation_deg)
        eye = centre + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                            np.sin(el)])
        pose = look_at(eye, centre)
        view = renderer.render(pose, np.random.default_rng([seed, k]))
        out.append((RGBDFrame(k, 0, view.color, view.depth, INTR, pose, pose), view.ids))
    return out


def _cover(labels: np.ndarray, ids: np.ndarray, oid: int) -> np.ndarray:
    """Share of object ``oid``'s pixels under each instance 1..N (index 0: none)."""
    mine = labels[ids == oid]
    return np.bincount(mine, minlength=int(labels.max()) + 1) / max(mine.size, 1)


def _whole(labels: np.ndarray, ids: np.ndarray, oid: int) -> bool:
    share = np.sort(_cover(labels, ids, oid)[1:])[::-1]
    return share.size > 0 and share[0] >= WHOLE and (share.size == 1 or share[1] <= PIECE)


def _apart(labels: np.ndarray, ids: np.ndarray, a: int, b: int) -> bool:
    share_a, share_b = _cover(labels, ids, a)[1:], _cover(labels, ids, b)[1:]
    n = min(share_a.size, share_b.size)
    return not np.any((share_a[:n] > PIECE) & (share_b[:n] > PIECE))


@pytest.fixture(scope='module')
def segmenter():
    return make_segmenter('surface')


def test_a_printed_box_is_one_instance_from_every_side(segmenter):
    box = _object(1, 'cuboid', (0.16, 0.1, 0.2), (0.0, 0.0), yaw=0.3, seed=1)
    for frame, ids in _views([box], [0, 90, 180, 270]):
        labels = segmenter.segment(frame)
        assert _whole(labels, ids, 1), f'view {frame.index}: {_cover(labels, ids, 1)}'


def test_a_cylinder_with_a_wrapped_label_is_one_instance(segmenter):
    can = _object(1, 'cylinder', (0.04, 0.14), (0.0, 0.0), seed=2)
    for frame, ids in _views([can], [20, 200]):
        labels = segmenter.segment(frame)
        assert _whole(labels, ids, 1), f'view {frame.index}: {_cover(labels, ids, 1)}'


def test_a_mug_with_its_handle_is_one_instance(segmenter):
    mug = _object(1, 'mug', (0.04, 0.095), (0.0, 0.0), seed=3)
    for frame, ids in _views([mug], [60, 120], distance=0.6):  # handle to the side
        labels = segmenter.segment(frame)
        assert _whole(labels, ids, 1), f'view {frame.index}: {_cover(labels, ids, 1)}'


def test_two_touching_boxes_of_different_print_meeting_at_a_concave_seam_are_two(segmenter):
    # side by side, the low one turned a little and further forward, so that no faces are
    # flush (a flush seam is where only colour could tell them apart)
    tall = _object(1, 'cuboid', (0.12, 0.12, 0.2), (0.0, -0.061), seed=4)
    low = _object(2, 'cuboid', (0.12, 0.1, 0.1), (0.035, 0.066), yaw=0.25, seed=5)
    for frame, ids in _views([tall, low], [45, 70]):
        assert _two_apart(segmenter.segment(frame), ids), f'view {frame.index}'


def test_a_can_just_in_front_of_a_taller_can_is_two(segmenter):
    # 3 cm apart in depth: at the near can's outline the cut pixels of the far can's surface
    # lie beside a scrap of the near can, and must not make a seam between the two
    back = _object(1, 'cylinder', (0.045, 0.22), (0.0, 0.0), seed=11)
    front = _object(2, 'cylinder', (0.035, 0.11), (0.045 + 0.03 + 0.035, 0.02), seed=12)
    for frame, ids in _views([back, front], [0, -20], distance=0.8, elevation_deg=30):
        assert _two_apart(segmenter.segment(frame), ids), f'view {frame.index}'


def test_a_small_cube_beside_a_box_is_found_apart_from_it(segmenter):
    # 5 cm, some 600 pixels of 320x240: above the least object area (31 pixels here) and
    # the least extent (4 cm), so neither drops it; a 3 cm cube falls under the extent
    box = _object(1, 'cuboid', (0.12, 0.1, 0.15), (0.0, 0.0), seed=15)
    cube = _object(2, 'cuboid', (0.05, 0.05, 0.05), (0.0, 0.1), yaw=0.5, seed=16)
    for frame, ids in _views([box, cube], [0, 60], distance=0.8, elevation_deg=45.0):
        labels = segmenter.segment(frame)
        assert _cover(labels, ids, 2)[1:].max() >= 0.75, f'view {frame.index}: cube'
        assert _apart(labels, ids, 1, 2), f'view {frame.index}'
    big = make_segmenter('surface', min_area_fraction=0.01)  # 768 pixels: the cube is lost
    [(frame, ids), _] = _views([box, cube], [0, 60], distance=0.8, elevation_deg=45.0)
    assert _cover(big.segment(frame), ids, 2)[1:].max(initial=0.0) < 0.75


def _box_on_box() -> list[SimObject]:
    lower = _object(1, 'cuboid', (0.2, 0.16, 0.1), (0.0, 0.0), seed=6)
    upper = _object(2, 'cuboid', (0.1, 0.08, 0.08), (0.01, 0.0), base=TABLE_Z + 0.1, yaw=0.4,
                    seed=7)
    return [lower, upper]


def _two_apart(labels: np.ndarray, ids: np.ndarray) -> bool:
    return _whole(labels, ids, 1) and _whole(labels, ids, 2) and _apart(labels, ids, 1, 2)


def test_a_box_standing_on_a_box_is_two(segmenter):
    [(frame, ids)] = _views(_box_on_box(), [60])
    assert _two_apart(segmenter.segment(frame), ids)


def test_a_box_standing_on_a_box_seen_square_on_is_two(segmenter):
    [(frame, ids)] = _views(_box_on_box(), [0])
    assert _two_apart(segmenter.segment(frame), ids)


def test_a_can_on_a_low_box_whose_top_is_hidden_is_not_joined_to_it(segmenter):
    # seen from 8 degrees up, the can hides the box's top: the two meet at a concave seam
    # between the can and the box's front face, whose footprint is a thin strip that the can
    # stands behind (a surface held up by another is not its part). The box's 5 cm front face
    # itself may come out in pieces at this angle; only the can and the seam are checked.
    box = _object(1, 'cuboid', (0.19, 0.075, 0.05), (0.0, 0.0), seed=13)
    can = _object(2, 'cylinder', (0.046, 0.11), (0.0, 0.0), base=TABLE_Z + 0.05, seed=14)
    for frame, ids in _views([box, can], [-10, 0, 10], distance=0.7, elevation_deg=8.0):
        labels = segmenter.segment(frame)
        assert _whole(labels, ids, 2), f'view {frame.index}: can {_cover(labels, ids, 2)}'
        assert _apart(labels, ids, 1, 2), f'view {frame.index}'


def test_two_plain_boxes_standing_flush_are_parted_by_their_colours(segmenter):
    # side by side, front faces and tops flush: only colour tells them apart (without
    # parting by uniform colours they are one instance from every one of these views)
    left = _plain(1, 'cuboid', (0.12, 0.1, 0.14), (0.0, -0.05), (170, 45, 40))
    right = _plain(2, 'cuboid', (0.12, 0.1, 0.14), (0.0, 0.05), (45, 80, 170))
    geometry_only = make_segmenter('surface', uniform_cover=0.0)
    for frame, ids in _views([left, right], [0, 25, -25]):
        assert _two_apart(segmenter.segment(frame), ids), f'view {frame.index}'
        assert not _apart(geometry_only.segment(frame), ids, 1, 2), f'view {frame.index}'


def test_a_plain_box_standing_flush_on_another_is_parted_by_their_colours(segmenter):
    # the same footprint, so each stands over the other's; seen square on (0 degrees) the
    # upper one's footprint is too thin a strip to tell, and they stay one
    lower = _plain(1, 'cuboid', (0.14, 0.12, 0.1), (0.0, 0.0), (60, 150, 60))
    upper = _plain(2, 'cuboid', (0.14, 0.12, 0.08), (0.0, 0.0), (200, 180, 50),
                   base=TABLE_Z + 0.1)
    geometry_only = make_segmenter('surface', uniform_cover=0.0)
    for frame, ids in _views([lower, upper], [30, 60], elevation_deg=30.0):
        assert _two_apart(segmenter.segment(frame), ids), f'view {frame.index}'
        assert not _apart(geometry_only.segment(frame), ids, 1, 2), f'view {frame.index}'


def test_lids_caps_and_insides_of_another_colour_stay_with_their_object(segmenter):
    # a lid and a cap lie over their object's footprint without the height of an object
    # standing there; a mug's white inside is concave
    white, metal = (236, 235, 228), (170, 172, 180)
    can = _plain(1, 'cylinder', (0.035, 0.12), (0.0, 0.1), (40, 90, 160),
                 parts={PART_TOP: metal})
    bottle = _plain(2, 'bottle', (0.035, 0.2), (-0.12, 0.0), (40, 120, 60),
                    parts={PART_CAP: (200, 40, 40)})
    mug = _plain(3, 'mug', (0.04, 0.095), (0.12, 0.0), (60, 60, 170),
                 parts={PART_INNER: white, PART_RIM: white})
    for frame, ids in _views([can, bottle, mug], [90, 180, 270], distance=0.8,
                             elevation_deg=50.0):
        labels = segmenter.segment(frame)
        for oid in (1, 2, 3):
            assert _whole(labels, ids, oid), f'view {frame.index}: {oid} {_cover(labels, ids, oid)}'


def test_colour_groups_are_large_uniform_pieces_of_different_colours():
    from rf_annotate_core.segmentation.surface import SurfaceConfig, _colour_groups

    cfg = SurfaceConfig()
    mine = np.ones((40, 60), dtype=bool)
    edges = np.zeros_like(mine)
    edges[:, 29:31] = True  # a colour edge down the middle
    rng = np.random.default_rng(3)
    two = np.zeros((40, 60, 3), dtype=np.uint8)
    two[:, :30] = (170, 45, 40)
    two[:, 30:] = (45, 80, 170)
    two = np.clip(two + rng.normal(0, 2, two.shape), 0, 255).astype(np.uint8)  # sensor noise
    groups = _colour_groups(mine, edges, two, cfg, min_area=20)
    assert groups is not None
    near, n = groups
    assert n == 2
    assert len(np.unique(near[:, :29])) == 1
    assert len(np.unique(near[:, 31:])) == 1
    assert near[0, 0] != near[0, -1]
    # one colour in light and shade (a top face and a side) is one group: nothing to part
    shaded = two.copy()
    shaded[:, 30:] = (two[:, :30].astype(np.float32) * 0.6).astype(np.uint8)
    assert _colour_groups(mine, edges, shaded, cfg, min_area=20) is None
    # print: the pieces are not uniform (lettering on the band)
    printed = two.copy()
    printed[::3, 35:55:2] = (250, 250, 250)
    assert _colour_groups(mine, edges, printed, cfg, min_area=20) is None
    # too little of the object in large pieces: many small ones between edges
    speckled = edges.copy()
    speckled[::4, :] = True
    speckled[:, ::4] = True
    assert _colour_groups(mine, speckled, two, cfg, min_area=20) is None


@pytest.mark.xfail(strict=True, reason="the can meets the bowl's inner floor where depth is "
                   'continuous and the floor is concave: the can is joined to the bowl')
def test_a_bowl_with_a_can_inside_is_two(segmenter):
    bowl = _object(1, 'bowl', (0.08, 0.07), (0.0, 0.0), seed=8)
    can = _object(2, 'cylinder', (0.03, 0.12), (0.0, 0.0), base=TABLE_Z + 0.006, seed=9)
    for frame, ids in _views([bowl, can], [0, 120], distance=0.6, elevation_deg=50.0):
        labels = segmenter.segment(frame)
        assert _whole(labels, ids, 2), f'view {frame.index}: can {_cover(labels, ids, 2)}'
        assert _cover(labels, ids, 1)[1:].max() >= 0.7, f'view {frame.index}: bowl'
        assert _apart(labels, ids, 1, 2)


def test_a_bowls_inside_is_not_a_taller_can_standing_behind_it(segmenter):
    # a can touching the bowl's far rim, a box beside them: seen over the near rim, the bowl's
    # inside meets the can more than the bowl's own outside, whose top it shares; the can
    # rises 8 cm above it. Before inside_host_rise_m the inside joined the can (as its
    # inside, or as a concave appendage of it) in 3 of these 6 views (measured)
    for seed in range(3):
        bowl = _object(1, 'bowl', (0.07, 0.06), (0.0, 0.0), seed=10 + seed)
        can = _object(2, 'cylinder', (0.03, 0.14), (-0.101, 0.0), seed=20 + seed)
        box = _object(3, 'cuboid', (0.1, 0.12, 0.16), (-0.03, 0.135), seed=30 + seed)
        views = _views([bowl, can, box], [0, 20], distance=0.6, elevation_deg=45.0, seed=seed)
        for frame, ids in views:
            labels = segmenter.segment(frame)
            where = f'seed {seed} view {frame.index}'
            assert _apart(labels, ids, 1, 2), f'{where}: {_cover(labels, ids, 1)}'
            assert _apart(labels, ids, 1, 3), where
            assert _whole(labels, ids, 2), where


def test_scraps_of_a_mugs_inside_still_join_the_mug():
    # textured free scene 41, frame 20: low scraps of the mug's inside (1-2 cm across, 3-4
    # cm high under its 10 cm rim) link its pieces as appendages; the taller-neighbour rule
    # is for insides of inside_min_extent_m or more, else the mug came out in three pieces
    # (0.45 / 0.38 / 0.09 of it, measured)
    from rf_annotate_core.simulation import SceneConfig, simulate_scene
    from rf_annotate_core.simulation.recording import _render, _renderer

    cfg = SceneConfig(clutter='free', seed=41, n_objects=4, n_untagged=1, n_frames=100,
                      width=640, height=480, appearance='textured')
    scene = simulate_scene(cfg)
    pose = scene.camera_poses[20]
    view = _render(_renderer(scene), cfg, pose, 20)
    frame = RGBDFrame(20, 0, view.color, view.depth, scene.intrinsics, pose, pose)
    assert scene.layout.objects[4].kind == 'mug'
    for minimum, whole in ((0.025, True), (0.0, False)):
        labels = make_segmenter('surface', inside_min_extent_m=minimum).segment(frame)
        assert bool(_whole(labels, view.ids, 5)) is whole, (minimum, _cover(labels, view.ids, 5))


def test_the_surface_segmenter_is_registered_and_names_a_wrong_option():
    from rf_annotate_core.errors import ConfigError
    from rf_annotate_core.segmentation import SurfaceConfig, SurfaceSegmenter

    seg = make_segmenter('surface', max_rows=0, seam_angle_deg=12.0)
    assert isinstance(seg, SurfaceSegmenter)
    assert seg.config == SurfaceConfig(max_rows=0, seam_angle_deg=12.0)
    with pytest.raises(ConfigError, match=r"Unknown surface segmenter options \['seam_angel'\]"):
        make_segmenter('surface', seam_angel=12.0)
    with pytest.raises(ConfigError, match='max_rows must be >= 0'):
        SurfaceConfig(max_rows=-1)
    with pytest.raises(ConfigError, match='scrap_share must be >= 0'):
        SurfaceConfig(scrap_share=-0.1)
    with pytest.raises(ConfigError, match='inside_host_rise_m must be >= 0'):
        SurfaceConfig(inside_host_rise_m=-0.01)


def test_pixel_sizes_scale_with_the_rows_and_a_frame_without_a_plane_gives_no_instances():
    from rf_annotate_core.segmentation import SurfaceConfig

    half = SurfaceConfig().scaled_to(240)
    assert (half.crease_step_px, half.neck_px, half.regrow_radius_px) == (2, 2, 3)
    assert SurfaceConfig().scaled_to(480) == SurfaceConfig()
    blank = RGBDFrame(0, 0, np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.float32),
                      CameraIntrinsics(60.0, 60.0, 31.5, 23.5, 64, 48), np.eye(4), np.eye(4))
    labels = make_segmenter('surface').segment(blank)
    assert labels.shape == (48, 64)
    assert labels.dtype == np.int32
    assert labels.max() == 0


def _found(labels: np.ndarray, ids: np.ndarray, oid: int) -> float:
    """Share of object ``oid``'s pixels under its best instance."""
    return float(_cover(labels, ids, oid)[1:].max(initial=0.0))


def test_a_small_low_scrap_is_dropped_and_a_large_low_tray_kept(segmenter):
    # 240 rows: the scrap (a 5 x 3.5 x 2 cm box, about 250 px) stays under 0.5 % of the
    # image and 4 cm over the table; the tray (24 x 16 x 3 cm) is as low but large
    box = _object(1, 'cuboid', (0.1, 0.08, 0.12), (-0.12, 0.0), seed=10)
    scrap = _object(2, 'cuboid', (0.05, 0.035, 0.02), (0.14, 0.05), seed=11)
    tray = _object(3, 'cuboid', (0.24, 0.16, 0.03), (0.05, -0.22), seed=12)
    keep_all = make_segmenter('surface', scrap_fraction=0.0)
    for frame, ids in _views([box, scrap, tray], [250, 290], distance=0.8):
        assert 0 < np.count_nonzero(ids == 2) < 0.005 * ids.size, f'view {frame.index}'
        labels = segmenter.segment(frame)
        assert _whole(labels, ids, 1), f'view {frame.index}: box {_cover(labels, ids, 1)}'
        assert _found(labels, ids, 3) >= WHOLE, f'view {frame.index}: tray'
        assert _found(labels, ids, 2) <= PIECE, f'view {frame.index}: the scrap was kept'
        # the same frame without the rule: the scrap is an instance of its own
        assert _found(keep_all.segment(frame), ids, 2) >= 0.5, f'view {frame.index}'


def test_label_quantiles_are_each_labels_sorted_values_picked_low():
    from rf_annotate_core.segmentation.surface import _label_quantile

    rng = np.random.default_rng(4)
    labels = rng.integers(0, 40, (60, 80)).astype(np.int32)
    labels[labels == 7] = 0  # an absent label
    values = np.round(rng.normal(size=labels.shape), 1).astype(np.float32)  # many ties
    for q in (0.0, 0.02, 0.5, 0.9, 1.0):
        got = _label_quantile(labels, values, q)
        assert np.isnan(got[0])
        assert np.isnan(got[7])
        for k in range(1, 40):
            if k == 7:
                continue
            v = np.sort(values[labels == k])
            assert got[k] == v[int(np.floor(q * (v.size - 1)))], (q, k)


def test_thin_strips_are_dropped_and_thick_parts_kept():
    from rf_annotate_core.segmentation.surface import _drop_thin

    labels = np.zeros((40, 60), dtype=np.int32)
    labels[5:25, 5:25] = 1  # 20 x 20: its middle lies 10 px from its outline
    labels[5:25, 25:27] = 2  # a 2-px strip along label 1
    labels[30:32, 5:55] = 3  # a 2-px strip alone
    labels[30:40, 40:60] = 4  # touches the image's edge: the edge is no outline
    out = _drop_thin(labels, 3.0)
    assert set(np.unique(out)) == {0, 1, 4}
    assert np.array_equal(out == 1, labels == 1)


def _blobs(seed: int, shape: tuple[int, int] = (70, 90), n: int = 12) -> np.ndarray:
    """Random labels: discs, strips and specks, some touching, some at the image's edge."""
    rng = np.random.default_rng(seed)
    labels = np.zeros(shape, dtype=np.int32)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    for k in range(1, n + 1):
        cy, cx = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        ry, rx = rng.uniform(0.5, 12, 2)
        labels[((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1] = k
    return labels


def test_thin_parts_are_those_the_distance_transform_finds_thin():
    # _drop_thin erodes by a disc instead of computing every distance: the same labels as
    # the Euclidean distance to the outline, at whole and fractional thresholds
    from scipy import ndimage

    from rf_annotate_core.segmentation.surface import _drop_thin

    for seed in range(4):
        labels = _blobs(seed)
        edge = np.zeros(labels.shape, dtype=bool)
        for a, b, sa, sb in ((labels[:-1], labels[1:], edge[:-1], edge[1:]),
                             (labels[:, :-1], labels[:, 1:], edge[:, :-1], edge[:, 1:])):
            sa |= a != b
            sb |= a != b
        inner = ndimage.distance_transform_edt(~edge)
        for t in (1.0, 1.5, 2.0, 2.5, 3.0, 4.2):
            thick = np.zeros(int(labels.max()) + 1)
            np.maximum.at(thick, labels.ravel(), inner.ravel())
            keep = thick >= t
            keep[0] = False
            want = np.where(keep[labels], labels, 0)
            assert np.array_equal(_drop_thin(labels, t), want), (seed, t)
        assert 0 < np.count_nonzero(_drop_thin(labels, 3.0)) < np.count_nonzero(labels)


def test_speckles_are_filled_as_the_whole_image_filters_fill_them():
    # _fill_speckle looks at the windows of the candidates only: the same depths and the
    # same filled pixels as the window filters over the whole image (pixels beyond the image
    # at depth 0, so a window over the edge never agrees)
    from scipy import ndimage

    from rf_annotate_core.segmentation.surface import SurfaceConfig, _fill_speckle

    cfg = SurfaceConfig()
    rng = np.random.default_rng(2)
    z = (0.6 + 0.002 * np.arange(60)[:, None] + 0.001 * np.arange(80)).astype(np.float32)
    z[20:40, 30:55] -= np.float32(0.15)  # a box in front: a depth edge
    valid = rng.random(z.shape) > 0.25
    valid[45:55, 5:20] = False  # a hole larger than the window
    z = np.where(valid, z + rng.normal(0, 0.001, z.shape).astype(np.float32), np.float32(0))
    weight = ndimage.uniform_filter(valid.astype(np.float32), size=5, mode='constant')
    mean = ndimage.uniform_filter(z, size=5, mode='constant') / np.maximum(weight, 1e-6)
    hi = ndimage.maximum_filter(z, size=5, mode='constant')
    lo = -ndimage.maximum_filter(np.where(valid, -z, -np.inf), size=5, mode='constant')
    limit = cfg.depth_edge_m + cfg.depth_edge_per_m2 * hi * hi
    fill = ~valid & (weight >= cfg.speckle_share) & (hi - lo <= limit)
    got_z, got_valid = _fill_speckle(z, valid, cfg)
    assert np.array_equal(got_valid, valid | fill)
    assert np.array_equal(got_z, np.where(fill, mean, z).astype(np.float32))
    assert got_z.dtype == np.float32
    assert 0 < fill.sum() < (~valid).sum()  # some filled; the edges and the hole not


@pytest.fixture(scope='module')
def traced():
    """The stages of one rendered frame of two printed boxes and a bowl (its scene, points,
    normals, patches and surfaces)."""
    from rf_annotate_core.segmentation.resolution import decimate_frame
    from rf_annotate_core.segmentation.surface import (
        SurfaceConfig,
        _min_sizes,
        _prepare,
        _segment_scene,
    )

    objects = [_object(1, 'cuboid', (0.12, 0.08, 0.10), (0.0, 0.0)),
               _object(2, 'cuboid', (0.08, 0.08, 0.14), (0.10, 0.0), yaw=0.4),
               _object(3, 'bowl', (0.14, 0.06), (-0.02, 0.14))]
    frame, _ids = _views(objects, [30.0])[0]
    prepared = _prepare(decimate_frame(frame, 1), SurfaceConfig().scaled_to(240))
    assert prepared is not None
    scene, _box, cfg = prepared
    trace: dict = {}
    _segment_scene(scene, cfg, *_min_sizes(cfg, frame.depth.size), trace=trace)
    assert int(trace['patches'].max()) > 3
    return scene, cfg, trace


def test_seams_of_joined_patches_read_through_a_label_map_are_those_found_afresh(traced):
    # the second round of joins reads the first round's pixel pairs through the union's
    # label map instead of finding the pairs again
    from rf_annotate_core.segmentation.surface import _seam_pairs, _seams

    scene, cfg, trace = traced
    patches, pts, normals = trace['patches'], trace['pts'], trace['normals']
    n = int(patches.max())
    rng = np.random.default_rng(0)
    pairs = _seam_pairs(patches, scene, cfg)
    for _ in range(3):
        lut = np.r_[0, rng.integers(1, max(2, n // 2), n)]  # patches joined at random
        joined = lut[patches].astype(np.int32)
        want = _seams(_seam_pairs(joined, scene, cfg), np.arange(joined.max() + 1), pts,
                      normals, cfg)
        got = _seams(pairs, lut, pts, normals, cfg)
        assert got.keys() == want.keys()
        assert len(got) > 0
        for key, seam in got.items():
            other = want[key]
            assert (seam.continuous, seam.jump, seam.concave) == (
                other.continuous, other.jump, other.concave), key
            assert np.array_equal(seam.pixels_a, other.pixels_a)
            assert np.array_equal(seam.pixels_b, other.pixels_b)


def test_every_labels_bulge_at_once_is_each_ones_bulge(traced):
    from rf_annotate_core.segmentation.surface import _bulge, _bulges

    scene, _cfg, trace = traced
    for labels in (trace['patches'], trace['surfaces'], trace['kept']):
        got = _bulges(labels, trace['pts'], trace['normals'], scene.valid)
        assert got[0] == 0.0
        for k in range(1, int(labels.max()) + 1):
            want = _bulge(labels == k, trace['pts'], trace['normals'], scene.valid)
            assert abs(got[k] - want) <= 1e-4, k
    # the bowl's inside is concave, and something is convex
    got = _bulges(trace['surfaces'], trace['pts'], trace['normals'], scene.valid)
    assert got.min() < -0.1 < 0.1 < got.max()


def test_a_union_renumbers_like_relabelling_the_joined_roots():
    from rf_annotate_core.segmentation.cues import relabel
    from rf_annotate_core.segmentation.surface import _union, _union_lut

    labels = _blobs(5, n=20)
    labels[labels == 4] = 0  # an absent label
    pairs = [(1, 2), (3, 5), (5, 9), (12, 2), (20, 19)]
    roots = np.arange(21)
    for a, b in pairs:  # joined into the smallest label of each group
        ra, rb = roots[a], roots[b]
        roots[roots == max(ra, rb)] = min(ra, rb)
    want = relabel(roots[labels].astype(np.int32))
    assert np.array_equal(_union(labels, pairs), want)
    assert np.array_equal(_union_lut(labels, pairs)[labels], want)
    # bounds that would make one joined object too large keep that pair apart
    lo = np.zeros((21, 3))
    hi = np.full((21, 3), 0.01)
    hi[9] = 1.0
    kept_apart = _union(labels, pairs, (lo, hi), max_extent=0.5)
    assert int(kept_apart.max()) == int(want.max()) + 1


def _cup(rise: float) -> tuple[np.ndarray, object, np.ndarray, np.ndarray]:
    """A cup seen from above as two objects: its outside (1), a ring whose highest points are
    8 cm above the table, and its inside (2), a concave dish within it whose highest points
    (the far rim) stand ``rise`` above the outside's."""
    from types import SimpleNamespace

    yy, xx = np.mgrid[0:60, 0:60].astype(np.float32)
    r = np.hypot(yy - 30, xx - 30)
    labels = np.where(r < 12, 2, np.where(r < 18, 1, 0)).astype(np.int32)
    height = np.where(labels == 1, 0.08 * (18 - r) / 6, 0.0).astype(np.float32)
    height[labels == 2] = 0.04 + (0.04 + rise) * (r[labels == 2] / 12) ** 2
    # the inside's points on a paraboloid, its normals pointing up and in (concave)
    x, y = (xx - 30) * 0.003, (yy - 30) * 0.003
    pts = np.stack([x, y, height]).astype(np.float32)
    slope = 2 * (0.04 + rise) / (12 * 0.003) ** 2
    normals = np.stack([-slope * x, -slope * y, np.ones_like(x)])
    normals[:, labels == 1] *= np.array([-1.0, -1.0, 1.0])[:, None]  # the outside: convex
    normals /= np.linalg.norm(normals, axis=0)
    scene = SimpleNamespace(valid=np.ones(labels.shape, bool), height=height)
    return labels, scene, pts, normals.astype(np.float32)


def test_an_inside_whose_far_rim_stands_a_little_above_the_outside_joins_it():
    # the far rim seen over the near one belongs to the inside and may stand a little above
    # the outside's highest visible points; something standing in the cup rises further
    from rf_annotate_core.segmentation.surface import SurfaceConfig, _join_insides

    cfg = SurfaceConfig().scaled_to(240)
    for rise, joined in ((0.0, True), (0.015, True), (0.04, False)):
        labels, scene, pts, normals = _cup(rise)
        out = _join_insides(labels, scene, pts, normals, cfg)
        assert (int(out.max()) == 1) is joined, rise
    labels, scene, pts, normals = _cup(0.015)
    strict = SurfaceConfig(inside_rise_m=0.01).scaled_to(240)
    assert int(_join_insides(labels, scene, pts, normals, strict).max()) == 2


def test_a_can_on_a_box_that_the_image_cuts_off_is_kept_on_the_table(segmenter):
    # the shipped stacked bag close up: the box at the image's bottom edge hides the table
    # under and in front of it, the tall can standing on it is cut off by the top edge only;
    # the table's outline takes in the box's footprint, so the can is not beyond the table
    from conftest import BAGS

    from rf_annotate_core.bagio import Recording
    from rf_annotate_core.ground_truth import load_ground_truth

    bag = BAGS / 'stacked'
    truth = load_ground_truth(bag)
    with Recording(bag) as rec:
        frames = [f for f in rec.frames() if f.index in (30, 40, 50)]
    assert len(frames) == 3
    for frame in frames:
        ids = truth.mask_at(frame.stamp_ns)
        assert (ids[-1] == 2).any(), f'frame {frame.index}: the box leaves the bottom edge'
        assert (ids[0] == 4).any(), f'frame {frame.index}: the can leaves the top edge'
        labels = segmenter.segment(frame)
        assert _found(labels, ids, 4) >= WHOLE, f'frame {frame.index}: {_cover(labels, ids, 4)}'


def test_a_scrap_between_two_objects_joins_one_of_them_only():
    # a scrap (under scrap_share of two or more of the labels it would join: a bit of print
    # cut off at two objects' seam) joins only the one it meets along the longest seam; a
    # scrap keeps its joins to pieces of its own size, and a piece of comparable size
    # between two others (a bottle seen in three parts) joins both
    from rf_annotate_core.segmentation.surface import _scraps_join_one

    area = np.zeros(12, dtype=np.int64)
    area[[1, 2, 3, 4, 5]] = 1000
    area[[7, 8, 9]] = 20
    area[10] = 300
    pixels = {(1, 7): 5, (2, 7): 30, (7, 8): 3, (2, 8): 12, (2, 9): 4, (3, 9): 4,
              (4, 10): 9, (5, 10): 20}
    pairs = list(pixels)
    assert _scraps_join_one(pairs, pixels, area, 0.05) == [
        (2, 7), (7, 8), (2, 8), (2, 9), (4, 10), (5, 10)]
    assert _scraps_join_one(pairs, pixels, area, 0.0) == pairs  # 0: no scraps
    assert _scraps_join_one([], {}, area, 0.05) == []


def test_two_surfaces_touching_only_at_a_scrap_stay_apart():
    # two pieces of 60 pixels joined to each other make a surface of its own (6 % of a face
    # of 2000 pixels); a scrap's contact of a few pixels does not join it to that face, a
    # longer contact (print along the whole seam) does
    from rf_annotate_core.segmentation.surface import _scraps_join_one

    area = np.zeros(4, dtype=np.int64)
    area[1], area[2], area[3] = 2000, 60, 60
    for contact, joined in ((3, False), (6, False), (12, True)):
        pixels = {(1, 2): contact, (2, 3): 20}
        got = _scraps_join_one(list(pixels), pixels, area, 0.05, bridge_px=10)
        assert ((1, 2) in got) is joined, contact
        assert (2, 3) in got
    # bridge_px 0: the links are kept, as are those of a surface still a scrap (40 px)
    pixels = {(1, 2): 3, (2, 3): 20}
    assert _scraps_join_one(list(pixels), pixels, area, 0.05, bridge_px=0) == list(pixels)
    area[3] = 20
    assert _scraps_join_one(list(pixels), pixels, area, 0.05, bridge_px=10) == list(pixels)


def _seg_frames_view(clutter: str, seed: int, index: int) -> tuple[RGBDFrame, np.ndarray]:
    """Frame ``index`` of a textured scene as benchmarks/seg_frames.py renders it."""
    from rf_annotate_core.simulation import SceneConfig, simulate_scene
    from rf_annotate_core.simulation.recording import _render, _renderer

    cfg = SceneConfig(clutter=clutter, seed=seed, n_objects=4, n_untagged=1, n_frames=100,
                      width=640, height=480, appearance='textured')
    scene = simulate_scene(cfg)
    pose = scene.camera_poses[index]
    view = _render(_renderer(scene), cfg, pose, index)
    return RGBDFrame(index, int(scene.frame_stamps_ns[index]), view.color, view.depth,
                     scene.intrinsics, pose, pose), view.ids


def test_a_box_standing_on_a_box_behind_a_can_is_no_handle_of_it():
    # textured stacked scene 51, frame 30: a box stands on a yellow box, half hidden behind a
    # can; what shows of it is smaller than the yellow box and off the support, as a handle
    # is, but 8 cm or more across: an object of its own
    frame, ids = _seg_frames_view('stacked', 51, 30)
    assert _apart(make_segmenter('surface').segment(frame), ids, 1, 4)
    assert not _apart(make_segmenter('surface', appendage_max_m=0.0).segment(frame), ids, 1, 4)


def test_a_box_behind_another_is_not_joined_to_it_through_a_scrap_of_print():
    # textured touching scene 53, frame 40 (as benchmarks/seg_frames.py renders it): a black
    # printed box in front, a white one behind it rising above it and a blue one beside it;
    # a few pixels of the black box's print, cut off at its seams with each of the others,
    # once joined all three into one instance
    frame, ids = _seg_frames_view('touching', 53, 40)
    labels = make_segmenter('surface').segment(frame)
    for a, b in ((1, 2), (1, 3), (2, 3)):
        assert _apart(labels, ids, a, b), (a, b)
    for oid in (1, 2, 3, 4):
        assert _cover(labels, ids, oid)[1:].max() >= WHOLE, oid


@pytest.fixture(scope='module')
def dark_glossy_box() -> list[tuple[RGBDFrame, np.ndarray]]:
    """Two views of a dark glossy printed box alone on the table."""
    dark = ArtworkConfig(printed_share=1.0, dark_share=1.0, glossy_share=1.0)
    size = (0.2, 0.16, 0.14)
    box = SimObject(1, 'cuboid', size, _standing('cuboid', size, (0.0, 0.0), TABLE_Z),
                    (128, 128, 128), artwork=draw_artwork(np.random.default_rng([3, 1]),
                                                          'cuboid', dark))
    return _views([box], [110.0, 290.0], distance=0.6, seed=3)


def test_a_dark_glossy_box_seen_through_depth_holes_is_one_instance(dark_glossy_box):
    # a dark glossy box has depth on about half its pixels (the renderer's D435 faults), in
    # blobs: its patches border the same holes, face the same way and lie on one plane there,
    # so they are joined across them; without that step it is two to four pieces
    no_bridges = make_segmenter('surface', hole_angle_deg=0.0)
    for frame, ids in dark_glossy_box:
        assert float(np.mean(frame.depth[ids == 1] > 0)) < 0.6  # holes on half of it
        assert _whole(make_segmenter('surface').segment(frame), ids, 1), frame.index
        assert not _whole(no_bridges.segment(frame), ids, 1), frame.index


def test_the_holes_in_a_dark_glossy_boxs_depth_are_labelled_as_the_box(dark_glossy_box):
    # the pixels without depth between the box's blobs of depth are the box's: its instance
    # covers 0.86 of it with the step off and 0.90-0.91 with it (0.81-0.84 with the
    # outlines not closed either; measured), and the step labels no more than a few pixels
    # off the box (10 measured)
    off = make_segmenter('surface', hole_span_px=0)
    for frame, ids in dark_glossy_box:
        labels = make_segmenter('surface').segment(frame)
        covered = float(_cover(labels, ids, 1)[1:].max())
        assert covered >= 0.88, frame.index
        assert covered >= float(_cover(off.segment(frame), ids, 1)[1:].max()) + 0.03
        assert int(np.count_nonzero((labels > 0) & (ids != 1))) <= 30


def test_a_bowls_floor_seen_past_a_broken_rim_is_the_bowls():
    # seen from this side the floor of a printed bowl stands too low to be an object's and
    # its rim comes out broken, so the floor is not enclosed: the bowl's instance covered
    # 0.56-0.57 of it before the outline was closed over the gaps and 0.96-0.97 after
    # (measured); the pixels off the bowl labelled stay as they were (within 10 measured)
    off = make_segmenter('surface', hole_close_px=0)
    for seed in (0, 2):
        bowl = [_object(1, 'bowl', (0.16, 0.06), (0.0, 0.0), seed=seed)]
        frame, ids = _views(bowl, [30.0, 150.0, 270.0], elevation_deg=55.0, seed=seed)[2]
        labels, before = make_segmenter('surface').segment(frame), off.segment(frame)
        assert float(_cover(labels, ids, 1)[1:].max()) >= 0.93, seed
        assert float(_cover(before, ids, 1)[1:].max()) <= 0.65, seed
        stray = int(np.count_nonzero((labels > 0) & (ids != 1)))
        assert stray <= int(np.count_nonzero((before > 0) & (ids != 1))) + 15, seed


def test_holes_are_filled_once_an_outline_is_closed_over_its_gaps():
    from rf_annotate_core.segmentation.surface import _fill_holes

    yy, xx = np.mgrid[0:50, 0:50]
    r = np.hypot(yy - 25, xx - 25)
    labels = np.where((r >= 10) & (r < 18), 1, 0).astype(np.int32)  # a rim 8 px thick
    labels[r < 4] = 2  # a can standing on the floor inside it
    labels[22:28, 34:45] = 0  # a gap of 6 px in the rim
    floor = (r < 10) & (r >= 4)
    assert (_fill_holes(labels)[floor] == 0).all()  # not enclosed as it is
    out = _fill_holes(labels, close_px=3)
    # all of the floor but the few pixels in the mouth of the gap (which the closing covers,
    # as it covers notches: those are left as they are)
    assert float(np.mean(out[floor] == 1)) >= 0.95
    assert (out[labels == 2] == 2).all()  # another object inside stays itself
    assert (out[r >= 18] == 0).all()  # nothing beyond the rim
    assert (_fill_holes(labels, close_px=2)[floor] == 0).all()  # over twice as wide


def _between_by_hand(labels: np.ndarray, holes: np.ndarray, span: int,
                     on_line: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """The rule of ``_fill_between`` pixel by pixel: along the column, else along the row,
    the nearest labelled pixels on both sides carry one label and are within ``span`` (and,
    with ``on_line``, have depth, the pixel's own within the tolerance of their line)."""
    out = labels.copy()
    h, w = labels.shape
    z = np.zeros(labels.shape) if on_line is None else on_line[0]
    for r in range(h):
        for c in range(w):
            if labels[r, c] or not holes[r, c]:
                continue
            for line, depth, at in ((labels[:, c], z[:, c], r), (labels[r, :], z[r, :], c)):
                before = [i for i in range(at) if line[i]]
                after = [i for i in range(at + 1, line.size) if line[i]]
                if not (before and after and line[before[-1]] == line[after[0]]
                        and at - before[-1] <= span and after[0] - at <= span):
                    continue
                b, a = before[-1], after[0]
                if on_line is not None:
                    between = depth[b] + (depth[a] - depth[b]) * (at - b) / (a - b)
                    if not (depth[b] > 0 and depth[a] > 0
                            and abs(depth[at] - between) <= on_line[1]):
                        continue
                out[r, c] = line[b]
                break
    return out


def test_pixels_without_depth_between_pixels_of_one_object_become_its():
    from rf_annotate_core.segmentation.surface import _fill_between

    labels = np.zeros((12, 16), dtype=np.int32)
    labels[2:10, 2:6] = 1
    labels[2:10, 9:13] = 2
    holes = np.zeros(labels.shape, dtype=bool)
    labels[4:6, 3:5] = 0  # a hole inside object 1
    holes[4:6, 3:5] = True
    holes[2:10, 6:9] = True  # a hole between objects 1 and 2
    holes[10:12, 9:13] = True  # the depth shadow below object 2
    labels[7, 10:12] = 0  # a gap in object 2 with depth: the table seen through it
    out = _fill_between(labels, holes, span=3)
    assert (out[4:6, 3:5] == 1).all()
    assert (out[2:10, 6:9] == 0).all()  # between two objects
    assert (out[10:12, 9:13] == 0).all()  # beside one
    assert (out[7, 10:12] == 0).all()
    assert (_fill_between(labels, holes, span=1)[4:6, 3:5] == 0).all()  # 2 px from a side
    assert (_fill_between(labels, holes, span=2)[4:6, 3:5] == 1).all()
    rng = np.random.default_rng(5)
    for _ in range(20):
        labels = rng.integers(0, 4, size=(14, 18)).astype(np.int32)
        labels[rng.random(labels.shape) < 0.5] = 0
        holes = rng.random(labels.shape) < 0.6
        span = int(rng.integers(1, 6))
        assert np.array_equal(_fill_between(labels, holes, span),
                              _between_by_hand(labels, holes, span))
        z = (0.6 + 0.002 * np.arange(18)[None, :] + rng.normal(0.0, 0.004, labels.shape))
        z = np.where(rng.random(labels.shape) < 0.1, 0.0, z).astype(np.float32)
        assert np.array_equal(_fill_between(labels, holes, span, (z, 0.005)),
                              _between_by_hand(labels, holes, span, (z, 0.005)))


def test_print_on_a_face_between_pixels_of_one_object_becomes_its_not_the_table_behind():
    from rf_annotate_core.segmentation.surface import _fill_between

    labels = np.zeros((11, 16), dtype=np.int32)
    labels[[2, 5, 8], 2:14] = 1  # three rows of one object on a face leaning away
    z = (0.6 + 0.01 * np.arange(16)[None, :] + np.zeros((11, 1))).astype(np.float32)
    labels[[2, 5, 8], 5:9] = 0  # a gap in each row, with depth
    z[5, 5:9] += 0.05  # row 5: the table seen through a handle, 5 cm behind
    z[8, 4] = z[8, 9] = 0.0  # row 8: the pixels either side have no depth
    holes = np.ones(labels.shape, dtype=bool)
    out = _fill_between(labels, holes, 6, (z, 0.01))
    assert (out[2, 5:9] == 1).all()  # print on the face
    assert (out[5, 5:9] == 0).all()
    assert (out[8, 5:9] == 0).all()
    assert (_fill_between(labels, holes, 2, (z, 0.01))[2, 5:9] == 0).all()  # 4 px wide
    z[2, 6] += 0.02  # a pixel 2 cm off the face
    assert list(_fill_between(labels, holes, 6, (z, 0.01))[2, 5:9]) == [1, 0, 1, 1]


@pytest.mark.parametrize('seed', [4, 6])
def test_the_print_on_a_printed_box_is_labelled_as_the_box(segmenter, seed):
    # the letters and thin bands whose colour regrowing does not take, between pixels of the
    # box on its faces: covered 0.898 -> 0.919 and 0.889 -> 0.906 of the box from 20 degrees
    # (measured), more from 140 degrees too, and no pixel off the box more
    box = _object(1, 'cuboid', (0.2, 0.14, 0.16), (0.0, 0.0), seed=seed)
    without = make_segmenter('surface', print_span_px=0)
    for k, (frame, ids) in enumerate(_views([box], [20, 140])):
        on, off = segmenter.segment(frame), without.segment(frame)
        cover_on, cover_off = _cover(on, ids, 1)[1:].max(), _cover(off, ids, 1)[1:].max()
        assert cover_on >= cover_off + (0.01 if k == 0 else 0.0), (cover_on, cover_off)
        assert ((on > 0) & (ids != 1)).sum() <= ((off > 0) & (ids != 1)).sum()


def test_patches_across_a_hole_are_paired_only_on_one_plane_and_in_one_colour():
    from types import SimpleNamespace

    from rf_annotate_core.segmentation.surface import SurfaceConfig, _across_holes

    cfg = SurfaceConfig()
    h, w = 40, 60
    valid = np.ones((h, w), dtype=bool)
    valid[5:35, 25:35] = False  # a hole between two halves of one face
    patches = np.zeros((h, w), dtype=np.int32)
    patches[5:35, 5:25], patches[5:35, 35:55] = 1, 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    z = np.full((h, w), 0.6, dtype=np.float32)
    normals = np.zeros((3, h, w), dtype=np.float32)
    normals[2] = -1.0  # facing the camera
    color = np.full((h, w, 3), 30, dtype=np.uint8)

    def pairs(z: np.ndarray, color: np.ndarray) -> list:
        pts = np.stack([(xx - 30) * 0.002 * z, (yy - 20) * 0.002 * z, z])
        scene = SimpleNamespace(valid=valid, color=color)
        return _across_holes(patches, scene, pts, normals, cfg)

    got = pairs(z, color)
    assert [k for k, _ in got] == [(1, 2)]
    assert got[0][1] == 30 * 2  # each band: 2 px along the hole's 30 rows
    step = z.copy()
    step[:, 35:] += np.float32(0.03)  # the right half 3 cm farther: another object
    assert pairs(step, color) == []
    other = color.copy()
    other[:, 35:] = (200, 40, 40)  # the right half red: another object
    assert pairs(z, other) == []
    assert _across_holes(patches, SimpleNamespace(valid=valid, color=color),
                         np.stack([xx, yy, z]), normals,
                         SurfaceConfig(hole_angle_deg=0.0)) == []
