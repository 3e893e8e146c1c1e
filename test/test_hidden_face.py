"""The ``coherent`` matcher's hidden-face rule: a tag pinned inside a track's prism, off its
cloud, scores as if on the cloud; a tag pinned under it is still a distractor."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest
from test_coherence import FPS, T0, antenna_path, hopping_reads
from test_facing import antenna_poses

from rf_annotate_core.coherence import (
    REASON_NO_TRACK,
    CoherenceConfig,
    CoherentMatcher,
    hidden_face_pick,
    inside_prism,
)
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.facing import FacingConfig
from rf_annotate_core.matching import MatchConfig, MatchInputs, build_match_inputs
from rf_annotate_core.simulation.rfid import simulate_reads
from rf_annotate_core.simulation.scene import TagSpec

CUBE = np.array([0.0, 0.05, 0.03])
"""A 6 cm cube on a table, its front face towards the rig (-y)."""

BACK = CUBE + np.array([0.0, 0.03, 0.0])
"""A tag on the cube's back face, which the camera never sees (3 cm from the seen faces)."""

UNDER = CUBE + np.array([0.0, 0.0, -0.09])
"""A distractor tag 6 cm under the cube's bottom (under the table top)."""

OFF = CoherenceConfig(hidden_face_sigma_m=0.0)


def seen_faces(centre: np.ndarray, side: float = 0.06, n: int = 600) -> np.ndarray:
    """(n, 3) points on the top and front faces of a cube: what the camera saw of it (m)."""
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (n, 3)) * side
    top = rng.random(n) < 0.5
    p[top, 2] = 0.5 * side
    p[~top, 1] = -0.5 * side
    return p + centre


@cache
def cube_with(seed: int, *, fixed_channel: bool = True) -> MatchInputs:
    """Reads of BACK and UNDER (13 s, noise 0.1 rad) and the cube's seen faces as its track."""
    rng = np.random.default_rng(seed)
    stamps = T0 + np.round(np.arange(200) * 1e9 / FPS).astype(np.int64)
    antenna = antenna_path(200)
    reads = hopping_reads(rng, np.array([BACK, UNDER]), stamps, antenna,
                          fixed_channel=fixed_channel)
    return build_match_inputs(track_ids=[1], track_centroids=CUBE[None],
                              track_points=[seen_faces(CUBE)], antenna_positions=antenna,
                              frame_stamps_ns=stamps, reads=reads)


def test_the_prism_holds_hidden_faces_and_nothing_under_or_beside_the_object():
    cloud = seen_faces(CUBE)
    assert inside_prism(cloud, BACK, 0.01)
    assert inside_prism(cloud, CUBE + np.array([0.03, 0.0, -0.02]), 0.01)  # a hidden side
    assert not inside_prism(cloud, UNDER, 0.01)
    assert not inside_prism(cloud, CUBE + np.array([0.06, 0.0, 0.0]), 0.01)  # 3 cm beside
    line = np.stack([np.linspace(0, 0.1, 20), np.zeros(20), np.zeros(20)], axis=1)
    assert not inside_prism(line, np.zeros(3), 0.01)  # no footprint: never inside


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_a_fixed_channel_tag_on_a_hidden_face_is_matched_and_a_tag_under_the_table_is_not(seed):
    """Measured, seeds 1-5: the back-face tag's LLR on the cube is -68 to -101 (below the
    "on no track" score of -60) and its position is known to 0.8-1.0 cm; the tag under the
    table scores -96 to -110, known to 1.9-2.0 cm, and lies outside the prism anyway."""
    inputs = cube_with(seed)
    llr = CoherentMatcher(config=OFF).scores(inputs).llr[0]
    assert llr[0] < -CoherenceConfig().distractor_llr  # the misfit of a face never seen
    without = CoherentMatcher(config=OFF).match(inputs, MatchConfig())
    assert without.pairs == ()
    assert without.reason_of_tag(0) == REASON_NO_TRACK
    result = CoherentMatcher().match(inputs, MatchConfig())
    assert [(p.track_index, p.tag_index) for p in result.pairs] == [(0, 0)]
    assert result.reason_of_tag(1) == REASON_NO_TRACK


def test_a_tag_on_a_seen_face_scores_the_same_with_and_without_the_rule():
    rng = np.random.default_rng(4)
    stamps = T0 + np.round(np.arange(200) * 1e9 / FPS).astype(np.int64)
    antenna = antenna_path(200)
    front = CUBE + np.array([0.01, -0.03, 0.0])
    reads = hopping_reads(rng, front[None], stamps, antenna, fixed_channel=True)
    inputs = build_match_inputs(track_ids=[1], track_centroids=CUBE[None],
                                track_points=[seen_faces(CUBE)], antenna_positions=antenna,
                                frame_stamps_ns=stamps, reads=reads)
    on = CoherentMatcher().scores(inputs)
    off = CoherentMatcher(config=OFF).scores(inputs)
    assert on.llr[0, 0] == pytest.approx(off.llr[0, 0])
    assert on.llr[0, 0] > -5.0


def test_the_rule_scores_the_hidden_face_pair_at_the_tags_own_place():
    inputs = cube_with(1)
    on = CoherentMatcher().scores(inputs)
    assert on.llr[0, 0] == pytest.approx(on.facing[0, 0])  # phase LLR 0, the facing term
    assert on.llr[0, 0] > -5.0
    assert on.llr[0, 1] == pytest.approx(CoherentMatcher(config=OFF).scores(inputs).llr[0, 1])


def test_with_hopping_the_position_is_too_loose_for_the_rule_to_act():
    inputs = cube_with(1, fixed_channel=False)
    fits = CoherentMatcher().scores(inputs).fits
    assert fits[0] is not None
    weakest = np.linalg.eigvalsh(fits[0].information)[0]
    assert np.sqrt(CoherenceConfig().temperature / weakest) > 0.015
    on = CoherentMatcher().match(inputs, MatchConfig())
    off = CoherentMatcher(config=OFF).match(inputs, MatchConfig())
    assert [(p.track_index, p.tag_index) for p in on.pairs] == [
        (p.track_index, p.tag_index) for p in off.pairs]


def test_invalid_hidden_face_settings_are_refused_with_the_bad_value():
    with pytest.raises(ConfigError, match='hidden_face_sigma_m'):
        CoherenceConfig(hidden_face_sigma_m=-0.01)
    with pytest.raises(ConfigError, match='hidden_face_margin_m'):
        CoherenceConfig(hidden_face_margin_m=-1.0)
    with pytest.raises(ConfigError, match='hidden_face_gap_m'):
        CoherenceConfig(hidden_face_gap_m=-0.5)


def _standing_cylinder(n: int = 800) -> np.ndarray:
    """(n, 3) points on the side of a cylinder, radius 3 cm, z from 0 to 15 cm (m)."""
    rng = np.random.default_rng(5)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([0.03 * np.cos(a), 0.03 * np.sin(a), rng.uniform(0, 0.15, n)], axis=1)


Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking a z-up world to a y-up one (z -> y)."""


def test_the_prism_stands_along_the_given_up_axis():
    """A standing cylinder's prism is the cylinder: a point by its corner of the bounding box
    (4.2 cm from the axis, 1 cm margin) is outside when z is up, inside a prism taken
    along x (the box). The same world turned y-up gives the z-up answers with up = y."""
    cloud = _standing_cylinder()
    corner, axis, above = (np.array([0.03, 0.03, 0.07]), np.array([0.0, 0.0, 0.07]),
                           np.array([0.0, 0.0, 0.18]))
    assert not inside_prism(cloud, corner, 0.01)
    assert not inside_prism(cloud, corner, 0.01, np.array([0.0, 0.0, 2.0]))  # any length
    assert inside_prism(cloud, corner, 0.01, np.array([1.0, 0.0, 0.0]))
    turned = cloud @ Y_UP.T
    y_up = np.array([0.0, 1.0, 0.0])
    for point, inside in ((corner, False), (axis, True), (above, False)):
        assert inside_prism(cloud, point, 0.01) is inside
        assert inside_prism(turned, Y_UP @ point, 0.01, y_up) is inside


def test_the_matcher_takes_its_prisms_along_up_world(monkeypatch):
    import rf_annotate_core.coherence as coherence

    seen: list[np.ndarray] = []
    real = coherence.inside_prism

    def spy(cloud, point, margin, up=None):
        seen.append(np.asarray(up))
        return real(cloud, point, margin, up)

    monkeypatch.setattr(coherence, 'inside_prism', spy)
    inputs = cube_with(1)
    turned = build_match_inputs(
        track_ids=[1], track_centroids=(Y_UP @ CUBE)[None],
        track_points=[seen_faces(CUBE) @ Y_UP.T],
        antenna_positions=np.asarray(inputs.antenna_positions) @ Y_UP.T,
        frame_stamps_ns=inputs.frame_stamps_ns, reads=inputs.reads)
    upright = CoherentMatcher().scores(inputs)
    assert seen
    assert all(np.allclose(u, [0, 0, 1]) for u in seen)
    seen.clear()
    on_y = CoherentMatcher(config=CoherenceConfig(up_world=(0.0, 1.0, 0.0))).scores(turned)
    assert seen
    assert all(np.allclose(u, [0, 1, 0]) for u in seen)
    np.testing.assert_allclose(on_y.llr, upright.llr, atol=0.05)  # the same scene, turned
    with pytest.raises(ConfigError, match=r'up_world must be 3 finite numbers'):
        CoherenceConfig(up_world=(0.0, 0.0, 0.0))


CONTACT = TagSpec('E20000000000000000000002', np.array([-0.002, 0.0, 0.03]),
                  np.array([1.0, 0.0, 0.0]), object_id=1)
"""A tag on the contact face of the left of two touching 6 cm cubes (x = 0), facing out of
it into the right one: on neither camera-seen cloud, inside both cubes' prisms."""


@cache
def touching_cubes(seed: int, right_back_m: float) -> MatchInputs:
    """Fixed-channel reads (RSSI included) of CONTACT and the seen faces of the left cube and
    of the right one, set ``right_back_m`` further from the rig (its front face nearer the
    tag's place)."""
    stamps, centres, poses_at = antenna_poses(200)
    cubes = np.array([[-0.03, 0.0, 0.03], [0.03, right_back_m, 0.03]])
    reads, _ = simulate_reads((CONTACT,), int(stamps[0]), int(stamps[-1]), poses_at,
                              hopping=False, rng=np.random.default_rng(seed))
    return build_match_inputs(track_ids=[1, 2], track_centroids=cubes,
                              track_points=[seen_faces(c) for c in cubes],
                              antenna_positions=centres, frame_stamps_ns=stamps, reads=reads)


@pytest.mark.parametrize(('right_back_m', 'facing_weight'), [(0.02, 1.0), (0.01, 0.3)])
def test_a_tag_on_the_hidden_face_between_two_objects_goes_to_the_one_it_faces_out_of(
        right_back_m, facing_weight):
    """Both cubes' prisms hold the tag's pinned place; the phase fits the neighbour's cloud
    about as well or better. Picking the prism with the best LLR gave the tag to the
    neighbour in 1 of seeds 1-8 (right cube 2 cm back, default facing weight) and in 4 (1 cm
    back, weight 0.3); picking the one it faces out of gives it to its own cube in all."""
    cfg = dataclasses.replace(CoherenceConfig(), facing=FacingConfig(weight=facing_weight))
    for seed in range(1, 9):
        inputs = touching_cubes(seed, right_back_m)
        pairs = CoherentMatcher(config=cfg).match(inputs, MatchConfig()).pairs
        assert [(p.track_index, p.tag_index) for p in pairs] == [(0, 0)], seed
        scores = CoherentMatcher(config=cfg).scores(inputs)
        assert scores.llr[0, 0] == pytest.approx(scores.facing[0, 0])  # the rule's score


def test_of_two_hidden_faces_the_one_the_tag_faces_out_of_wins_over_a_better_phase_fit():
    llr = np.array([-57.4, -1.9, -300.0])  # the own track's cloud fits the phase worse
    assert hidden_face_pick([0, 1], [0.0, -1.9], llr) == (0, 0.0)
    assert hidden_face_pick([1, 0], [-1.9, 0.0], llr) == (0, 0.0)  # in any order
    assert hidden_face_pick([0, 1], [-0.5, -0.5], llr) == (1, -0.5)  # a tie: the better LLR
    assert hidden_face_pick([2], [-3.0], llr) == (2, -3.0)
