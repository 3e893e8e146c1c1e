"""Tests of Chamfer distances, back-projection and streaming instance registration."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from test_segmentation import (
    BLUE,
    GREEN,
    RED,
    YELLOW,
    Box,
    Cylinder,
    Tabletop,
    camera_at,
    intrinsics,
)

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.registration import (
    InstanceRegistrar,
    RegistrationConfig,
    Track,
    backproject_instances,
    chamfer_distance,
    final_tracks,
    voxel_downsample,
)
from rf_annotate_core.types import RGBDFrame

OBJECTS: list[Box | Cylinder] = [
    Box((0.12, 0.08, 0.10), (-0.15, 0.05), RED, yaw=0.4),
    Cylinder(0.04, 0.15, (0.10, 0.12), GREEN),
    Box((0.06, 0.06, 0.06), (0.05, -0.15), BLUE, yaw=-0.2)]
SCENE = Tabletop(OBJECTS)
INTR = intrinsics(320, 240)


def patch(spacing: float = 0.002, size: float = 0.2) -> NDArray[np.float64]:
    """A square grid of points in the plane z = 0 (m)."""
    g = np.arange(0.0, size, spacing)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def sequence(n: int = 30, seed: int = 0) -> list[tuple[RGBDFrame, NDArray[np.int32]]]:
    """Frames of SCENE from a camera sweeping 1.2 rad around it, with ground-truth labels."""
    return [SCENE.render(camera_at(0.3 + 1.2 * k / (n - 1), distance=0.75 + 0.1 * np.sin(k)),
                         INTR, index=k, seed=seed) for k in range(n)]


def relabelled(labels: NDArray[np.int32], rng: np.random.Generator,
               ) -> tuple[NDArray[np.int32], dict[int, int]]:
    """Labels with the object ids shuffled (as a segmenter numbers them), and object -> label."""
    ids = np.arange(1, len(OBJECTS) + 1)
    new = rng.permutation(ids) + 10
    lut = np.zeros(len(OBJECTS) + 1, dtype=np.int32)
    lut[ids] = new
    return lut[labels], {int(k): int(v) for k, v in zip(ids, new)}


def world_disc(frame: RGBDFrame, centre: tuple[float, float, float], radius: float,
               ) -> NDArray[np.bool_]:
    """Pixels whose back-projected world point lies within ``radius`` of ``centre`` (m)."""
    cam = np.linalg.inv(frame.t_world_camera) @ np.array([*centre, 1.0])
    z = frame.depth
    u, v = np.meshgrid(np.arange(z.shape[1]), np.arange(z.shape[0]))
    x = (u - frame.intrinsics.cx) * z / frame.intrinsics.fx
    y = (v - frame.intrinsics.cy) * z / frame.intrinsics.fy
    near = (x - cam[0]) ** 2 + (y - cam[1]) ** 2 + (z - cam[2]) ** 2 < radius**2
    return near & (z > 0)


def nearest_object(track: Track) -> int:
    return int(np.argmin([np.linalg.norm(track.centroid - o.centre) for o in OBJECTS])) + 1


# -- Chamfer distance --------------------------------------------------------------------------

@pytest.mark.parametrize('one_sided', [False, True])
def test_chamfer_distance_of_a_patch_and_its_copy_shifted_along_its_normal_is_the_shift(
        one_sided: bool) -> None:
    rot = Rotation.from_euler('xyz', [0.3, -0.5, 1.1]).as_matrix()
    a = patch() @ rot.T
    b = (patch() + np.array([0.0, 0.0, 0.007])) @ rot.T
    assert chamfer_distance(a, b, one_sided=one_sided) == pytest.approx(0.007, abs=1e-9)


def test_chamfer_distance_of_a_cloud_with_itself_is_zero_and_with_no_points_is_infinite() -> None:
    a = patch()
    assert chamfer_distance(a, a) == 0.0
    assert chamfer_distance(a, np.zeros((0, 3))) == float('inf')


def test_one_sided_chamfer_of_a_part_to_its_whole_is_zero_but_not_the_reverse() -> None:
    whole = patch()
    part = whole[whole[:, 0] < 0.05]
    assert chamfer_distance(part, whole, one_sided=True) == 0.0
    assert chamfer_distance(whole, part, one_sided=True) > 0.04
    assert chamfer_distance(part, whole) > 0.02


def test_chamfer_distance_rejects_arrays_that_are_not_n_by_3() -> None:
    with pytest.raises(ConfigError, match=r'\(n, 3\)'):
        chamfer_distance(np.zeros((4, 2)), np.zeros((4, 3)))


def test_voxel_downsample_keeps_the_mean_point_of_each_voxel() -> None:
    pts = np.array([[0.001, 0.001, 0.001], [0.003, 0.003, 0.003], [0.012, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.005)
    np.testing.assert_allclose(out, [[0.002, 0.002, 0.002], [0.012, 0.0, 0.0]])


@pytest.mark.parametrize(('points', 'extent'), [(3000, 0.05), (3000, 0.3), (200, 0.02)])
def test_voxel_downsample_gives_the_same_bits_by_grid_and_by_sort(
        monkeypatch: pytest.MonkeyPatch, points: int, extent: float) -> None:
    import rf_annotate_core.registration as registration

    pts = np.random.default_rng(points).random((points, 3)) * extent
    monkeypatch.setattr(registration, '_DENSE_CELLS_PER_POINT', 10**9)  # always the grid
    grid = voxel_downsample(pts, 0.005)
    monkeypatch.setattr(registration, '_DENSE_CELLS_PER_POINT', 0)  # always the sort
    by_sort = voxel_downsample(pts, 0.005)
    assert grid.shape[0] > 1
    assert np.array_equal(grid, by_sort)


# -- back-projection ---------------------------------------------------------------------------

def test_backproject_instances_drops_depth_beyond_the_cutoff() -> None:
    frame, _ = Tabletop([]).render(camera_at(0.0, distance=1.0), INTR, noise=False)
    labels = np.ones(frame.depth.shape, dtype=np.int32)
    near = backproject_instances(frame, labels, RegistrationConfig(depth_cutoff_m=1.1))
    assert near
    assert np.all(np.linalg.norm(near[0].points_world - frame.t_world_camera[:3, 3], axis=1)
                  < 1.1 / np.cos(np.deg2rad(40)))
    assert backproject_instances(frame, labels, RegistrationConfig(depth_cutoff_m=0.5)) == []


def test_backproject_instances_rejects_labels_of_another_size() -> None:
    frame, _ = Tabletop([]).render(camera_at(0.0), INTR, noise=False)
    with pytest.raises(ConfigError, match='differ in size'):
        backproject_instances(frame, np.zeros((10, 10), dtype=np.int32), RegistrationConfig())


# -- registrar ---------------------------------------------------------------------------------

def test_registrar_keeps_one_track_per_object_with_consistent_ids_and_prunes_a_spurious_one(
        ) -> None:
    rng = np.random.default_rng(5)
    reg = InstanceRegistrar()
    ids_of_object: dict[int, set[int]] = {k: set() for k in range(1, len(OBJECTS) + 1)}
    spurious_ids = set()
    for frame, truth in sequence():
        labels, label_of = relabelled(truth, rng)
        if frame.index in (10, 11):
            labels[world_disc(frame, (0.25, -0.25, 0.0), 0.025)] = 99
        for inst, cid in reg.add_frame(frame, labels):
            if inst.label == 99:
                spurious_ids.add(cid)
            else:
                obj = next(k for k, v in label_of.items() if v == inst.label)
                ids_of_object[obj].add(cid)
    assert all(len(v) == 1 for v in ids_of_object.values()), ids_of_object
    tracks = reg.tracks()
    assert sorted(t.track_id for t in tracks) == sorted(next(iter(v))
                                                       for v in ids_of_object.values())
    assert len(spurious_ids) == 1
    assert not spurious_ids & {t.track_id for t in tracks}
    assert sorted(nearest_object(t) for t in tracks) == [1, 2, 3]
    for t in tracks:
        assert t.seen_count == 30
        assert t.expected_count == 30
        np.testing.assert_array_equal(t.frame_indices, np.arange(30))
        assert t.frame_centroids.shape == (30, 3)
        assert np.linalg.norm(t.centroid - OBJECTS[nearest_object(t) - 1].centre) < 0.06


def test_tracks_can_be_read_mid_stream_without_changing_the_registrar() -> None:
    reg = InstanceRegistrar()
    frames = sequence(12)
    for frame, truth in frames[:8]:
        reg.add_frame(frame, truth)
    before = reg.candidate_count
    first = reg.tracks()
    assert [t.track_id for t in reg.tracks()] == [t.track_id for t in first]
    assert reg.candidate_count == before
    for frame, truth in frames[8:]:
        reg.add_frame(frame, truth)
    assert [t.seen_count for t in reg.tracks()] == [12, 12, 12]


def test_an_object_split_in_two_in_some_frames_stays_one_track() -> None:
    reg = InstanceRegistrar()
    for frame, truth in sequence(20):
        labels = truth.copy()
        if 5 <= frame.index < 9:
            cols = np.arange(labels.shape[1])[None, :]
            box = labels == 1
            cut = int(np.median(np.nonzero(box)[1]))
            labels[box & (cols >= cut)] = 8
        reg.add_frame(frame, labels)
    assert sorted(nearest_object(t) for t in reg.tracks()) == [1, 2, 3]


def fragment_labels(frames_with_fragment: range) -> list[tuple[RGBDFrame, NDArray[np.int32]]]:
    """The sweep of SCENE with a 3 cm disc in the middle of the red box's top face never in
    the box's segment: labelled 8 in ``frames_with_fragment``, background elsewhere."""
    out = []
    for frame, truth in sequence(30):
        labels = truth.copy()
        disc = world_disc(frame, (-0.15, 0.05, 0.10), 0.03) & (labels == 1)
        labels[disc] = 8 if frame.index in frames_with_fragment else 0
        out.append((frame, labels))
    return out


def test_a_seldom_seen_piece_of_an_object_that_the_track_never_took_in_is_merged_into_it(
        ) -> None:
    reg = InstanceRegistrar()
    for frame, labels in fragment_labels(range(10, 20)):
        reg.add_frame(frame, labels)
    tracks = reg.tracks()
    assert sorted(nearest_object(t) for t in tracks) == [1, 2, 3]
    box = next(t for t in tracks if nearest_object(t) == 1)
    assert np.min(np.linalg.norm(box.points - [-0.15, 0.05, 0.10], axis=1)) < 0.005
    unmerged = InstanceRegistrar(RegistrationConfig(enclosed_max_seen=0.0))
    for frame, labels in fragment_labels(range(10, 20)):
        unmerged.add_frame(frame, labels)
    assert len(unmerged.tracks()) == 4


def test_a_piece_inside_a_track_seen_as_often_as_it_stays_its_own_track() -> None:
    reg = InstanceRegistrar()
    for frame, labels in fragment_labels(range(30)):
        reg.add_frame(frame, labels)
    assert len(reg.tracks()) == 4


def test_two_objects_segmented_as_one_in_a_few_frames_stay_two_tracks() -> None:
    reg = InstanceRegistrar()
    for frame, truth in sequence(20):
        labels = truth.copy()
        if frame.index in (6, 7, 12):
            labels[labels == 3] = 1
        reg.add_frame(frame, labels)
    tracks = reg.tracks()
    assert sorted(nearest_object(t) for t in tracks) == [1, 2, 3]
    assert {t.seen_count for t in tracks} == {17, 20}


@pytest.mark.parametrize('young', [False, True])
def test_two_objects_segmented_as_one_in_the_first_frame_get_two_tracks(young: bool) -> None:
    """Objects 1 and 3 are one segment in the first frame only: the candidate started there
    holds both surfaces, so afterwards object 3's own segments lie on it. Taking one instance
    a frame while it is young, object 3 starts a track of its own; without, it has none."""
    reg = InstanceRegistrar(RegistrationConfig(one_instance_while_young=young))
    for frame, truth in sequence(20):
        labels = truth.copy()
        if frame.index == 0:
            labels[labels == 3] = 1
        reg.add_frame(frame, labels)
    objects = sorted(nearest_object(t) for t in reg.tracks())
    assert objects == ([1, 2, 3] if young else [1, 2])


@pytest.mark.parametrize('exclusive', [False, True])
def test_a_candidate_takes_in_no_points_of_another_object_its_segments_took(
        exclusive: bool) -> None:
    """From frame 6 on, a 2 cm disc of the blue box is labelled as the red box: the red box's
    cloud takes in those points only without ``exclusive_clouds`` (they lie on the blue box's
    established candidate), and both stay tracks of their own either way."""
    from scipy.spatial import cKDTree

    reg = InstanceRegistrar(RegistrationConfig(exclusive_clouds=exclusive))
    top = OBJECTS[2].centre.copy()
    top[2] = 0.06
    for frame, truth in sequence(20):
        labels = truth.copy()
        if frame.index >= 6:
            labels[world_disc(frame, (top[0], top[1], top[2]), 0.02) & (labels == 3)] = 1
        reg.add_frame(frame, labels)
    tracks = reg.tracks()
    assert sorted(nearest_object(t) for t in tracks) == [1, 2, 3]
    red, blue = (next(t for t in tracks if nearest_object(t) == k) for k in (1, 3))
    on_blue = int(np.count_nonzero(cKDTree(blue.points).query(red.points)[0] < 0.005))
    if exclusive:
        assert on_blue == 0
    else:
        assert on_blue > 50


@pytest.mark.parametrize('absorb', [0.0, 0.75])
def test_a_neighbour_joined_to_a_track_in_a_few_frames_does_not_become_its_surface(
        absorb: float) -> None:
    """A blue box touching the red one is hidden in frames 0-7 and one segment with the red
    box in frames 8-10 (a third of the segment's points). Those segments match the red box's
    track fully; taking all their points in, its cloud would hold the blue box, whose own
    segments from frame 11 on then lie on it and never start a track: one track for two
    boxes. With ``absorb_min_inlier`` the cloud stays the red box's."""
    objects = [Box((0.12, 0.08, 0.10), (0.0, 0.0), RED),
               Box((0.06, 0.08, 0.10), (0.09, 0.0), BLUE)]
    scene = Tabletop(objects)
    reg = InstanceRegistrar(RegistrationConfig(absorb_min_inlier=absorb))
    for k in range(20):
        frame, truth = scene.render(camera_at(0.3 + 1.2 * k / 19, distance=0.75), INTR,
                                    index=k, seed=0)
        labels = truth.copy()
        labels[labels == 2] = 0 if k < 8 else (1 if k <= 10 else 2)
        reg.add_frame(frame, labels)
    centres = sorted(round(float(t.centroid[0]), 2) for t in reg.tracks())
    if absorb:  # the red box's centre x = 0, the blue box's 0.09 (+-1 cm: seen sides)
        assert len(centres) == 2
        assert abs(centres[0]) <= 0.01
        assert abs(centres[1] - 0.09) <= 0.015
    else:
        assert len(centres) == 1


def touching_boxes_sequence(merged_from: int, merged_until: int,
                            ) -> list[tuple[RGBDFrame, NDArray[np.int32]]]:
    """A tall red box and a low blue box touching it, one segment in frames ``merged_from``
    to ``merged_until`` - 1 (seen from afar, the segmenter did not part them), their own
    segments in the others: the blue box's top meets the red box's side at a concave
    crease."""
    scene = Tabletop([Box((0.12, 0.08, 0.12), (0.0, 0.0), RED),
                      Box((0.06, 0.06, 0.05), (0.09, 0.0), BLUE)])
    out = []
    for k in range(24):
        frame, truth = scene.render(camera_at(0.3 + 1.0 * k / 23, distance=0.75), INTR,
                                    index=k, seed=0)
        labels = truth.copy()
        if merged_from <= k < merged_until:
            labels[labels == 2] = 1
        out.append((frame, labels))
    return out


@pytest.mark.parametrize(('excuse', 'drop'), [(False, False), (True, False), (True, True)])
def test_two_boxes_one_segment_in_the_middle_of_the_sweep_get_two_tracks(
        excuse: bool, drop: bool) -> None:
    """The boxes are one segment in frames 6-19 and apart in the other ten: the joined
    segments start a candidate of their own (they lie on both boxes' candidates), and the
    boxes' candidates, seen in ten of 24 frames, would be pruned. Frames that saw a
    candidate inside another's segment do not count against it (``excuse_merged_views``),
    and the candidate that the two boxes, seen apart in the same frames, cover together is
    the two segmented as one (``drop_joined_pairs``): two tracks, one per box."""
    reg = InstanceRegistrar(RegistrationConfig(excuse_merged_views=excuse,
                                               drop_joined_pairs=drop))
    for frame, labels in touching_boxes_sequence(6, 20):
        reg.add_frame(frame, labels)
    centres = sorted(round(float(t.centroid[0]), 3) for t in reg.tracks())
    if excuse and drop:  # the red box's centre x = 0, the blue box's 0.09 (seen sides)
        assert len(centres) == 2
        assert abs(centres[0]) <= 0.025
        assert abs(centres[1] - 0.09) <= 0.015
    else:
        assert len(centres) == 1  # the joined candidate, holding both
        assert 0.02 < centres[0] < 0.07


def test_pieces_of_one_box_cut_along_print_from_some_frame_on_join_its_track_as_parts(
        ) -> None:
    """The red box's segment cut in two down the middle of its faces (along print) from frame
    8 on: the pieces lie on the box's track, and it takes both, to the end."""
    reg = InstanceRegistrar()
    for frame, truth in sequence(20):
        labels = truth.copy()
        if frame.index >= 8:
            cols = np.arange(labels.shape[1])[None, :]
            box = labels == 1
            labels[box & (cols >= int(np.median(np.nonzero(box)[1])))] = 8
        reg.add_frame(frame, labels)
    assert sorted(nearest_object(t) for t in reg.tracks()) == [1, 2, 3]


def test_a_part_joins_the_candidate_it_covers_most_of_those_holding_all_of_it() -> None:
    from rf_annotate_core.registration import _part_choice

    ok = np.array([True, True, True, False])
    # candidates 0 and 1 hold all of the part's points; 1 has fewer others (a neighbour)
    assert _part_choice(ok, np.array([1.0, 1.0, 0.9, 1.0]), np.array([0.4, 0.9, 1.0, 1.0])) == 1
    # the largest share decides first
    assert _part_choice(ok, np.array([1.0, 0.95, 0.9, 1.0]), np.array([0.1, 0.9, 1.0, 1.0])) == 0


def test_the_registration_options_reach_the_registration() -> None:
    from rf_annotate_core.cli import build_parser
    from rf_annotate_core.commands.annotate import pipeline_settings

    for command in ('annotate', 'batch'):
        dest = ['--out', 'o'] if command == 'annotate' else ['--out-root', 'o']
        for flag, want in (([], False), (['--exclusive-clouds'], True),
                           (['--no-exclusive-clouds'], False)):
            args = build_parser().parse_args([command, 'bag', *dest, *flag])
            config, _options = pipeline_settings(args, progress=False)
            assert config.registration.exclusive_clouds is want
            assert config.registration.join_pieces is True
            assert config.registration.one_instance_while_young is True
        args = build_parser().parse_args([command, 'bag', *dest, '--no-one-instance-while-young'])
        config, _options = pipeline_settings(args, progress=False)
        assert config.registration.one_instance_while_young is False


def cube_surface(centre: tuple[float, float, float], side: float, spacing: float = 0.004,
                 ) -> NDArray[np.float64]:
    """Grid points on the six faces of an axis-aligned cube (m)."""
    g = np.arange(-side / 2, side / 2 + 1e-9, spacing)
    a, b = (m.ravel() for m in np.meshgrid(g, g))
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            f = np.zeros((a.size, 3))
            f[:, axis] = sign * side / 2
            f[:, [k for k in range(3) if k != axis]] = np.stack([a, b], axis=1)
            faces.append(f)
    return np.unique(np.concatenate(faces), axis=0) + np.asarray(centre)


def track_of(track_id: int, points: NDArray[np.float64], frames: range) -> Track:
    idx = np.asarray(frames, dtype=np.int64)
    return Track(track_id, points, points.mean(axis=0), idx,
                 np.repeat(points.mean(axis=0)[None], idx.size, axis=0), idx.size, idx.size)


@pytest.mark.parametrize(('neighbour_frames', 'kept'), [(range(4, 28), 2), (range(10, 16), 1)])
def test_a_neighbour_the_larger_track_took_in_stays_its_own_track_when_seen_beside_it(
        neighbour_frames: range, kept: int) -> None:
    """A 12 cm box seen in 30 frames whose cloud also holds a touching 5 cm cube (the two
    were segmented as one in some frames), and the cube's own track. Seen beside the box in
    24 frames, the cube is another object; seen in 6, it is a fragment and is merged."""
    box = cube_surface((0.0, 0.0, 0.06), 0.12)
    cube = cube_surface((0.085, 0.0, 0.025), 0.05)
    big = track_of(1, np.concatenate([box, cube]), range(30))
    small = track_of(2, cube, neighbour_frames)
    tracks = final_tracks([big, small], RegistrationConfig())
    assert len(tracks) == kept
    assert tracks[0].track_id == 1
    # with the guard off the cube is always folded into the box's track
    assert len(final_tracks([big, small], RegistrationConfig(beside_together=0.0))) == 1


def test_a_larger_track_its_more_often_seen_part_covers_is_the_same_object_seen_again() -> None:
    """The whole cube seen in 60 frames, then only four of its faces in 140 more: one object,
    every face kept. A track of two cubes seen in 60 frames, then each cube on its own more
    often: two objects segmented as one, the joint track is dropped."""
    cube = cube_surface((0.0, 0.0, 0.04), 0.08)
    sides = cube[np.abs(cube[:, 2] - 0.04) < 0.04 - 1e-9]
    whole = track_of(1, cube, range(60))
    tracks = final_tracks([whole, track_of(2, sides, range(60, 200))], RegistrationConfig())
    assert len(tracks) == 1
    assert tracks[0].points[:, 2].max() == pytest.approx(0.08, abs=0.003)
    dropped = final_tracks([whole, track_of(2, sides, range(60, 200))],
                           RegistrationConfig(restart_share=1.0))
    assert len(dropped) == 1
    assert dropped[0].points[:, 2].max() < 0.08 - 0.003
    small = cube_surface((0.0, 0.0, 0.03), 0.06)
    large = cube_surface((0.2, 0.0, 0.05), 0.10)
    joint = track_of(1, np.concatenate([small, large]), range(60))
    kept = final_tracks([joint, track_of(2, small, range(60, 200)),
                         track_of(3, large, range(60, 190))], RegistrationConfig())
    assert sorted(t.track_id for t in kept) == [2, 3]


def test_an_object_first_seen_on_the_far_side_of_the_sweep_gets_its_own_track() -> None:
    scene = Tabletop([*OBJECTS, Box((0.05, 0.05, 0.12), (0.3, -0.3), YELLOW)])
    reg = InstanceRegistrar()
    for k in range(16):
        frame, truth = scene.render(camera_at(0.2 * k, distance=0.8), INTR, index=k)
        reg.add_frame(frame, truth)
    assert len(reg.tracks()) == 4


def test_registration_config_rejects_a_non_positive_voxel_size() -> None:
    with pytest.raises(ConfigError, match='voxel_size_m'):
        RegistrationConfig(voxel_size_m=0.0)
    with pytest.raises(ConfigError, match=r'absorb_min_inlier must be a fraction in \[0, 1\]'):
        RegistrationConfig(absorb_min_inlier=1.5)
    with pytest.raises(ConfigError, match=r'chamfer_trim must be a fraction in \[0, 1\)'):
        RegistrationConfig(chamfer_trim=1.0)
    RegistrationConfig(min_inlier_fraction=1.0)  # a share may be all


# -- speed paths -------------------------------------------------------------------------------

def test_brute_force_index_finds_the_same_nearest_points_as_the_kd_tree() -> None:
    from scipy.spatial import cKDTree

    from rf_annotate_core.registration import BruteForceIndex

    rng = np.random.default_rng(3)
    cloud = rng.uniform(0.0, 0.2, size=(700, 3))
    queries = rng.uniform(-0.05, 0.25, size=(600, 3))
    for bound in (np.inf, 0.01):
        d_kd, i_kd = cKDTree(cloud).query(queries, distance_upper_bound=bound)
        d_bf, i_bf = BruteForceIndex(cloud).query(queries, distance_upper_bound=bound)
        np.testing.assert_allclose(d_bf, d_kd, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(i_bf, i_kd)
    empty = BruteForceIndex(np.zeros((0, 3)))
    assert empty.n == 0
    assert np.all(np.isinf(empty.query(queries)[0]))


def test_brute_force_registration_gives_the_kd_tree_tracks() -> None:
    frames = sequence(12)
    fast = InstanceRegistrar()
    slow = InstanceRegistrar(RegistrationConfig(brute_force=True))
    for frame, truth in frames:
        ids_fast = [cid for _i, cid in fast.add_frame(frame, truth)]
        ids_slow = [cid for _i, cid in slow.add_frame(frame, truth)]
        assert ids_fast == ids_slow
    a, b = fast.tracks(), slow.tracks()
    assert [t.track_id for t in a] == [t.track_id for t in b]
    for ta, tb in zip(a, b):
        np.testing.assert_allclose(ta.points, tb.points, atol=1e-12)


def test_matching_a_frame_and_committing_it_later_gives_the_tracks_of_add_frame() -> None:
    frames = sequence(12)
    whole, split = InstanceRegistrar(), InstanceRegistrar()
    for k, (frame, truth) in enumerate(frames):
        ids_whole = [cid for _i, cid in whole.add_frame(frame, truth)]
        ids_split = [cid for _i, cid in split.match_frame(frame, truth)]
        assert ids_split == ids_whole
        if k % 3 == 0:
            split.commit()  # otherwise the next match_frame (or tracks) commits it
            split.commit()  # committing twice takes the frame in once
    a, b = whole.tracks(), split.tracks()
    assert [(t.track_id, t.seen_count, t.expected_count) for t in a] == \
        [(t.track_id, t.seen_count, t.expected_count) for t in b] == \
        [(t.track_id, 12, 12) for t in a]
    for ta, tb in zip(a, b):
        np.testing.assert_array_equal(ta.points, tb.points)
        np.testing.assert_array_equal(ta.frame_centroids, tb.frame_centroids)


def test_skipping_candidates_that_cannot_match_changes_no_answer(monkeypatch) -> None:
    from rf_annotate_core import registration

    touching = Tabletop([Box((0.10, 0.08, 0.10), (-0.05, 0.0), RED),
                         Box((0.08, 0.08, 0.06), (0.04, 0.0), GREEN),
                         Box((0.06, 0.06, 0.12), (0.0, 0.07), BLUE)])
    frames = []
    for k in range(20):
        frame, truth = touching.render(camera_at(0.3 + 1.2 * k / 19, distance=0.7), INTR,
                                       index=k)
        if k % 4 == 3:  # under-segmented: red and green as one region, half on each
            truth = np.where(truth == 2, 1, truth)
        frames.append((frame, truth))
    reg = InstanceRegistrar()
    cfg = reg.config
    useful = min(cfg.min_inlier_fraction, cfg.min_part_inlier_fraction)
    compared = skipped = 0
    for frame, truth in frames:
        views = [reg._view(c, frame) for c in reg._candidates]
        for inst in backproject_instances(frame, truth, cfg) if views else []:
            state = reg._rng.bit_generator.state  # both runs draw the same samples
            scores = {}
            for prune in (False, True):
                monkeypatch.setattr(registration, '_PRUNE', prune)
                reg._rng.bit_generator.state = state
                scores[prune] = reg._scores(inst, views)
            (f0, r0, i0, c0), (f1, r1, i1, c1) = scores[False], scores[True]
            can = i0 >= useful  # the candidates the instance may match, without skipping
            np.testing.assert_array_equal(f1[can], f0[can])
            np.testing.assert_array_equal(r1[can], r0[can])
            np.testing.assert_array_equal(i1[can], i0[can])
            np.testing.assert_array_equal(c1[can], c0[can])
            assert np.all(np.isinf(f1[~can]) | (f1[~can] == f0[~can]))
            compared += int(can.sum())
            skipped += int(np.isinf(f1[~can]).sum() - np.isinf(f0[~can]).sum())
        reg.add_frame(frame, truth)
    assert compared >= 40
    assert skipped >= 20, 'the touching neighbours should have been skipped'
    assert len(reg.tracks()) == 3


def test_the_back_projection_stride_grows_with_the_image_rows() -> None:
    cfg = RegistrationConfig()
    assert [cfg.stride_for(r) for r in (120, 168, 240, 480, 720)] == [2, 2, 2, 4, 6]
    assert RegistrationConfig(max_sample_rows=0).stride_for(480) == cfg.pixel_stride
    with pytest.raises(ConfigError, match='max_sample_rows'):
        RegistrationConfig(max_sample_rows=-1)
