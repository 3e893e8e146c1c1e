"""Tests of label reprojection: frame instances -> final tracks -> painted label images."""

from __future__ import annotations

import numpy as np
import pytest
from test_registration import INTR, OBJECTS, SCENE, nearest_object, sequence
from test_segmentation import camera_at

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.registration import (
    FrameInstance,
    InstanceRegistrar,
    RegistrationConfig,
    Track,
    backproject_instances,
)
from rf_annotate_core.reprojection import assign_instances_to_tracks, paint_labels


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
