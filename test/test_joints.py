"""Joints between segments of one frame (rf_annotate_core.joints) and the merge of tracks that
are joined in most views (registration.join_pieces), on depth images with known geometry."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.joints import frame_joints
from rf_annotate_core.registration import RegistrationConfig, Track, join_pieces, joined_counts
from rf_annotate_core.types import CameraIntrinsics

W, H = 160, 120
K = CameraIntrinsics(fx=150.0, fy=150.0, cx=W / 2, cy=H / 2, width=W, height=H)


def depth_of(surface) -> NDArray[np.float32]:
    """Depth of the surface z = surface(x) seen by the camera (ray-marched per column: x/z
    of a column's ray is fixed, so solve x = u' z on the surface by fixed-point steps)."""
    u = (np.arange(W) - K.cx) / K.fx
    z = np.full(W, 0.6)
    for _ in range(60):
        z = surface(u * z)
    return np.repeat(z[None, :].astype(np.float32), H, axis=0)


def halves() -> NDArray[np.int32]:
    labels = np.ones((H, W), dtype=np.int32)
    labels[:, W // 2:] = 2
    return labels


@pytest.mark.parametrize(('surface', 'joined'), [
    (lambda x: 0.6 + 0.0 * x, True),                        # one flat face, cut by print
    (lambda x: 0.6 + 0.5 * np.abs(x), True),                # a convex edge (the box's corner)
    (lambda x: 0.6 - 0.5 * np.abs(x), False),               # a concave crease (box beside box)
    (lambda x: np.where(x < 0, 0.55, 0.62), False),         # a step in depth (one in front)
], ids=['flat', 'convex-edge', 'concave-crease', 'depth-step'])
def test_two_segments_are_joined_on_a_smooth_convex_surface_only(surface, joined):
    z = depth_of(surface)
    got = frame_joints(z, K, halves())
    assert got == ([(1, 2)] if joined else [])


def test_a_border_without_depth_is_no_joint_and_background_meets_nothing():
    z = depth_of(lambda x: 0.6 + 0.0 * x)
    z[:, W // 2 - 6:W // 2 + 6] = 0.0  # a hole along the border
    assert frame_joints(z, K, halves()) == []
    labels = halves()
    labels[:, :W // 2] = 0
    assert frame_joints(depth_of(lambda x: 0.6 + 0.0 * x), K, labels) == []


def track(track_id: int, frames: range, x: float, members: tuple[int, ...] = ()) -> Track:
    pts = np.array([[x, 0.0, 0.0], [x + 0.01, 0.0, 0.0], [x, 0.01, 0.0]])
    return cloud_track(track_id, pts, frames, members)


def cloud_track(track_id: int, pts: np.ndarray, frames: range = range(10),
                members: tuple[int, ...] = ()) -> Track:
    idx = np.asarray(frames, dtype=np.int64)
    return Track(track_id, pts, pts.mean(axis=0), idx, np.zeros((idx.size, 3)), idx.size,
                 idx.size, members or (track_id,))


@pytest.mark.parametrize(('joined_frames', 'merged'), [(6, True), (3, True), (2, False)])
def test_tracks_joined_in_30_percent_of_the_frames_where_both_are_seen_are_merged(joined_frames,
                                                                                  merged):
    a, b = track(1, range(20), 0.0), track(2, range(10, 20), 0.5)
    out = join_pieces([a, b], {(1, 2): joined_frames}, RegistrationConfig())
    assert len(out) == (1 if merged else 2)
    if merged:
        assert out[0].track_id == 1  # the most seen piece's id
        assert out[0].member_ids == (1, 2)
        assert out[0].seen_count == 20


def test_two_tagged_tracks_are_never_joined_and_a_piece_takes_its_tagged_neighbours_id():
    """Flush boxes look like one printed face: a tag on each keeps them apart; an untagged
    piece joins the tagged one, under the tagged one's id even when seen more often."""
    a, b, c = track(1, range(10), 0.0), track(2, range(10), 0.5), track(3, range(12), 1.0)
    joined = {(1, 2): 10, (2, 3): 10}
    out = join_pieces([a, b, c], joined, RegistrationConfig(), tagged={1, 3})
    assert [t.track_id for t in out] in ([1, 3], [3, 1])
    assert {t.track_id: t.member_ids for t in out} in ({1: (1, 2), 3: (3,)},
                                                       {1: (1,), 3: (2, 3)})
    out = join_pieces([a, c], {(1, 3): 10}, RegistrationConfig(), tagged={1})
    assert [(t.track_id, t.member_ids) for t in out] == [(1, (1, 3))]
    assert len(join_pieces([a, c], {(1, 3): 10}, RegistrationConfig(), tagged={1, 3})) == 2


def test_joined_counts_follow_the_candidates_merged_into_a_track():
    a = track(1, range(10), 0.0, members=(1, 4))
    b = track(2, range(10), 0.5)
    c = track(3, range(10), 1.0)
    joints = {(2, 4): frozenset({1, 2, 3}), (1, 2): frozenset({3, 5}),
              (3, 9): frozenset({1})}
    assert joined_counts([a, b, c], joints) == {(1, 2): 4}


def ring(radius: float, z0: float, z1: float, x: float = 0.0, turn: float = 1.5,
         n: int = 400) -> np.ndarray:
    """Points on a vertical cylinder wall of ``radius`` from z0 to z1 (m): ``turn`` pi of it,
    centred on the side facing -x (a camera at -x sweeping round a little sees 1.5 pi of a
    bowl's outside over a recording, and the far part of its inside)."""
    rng = np.random.default_rng(0)
    a = np.pi + rng.uniform(-turn / 2, turn / 2, n) * np.pi
    return np.stack([x + radius * np.cos(a), radius * np.sin(a), rng.uniform(z0, z1, n)], 1)


def test_the_inside_and_outside_of_a_bowl_kept_apart_are_nested_pieces_and_a_can_in_it_not():
    from rf_annotate_core.registration import nested_pieces, piece_counts

    cfg = RegistrationConfig()
    outside = cloud_track(1, ring(0.07, 0.0, 0.06))
    inside = ring(0.06, 0.008, 0.058, turn=1.0)
    inside[:, 0] = -inside[:, 0]  # the far half of the inner wall, seen over the near rim
    tracks = [outside, cloud_track(2, inside, range(3, 10)),
              cloud_track(3, ring(0.02, 0.01, 0.14)),  # a can standing in it, taller
              cloud_track(4, ring(0.07, 0.0, 0.06, x=0.16)),  # a bowl beside it
              cloud_track(5, ring(0.07, 0.06, 0.12))]  # a bowl standing on it
    assert nested_pieces(tracks, cfg) == {(1, 2): 7}
    # the inside and the outside lie on one circle too: the wall rule alone finds them
    assert nested_pieces(tracks, RegistrationConfig(nested_share=0.0)) == {(1, 2): 7}
    assert nested_pieces(tracks, RegistrationConfig(nested_share=0.0, wall_fit=0.0)) == {}
    assert piece_counts(tracks, {}, cfg) == {(1, 2): 7}
    assert piece_counts(tracks, {(1, 4): frozenset({1, 2})}, cfg) == {(1, 2): 7, (1, 4): 2}
    merged = join_pieces(tracks, piece_counts(tracks, {}, cfg), cfg)
    assert [t.member_ids for t in merged] == [(1, 2), (3,), (4,), (5,)]
    with pytest.raises(ConfigError, match='nested_height_m, shared_surface_m and wall_gap_m'):
        RegistrationConfig(nested_height_m=-0.01)


def test_two_pieces_of_one_surface_over_one_footprint_are_pieces_and_neighbours_not():
    """A can whose label was cut along a seam: a track of its wall and one of a band of it
    (the pieces seen as two segments in most frames), the band's top 18 mm under the wall's,
    which the bowl rule's height check does not take. A cube beside a box whose track took
    the cube's surface in, a box standing on a box of the same footprint, and a sleeve 8 mm
    outside a can are no pieces."""
    from test_registration import cube_surface

    from rf_annotate_core.registration import nested_pieces

    cfg = RegistrationConfig()
    wall = ring(0.025, 0.0, 0.12, n=3000)
    band = ring(0.025, 0.02, 0.10, n=1500)
    band[:, :2] += np.random.default_rng(1).normal(0.0, 0.001, (band.shape[0], 2))
    box, cube = cube_surface((0.5, 0.0, 0.06), 0.12), cube_surface((0.585, 0.0, 0.025), 0.05)
    lower = cube_surface((1.0, 0.0, 0.05), 0.10)
    upper = cube_surface((1.0, 0.0, 0.15), 0.10)
    sleeve = ring(0.033, 0.02, 0.10, n=1500)
    sleeve[:, 1] += 2.0
    tracks = [cloud_track(1, wall), cloud_track(2, band, range(2, 10)),
              cloud_track(3, np.concatenate([box, cube])), cloud_track(4, cube),
              cloud_track(5, lower), cloud_track(6, upper),
              cloud_track(7, ring(0.025, 0.0, 0.12, n=3000) + np.array([0.0, 2.0, 0.0])),
              cloud_track(8, sleeve)]
    assert nested_pieces(tracks, cfg) == {(1, 2): 8}
    only = {'nested_share': 0.0, 'wall_fit': 0.0}
    assert nested_pieces(tracks, RegistrationConfig(**only)) == {(1, 2): 8}
    assert nested_pieces(tracks, RegistrationConfig(**only, shared_footprint=0.0)) == {}
    assert nested_pieces(tracks, RegistrationConfig(**only, shared_surface_m=0.0005)) == {}
    merged = join_pieces(tracks, nested_pieces(tracks, cfg), cfg, tagged={1})
    assert [t.member_ids for t in merged][:2] == [(1, 2), (3,)]
    with pytest.raises(ConfigError, match='wall_gap_m must be >= 0'):
        RegistrationConfig(shared_surface_m=-0.01)


def arc(radius: float, start_deg: float, stop_deg: float, z0: float, z1: float,
        x: float = 0.0, n: int = 600) -> np.ndarray:
    """Points on an arc of a vertical wall of ``radius`` between two angles (deg), z0 to z1."""
    rng = np.random.default_rng(int(start_deg) + 1000)
    a = np.radians(rng.uniform(start_deg, stop_deg, n))
    return np.stack([x + radius * np.cos(a), radius * np.sin(a), rng.uniform(z0, z1, n)], 1)


def test_arcs_of_one_bowls_wall_at_one_height_are_pieces_and_cans_side_by_side_not():
    """A bowl's wall cut into three arcs around a can standing in it (gaps of 10, 20 and 10
    degrees: 1.2 to 2.6 cm), each arc seen from the rim down to the foot: the arcs are
    pieces of one object, and at a gap of 1.5 cm only the two pairs nearer than that are;
    the can is not (taller). Two cans of one height touching side by side, two boxes of one
    height touching, and arcs of two bowls side by side lie on no one circle."""
    from test_registration import cube_surface

    from rf_annotate_core.registration import nested_pieces

    cfg = RegistrationConfig(nested_share=0.0, shared_footprint=0.0)
    tracks = [cloud_track(1, arc(0.07, 0, 110, 0.0, 0.06)),
              cloud_track(2, arc(0.07, 120, 230, 0.0, 0.06)),
              cloud_track(3, arc(0.066, 250, 350, 0.004, 0.058)),
              cloud_track(4, ring(0.02, 0.006, 0.14)),  # the can in it
              cloud_track(5, ring(0.025, 0.0, 0.12, x=1.0)),  # two cans side by side
              cloud_track(6, ring(0.025, 0.0, 0.12, x=1.05)),
              cloud_track(7, cube_surface((2.0, 0.0, 0.05), 0.10)),  # two boxes
              cloud_track(8, cube_surface((2.1, 0.0, 0.05), 0.10)),
              cloud_track(9, arc(0.07, -60, 60, 0.0, 0.06, x=3.0)),  # two bowls' near arcs
              cloud_track(10, arc(0.07, 120, 240, 0.0, 0.06, x=3.145))]
    assert nested_pieces(tracks, cfg) == {(1, 2): 10, (1, 3): 10, (2, 3): 10}
    merged = join_pieces(tracks, nested_pieces(tracks, cfg), cfg, tagged={2})
    assert merged[0].track_id == 2  # under the tagged arc's id
    assert sorted(merged[0].member_ids) == [1, 2, 3]
    assert [t.member_ids for t in merged[1:]] == [(k,) for k in range(4, 11)]
    assert nested_pieces(tracks, RegistrationConfig(nested_share=0.0, shared_footprint=0.0,
                                                    wall_fit=0.0)) == {}
    assert nested_pieces(tracks, RegistrationConfig(nested_share=0.0, shared_footprint=0.0,
                                                    wall_gap_m=0.015)) == {(1, 2): 10,
                                                                           (1, 3): 10}


def test_a_chain_of_joined_pieces_becomes_one_track():
    a, b, c = track(1, range(10), 0.0), track(2, range(10), 0.5), track(3, range(10), 1.0)
    out = join_pieces([a, b, c], {(1, 2): 10, (2, 3): 8}, RegistrationConfig())
    assert [t.member_ids for t in out] == [(1, 2, 3)]


def test_too_few_frames_together_merge_nothing():
    a, b = track(1, range(2), 0.0), track(2, range(2), 0.5)
    assert len(join_pieces([a, b], {(1, 2): 2}, RegistrationConfig())) == 2


def test_join_pieces_registers_each_printed_object_of_a_textured_scene_as_one_track(tmp_path):
    """A free textured scene (seed 5, 40 frames, 320x240, 3 printed objects): the ``classical``
    segmenter (not the default) cuts objects along their print, so without joins 5 tracks
    hold 2 of the 3 objects whole; with ``join_pieces`` 3 tracks hold all 3 (instance recall
    1), and the mask F does not drop."""
    from rf_annotate_core import evaluation as ev
    from rf_annotate_core.annotate import AnnotateOptions, annotate_bag
    from rf_annotate_core.pipeline import PipelineConfig
    from rf_annotate_core.simulation import SceneConfig, write_recording

    bag = tmp_path / 'printed'
    write_recording(SceneConfig(clutter='free', seed=5, n_frames=40, width=320, height=240,
                                n_objects=3), bag, progress=False)
    scores = {}
    for join in (False, True):
        out = tmp_path / f'out-{join}'
        summary = annotate_bag(bag, out, PipelineConfig(
            segmenter='classical', registration=RegistrationConfig(join_pieces=join)),
            AnnotateOptions(progress=False, overlays=False, report=False))
        scene = ev.evaluate_scene(out, ev.find_ground_truth(bag), bag=bag)
        scores[join] = (summary.tracks, scene.instance_recall, scene.mask.f)
    assert scores[True][0] < scores[False][0]
    assert scores[False][1] < 1.0
    assert scores[True][1] == 1.0
    assert scores[True][2] >= scores[False][2] - 0.005


def test_the_join_pieces_option_reaches_the_registration():
    from rf_annotate_core.cli import build_parser
    from rf_annotate_core.commands.annotate import pipeline_settings

    for command in ('annotate', 'batch'):
        dest = ['--out', 'o'] if command == 'annotate' else ['--out-root', 'o']
        for flag, want in (([], True), (['--no-join-pieces'], False), (['--join-pieces'], True)):
            args = build_parser().parse_args([command, 'bag', *dest, *flag])
            config, _options = pipeline_settings(args, progress=False)
            assert config.registration.join_pieces is want


def test_a_tall_frame_is_judged_as_its_decimated_self():
    z = depth_of(lambda x: 0.6 - 0.5 * np.abs(x))  # concave at 120 rows
    big = np.kron(z, np.ones((4, 4), dtype=np.float32))
    labels = np.kron(halves(), np.ones((4, 4), dtype=np.int32))
    k4 = CameraIntrinsics(fx=600.0, fy=600.0, cx=2 * W, cy=2 * H, width=4 * W, height=4 * H)
    assert frame_joints(big, k4, labels) == []
    flat = np.kron(depth_of(lambda x: 0.6 + 0.0 * x), np.ones((4, 4), dtype=np.float32))
    assert frame_joints(flat, k4, labels) == [(1, 2)]
