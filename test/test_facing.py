"""RSSI facing term of ``coherent``: known answers on the reader model's reads."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest
from test_coherence import FPS, T0, antenna_path, cube_cloud

from rf_annotate_core.coherence import CoherenceConfig, CoherentMatcher, prepare_tag
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.facing import (
    FacingConfig,
    facing_evidence,
    facing_penalty,
    normal_log_likelihood,
    sphere_directions,
)
from rf_annotate_core.geometry import look_at
from rf_annotate_core.matching import MatchConfig, MatchInputs, build_match_inputs
from rf_annotate_core.simulation.rfid import simulate_reads
from rf_annotate_core.simulation.scene import TagSpec

LOOK = np.array([0.0, 0.0, 0.03])
CUBES = np.array([[-0.03, 0.0, 0.03], [0.03, 0.0, 0.03]])
"""Two 6 cm cubes side by side on a table, touching in the plane x = 0."""

BACK_TO_BACK = (
    TagSpec('E20000000000000000000000', np.array([-0.001, 0.0, 0.045]), np.array([1.0, 0, 0]),
            object_id=1),
    TagSpec('E20000000000000000000001', np.array([0.001, 0.0, 0.03]), np.array([-1.0, 0, 0]),
            object_id=2),
)
"""A tag on each contact face, 1.5 cm apart, facing opposite ways (into the other cube)."""


def antenna_poses(n_frames: int):
    """Frame stamps, antenna centres, and T_world_antenna at any stamps (boresight +x at LOOK)."""
    stamps = T0 + np.round(np.arange(n_frames) * 1e9 / FPS).astype(np.int64)
    centres = antenna_path(n_frames)

    def poses_at(query_ns):
        eye = np.stack([np.interp(query_ns, stamps, centres[:, a]) for a in range(3)], axis=1)
        out = np.empty((len(eye), 4, 4))
        for i, e in enumerate(eye):
            optical = look_at(e, LOOK)
            out[i] = optical[:, [2, 0, 1, 3]]  # x along the optical axis, right-handed
        return out

    return stamps, centres, poses_at


@cache
def back_to_back(seed: int, n_frames: int = 200) -> MatchInputs:
    """Simulated hopping reads (RSSI included) of BACK_TO_BACK, and the two cubes' clouds."""
    stamps, centres, poses_at = antenna_poses(n_frames)
    reads, _ = simulate_reads(BACK_TO_BACK, int(stamps[0]), int(stamps[-1]), poses_at,
                              hopping=True, rng=np.random.default_rng(seed))
    return build_match_inputs(track_ids=[1, 2], track_centroids=CUBES,
                              track_points=[cube_cloud(c, seed=i) for i, c in enumerate(CUBES)],
                              antenna_positions=centres, frame_stamps_ns=stamps, reads=reads)


def evidence(seed: int, tag: int):
    return prepare_tag(back_to_back(seed), tag, CoherenceConfig()).facing


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_the_rssi_of_a_tag_tells_which_way_it_faces(seed):
    """The true normal beats its opposite by far more than any pair score, and the best
    normal lies on its side (the sweep pins the normal only to a broad region: 5-67 degrees
    off over seeds 1-8)."""
    normals = sphere_directions(300)
    for tag in range(2):
        ev = evidence(seed, tag)
        assert ev is not None
        spec = BACK_TO_BACK[tag]
        ll = normal_log_likelihood(ev, spec.position, LOOK, normals, FacingConfig())
        assert normals[int(np.argmax(ll))] @ spec.normal > 0.0
        at = normal_log_likelihood(ev, spec.position, LOOK,
                                   np.stack([spec.normal, -spec.normal]), FacingConfig())
        assert at[0] - at[1] > 100.0, (tag, at)


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_a_tag_facing_out_of_its_track_costs_nothing_and_into_the_other_a_lot(seed):
    cfg = FacingConfig()
    for tag, own in ((0, 0), (1, 1)):
        ev = evidence(seed, tag)
        place = BACK_TO_BACK[tag].position
        mine = facing_penalty(ev, place, CUBES[own], LOOK, cfg)
        other = facing_penalty(ev, place, CUBES[1 - own], LOOK, cfg)
        assert -0.5 <= mine <= 0.0, (tag, mine)
        assert other < -5.0, (tag, other)


def test_back_to_back_tags_on_touching_objects_are_told_apart_by_their_rssi():
    """Phase alone cannot tell the two cubes apart (both clouds reach both tags): without the
    facing term every seed is a coin flip, and some go wrong; with it, each tag goes to its
    own cube in every seed."""
    on, off = [], []
    facing_off = dataclasses.replace(CoherenceConfig(), facing=FacingConfig(weight=0.0))
    for seed in range(1, 9):
        inputs = back_to_back(seed)
        on.append(CoherentMatcher().match(inputs, MatchConfig()).pairs)
        off.append(CoherentMatcher(config=facing_off).match(inputs, MatchConfig()).pairs)
    for pairs in on:
        assert sorted((p.track_index, p.tag_index) for p in pairs) == [(0, 0), (1, 1)]
    conf_on = [p.confidence for pairs in on for p in pairs]
    assert min(conf_on) > 0.6
    assert np.mean(conf_on) > 0.8
    assert max(p.confidence for pairs in off for p in pairs) < 0.6
    assert any(p.track_index != p.tag_index for pairs in off for p in pairs)


def test_an_rssi_that_does_not_vary_says_nothing():
    n = 200
    ant = np.column_stack([np.linspace(-0.3, 0.3, n), np.full(n, -0.8), np.full(n, 0.4)])
    stretch = np.repeat(np.arange(20), 10)
    t = np.linspace(0.0, 10.0, n)
    cfg = FacingConfig()
    assert facing_evidence(ant, np.full(n, -55.0), stretch, t, cfg) is None
    assert facing_evidence(ant, np.full(n, np.nan), stretch, t, cfg) is None
    rssi = np.where(np.arange(n) % 7 == 0, np.nan, np.linspace(-60.0, -50.0, n))
    ev = facing_evidence(ant, rssi, stretch, t, cfg)
    assert ev is not None
    assert np.all(np.isfinite(ev.rssi))
    assert facing_penalty(None, ant[0], ant[1], LOOK, cfg) == 0.0
    assert facing_penalty(ev, LOOK, LOOK, LOOK, cfg) == 0.0  # at the centroid itself


def test_bins_never_span_two_stretches_and_weigh_their_reads():
    ant = np.zeros((6, 3))
    ev = facing_evidence(ant, np.array([-50.0, -52, -54, -60, -61, -62]),
                         np.array([0, 0, 0, 1, 1, 1]), np.array([0.0, 0.1, 0.2, 0.21, 0.22, 0.5]),
                         FacingConfig(bin_s=0.25))
    assert ev is not None
    np.testing.assert_allclose(ev.rssi, [-52.0, -60.5, -62.0])
    np.testing.assert_allclose(ev.weight, [3 / 6, 2 / 5, 1 / 4])


def test_sphere_directions_are_unit_and_even():
    d = sphere_directions(300)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d.mean(axis=0)).max() < 0.01
    assert not d.flags.writeable


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'weight': -1.0}, 'weight'), ({'sigma_db': 0.0}, 'sigma_db'), ({'bin_s': 0.0}, 'bin_s'),
    ({'directions': 4}, 'directions'), ({'back_gain': 0.0}, 'back_gain'),
])
def test_invalid_facing_configuration_is_refused_with_the_bad_value(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        FacingConfig(**kwargs)


def _exact_rssi(antenna, point, normal, boresight, cfg):
    """RSSI (dBm) of the facing model itself, without noise, for a tag at ``point``."""
    to_ant = antenna - point
    d = np.linalg.norm(to_ant, axis=1)
    u = to_ant / d[:, None]
    b = np.clip(np.einsum('bi,bi->b', -u, boresight), 1e-6, 1.0)
    beam = np.maximum(10.0 * cfg.beam_exponent * np.log10(b), -20.0)
    x = u @ normal
    tag = 10.0 * np.log10(cfg.back_gain + (1.0 - cfg.back_gain) * ((1.0 + x) / 2) ** 2)
    return -30.0 - 40.0 * np.log10(d) + 2.0 * beam + 2.0 * tag


def test_the_beam_model_turns_with_the_antenna_boresight_where_the_inputs_carry_it():
    """A robot drives past with its antenna facing one way (+y), not turning to the scene:
    with the boresight the model explains the RSSI exactly (LL 0 at the true normal);
    taking the antenna to aim at the scene reads the beam's rise and fall as the tag's own
    pattern, and the true normal no longer fits (measured: LL -25.2 there, and -24.4 at the
    best of 300 normals)."""
    from rf_annotate_core.facing import FacingEvidence

    cfg = FacingConfig()
    n = 40
    antenna = np.column_stack([np.linspace(-0.6, 0.6, n), np.full(n, -0.6),
                               np.full(n, 0.35)])
    point, normal = np.array([0.0, 0.0, 0.03]), np.array([0.0, -1.0, 0.0])
    bore = np.tile([0.0, 1.0, 0.0], (n, 1))
    rssi = _exact_rssi(antenna, point, normal, bore, cfg)
    weight = np.ones(n)
    at_true = np.stack([normal])
    carried = normal_log_likelihood(FacingEvidence(antenna, rssi, weight, bore), point, LOOK,
                                    at_true, cfg)[0]
    assumed = normal_log_likelihood(FacingEvidence(antenna, rssi, weight), point, LOOK,
                                    at_true, cfg)[0]
    assert carried == pytest.approx(0.0, abs=1e-9)
    assert assumed < -20.0
    aim = LOOK - antenna
    aim /= np.linalg.norm(aim, axis=1)[:, None]
    straight = FacingEvidence(antenna, _exact_rssi(antenna, point, normal, aim, cfg), weight)
    assert normal_log_likelihood(straight, point, LOOK, at_true, cfg)[0] == pytest.approx(
        0.0, abs=1e-9)  # an antenna that does aim at the scene: the assumption is exact


def test_match_inputs_carry_unit_boresights_that_reach_the_rssi_bins():
    stamps, centres, poses_at = antenna_poses(200)
    reads, _ = simulate_reads(BACK_TO_BACK, int(stamps[0]), int(stamps[-1]), poses_at,
                              hopping=True, rng=np.random.default_rng(1))
    axes = poses_at(stamps)[:, :3, 0]
    inputs = build_match_inputs(track_ids=[1, 2], track_centroids=CUBES,
                                track_points=[cube_cloud(c, seed=i) for i, c in enumerate(CUBES)],
                                antenna_positions=centres, frame_stamps_ns=stamps, reads=reads,
                                antenna_axes=3.0 * axes)
    assert inputs.antenna_axes is not None
    np.testing.assert_allclose(inputs.antenna_axes, axes, atol=1e-12)
    ev = prepare_tag(inputs, 0, CoherenceConfig()).facing
    assert ev is not None
    assert ev.boresight is not None
    assert ev.boresight.shape == (ev.n_bins, 3)
    np.testing.assert_allclose(np.linalg.norm(ev.boresight, axis=1), 1.0, atol=1e-9)
    aim = LOOK - ev.antenna  # this rig does aim at LOOK: the bins' boresight says so
    aim /= np.linalg.norm(aim, axis=1)[:, None]
    assert np.min(np.einsum('bi,bi->b', aim, ev.boresight)) > 0.999
    assert prepare_tag(back_to_back(1), 0, CoherenceConfig()).facing.boresight is None
    zero = axes.copy()
    zero[7] = 0.0
    with pytest.raises(ConfigError, match=r'1 boresight.* of zero length or not finite, '
                                          r'first at frame 7'):
        build_match_inputs(track_ids=[1], track_centroids=CUBES[:1], antenna_positions=centres,
                           frame_stamps_ns=stamps, reads=reads, antenna_axes=zero)
    with pytest.raises(ConfigError, match=r'antenna_axes has shape \(199, 3\), expected'):
        build_match_inputs(track_ids=[1], track_centroids=CUBES[:1], antenna_positions=centres,
                           frame_stamps_ns=stamps, reads=reads, antenna_axes=axes[1:])


def test_the_pipeline_turns_the_configured_boresight_with_each_antenna_pose():
    from rf_annotate_core.geometry import transform_from
    from rf_annotate_core.pipeline import FrameRecord, PipelineConfig, SceneAnnotator

    rng = np.random.default_rng(3)
    quats = rng.normal(size=(4, 4))
    poses = [transform_from(rng.normal(size=3), q / np.linalg.norm(q)) for q in quats]

    def annotator(config: PipelineConfig) -> SceneAnnotator:
        a = SceneAnnotator(config)
        for i, pose in enumerate(poses):
            a.add_record(FrameRecord.of_labels(np.zeros((2, 2)), index=i, stamp_ns=T0 + i,
                                               instances=(), t_world_camera=np.eye(4),
                                               t_world_antenna=pose))
        return a

    np.testing.assert_allclose(annotator(PipelineConfig()).antenna_axes(),
                               [p[:3, 0] for p in poses], atol=1e-12)  # +x, REP 103
    np.testing.assert_allclose(
        annotator(PipelineConfig(antenna_boresight=(0.0, 0.0, 2.0))).antenna_axes(),
        [p[:3, 2] for p in poses], atol=1e-12)
    assert annotator(PipelineConfig(antenna_boresight=(0.0, 0.0, 0.0))).antenna_axes() is None
    with pytest.raises(ConfigError, match='antenna_boresight must be 3 finite numbers'):
        PipelineConfig(antenna_boresight=(1.0, 0.0))  # type: ignore[arg-type]
