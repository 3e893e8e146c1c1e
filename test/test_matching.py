"""Reward, Hungarian assignment, confidence and the matcher registry (paper III-C)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest
from numpy.testing import assert_allclose

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.matching import (
    MATCHERS,
    REASON_BELOW,
    REASON_LOST,
    REASON_NO_OVERLAP,
    REASON_NO_PROFILE,
    REASON_NO_READS,
    REASON_NO_TAGS,
    REASON_NO_TRACKS,
    REASON_READS_OUTSIDE,
    REASON_STILL,
    REASON_UNCERTAIN,
    Assignment,
    MatchConfig,
    Matcher,
    MatchInputs,
    MatchResult,
    RewardMatrices,
    Unmatched,
    assignment_confidence,
    build_match_inputs,
    drop_uncertain,
    get_matcher,
    match_informative,
    reward,
    reward_matrices,
    reward_scale,
    solve_assignment,
    uninformative_tags,
)
from rf_annotate_core.types import TagReads, wavelength

T0 = 1_700_000_000_000_000_000
FRAME_NS = 10**9 // 15
CHANNELS_KHZ = 902_750 + 500 * np.arange(50)


def antenna_path(n_frames):
    """A hand-held sweep: sideways, towards/away and a little up/down (m)."""
    t = np.arange(n_frames) / 15.0
    return np.stack([0.3 * np.sin(2 * np.pi * t / 4.0),
                     0.75 + 0.15 * np.sin(2 * np.pi * t / 3.1),
                     0.4 + 0.05 * np.sin(2 * np.pi * t / 2.3)], axis=1)


def hopping_reads(rng, tag_positions, frame_stamps, antenna, *, rate_hz=50.0, noise_rad=0.1):
    """Pi-periodic reads of tags at known positions: 50 hopping channels dwelling 0.2-0.4 s,
    a random phase offset per tag and channel, Gaussian phase noise."""
    ts = (frame_stamps - frame_stamps[0]) / 1e9
    hops = np.cumsum(rng.uniform(0.2, 0.4, size=int(ts[-1] / 0.2) + 2))
    hop_channel = rng.integers(0, CHANNELS_KHZ.size, size=hops.size + 1)
    parts = []
    for j, tag in enumerate(tag_positions):
        n = int(rate_hz * ts[-1])
        rt = np.sort(rng.uniform(0.0, ts[-1], n))
        channel = hop_channel[np.searchsorted(hops, rt)]
        offsets = rng.uniform(0.0, 2 * np.pi, size=CHANNELS_KHZ.size)
        pos = np.stack([np.interp(rt, ts, antenna[:, a]) for a in range(3)], axis=1)
        d = np.linalg.norm(pos - tag, axis=1)
        f = CHANNELS_KHZ[channel]
        phase = 4 * np.pi * d / wavelength(f) + offsets[channel] + rng.normal(0, noise_rad, n)
        parts.append(TagReads(frame_stamps[0] + np.round(rt * 1e9).astype(np.int64),
                              np.full(n, f'E2000000000000000000{j:04X}'), np.ones(n, np.int64),
                              np.full(n, -55.0), np.mod(phase, np.pi), np.full(n, np.pi),
                              f.astype(np.int64)))
    return TagReads.concatenate(parts)


@cache
def synthetic_scene(seed, n_tracks=4, distractor=False, n_frames=150):
    """Match inputs of tracks at random centroids and their tags (cached: treat as read-only)."""
    rng = np.random.default_rng(seed)
    stamps = T0 + np.arange(n_frames, dtype=np.int64) * FRAME_NS
    antenna = antenna_path(n_frames)
    centroids = rng.uniform([-0.25, -0.15, 0.0], [0.25, 0.15, 0.1], size=(n_tracks, 3))
    tags = centroids + rng.normal(0.0, 0.01, size=centroids.shape)
    if distractor:
        tags = np.vstack([tags, [[0.9, -0.4, 0.3]]])
    reads = hopping_reads(rng, tags, stamps, antenna)
    inputs = build_match_inputs(track_ids=list(range(1, n_tracks + 1)),
                                track_centroids=centroids, antenna_positions=antenna,
                                frame_stamps_ns=stamps, reads=reads)
    return inputs


def matrices(normalised, overlap=10):
    """Reward matrices whose every instant scores the pair's normalised reward."""
    n = np.asarray(normalised, dtype=np.float64)
    terms = np.repeat(n[:, :, None], overlap, axis=2)
    return RewardMatrices(reward=terms.sum(axis=2), normalised=n,
                          overlap=np.full(n.shape, float(overlap)), scale=1.0, terms=terms,
                          valid=np.ones(terms.shape, dtype=bool))


def noisy_matrices(diagonal_margin, seed=0, n=60):
    """2 x 2 rewards: each instant scores 0.8 + noise, the diagonal ``diagonal_margin`` more."""
    rng = np.random.default_rng(seed)
    terms = 0.8 + rng.normal(0.0, 0.05, size=(2, 2, n))
    terms[[0, 1], [0, 1]] += diagonal_margin
    return RewardMatrices(reward=terms.sum(axis=2), normalised=terms.mean(axis=2),
                          overlap=np.full((2, 2), float(n)), scale=1.0, terms=terms,
                          valid=np.ones(terms.shape, dtype=bool))


def test_reward_follows_the_paper_equation_and_skips_missing_tag_values():
    r = reward([0.0, 1.0, 2.0, 1.0], [0.0, 0.0, np.nan, 4.0], [1.0, 1.0, 1.0, 0.5], scale=2.0)
    assert_allclose(r, 1.0 + 0.5 + 0.0)


def test_reward_matrix_normalises_by_the_weight_of_the_instants_with_data():
    m = reward_matrices([[0.0, 1.0, 2.0]], [[0.0, 0.0, np.nan]], [1.0, 1.0, 1.0], scale=2.0)
    assert_allclose(m.reward, [[1.5]])
    assert_allclose(m.overlap, [[2.0]])
    assert_allclose(m.normalised, [[0.75]])


def test_scale_is_the_largest_difference_over_the_whole_matrix_or_a_quantile():
    dsx = [[0.0, 0.0], [1.0, 0.0]]
    dsy = [[0.0, np.nan], [3.0, 0.5]]
    assert reward_scale(dsx, dsy) == 3.0
    assert reward_scale(dsx, dsy, quantile=0.5) == pytest.approx(0.75)
    m = reward_matrices(dsx, dsy, [1.0, 1.0])
    assert m.scale == 3.0
    assert_allclose(m.reward, [[1.0, 1.0 - 0.5 / 3.0], [1.0 - 1.0 / 3.0, 1.0 / 3.0 + 2.5 / 3.0]])


def test_a_zero_scale_counts_every_instant_as_a_perfect_fit():
    m = reward_matrices([[0.0, 0.0]], [[0.0, 0.0]], [1.0, 0.0])
    assert_allclose(m.reward, [[1.0]])
    assert_allclose(m.normalised, [[1.0]])


def test_hungarian_leaves_the_extra_tag_and_drops_a_pair_below_min_reward():
    normalised = [[0.9, 0.2, 0.5], [0.3, 0.4, 0.35]]
    kept, dropped = solve_assignment(matrices(normalised), MatchConfig(min_reward=0.45))
    assert [(a.track_index, a.tag_index) for a in kept] == [(0, 0)]
    assert dropped == {(1, 1): REASON_BELOW}
    assert kept[0].normalised_reward == pytest.approx(0.9)
    assert kept[0].reward == pytest.approx(9.0)


def test_hungarian_maximises_the_total_not_each_row():
    kept, _ = solve_assignment(matrices([[0.9, 0.8], [0.85, 0.1]]), MatchConfig(min_reward=0.0))
    assert sorted((a.track_index, a.tag_index) for a in kept) == [(0, 1), (1, 0)]


def test_pairs_with_too_little_overlap_are_never_assigned():
    m = matrices([[0.9, 0.5]])
    m = RewardMatrices(m.reward, m.normalised, np.array([[2.0, 10.0]]), 1.0, m.terms, m.valid)
    kept, _ = solve_assignment(m, MatchConfig(min_overlap=5.0, min_reward=0.0))
    assert [(a.track_index, a.tag_index) for a in kept] == [(0, 1)]


def test_confidence_is_near_one_for_a_consistent_margin_and_zero_without_one():
    eligible = np.ones((2, 2), dtype=bool)
    clear = noisy_matrices(0.2)
    assert assignment_confidence(clear, eligible, [(0, 0), (1, 1)], (0, 0)) > 0.999
    tie = noisy_matrices(0.0)
    tie.terms[[0, 1], [0, 1]] = tie.terms[[0, 1], [1, 0]]
    assert assignment_confidence(tie, eligible, [(0, 0), (1, 1)], (0, 0)) == 0.0
    worse = noisy_matrices(-0.2)
    assert assignment_confidence(worse, eligible, [(0, 0), (1, 1)], (0, 0)) == 0.0


def test_confidence_grows_with_the_margin_for_a_fixed_spread():
    eligible = np.ones((2, 2), dtype=bool)
    values = [assignment_confidence(noisy_matrices(m, seed=5), eligible, [(0, 0), (1, 1)],
                                    (1, 1)) for m in (0.005, 0.01, 0.02, 0.04)]
    assert values == sorted(values)
    assert 0.0 < values[0] < 0.9 < values[-1]


def test_a_lone_pair_is_confident_against_leaving_it_unassigned():
    lone = matrices([[0.7]])
    assert assignment_confidence(lone, np.ones((1, 1), dtype=bool), [(0, 0)], (0, 0)) == 1.0


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_paper_matcher_matches_perfect_synthetic_profiles(seed):
    inputs = synthetic_scene(seed)
    result = get_matcher('paper').match(inputs, MatchConfig())
    assert [(a.track_index, a.tag_index) for a in result.pairs] == [(i, i) for i in range(4)]
    assert not result.unmatched_tags
    assert not result.unmatched_tracks
    assert all(0.0 <= a.confidence <= 1.0 for a in result.pairs)
    assert 0.0 < result.weights.mean() < 1.0


def test_a_distractor_tag_is_left_unmatched_when_there_are_more_tags_than_tracks():
    inputs = synthetic_scene(4, distractor=True)
    result = get_matcher('paper').match(inputs, MatchConfig())
    assert [(a.track_index, a.tag_index) for a in result.pairs] == [(i, i) for i in range(4)]
    assert [(u.index, u.reason) for u in result.unmatched_tags] == [(4, REASON_LOST)]
    assert result.reason_of_tag(4) == REASON_LOST
    assert result.track_of_tag(2) == 2


def test_unweighted_ablation_uses_unit_weights_and_paper_uses_w():
    inputs = synthetic_scene(0)
    paper = get_matcher('paper').match(inputs, MatchConfig())
    ablation = get_matcher('paper-unweighted').match(inputs, MatchConfig())
    assert_allclose(paper.weights, inputs.weights)
    assert_allclose(ablation.weights, np.ones_like(inputs.weights))
    off = get_matcher('paper').match(inputs, MatchConfig(weighted=False))
    assert_allclose(off.reward_matrix, ablation.reward_matrix)


def test_one_outlier_compresses_the_paper_rewards_but_not_the_robust_ones():
    inputs = synthetic_scene(1)
    dsy = inputs.delta_s_y.copy()
    dsy[0, 10] = 2.0
    spoiled = MatchInputs(**{**inputs.__dict__, 'delta_s_y': dsy})
    off_diagonal = ~np.eye(4, dtype=bool)
    paper = get_matcher('paper').match(spoiled, MatchConfig()).normalised_matrix
    robust = get_matcher('robust').match(spoiled, MatchConfig()).normalised_matrix
    assert paper[off_diagonal].min() > 0.95
    assert robust[off_diagonal].min() < 0.8


def test_tag_without_reads_is_unmatched_with_its_reason():
    inputs = synthetic_scene(0)
    dsy = inputs.delta_s_y.copy()
    dsy[3] = np.nan
    silent = MatchInputs(**{**inputs.__dict__, 'delta_s_y': dsy,
                            'epcs': (*inputs.epcs[:3], 'E200000000000000000000FF')})
    result = get_matcher('paper').match(silent, MatchConfig())
    assert silent.epcs[3] not in set(silent.reads.epc)
    assert result.reason_of_tag(3) == REASON_NO_READS
    assert result.tag_of_track(3) is None
    assert result.reason_of_track(3) == REASON_LOST


def _scene_with(seed, *, antenna=None, edit_reads=None, n_tracks=4, n_frames=150):
    """``synthetic_scene`` with another antenna path and/or reads edited before profiling."""
    rng = np.random.default_rng(seed)
    stamps = T0 + np.arange(n_frames, dtype=np.int64) * FRAME_NS
    path = antenna_path(n_frames) if antenna is None else antenna
    centroids = rng.uniform([-0.25, -0.15, 0.0], [0.25, 0.15, 0.1], size=(n_tracks, 3))
    tags = centroids + rng.normal(0.0, 0.01, size=centroids.shape)
    reads = hopping_reads(rng, tags, stamps, path)
    if edit_reads is not None:
        reads = edit_reads(reads, stamps)
    return build_match_inputs(track_ids=list(range(1, n_tracks + 1)), track_centroids=centroids,
                              antenna_positions=path, frame_stamps_ns=stamps, reads=reads)


@pytest.mark.parametrize('name', ['paper', 'coherent'])
def test_every_tag_of_a_still_recording_is_unmatched_because_the_antenna_did_not_move(name):
    still = np.tile(antenna_path(150)[:1], (150, 1))
    inputs = _scene_with(0, antenna=still)
    assert len(inputs.reads) > 1000
    result = match_informative(get_matcher(name), inputs, MatchConfig())
    assert result.pairs == ()
    assert [result.reason_of_tag(j) for j in range(4)] == [REASON_STILL] * 4


def test_a_tag_read_only_while_the_antenna_stood_still_is_set_aside_and_the_rest_match():
    path = antenna_path(150)
    path[100:] = path[100]  # the rig stops for the last third

    def tag_2_late(reads, stamps):
        keep = (reads.epc != reads.epcs[2]) | (reads.stamp_ns > stamps[101])
        return reads.select(keep)

    inputs = _scene_with(1, antenna=path, edit_reads=tag_2_late)
    assert uninformative_tags(inputs, 0.01) == {2: REASON_STILL}
    result = match_informative(get_matcher('coherent'), inputs, MatchConfig())
    assert result.reason_of_tag(2) == REASON_STILL
    assert {(p.track_index, p.tag_index) for p in result.pairs} == {(0, 0), (1, 1), (3, 3)}
    # the rule is the threshold's: with none, nothing is set aside
    assert uninformative_tags(inputs, 0.0) == {}


def test_a_tag_read_only_outside_the_frames_time_span_is_named_so():
    def tag_1_early(reads, stamps):
        mine = reads.epc == reads.epcs[1]
        moved = reads.stamp_ns.copy()
        moved[mine] = stamps[0] - 10_000_000 - (reads.stamp_ns[mine] - stamps[0]) // 100
        return TagReads(moved, reads.epc, reads.antenna, reads.rssi, reads.phase,
                        reads.phase_period, reads.frequency_khz)

    inputs = _scene_with(2, edit_reads=tag_1_early)
    assert uninformative_tags(inputs, 0.01) == {1: REASON_READS_OUTSIDE}
    result = match_informative(get_matcher('coherent'), inputs, MatchConfig())
    assert result.reason_of_tag(1) == REASON_READS_OUTSIDE
    assert result.track_of_tag(0) == 0


def test_a_moving_antenna_sets_no_tag_aside_and_changes_nothing():
    inputs = synthetic_scene(3)
    assert uninformative_tags(inputs, MatchConfig().min_antenna_travel_m) == {}
    plain = get_matcher('paper').match(inputs, MatchConfig())
    via = match_informative(get_matcher('paper'), inputs, MatchConfig())
    assert via.pairs == plain.pairs
    assert via.unmatched_tags == plain.unmatched_tags


def test_coherent_names_reads_too_sparse_for_any_stretch_as_no_phase_runs_not_no_reads():
    def tag_3_sparse(reads, stamps):
        mine = np.flatnonzero(reads.epc == reads.epcs[3])
        drop = np.zeros(len(reads), bool)
        drop[mine] = True
        drop[mine[::40]] = False  # one read in 40: never min_reads on one channel dwell
        return reads.select(~drop)

    inputs = _scene_with(4, edit_reads=tag_3_sparse)
    assert np.sum(inputs.reads.epc == inputs.epcs[3]) > 5
    result = get_matcher('coherent').match(inputs, MatchConfig())
    assert result.reason_of_tag(3) == REASON_NO_PROFILE


def test_tag_with_too_few_instants_of_data_is_unmatched_for_lack_of_overlap():
    inputs = synthetic_scene(0)
    dsy = inputs.delta_s_y.copy()
    dsy[2, 3:] = np.nan
    sparse = MatchInputs(**{**inputs.__dict__, 'delta_s_y': dsy})
    result = get_matcher('paper').match(sparse, MatchConfig(min_overlap=5.0))
    assert result.reason_of_tag(2) == REASON_NO_OVERLAP
    assert result.track_of_tag(2) is None


def test_no_tracks_or_no_tags_give_an_empty_result_with_a_reason():
    inputs = synthetic_scene(0)
    none_tracked = build_match_inputs(track_ids=[], track_centroids=np.zeros((0, 3)),
                                      antenna_positions=inputs.antenna_positions,
                                      frame_stamps_ns=inputs.frame_stamps_ns, reads=inputs.reads)
    result = get_matcher('paper').match(none_tracked, MatchConfig())
    assert result.pairs == ()
    assert result.reason == REASON_NO_TRACKS
    assert {u.reason for u in result.unmatched_tags} == {REASON_NO_TRACKS}
    no_tags = build_match_inputs(track_ids=[1], track_centroids=np.zeros((1, 3)),
                                 antenna_positions=inputs.antenna_positions,
                                 frame_stamps_ns=inputs.frame_stamps_ns, reads=TagReads.empty())
    result = get_matcher('paper').match(no_tags, MatchConfig())
    assert result.reason == REASON_NO_TAGS
    assert result.reward_matrix.shape == (1, 0)


@dataclass(frozen=True)
class FakeTrack:
    track_id: int
    centroid: np.ndarray
    points: np.ndarray


def test_build_match_inputs_accepts_track_objects():
    inputs = synthetic_scene(2)
    tracks = [FakeTrack(10 + i, c, np.tile(c, (5, 1))) for i, c in
              enumerate(inputs.track_centroids)]
    again = build_match_inputs(tracks=tracks, antenna_positions=inputs.antenna_positions,
                               frame_stamps_ns=inputs.frame_stamps_ns, reads=inputs.reads)
    assert again.track_ids == (10, 11, 12, 13)
    assert_allclose(again.delta_s_x, inputs.delta_s_x)
    assert [p.shape for p in again.track_points] == [(5, 3)] * 4
    with pytest.raises(ConfigError, match='needs tracks='):
        build_match_inputs(antenna_positions=inputs.antenna_positions,
                           frame_stamps_ns=inputs.frame_stamps_ns, reads=inputs.reads)


def test_match_inputs_reject_inconsistent_shapes():
    inputs = synthetic_scene(0)
    with pytest.raises(ConfigError, match=r'delta_s_y has shape \(4, 3\), expected \(4, 149\)'):
        MatchInputs(**{**inputs.__dict__, 'delta_s_y': np.zeros((4, 3))})


def test_registry_holds_the_paper_matchers_and_names_them_on_a_typo():
    assert {'paper', 'paper-unweighted'} <= set(MATCHERS)
    for name, matcher in MATCHERS.items():
        typed: Matcher = matcher
        assert typed.name == name
    with pytest.raises(ConfigError, match=r"Unknown matcher 'hungarian'.*paper, paper-unweighted"):
        get_matcher('hungarian')


@pytest.mark.parametrize(('kwargs', 'pattern'), [
    ({'min_reward': 1.5}, 'min_reward must be in'), ({'min_overlap': -1.0}, 'min_overlap'),
    ({'robust_quantile': 0.0}, 'robust_quantile'), ({'min_confidence': 1.5}, 'min_confidence')])
def test_match_config_rejects_bad_values(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        MatchConfig(**kwargs)


def test_drop_uncertain_unmatches_the_pairs_below_the_confidence_and_keeps_the_rest():
    pairs = (Assignment(0, 2, -1.0, 0.9, 0.99), Assignment(1, 0, -2.0, 0.8, 0.55),
             Assignment(3, 1, -3.0, 0.7, 0.6))
    result = MatchResult(pairs=pairs, unmatched_tracks=(Unmatched(2, REASON_LOST),),
                         unmatched_tags=(Unmatched(3, REASON_NO_READS),),
                         reward_matrix=np.zeros((4, 4)), normalised_matrix=np.zeros((4, 4)),
                         weights=np.ones(3))
    assert drop_uncertain(result, 0.0) is result
    kept = drop_uncertain(result, 0.6)
    assert [(p.track_index, p.tag_index) for p in kept.pairs] == [(0, 2), (3, 1)]
    assert kept.unmatched_tracks == (Unmatched(1, REASON_UNCERTAIN), Unmatched(2, REASON_LOST))
    assert kept.unmatched_tags == (Unmatched(0, REASON_UNCERTAIN), Unmatched(3, REASON_NO_READS))
    assert kept.reason_of_tag(0) == REASON_UNCERTAIN


def test_scene_report_is_a_150_dpi_png_and_checks_shapes(tmp_path):
    from PIL import Image

    from rf_annotate_core.report import write_scene_report

    inputs = synthetic_scene(4, distractor=True)
    result = get_matcher('paper').match(inputs, MatchConfig())
    common = {'frame_stamps_ns': inputs.frame_stamps_ns, 'delta_s_x': result.delta_s_x,
              'delta_s_y': result.delta_s_y, 'w': result.weights,
              'reward': result.reward_matrix, 'track_ids': inputs.track_ids,
              'epcs': inputs.epcs}
    path = write_scene_report(tmp_path / 'sub' / 'report.png', pairs=result.pairs,
                              normalised=result.normalised_matrix, **common)
    with Image.open(path) as img:
        assert img.size == (2250, 1275)
        assert round(img.info['dpi'][0]) == 150
    with pytest.raises(ConfigError, match=r'reward has shape \(4, 4\), expected \(4, 5\)'):
        write_scene_report(tmp_path / 'bad.png', pairs=[(0, 0)],
                           **{**common, 'reward': result.reward_matrix[:, :4]})
    empty = write_scene_report(tmp_path / 'empty.png', pairs=[], frame_stamps_ns=[0, 1, 2],
                               delta_s_x=np.zeros((0, 2)), delta_s_y=np.zeros((0, 2)),
                               w=[1.0, 1.0], reward=np.zeros((0, 0)), track_ids=[], epcs=[])
    assert empty.stat().st_size > 0


def test_the_heat_map_colours_each_pair_below_its_tags_best_track():
    from rf_annotate_core.report import reward_gaps

    r = np.array([[-0.5, -40.0, np.nan],
                  [-12.0, -2.0, -np.inf],
                  [-0.1, -3.0, np.nan]])
    gaps = reward_gaps(r)
    np.testing.assert_allclose(gaps[:, :2], [[-0.4, -38.0], [-11.9, 0.0], [0.0, -1.0]],
                               atol=1e-12)
    assert np.isnan(gaps[:, 2]).all()  # a tag with no finite reward has no best track


def test_registered_matchers_are_found_by_name(monkeypatch):
    @dataclass(frozen=True)
    class Echo:
        name: str = 'echo'

        def match(self, inputs, config):
            return get_matcher('paper').match(inputs, config)

    monkeypatch.setattr('rf_annotate_core.matching.MATCHERS', dict(MATCHERS))
    from rf_annotate_core.matching import register_matcher

    register_matcher(Echo())
    assert get_matcher('echo').name == 'echo'
    with pytest.raises(ConfigError, match=r'echo'):
        get_matcher('nothing-like-it')
