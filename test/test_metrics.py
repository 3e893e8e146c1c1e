"""Mask and boundary P/R/F, Recall@, instance recall and matching precision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.metrics import (
    PRF,
    boundary,
    boundary_prf,
    default_boundary_tolerance,
    instance_recall,
    majority_owner,
    mask_prf,
    matching_precision,
    recall_at,
    registered_objects,
)


def square(top, left, side=20, shape=(60, 80)):
    m = np.zeros(shape, dtype=bool)
    m[top:top + side, left:left + side] = True
    return m


def test_shifted_squares_have_the_analytic_mask_scores():
    gt = square(10, 10)
    score = mask_prf(square(10, 15), gt)
    assert score == pytest.approx(PRF(0.75, 0.75, 0.75))
    half = np.zeros_like(gt)
    half[10:20, 10:30] = True
    assert mask_prf(half, gt) == pytest.approx(PRF(1.0, 0.5, 2 * 0.5 / 1.5))
    assert mask_prf(gt, half) == pytest.approx(PRF(0.5, 1.0, 2 * 0.5 / 1.5))


def test_empty_masks_follow_the_documented_conventions():
    empty = np.zeros((10, 10), dtype=bool)
    full = square(2, 2, side=5, shape=(10, 10))
    assert mask_prf(empty, empty) is None
    assert mask_prf(empty, full) == PRF(0.0, 0.0, 0.0)
    assert mask_prf(full, empty) == PRF(0.0, 1.0, 0.0)
    assert boundary_prf(empty, empty) is None
    assert boundary_prf(empty, full) == PRF(0.0, 0.0, 0.0)


def test_masks_of_different_shapes_are_rejected():
    with pytest.raises(ConfigError, match=r'equal shape, got \(4, 4\) and \(4, 5\)'):
        mask_prf(np.zeros((4, 4), bool), np.zeros((4, 5), bool))


def test_boundary_is_the_inner_ring_and_skips_the_image_border():
    ring = boundary(square(10, 10))
    assert ring.sum() == 4 * 20 - 4
    assert not ring[11:29, 11:29].any()
    corner = boundary(square(0, 0, side=5, shape=(10, 10)))
    assert corner.sum() == 5 + 5 - 1
    assert not corner[0, :4].any()


def test_boundary_scores_of_shifted_squares_without_tolerance_are_analytic():
    score = boundary_prf(square(10, 15), square(10, 10), tolerance_px=0)
    assert score == pytest.approx(PRF(30 / 76, 30 / 76, 30 / 76))


def test_boundary_scores_reach_one_once_the_tolerance_covers_the_shift():
    gt, pred = square(10, 10), square(10, 15)
    scores = [boundary_prf(pred, gt, tolerance_px=t).f for t in (0, 1, 2, 3, 4, 5)]
    assert scores == sorted(scores)
    assert scores[-1] == pytest.approx(1.0)
    assert scores[-2] < 1.0


def test_default_boundary_tolerance_is_davis_rounded_up():
    assert default_boundary_tolerance((480, 640)) == 7
    assert default_boundary_tolerance((10, 10)) == 1


def test_recall_at_counts_values_at_or_above_the_threshold_and_skips_missing():
    assert recall_at([0.8, 0.7, None, math.nan, 0.75]) == pytest.approx(2 / 3)
    assert recall_at([0.5], threshold=0.5) == 1.0
    assert math.isnan(recall_at([]))


def test_majority_owner_needs_purity_and_ignores_background_majorities():
    counts = {1: {0: 10, 5: 90}, 2: {0: 60, 6: 40}, 3: {6: 40, 7: 35, 0: 25}, 4: {}}
    assert majority_owner(counts, background=0) == {1: 5, 2: None, 3: None, 4: None}
    assert majority_owner(counts, background=0, min_purity=0.4)[3] == 6


def test_instance_recall_counts_objects_owned_by_exactly_one_track():
    owner = {1: 5, 2: 6, 3: 6, 4: None, 5: 9}
    assert registered_objects(owner, {5, 6, 7}) == {5}
    assert instance_recall(owner, {5, 6, 7}) == pytest.approx(1 / 3)
    assert math.isnan(instance_recall(owner, set()))


def test_matching_precision_counts_distractor_and_wrong_tracks_as_errors():
    owner = {1: 5, 2: 6, 3: None}
    epc_object = {'A': 5, 'B': 6, 'D': None}
    assert matching_precision({'A': 1, 'B': 2}, epc_object, owner) == 1.0
    assert matching_precision({'A': 2, 'B': 1, 'D': 3, 'X': 1}, epc_object, owner) == 0.0
    assert matching_precision({'A': 1, 'B': 3}, epc_object, owner) == 0.5
    assert math.isnan(matching_precision({}, epc_object, owner))
