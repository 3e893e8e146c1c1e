"""Phase-likelihood matcher ``coherent``: known answers on synthetic hopping reads."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest

import rf_annotate_core.coherence as coherence
from rf_annotate_core.coherence import (
    REASON_NO_TRACK,
    CoherenceConfig,
    CoherentMatcher,
    TagFit,
    _segments,
    assign_with_none,
    free_spread,
    log_likelihood,
    none_scores,
    pair_confidence,
    prepare_tag,
    refine_position,
    refine_positions,
    search_grid,
)
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.matching import MatchConfig, MatchInputs, build_match_inputs, get_matcher
from rf_annotate_core.types import TagReads, wavelength

T0 = 1_700_000_000_000_000_000
FPS = 15.0
CHANNELS_KHZ = 902_750 + 500 * np.arange(50)


def antenna_path(n_frames: int) -> np.ndarray:
    """A hand-held sweep about 0.8 m from the scene: sideways, in and out, up and down (m)."""
    t = np.arange(n_frames) / FPS
    return np.stack([0.35 * np.sin(2 * np.pi * t / 6.0),
                     -0.8 + 0.15 * np.sin(2 * np.pi * t / 3.7),
                     0.45 + 0.12 * np.sin(2 * np.pi * t / 2.9)], axis=1)


def cube_cloud(centre, side=0.06, n=600, seed=0) -> np.ndarray:
    """(n, 3) points on the faces of an axis-aligned cube (m)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, (n, 3)) * side
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = rng.choice([-0.5, 0.5], n) * side
    return p + np.asarray(centre, dtype=np.float64)


def hopping_reads(rng, tags, stamps, antenna, *, rate_hz=60.0, noise_rad=0.1,
                  outlier_share=0.0, fixed_channel=False) -> TagReads:
    """Pi-periodic reads: 50 channels dwelling 0.2-0.4 s (or channel 25 throughout), a random
    offset per tag and channel, Gaussian noise and a share of uniformly random phases."""
    ts = (stamps - stamps[0]) / 1e9
    hops = np.cumsum(rng.uniform(0.2, 0.4, size=int(ts[-1] / 0.2) + 2))
    hop_channel = rng.permutation(np.resize(np.arange(50), hops.size + 1))
    parts = []
    for j, tag in enumerate(tags):
        n = int(rate_hz * ts[-1])
        rt = np.sort(rng.uniform(0.0, ts[-1], n))
        freq = CHANNELS_KHZ[25 if fixed_channel else hop_channel[np.searchsorted(hops, rt)]]
        freq = np.broadcast_to(freq, rt.shape)
        offsets = rng.uniform(0.0, 2 * np.pi, size=50)
        pos = np.stack([np.interp(rt, ts, antenna[:, a]) for a in range(3)], axis=1)
        d = np.linalg.norm(pos - tag, axis=1)
        phase = (4 * np.pi * d / wavelength(freq) + offsets[(freq - CHANNELS_KHZ[0]) // 500]
                 + rng.normal(0, noise_rad, n))
        phase = np.where(rng.random(n) < outlier_share, rng.uniform(0, np.pi, n), phase)
        parts.append(TagReads(stamps[0] + np.round(rt * 1e9).astype(np.int64),
                              np.full(n, f'E2000000000000000000{j:04X}'), np.ones(n, np.int64),
                              np.full(n, -55.0), np.mod(phase, np.pi), np.full(n, np.pi),
                              freq.astype(np.int64)))
    return TagReads.concatenate(parts)


def scene(tracks, tags, *, seed=0, n_frames=150, outlier_share=0.0,
          fixed_channel=False) -> MatchInputs:
    """Inputs for cube tracks at ``tracks`` (K, 3) and tags at ``tags`` (M, 3) (m)."""
    rng = np.random.default_rng(seed)
    stamps = T0 + np.round(np.arange(n_frames) * 1e9 / FPS).astype(np.int64)
    antenna = antenna_path(n_frames)
    tracks = np.asarray(tracks, dtype=np.float64).reshape(-1, 3)
    reads = hopping_reads(rng, np.asarray(tags, np.float64).reshape(-1, 3), stamps, antenna,
                          outlier_share=outlier_share, fixed_channel=fixed_channel)
    clouds = [cube_cloud(c, seed=i) for i, c in enumerate(tracks)]
    return build_match_inputs(track_ids=list(range(1, len(tracks) + 1)),
                              track_centroids=tracks, track_points=clouds,
                              antenna_positions=antenna, frame_stamps_ns=stamps, reads=reads)


TRACKS = np.array([[-0.15, 0.0, 0.03], [0.0, 0.05, 0.03], [0.16, -0.02, 0.03]])
"""Three 6 cm cubes on a table, 9-16 cm apart."""


def on_face(track: np.ndarray, dx=0.0, dz=0.01) -> np.ndarray:
    """A point on the face of a 6 cm cube that looks towards the antenna (-y) (m)."""
    return track + np.array([dx, -0.03, dz])


@cache
def three_tags(outlier_share=0.0, seed=3):
    tags = np.array([on_face(TRACKS[0], 0.01), on_face(TRACKS[1], -0.015),
                     on_face(TRACKS[2], 0.0, -0.01)])
    inputs = scene(TRACKS, tags, seed=seed, outlier_share=outlier_share)
    return inputs, CoherentMatcher().match(inputs, MatchConfig())


def test_coherent_is_registered_under_its_name():
    assert isinstance(get_matcher('coherent'), CoherentMatcher)


def test_tag_on_a_known_track_is_matched_with_coherence_near_one_under_hopping():
    _, result = three_tags()
    assert [(p.track_index, p.tag_index) for p in result.pairs] == [(0, 0), (1, 1), (2, 2)]
    for p in result.pairs:
        assert p.normalised_reward > 0.95
        assert p.confidence > 0.99
        assert p.reward > -CoherenceConfig().distractor_llr


def test_readings_cover_pi_ambiguity_and_many_channels():
    inputs, _ = three_tags()
    ev = prepare_tag(inputs, 0, CoherenceConfig())
    assert np.unique(inputs.reads.frequency_khz).size >= 30
    assert ev.angle.max() > 5.5  # the whole circle: phase mod pi, doubled
    assert ev.angle.min() < 0.8


@pytest.mark.parametrize('seed', [5, 6, 7, 8])
def test_tag_five_centimetres_from_a_neighbouring_track_is_rejected(seed):
    tag = on_face(TRACKS[0])
    neighbour = TRACKS[0] + np.array([0.05 + 0.03, 0.0, 0.0])  # its nearest face: 5 cm aside
    both = scene([TRACKS[0], neighbour], [tag], seed=seed)
    s = CoherentMatcher().scores(both)
    assert s.llr[0, 0] > -5.0
    assert s.llr[0, 0] - s.llr[1, 0] > 30.0  # measured 38-78 over these seeds
    result = CoherentMatcher().match(both, MatchConfig())
    assert [(p.track_index, p.tag_index) for p in result.pairs] == [(0, 0)]
    assert result.pairs[0].confidence > 0.99
    # alone, the neighbour fits 34-60 worse than the free position: far below a tag on its
    # track, though with hopping not always below the "on no track" option (-60)
    alone = CoherentMatcher().scores(scene([neighbour], [tag], seed=seed))
    assert alone.llr[0, 0] < -30.0


def test_ten_percent_random_phase_reads_do_not_flip_the_assignment():
    _, clean = three_tags()
    _, noisy = three_tags(outlier_share=0.10)
    pairs = [(p.track_index, p.tag_index) for p in noisy.pairs]
    assert pairs == [(p.track_index, p.tag_index) for p in clean.pairs] == [(0, 0), (1, 1),
                                                                           (2, 2)]
    assert min(p.confidence for p in noisy.pairs) > 0.99


def test_distractor_tag_far_from_all_tracks_stays_unmatched():
    tags = np.vstack([[on_face(t) for t in TRACKS], [[0.9, 0.5, -0.3]]])
    inputs = scene(TRACKS, tags, seed=7)
    result = CoherentMatcher().match(inputs, MatchConfig())
    assert sorted((p.track_index, p.tag_index) for p in result.pairs) == [(0, 0), (1, 1),
                                                                          (2, 2)]
    assert result.track_of_tag(3) is None
    assert result.reason_of_tag(3) == REASON_NO_TRACK


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_fixed_channel_tag_fifteen_centimetres_behind_a_track_on_its_line_of_sight_is_rejected(
        seed):
    track = TRACKS[1]
    towards = track - antenna_path(150).mean(axis=0)
    behind = track + 0.15 * towards / np.linalg.norm(towards)
    inputs = scene([track], [on_face(track), behind], seed=seed, fixed_channel=True)
    llr = CoherentMatcher().scores(inputs).llr[0]
    assert llr[0] > -5.0
    assert llr[1] < -CoherenceConfig().distractor_llr
    alone = scene([track], [behind], seed=seed, fixed_channel=True)
    assert CoherentMatcher().match(alone, MatchConfig()).reason_of_tag(0) == REASON_NO_TRACK
    # stretches of 1 s carry too little absolute distance change to tell the two apart
    short = CoherenceConfig(segment_s=1.0, max_gap_s=0.25)
    assert CoherentMatcher(config=short).scores(inputs).llr[0, 1] > -CoherenceConfig(
        ).distractor_llr


def test_more_tags_than_tracks_leaves_the_worse_fitting_tag_out():
    llr = np.array([[-1.0, -3.0], [-50.0, -60.0]])
    pairs, total = assign_with_none(llr, np.ones((2, 2), bool), -40.0)
    assert pairs == [(0, 0)]
    assert total == pytest.approx(-1.0 - 40.0)


def test_confidence_is_the_posterior_against_the_best_rival_assignment():
    llr = np.array([[-1.0, -3.0], [-3.0, -1.0]])
    allowed = np.ones((2, 2), bool)
    _, total = assign_with_none(llr, allowed, -40.0)
    conf = pair_confidence(llr, allowed, -40.0, total, (0, 0), temperature=2.0)
    # rival: the swap, 4 worse in total -> 1 / (1 + exp(-4 / 2))
    assert conf == pytest.approx(1.0 / (1.0 + np.exp(-2.0)))


def test_a_tag_with_few_reads_scores_no_track_in_proportion_to_them():
    cfg = CoherenceConfig(distractor_llr=60.0, distractor_reads=300.0)
    assert none_scores(np.array([0.0, 30.0, 150.0, 300.0, 2000.0]), cfg) == pytest.approx(
        [0.0, -6.0, -30.0, -60.0, -60.0])
    flat = dataclasses.replace(cfg, distractor_reads=0.0)
    assert none_scores(np.array([30.0, 2000.0]), flat) == pytest.approx([-60.0, -60.0])
    # one track wanted by a tag that fits it a little worse and a tag with little evidence
    llr = np.array([[-20.0, -0.5]])
    allowed = np.ones((1, 2), bool)
    assert assign_with_none(llr, allowed, -60.0) == ([(0, 1)], pytest.approx(-60.5))
    pairs, total = assign_with_none(llr, allowed, np.array([-60.0, -9.0]))
    assert pairs == [(0, 0)]
    assert total == pytest.approx(-29.0)


def loose_fit(sigmas_m, temperature, n_reads=100):
    """A tag fit whose free position has standard deviations ``sigmas_m`` along axes turned
    off the world's (its information is temperature / sigma^2 in that frame)."""
    turn = np.linalg.qr(np.array([[1.0, 0.3, -0.2], [0.1, 1.0, 0.4], [0.2, -0.5, 1.0]]))[0]
    information = turn @ np.diag(temperature / np.square(sigmas_m)) @ turn.T
    return TagFit(np.zeros(3), 0.0, 1.0, information, np.zeros(2), np.zeros((2, 3)), n_reads)


def test_a_loose_tag_scores_no_track_higher_by_the_volume_its_reads_leave_open():
    cfg = CoherenceConfig(distractor_llr=60.0, distractor_reads=300.0, spread_weight=1.0,
                          spread_sigma_m=0.005)
    t = cfg.temperature
    fits = [loose_fit([0.05, 0.05, 0.05], t), loose_fit([0.002, 0.004, 0.001], t), None,
            loose_fit([0.5, 0.4, 0.3], t)]
    spread = free_spread(fits, t)
    assert spread[:2] == pytest.approx([3 * np.log(0.05), np.log(8e-9)], abs=1e-9)
    assert np.isnan(spread[2])
    flat = fits[0].information.copy()
    flat[:, 0] = flat[0, :] = 0.0  # a direction the reads do not constrain
    assert np.isnan(free_spread([dataclasses.replace(fits[0], information=flat)], t)[0])
    n = np.array([600.0, 600.0, 600.0, 600.0, 150.0])
    # 5 cm each way: 1000x the volume of 5 mm each way, log 1000 = 6.91 less
    got = none_scores(n, cfg, np.append(spread, spread[0]))
    assert got == pytest.approx([-60.0 + 3 * np.log(10.0), -60.0, -60.0,
                                 -60.0 + np.log(0.06 / 0.005 ** 3),
                                 (-60.0 + 3 * np.log(10.0)) / 2])
    heavy = dataclasses.replace(cfg, spread_weight=10.0)  # never above 0: 69 > 60 is 0
    assert none_scores(n[:1], heavy, spread[:1]) == pytest.approx([0.0])
    assert none_scores(n, cfg) == pytest.approx([-60.0, -60.0, -60.0, -60.0, -30.0])
    off = dataclasses.replace(cfg, spread_weight=0.0)
    assert none_scores(n, off, np.append(spread, spread[0])) == pytest.approx(
        [-60.0, -60.0, -60.0, -60.0, -30.0])
    for bad in ({'spread_weight': -1.0}, {'spread_sigma_m': 0.0}):
        with pytest.raises(ConfigError, match='spread'):
            CoherenceConfig(**bad)


def test_a_loose_distractor_does_not_take_a_track_from_a_tag_its_reads_pin_there(monkeypatch):
    """The scores of textured 51000+ `touching-1-fixed` (200 frames): the track's own tag A
    (1515 reads, free position known to 0.5 x 0.4 x 0.1 cm) fits it at -7.6 (it fits the
    neighbour's track, which its tag C takes, as well); a distractor B under the table (159
    reads, 17.5 x 5.8 x 0.8 cm) fits it at -3.4. With the same "on no track" score for both,
    B takes the track; counting how loose B is, A does."""
    inputs, _ = three_tags()
    t = CoherenceConfig().temperature
    llr = np.array([[-7.6, -3.4, -150.0], [-2.0, -40.0, 0.0], [-200.0, -200.0, -200.0]])
    fits = (loose_fit([0.005, 0.004, 0.001], t, 1515), loose_fit([0.175, 0.058, 0.008], t, 159),
            loose_fit([0.01, 0.007, 0.001], t, 997))
    scores = coherence.CoherenceScores(llr, np.ones_like(llr), np.array([1515.0, 159.0, 997.0]),
                                       fits)
    monkeypatch.setattr(CoherentMatcher, 'scores', lambda self, inputs: scores)

    def pairs(**options):
        result = CoherentMatcher(config=CoherenceConfig(**options)).match(inputs, MatchConfig())
        return sorted((p.track_index, p.tag_index) for p in result.pairs), result

    got, result = pairs()
    assert got == [(0, 0), (1, 2)]
    # the rival is B's pair instead: -3.4 - 60 against -7.6 - (60 - log(B's volume / 5 mm^3))
    gap = -7.6 - (60.0 - np.log(0.175 * 0.058 * 0.008 / 0.005 ** 3)) + 3.4 + 60.0
    assert result.pairs[0].confidence == pytest.approx(1.0 / (1.0 + np.exp(-gap / t)))
    assert pairs(spread_weight=0.0)[0] == [(0, 1), (1, 2)]


def test_a_tag_that_loses_much_a_read_on_every_track_takes_none_of_them(monkeypatch):
    """The scores of textured 21000+ `stacked-1-fixed`: tag 0 (150 reads) fits track 0 at
    -38.4, -0.26 a read (its own object has no track: it was joined to the box on it); tag 1
    (45 reads, "on no track" worth only -18) fits track 0 at -4 here (-0.49 there), -0.09 a
    read but within the slack of 10. Without the bound tag 0 takes the track (-38.4 - 18
    beats -4 - 60); with it, tag 1 does."""
    inputs, _ = three_tags()
    llr = np.array([[-38.4, -4.0, -90.0], [-100.0, -30.0, 0.0], [-100.0, -30.0, -50.0]])
    scores = coherence.CoherenceScores(llr, np.ones_like(llr), np.array([150.0, 45.0, 500.0]))
    monkeypatch.setattr(CoherentMatcher, 'scores', lambda self, inputs: scores)

    def pairs(**options):
        result = CoherentMatcher(config=CoherenceConfig(**options)).match(inputs, MatchConfig())
        return [(p.track_index, p.tag_index) for p in result.pairs], result

    got, result = pairs()
    assert got == [(0, 1), (1, 2)]
    assert result.reason_of_tag(0) == REASON_NO_TRACK
    assert result.reward_matrix[0, 0] == pytest.approx(-60.0)  # shown as "on no track"
    assert pairs(max_loss_per_read=0.0)[0] == [(0, 0), (1, 2)]
    assert pairs(max_loss_per_read=0.3)[0] == [(0, 0), (1, 2)]  # -0.26 a read is allowed
    got, result = pairs(loss_slack=0.0)  # -4 over 45 reads is then too much as well
    assert got == [(1, 2)]
    assert result.reason_of_tag(1) == REASON_NO_TRACK
    for bad in ({'max_loss_per_read': -0.1}, {'loss_slack': -1.0}):
        with pytest.raises(ConfigError, match='max_loss_per_read'):
            CoherenceConfig(**bad)


@pytest.mark.parametrize('seed', [5, 6, 7, 8, 9])
def test_a_tag_read_a_few_dozen_times_does_not_take_a_track_from_its_tag(seed):
    """Fixed channel: the track's tag sits 6 mm beyond the cloud's surface tolerance (LLR -12
    to -24 measured), a second tag on the cloud is read 5 times a second (47-49 counted reads,
    LLR > -1). With the full "no track" score for both, the second takes the track."""
    rng = np.random.default_rng(seed)
    stamps = T0 + np.round(np.arange(150) * 1e9 / FPS).astype(np.int64)
    antenna = antenna_path(150)
    own = hopping_reads(rng, (TRACKS[0] + [0.036, -0.03, 0.01])[None], stamps, antenna,
                        fixed_channel=True)
    weak = hopping_reads(rng, on_face(TRACKS[0])[None], stamps, antenna, rate_hz=5.0,
                         fixed_channel=True)
    weak = dataclasses.replace(weak, epc=np.full(weak.epc.shape, 'E20000000000000000001111'))
    inputs = build_match_inputs(
        track_ids=[1, 2, 3], track_centroids=TRACKS,
        track_points=[cube_cloud(c, seed=i) for i, c in enumerate(TRACKS)],
        antenna_positions=antenna, frame_stamps_ns=stamps,
        reads=TagReads.concatenate([own, weak]))
    assert inputs.epcs[1] == 'E20000000000000000001111'
    scores = CoherentMatcher().scores(inputs)
    assert scores.n_reads[1] < 60 < 500 < scores.n_reads[0]
    assert scores.llr[0, 1] > -2.0 > -10.0 > scores.llr[0, 0] > -CoherenceConfig().distractor_llr
    result = CoherentMatcher().match(inputs, MatchConfig())
    assert [(p.track_index, p.tag_index) for p in result.pairs] == [(0, 0)]
    assert result.pairs[0].confidence > 0.9
    flat = CoherentMatcher(config=CoherenceConfig(distractor_reads=0.0))
    assert [(p.track_index, p.tag_index) for p in flat.match(inputs, MatchConfig()).pairs] == [
        (0, 1)]


def test_search_grid_spans_the_tracks_and_the_margin():
    cfg = CoherenceConfig(free_grid_m=0.1, free_margin_m=0.2)
    grid = search_grid([np.zeros((1, 3))], np.zeros((1, 3)), cfg)
    assert grid.min(axis=0) == pytest.approx([-0.2] * 3)
    assert grid.max(axis=0) == pytest.approx([0.2] * 3)
    assert len(grid) == 5 ** 3


def test_scenes_without_tracks_or_tags_match_nothing():
    inputs, _ = three_tags()
    empty = MatchInputs(inputs.delta_s_x[:0], inputs.delta_s_y, inputs.weights,
                        inputs.frame_stamps_ns, inputs.track_centroids[:0], (),
                        inputs.antenna_positions, inputs.reads, inputs.epcs, ())
    result = CoherentMatcher().match(empty, MatchConfig())
    assert result.pairs == ()
    assert len(result.unmatched_tags) == len(inputs.epcs)


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'segment_s': 0.0}, 'segment_s'),
    ({'outlier_share': 1.0}, 'outlier_share'),
    ({'temperature': 0.0}, 'temperature'),
    ({'stretch_cap': -1.0}, 'stretch_cap'),
    ({'reference_slopes': 1}, 'reference_slopes'),
    ({'distractor_reads': -1.0}, 'distractor_reads'),
])
def test_invalid_configuration_is_refused_with_the_bad_value(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        CoherenceConfig(**kwargs)


def test_ranking_out_distant_tracks_keeps_the_assignment_of_a_full_fit():
    rng = np.random.default_rng(8)
    grid = np.array([[x, y, 0.03] for x in np.arange(-0.27, 0.28, 0.135)
                     for y in (-0.09, 0.09)])  # ten 6 cm cubes, 7-12 cm apart
    order = rng.permutation(len(grid))[:4]
    tags = np.array([on_face(grid[i], 0.01 * (k - 1)) for k, i in enumerate(order)])
    inputs = scene(grid, tags, seed=9)
    ranked = CoherentMatcher(CoherenceConfig(full_tracks=3)).match(inputs, MatchConfig())
    full = CoherentMatcher(CoherenceConfig(full_tracks=0)).match(inputs, MatchConfig())
    truth = [(int(i), j) for j, i in enumerate(order)]
    assert sorted((p.track_index, p.tag_index) for p in full.pairs) == sorted(truth)
    assert sorted((p.track_index, p.tag_index) for p in ranked.pairs) == sorted(truth)
    fitted = CoherentMatcher(CoherenceConfig(full_tracks=3)).scores(inputs).llr
    every = CoherentMatcher(CoherenceConfig(full_tracks=0)).scores(inputs).llr
    for i, j in truth:
        assert fitted[i, j] == pytest.approx(every[i, j], abs=1e-6)



def _one_tag(seed=11):
    """Inputs of one hopping tag on the middle cube, and its true position."""
    tag = on_face(TRACKS[1])
    return scene(TRACKS, [tag], seed=seed), tag


def _bent(inputs, tag_index, stretch, rate):
    """``inputs`` with a phase ramp of ``rate`` (rad/s on the circle, i.e. twice that in phase
    mod pi) over one stretch of a tag's reads, as a multipath bump adds it to every channel."""
    reads = inputs.reads
    span = inputs.frame_stamps_ns
    idx = np.flatnonzero((reads.epc == inputs.epcs[tag_index]) & (reads.stamp_ns >= span[0])
                         & (reads.stamp_ns <= span[-1]))
    seg = _segments(reads.stamp_ns[idx], reads.frequency_khz[idx], CoherenceConfig())
    hit = idx[seg == stretch]
    t = reads.stamp_ns[hit] * 1e-9
    phase = reads.phase.copy()
    phase[hit] = np.mod(phase[hit] + 0.5 * rate * (t - t.mean()), np.pi)
    return dataclasses.replace(inputs, reads=dataclasses.replace(reads, phase=phase))


@pytest.mark.parametrize('seed', [11, 12, 13])
def test_the_stretch_cap_leaves_a_tag_where_the_geometry_says_almost_untouched(seed):
    inputs, tag = _one_tag(seed)
    capped, uncapped = CoherenceConfig(), CoherenceConfig(stretch_cap=0.0)
    ev = prepare_tag(inputs, 0, capped)
    off = tag + np.array([0.1, 0.1, 0.0])  # 14 cm away: far off in many dwells
    with_cap = log_likelihood(ev, np.vstack([tag, off]), 20.0, capped)
    without = log_likelihood(ev, np.vstack([tag, off]), 20.0, uncapped)
    assert with_cap[0] - without[0] < 1.0  # measured 0.1-0.5
    assert with_cap[1] - without[1] > 40.0  # there it acts (73-120): the bad dwells pay less
    assert with_cap[0] - with_cap[1] > 60.0  # and the place is still far worse (105-128)


def test_a_dwell_bent_by_multipath_costs_the_true_position_at_most_the_cap():
    inputs, tag = _one_tag()
    bent = _bent(inputs, 0, stretch=10, rate=40.0)
    capped, uncapped = CoherenceConfig(), CoherenceConfig(stretch_cap=0.0)
    drop = {}
    for name, cfg in (('capped', capped), ('uncapped', uncapped)):
        before = log_likelihood(prepare_tag(inputs, 0, cfg), tag[None], 20.0, cfg)[0]
        after = log_likelihood(prepare_tag(bent, 0, cfg), tag[None], 20.0, cfg)[0]
        drop[name] = before - after
    assert drop['uncapped'] > 3 * capped.stretch_cap
    assert 0.5 * capped.stretch_cap < drop['capped'] < capped.stretch_cap + 0.5


# --- the fit's reuse of its work (speed without changing the answer) -------------------------

def test_a_points_likelihood_does_not_depend_on_the_points_evaluated_with_it():
    inputs = scene(TRACKS, [on_face(TRACKS[1])], seed=21)
    config = CoherenceConfig()
    ev = prepare_tag(inputs, 0, config)
    rng = np.random.default_rng(4)
    points = TRACKS[1] + rng.uniform(-0.2, 0.2, (300, 3))
    together = log_likelihood(ev, points, 30.0, config)
    alone = np.array([log_likelihood(ev, p[None], 30.0, config)[0] for p in points[:40]])
    in_sevens = np.concatenate([log_likelihood(ev, points[a:a + 7], 30.0, config)
                                for a in range(0, 300, 7)])
    # element by element arithmetic only: equal up to rounding (1e-12 relative), not merely close
    np.testing.assert_allclose(alone, together[:40], rtol=1e-12, atol=0)
    np.testing.assert_allclose(in_sevens, together, rtol=1e-12, atol=0)
    assert np.ptp(together) > 10.0  # the points differ: the comparison is not of constants


def test_refining_starts_together_gives_each_start_its_own_refinement():
    inputs = scene(TRACKS, [on_face(TRACKS[0], 0.01)], seed=22)
    config = CoherenceConfig()
    ev = prepare_tag(inputs, 0, config)
    starts = np.vstack([TRACKS + np.array([0.02, -0.04, 0.0]), on_face(TRACKS[0]) + 0.003])
    ends, infos = refine_positions(ev, starts, 30.0, config)
    for start, end, info in zip(starts, ends, infos):
        one_end, one_info = refine_position(ev, start, 30.0, config)
        np.testing.assert_allclose(end, one_end, rtol=0, atol=1e-12)
        np.testing.assert_allclose(info, one_info, rtol=1e-9, atol=1e-9)
    moved = np.linalg.norm(ends - starts, axis=1)
    assert moved.max() > 5e-3  # the starts were refined, not handed back
    # an ascent: no end is less likely than its start
    assert np.all(log_likelihood(ev, ends, 30.0, config)
                  >= log_likelihood(ev, starts, 30.0, config) - 1e-9)


def test_a_second_solve_with_the_memo_redoes_only_the_changed_track():
    tags = np.array([on_face(TRACKS[0], 0.01), on_face(TRACKS[2], 0.0, -0.01)])
    first = scene(TRACKS, tags, seed=23)
    matcher = CoherentMatcher()
    fresh = matcher.scores(first)
    counted = []
    original = log_likelihood

    def counting(ev, points, kappa, config):
        counted.append(len(points))
        return original(ev, points, kappa, config)

    memo: dict = {}
    again = dataclasses.replace(first, memo=memo)
    matcher.scores(again)
    # the middle track changes (another cloud), the other two stay as they were
    moved = [cube_cloud(TRACKS[1] + [0.0, 0.01, 0.0], seed=7) if i == 1 else c
             for i, c in enumerate(first.track_points)]
    changed = dataclasses.replace(first, track_points=tuple(moved), memo=memo)
    coherence.log_likelihood = counting
    try:
        kept = matcher.scores(changed)
        with_memo = sum(counted)
        counted.clear()
        full = matcher.scores(dataclasses.replace(changed, memo={}))
        without = sum(counted)
    finally:
        coherence.log_likelihood = original
    np.testing.assert_allclose(kept.llr, full.llr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kept.coherence, full.coherence, rtol=1e-12, atol=1e-12)
    assert np.isfinite(fresh.llr).all()
    # evaluated again: the changed track's candidates and what depends on the fit, not the
    # grid of free starts nor the other tracks' candidates
    assert 0 < with_memo < 0.25 * without
