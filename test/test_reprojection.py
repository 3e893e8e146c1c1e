"""Tests of label reprojection: frame instances -> final tracks -> painted label images."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_registration import INTR, OBJECTS, SCENE, nearest_object, sequence
from test_segmentation import camera_at

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import image_positions, invert
from rf_annotate_core.registration import (
    FrameInstance,
    InstanceRegistrar,
    RegistrationConfig,
    Track,
    backproject_instances,
)
from rf_annotate_core.reprojection import (
    Reprojector,
    assign_instances_to_tracks,
    paint_labels,
    split_mixed,
)


@pytest.fixture(scope='module')
def tracks() -> list[Track]:
    reg = InstanceRegistrar()
    for frame, truth in sequence(16, seed=3):
        reg.add_frame(frame, truth)
    out = reg.tracks()
    assert sorted(nearest_object(t) for t in out) == [1, 2, 3]
    return out


def test_each_instance_of_a_new_view_is_assigned_the_track_of_its_object(
        tracks: list[Track]) -> None:
    frame, truth = SCENE.render(camera_at(0.9, distance=0.7, elevation=1.1), INTR, index=50)
    labels = np.zeros_like(truth)
    for obj, label in ((1, 7), (2, 3), (3, 12)):
        labels[truth == obj] = label
    instances = backproject_instances(frame, labels, RegistrationConfig())
    assigned = assign_instances_to_tracks(instances, tracks, max_distance_m=0.02)
    track_of = {nearest_object(t): t.track_id for t in tracks}
    assert assigned == {7: track_of[1], 3: track_of[2], 12: track_of[3]}


def test_a_part_of_an_object_is_assigned_the_object_track(tracks: list[Track]) -> None:
    frame, truth = SCENE.render(camera_at(0.6), INTR, index=51)
    rows = np.arange(truth.shape[0])[:, None]
    top = int(np.median(np.nonzero(truth == 2)[0]))
    labels = np.where((truth == 2) & (rows < top), 5, 0).astype(np.int32)
    instances = backproject_instances(frame, labels, RegistrationConfig())
    track_of = {nearest_object(t): t.track_id for t in tracks}
    assert assign_instances_to_tracks(instances, tracks, max_distance_m=0.02) == {5: track_of[2]}


def test_an_instance_far_from_every_track_is_assigned_zero(tracks: list[Track]) -> None:
    frame, truth = SCENE.render(camera_at(0.6), INTR, index=52)
    labels = np.zeros_like(truth)
    labels[(truth == 0) & (frame.depth > 0)] = 9
    labels[(truth == 1)] = 4
    instances = backproject_instances(frame, labels, RegistrationConfig())
    assigned = assign_instances_to_tracks(instances, tracks, max_distance_m=0.02)
    assert assigned[9] == 0
    assert assigned[4] == {nearest_object(t): t.track_id for t in tracks}[1]


def test_assign_instances_to_tracks_with_no_tracks_assigns_zero() -> None:
    frame, truth = SCENE.render(camera_at(0.6), INTR, index=53)
    instances = backproject_instances(frame, truth, RegistrationConfig())
    assert assign_instances_to_tracks(instances, [], max_distance_m=0.02) == {
        i.label: 0 for i in instances}
    assert len(instances) == len(OBJECTS)


def test_assign_instances_to_tracks_rejects_a_non_positive_distance() -> None:
    with pytest.raises(ConfigError, match='max_distance_m'):
        assign_instances_to_tracks([], [], max_distance_m=0.0)


def test_paint_labels_maps_ids_and_leaves_unknown_ids_unlabelled() -> None:
    seg = np.array([[0, 1, 2], [3, 2, 1]], dtype=np.int32)
    out = paint_labels(seg, {1: 40000, 2: 7})
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, [[0, 40000, 7], [0, 7, 40000]])


def test_paint_labels_accepts_ids_beyond_those_in_the_image() -> None:
    seg = np.array([[0, 1]], dtype=np.int32)
    np.testing.assert_array_equal(paint_labels(seg, {1: 2, 9: 3}), [[0, 2]])


@pytest.mark.parametrize(('seg', 'mapping', 'match'), [
    (np.array([[0, 1]]), {1: 70000}, '0..65535'),
    (np.array([[0, -1]]), {1: 1}, '>= 0'),
])
def test_paint_labels_rejects_values_or_ids_out_of_range(seg: np.ndarray, mapping: dict[int, int],
                                                        match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        paint_labels(seg, mapping)


def test_a_reprojector_built_once_assigns_as_the_one_shot_function(tracks: list[Track]) -> None:
    from rf_annotate_core.reprojection import Reprojector

    rng = np.random.default_rng(4)
    reprojector = Reprojector(tracks, max_distance_m=0.02)
    for k in range(5):
        instances = [FrameInstance(k, 1 + j, t.points[rng.choice(len(t.points), 80)]
                                   + rng.normal(0, 0.002, (80, 3)), t.centroid, 80)
                     for j, t in enumerate(tracks)]
        assert reprojector.assign(instances) == assign_instances_to_tracks(
            instances, tracks, max_distance_m=0.02)
        assert reprojector.assign(instances) == {1 + j: t.track_id for j, t in enumerate(tracks)}


def test_an_instance_keeps_the_track_the_registration_matched_it_to(
        tracks: list[Track]) -> None:
    """A track that took a segment of two objects in some frames holds both surfaces, and
    explains a segment of either as well as its own track does (here: better, it holds the
    segment's very points). The segment keeps the track the registration matched it to in
    its frame (its centroid is that track's centroid there); the nearest track otherwise."""
    frame, truth = SCENE.render(camera_at(0.9, distance=0.7, elevation=1.1), INTR, index=50)
    labels = np.where(truth == 2, 3, 0).astype(np.int32)
    (inst,) = backproject_instances(frame, labels, RegistrationConfig())
    track_of = {nearest_object(t): t for t in tracks}
    own = dataclasses.replace(track_of[2], frame_indices=np.array([inst.frame_index]),
                              frame_centroids=inst.centroid[None, :].copy())
    both = np.concatenate([track_of[1].points, inst.points_world])
    grown = Track(99, both, both.mean(axis=0), np.array([inst.frame_index + 1]),
                  inst.centroid[None, :] + 0.01, 2, 2)
    reproject = Reprojector([track_of[1], own, grown], max_distance_m=0.02)
    assert reproject.registered_track(inst) == 1
    assert reproject.assign([inst]) == {3: own.track_id}
    nearest = Reprojector([track_of[1], own, grown], max_distance_m=0.02,
                          follow_registration=False)
    assert nearest.assign([inst]) == {3: 99}
    # another frame, or a centroid that is not the instance's (several instances matched
    # together), or two tracks claiming it: the nearest track
    for other in (dataclasses.replace(inst, frame_index=inst.frame_index + 2),
                  dataclasses.replace(inst, centroid=inst.centroid + 1e-4)):
        assert reproject.registered_track(other) is None
        assert reproject.assign([other]) == {3: 99}
    twice = dataclasses.replace(grown, frame_indices=own.frame_indices,
                                frame_centroids=own.frame_centroids)
    assert Reprojector([own, twice], max_distance_m=0.02).assign([inst]) == {3: 99}
    # the registration's track too far from the instance (moved off it): the nearest one
    moved = dataclasses.replace(own, points=own.points + 0.1)
    assert Reprojector([moved, grown], max_distance_m=0.02).assign([inst]) == {3: 99}


def test_an_instance_over_two_tracks_is_split_along_them(tracks: list[Track]) -> None:
    """One segment over all of object 1 and a strip of object 2 (a frame where the
    segmenter joined two objects the tracks keep apart): the strip goes to object 2's track,
    the rest stays object 1's."""
    frame, truth = SCENE.render(camera_at(0.6), INTR, index=53)
    rows = np.arange(truth.shape[0])[:, None]
    on_2 = np.nonzero(truth == 2)[0]
    strip = (truth == 2) & (rows < np.percentile(on_2, 25))
    labels = np.where((truth == 1) | strip, 4, 0).astype(np.int32)
    labels[truth == 3] = 6
    instances = backproject_instances(frame, labels, RegistrationConfig())
    reproject = Reprojector(tracks, max_distance_m=0.02)
    track_of = {nearest_object(t): t.track_id for t in tracks}
    assigned = reproject.assign(instances)
    assert assigned == {4: track_of[1], 6: track_of[3]}
    t_camera_world = invert(frame.t_world_camera)

    def seen(instances: list[FrameInstance]) -> list[FrameInstance]:
        return [dataclasses.replace(i, pixels_uv=image_positions(i.points_world, t_camera_world,
                                                                 INTR)) for i in instances]

    instances = seen(instances)
    split = {'within_m': 0.01, 'off_own_m': 0.02, 'min_points': 5}
    seg, got = split_mixed(labels, instances, assigned, reproject, min_share=0.05,
                           **split)
    assert got == {4: track_of[1], 6: track_of[3], 7: track_of[2]}
    assert np.array_equal(seg[labels == 6], np.full((labels == 6).sum(), 6))
    # the strip's pixels go to the new label; a few at its edge may stay (nearest point)
    assert np.mean(seg[strip] == 7) > 0.9
    assert np.mean(seg[truth == 1] == 4) > 0.97
    # no instance straddles: nothing changes, and a too-high share keeps the join
    whole = np.where(truth > 0, truth, 0).astype(np.int32)
    parts = seen(backproject_instances(frame, whole, RegistrationConfig()))
    same, kept = split_mixed(whole, parts, reproject.assign(parts), reproject, min_share=0.05,
                             **split)
    assert np.array_equal(same, whole)
    assert kept == reproject.assign(parts)
    joined, kept = split_mixed(labels, instances, assigned, reproject, min_share=0.5, **split)
    assert np.array_equal(joined, labels)
    assert kept == assigned
    # without image positions an instance is labelled whole
    blind = [dataclasses.replace(i, pixels_uv=None) for i in instances]
    joined, kept = split_mixed(labels, blind, assigned, reproject, min_share=0.05, **split)
    assert np.array_equal(joined, labels)
    assert kept == assigned


def test_an_instance_that_no_track_explains_alone_is_split_among_those_that_do_together(
        tracks: list[Track]) -> None:
    """One segment over the whole of the three objects (objects the segmenter joined in a
    frame; no track is within the reprojection distance of the whole: each holds less than
    half of it): its pixels go to the three tracks, each nearly all of its own object's; a
    segment that only one track covers, in part, stays unlabelled."""
    frame, truth = SCENE.render(camera_at(0.6), INTR, index=54)
    labels = np.where(truth > 0, 4, 0).astype(np.int32)
    t_camera_world = invert(frame.t_world_camera)
    instances = [dataclasses.replace(i, pixels_uv=image_positions(i.points_world,
                                                                  t_camera_world, INTR))
                 for i in backproject_instances(frame, labels, RegistrationConfig())]
    reproject = Reprojector(tracks, max_distance_m=0.02)
    assigned = reproject.assign(instances)
    assert assigned == {4: 0}
    track_of = {nearest_object(t): t.track_id for t in tracks}
    split = {'within_m': 0.01, 'off_own_m': 0.02, 'min_points': 5, 'min_share': 0.15}
    seg, got = split_mixed(labels, instances, assigned, reproject, **split)
    painted = np.vectorize(lambda v: got.get(int(v), 0))(seg)
    for k in (1, 2, 3):
        assert np.mean(painted[truth == k] == track_of[k]) > 0.95
    # the table beside object 1 in one segment with it: one track covers too little of it
    table = (truth == 0) & (frame.depth > 0) & (np.arange(truth.shape[1])[None, :] < 200)
    lone = np.where((truth == 1) | table, 4, 0).astype(np.int32)
    parts = [dataclasses.replace(i, pixels_uv=image_positions(i.points_world, t_camera_world,
                                                              INTR))
             for i in backproject_instances(frame, lone, RegistrationConfig())]
    same, kept = split_mixed(lone, parts, reproject.assign(parts), reproject, **split)
    assert np.array_equal(same, lone)
    assert kept == {4: 0}


@pytest.mark.parametrize('bad', [{'split_within_m': -0.01}, {'split_min_share': 1.5},
                                 {'split_min_points': -1}])
def test_the_split_settings_are_checked(bad: dict[str, float]) -> None:
    from rf_annotate_core.pipeline import PipelineConfig

    with pytest.raises(ConfigError, match='split_within_m'):
        PipelineConfig(**bad)  # type: ignore[arg-type]


def _nearest_labels(seg: np.ndarray, r: int, c: int) -> set[int]:
    """The labels at the least chessboard distance from pixel (r, c), by brute force."""
    rows, cols = np.nonzero(seg)
    d = np.maximum(np.abs(rows - r), np.abs(cols - c))
    return {int(v) for v in seg[rows[d == d.min()], cols[d == d.min()]]}


def test_unlabelled_pixels_the_segments_enclose_go_to_the_nearest_segment() -> None:
    """A ring's hole goes to the ring; a hole that two segments close together (a bowl's
    floor between its inside and its rim) is shared by nearness; a notch open to the
    image's edge, or to the unlabelled pixels around the segments, stays unlabelled."""
    from rf_annotate_core.reprojection import fill_enclosed

    seg = np.zeros((60, 80), dtype=np.uint16)
    seg[5:25, 5:25] = 1
    seg[10:20, 10:20] = 0  # the ring's hole
    seg[5:30, 40:50] = 2  # two segments around one hole
    seg[5:30, 50:60] = 3
    seg[10:25, 45:55] = 0
    seg[35:60, 5:25] = 4  # a U open at the image's bottom edge
    seg[40:60, 10:20] = 0
    seg[35:50, 40:60] = 5  # a notch open to its side
    seg[40:45, 45:60] = 0
    out = fill_enclosed(seg)
    assert out.dtype == np.uint16
    assert out.shape == seg.shape
    assert np.all(out[10:20, 10:20] == 1)
    hole = np.argwhere(seg[10:25, 45:55] == 0) + np.array([10, 45])
    for r, c in hole:
        assert int(out[r, c]) in _nearest_labels(seg, int(r), int(c))
    assert set(np.unique(out[10:25, 45:55]).tolist()) == {2, 3}
    assert np.all(out[40:60, 10:20] == 0)
    assert np.all(out[40:45, 45:60] == 0)
    changed = out != seg
    assert changed.sum() == 100 + hole.shape[0]
    # nothing enclosed: the very same image back; no segment at all: the same
    open_only = np.where(changed, out, seg)
    open_only[10:20, 10:20] = 1
    open_only[10:25, 45:55] = 2
    assert fill_enclosed(open_only) is open_only
    empty = np.zeros((8, 8), dtype=np.uint16)
    assert fill_enclosed(empty) is empty


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_enclosed_pixels_take_a_nearest_label_on_random_blobs(seed: int) -> None:
    """Random blobs of four labels: every pixel filled had no unlabelled path to the edge
    and took one of the labels nearest to it; no other pixel changed."""
    from scipy import ndimage

    from rf_annotate_core.reprojection import fill_enclosed

    rng = np.random.default_rng(seed)
    seg = np.zeros((48, 64), dtype=np.uint16)
    for label in range(1, 5):
        blob = ndimage.binary_dilation(rng.random(seg.shape) < 0.004, iterations=4)
        seg[blob & (rng.random(seg.shape) < 0.8)] = label
    out = fill_enclosed(seg)
    outside, _ = ndimage.label(seg == 0)
    edge = set(np.unique(np.concatenate([outside[0], outside[-1], outside[:, 0],
                                         outside[:, -1]])).tolist()) - {0}
    enclosed = (seg == 0) & ~np.isin(outside, list(edge))
    assert enclosed.any()
    assert np.array_equal(out != seg, enclosed)
    for r, c in np.argwhere(enclosed):
        assert int(out[r, c]) in _nearest_labels(seg, int(r), int(c))


def test_the_labelled_masks_fill_what_the_segments_enclose_only_when_asked() -> None:
    from rf_annotate_core.pipeline import PipelineConfig, split_frame

    seg = np.zeros((20, 20), dtype=np.uint16)
    seg[2:12, 2:12] = 3
    seg[5:8, 5:8] = 0
    reproject = Reprojector([], max_distance_m=0.02)
    filled, tracks = split_frame(PipelineConfig(), reproject, seg, [], {3: 7})
    assert tracks == {3: 7}
    assert np.all(filled[2:12, 2:12] == 3)
    assert int(filled.sum()) == 3 * 100
    kept, _ = split_frame(PipelineConfig(fill_enclosed=False), reproject, seg, [], {3: 7})
    assert np.array_equal(kept, seg)
