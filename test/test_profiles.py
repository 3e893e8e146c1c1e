"""Spatial profiles, phase unwrapping per channel run, and w(t) (paper III-B)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.profiles import (
    ProfileConfig,
    differential,
    distance_period,
    informative_weights,
    instance_profiles,
    phase_runs,
    phase_to_distance,
    robust_unwrap,
    tag_differential_profiles,
)
from rf_annotate_core.types import TagReads, wavelength

T0 = 1_700_000_000_000_000_000
EPC = 'E28011606000020000000001'
F_LOW, F_HIGH = 902_750, 927_250
SPEED = 0.8


def reads_of(t_s, distance_m, freq_khz, offset_rad, *, period=np.pi, epc=EPC, noise=None):
    """Reads of one tag at one-way distances, phase = (4 pi d / lambda + offset) mod period."""
    t_s = np.asarray(t_s, dtype=np.float64)
    freq = np.broadcast_to(np.asarray(freq_khz, dtype=np.int64), t_s.shape)
    phase = 4 * np.pi * np.asarray(distance_m) / wavelength(freq) + offset_rad
    if noise is not None:
        phase = phase + noise
    n = t_s.size
    return TagReads(T0 + np.round(t_s * 1e9).astype(np.int64), np.full(n, epc),
                    np.ones(n, np.int64), np.full(n, -50.0), np.mod(phase, period),
                    np.full(n, float(period)), freq.copy())


def frames(n, fps=15.0):
    return T0 + np.round(np.arange(n) / fps * 1e9).astype(np.int64)


def two_channel_reads(period):
    """A tag receding at SPEED m/s for 1 s (several wraps): channel A then channel B."""
    t = np.arange(0.0, 1.0, 0.005)
    d = 0.5 + SPEED * t
    first, second = t < 0.5, t >= 0.5
    return TagReads.concatenate([
        reads_of(t[first], d[first], F_LOW, 1.0, period=period),
        reads_of(t[second], d[second], F_HIGH, 2.5, period=period)]), t, d


def test_distance_from_phase_uses_each_reads_own_wavelength():
    d = phase_to_distance([np.pi, np.pi], [F_LOW, F_HIGH])
    assert_allclose(d, wavelength(np.array([F_LOW, F_HIGH])) / 4, rtol=1e-12)
    assert d[0] > d[1]


def test_distance_period_is_a_quarter_wavelength_for_a_pi_period_and_a_half_for_two_pi():
    lam = float(wavelength(915_000))
    assert_allclose(distance_period(np.pi, 915_000), lam / 4, rtol=1e-12)
    assert_allclose(distance_period(2 * np.pi, 915_000), lam / 2, rtol=1e-12)


@pytest.mark.parametrize('period', [np.pi, 2 * np.pi])
def test_runs_unwrap_several_wraps_and_break_at_the_channel_change(period):
    reads, t, d = two_channel_reads(period)
    runs = phase_runs(reads, ProfileConfig())
    assert [r.frequency_khz for r in runs] == [F_LOW, F_HIGH]
    wraps = (d[-1] - d[0]) / 2 / float(distance_period(period, F_LOW))
    assert wraps > 2
    for run, part in zip(runs, (t < 0.5, t >= 0.5), strict=True):
        assert_allclose(run.distance - run.distance[0], d[part] - d[part][0], atol=1e-9)


def test_robust_unwrap_does_not_slip_after_an_isolated_wrong_value():
    truth = 0.1 * np.arange(30)
    wrapped = np.mod(truth, 1.0)
    wrapped[10] = np.mod(truth[10] - 0.45, 1.0)
    plain = np.unwrap(wrapped, period=1.0)
    assert np.abs(plain[12:] - truth[12:]).max() == pytest.approx(1.0)
    robust = robust_unwrap(wrapped, 1.0)
    keep = np.arange(30) != 10
    assert_allclose(robust[keep] - robust[0], truth[keep], atol=1e-9)


def test_a_corrupted_read_is_dropped_and_the_run_stays_exact():
    t = np.arange(0.0, 0.5, 0.01)
    d = 0.5 + 0.3 * t
    reads = reads_of(t, d, F_LOW, 0.4)
    phase = reads.phase.copy()
    phase[20] = np.mod(phase[20] - 1.3, np.pi)
    corrupted = TagReads(reads.stamp_ns, reads.epc, reads.antenna, reads.rssi, phase,
                         reads.phase_period, reads.frequency_khz)
    (run,) = phase_runs(corrupted, ProfileConfig())
    assert run.stamp_ns.size == t.size - 1
    keep = np.arange(t.size) != 20
    assert_allclose(run.distance - run.distance[0], d[keep] - d[0], atol=1e-9)
    (whole,) = phase_runs(corrupted, ProfileConfig(outlier_m=0.0))
    assert whole.stamp_ns.size == t.size


def test_a_gap_longer_than_max_gap_starts_a_new_run_and_single_reads_are_dropped():
    t = np.concatenate([np.arange(0.0, 0.2, 0.01), [0.6], np.arange(1.0, 1.2, 0.01)])
    reads = reads_of(t, 0.5 + 0.1 * t, F_LOW, 0.3)
    runs = phase_runs(reads, ProfileConfig(max_gap_s=0.25))
    assert [r.stamp_ns.size for r in runs] == [20, 20]


def test_tag_profiles_recover_linear_motion_including_intervals_with_a_hop():
    reads, _, _ = two_channel_reads(np.pi)
    stamps = frames(15)
    dsy = tag_differential_profiles(reads, [EPC], stamps, ProfileConfig())
    interval_s = np.diff(stamps) / 1e9
    assert_allclose(dsy[0], SPEED * interval_s, atol=1e-9)


def test_an_interval_across_a_channel_change_is_nan_when_full_coverage_is_required():
    reads, _, _ = two_channel_reads(np.pi)
    stamps = frames(15)
    dsy = tag_differential_profiles(reads, [EPC], stamps, ProfileConfig(min_coverage=1.0))
    start_s, stop_s = (stamps[:-1] - T0) / 1e9, (stamps[1:] - T0) / 1e9
    across = (start_s < 0.5) & (stop_s > 0.495)
    assert across.sum() == 1
    assert np.isnan(dsy[0, across]).all()
    assert_allclose(dsy[0, ~across], SPEED * (stop_s - start_s)[~across], atol=1e-9)


def test_intervals_covered_less_than_min_coverage_are_nan_and_others_are_scaled():
    t = np.arange(0.0, 0.1, 0.002)
    reads = reads_of(t, 0.5 + 0.2 * t, F_LOW, 0.0)
    stamps = T0 + np.array([0, 60, 120, 240], dtype=np.int64) * 1_000_000
    dsy = tag_differential_profiles(reads, [EPC], stamps, ProfileConfig(min_coverage=0.3))
    assert_allclose(dsy[0, :2], [0.2 * 0.06, 0.2 * 0.06], atol=1e-9)
    assert np.isnan(dsy[0, 2])


def test_an_epc_without_reads_gets_a_nan_row_and_reads_of_other_epcs_are_ignored():
    reads, _, _ = two_channel_reads(np.pi)
    dsy = tag_differential_profiles(reads, ['AAAA', EPC], frames(15))
    assert np.isnan(dsy[0]).all()
    assert np.isfinite(dsy[1]).all()


def test_smoothing_reduces_phase_noise_and_keeps_linear_motion():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 2.0, 200))
    d = 0.6 + 0.1 * t
    reads = reads_of(t, d, F_LOW, 0.7, noise=rng.normal(0.0, 0.1, t.size))
    stamps = frames(30)
    truth = 0.1 * np.diff(stamps) / 1e9
    raw = tag_differential_profiles(reads, [EPC], stamps, ProfileConfig(smoothing_s=0.0))
    smooth = tag_differential_profiles(reads, [EPC], stamps, ProfileConfig(smoothing_s=0.15))
    rms_raw = np.sqrt(np.nanmean((raw[0] - truth) ** 2))
    rms_smooth = np.sqrt(np.nanmean((smooth[0] - truth) ** 2))
    assert rms_smooth < 0.7 * rms_raw
    clean = reads_of(t, d, F_LOW, 0.7)
    exact = tag_differential_profiles(clean, [EPC], stamps, ProfileConfig(smoothing_s=0.15))
    assert_allclose(exact[0], truth, atol=1e-9)


def test_instance_profiles_from_static_and_per_frame_centroids():
    antenna = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    assert_allclose(instance_profiles([[0.0, 0.0, 0.0]], antenna), [[5.0, 2.0, 1.0]])
    per_frame = np.zeros((1, 3, 3))
    per_frame[0, 1] = np.nan
    s = instance_profiles(per_frame, antenna)
    assert np.isnan(s[0, 1])
    assert s[0, 0] == 5.0
    ds = differential(s)
    assert ds.shape == (1, 2)
    assert np.isnan(ds).all()


def test_instance_profiles_reject_mismatched_shapes():
    with pytest.raises(ConfigError, match=r'centroids must have shape'):
        instance_profiles(np.zeros((2, 4, 3)), np.zeros((3, 3)))
    with pytest.raises(ConfigError, match=r'antenna_positions must have shape \(T, 3\)'):
        instance_profiles(np.zeros((2, 3)), np.zeros((3, 2)))


def test_weights_threshold_the_normalised_variance():
    dsx = np.array([[0.0, 1.0, 0.2, 0.5], [0.0, -1.0, -0.2, -0.5]])
    assert_allclose(informative_weights(dsx, 0.1), [0, 1, 0, 1])
    assert_allclose(informative_weights(dsx, 0.01), [0, 1, 1, 1])
    assert_allclose(informative_weights(dsx, 0.25), [0, 1, 0, 0])


def test_weights_are_all_one_when_no_instant_has_spread():
    assert_allclose(informative_weights(np.zeros((3, 5)), 0.1), np.ones(5))
    assert_allclose(informative_weights(np.array([[0.1, -0.3, 0.2]]), 0.1), np.ones(3))


def test_weights_ignore_nan_instances():
    dsx = np.array([[1.0, np.nan, np.nan], [-1.0, 0.4, np.nan], [np.nan, -0.4, np.nan]])
    assert_allclose(informative_weights(dsx, 0.1), [1, 1, 0])
    assert_allclose(informative_weights(dsx, 0.2), [1, 0, 0])


@pytest.mark.parametrize(('kwargs', 'pattern'), [
    ({'sigma': 1.5}, 'sigma must be in'), ({'max_gap_s': 0.0}, 'max_gap_s must be positive'),
    ({'min_reads_per_run': 1}, 'min_reads_per_run must be >= 2'),
    ({'min_coverage': 0.0}, 'min_coverage must be in'),
    ({'smoothing_s': -1.0}, 'smoothing_s must be >= 0'),
    ({'outlier_m': -0.1}, 'outlier_m must be >= 0')])
def test_profile_config_rejects_bad_values(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        ProfileConfig(**kwargs)


def test_frame_stamps_must_increase():
    reads, _, _ = two_channel_reads(np.pi)
    with pytest.raises(ConfigError, match='strictly increasing'):
        tag_differential_profiles(reads, [EPC], np.array([T0, T0]))


def _unwrap_with_numpy(wrapped: np.ndarray, period: float, reach: int) -> np.ndarray:
    """The unwrapping rule written with np.median and np.round (the reference)."""
    out = wrapped.astype(np.float64).copy()
    for i in range(1, out.size):
        ref = float(np.median(out[max(0, i - reach):i]))
        out[i] = wrapped[i] + period * np.round((ref - wrapped[i]) / period)
    return out


@pytest.mark.parametrize('reach', [1, 2, 3, 4])
def test_robust_unwrap_follows_the_median_rule_for_every_reach(reach):
    rng = np.random.default_rng(40 + reach)
    period = 0.166
    true = np.cumsum(rng.normal(0.0, 0.03, 400))
    true[rng.random(400) < 0.05] += rng.normal(0.0, 0.2, 1).item()
    wrapped = np.mod(true, period)
    got = robust_unwrap(wrapped, period, reach=reach)
    assert_allclose(got, _unwrap_with_numpy(wrapped, period, reach), rtol=0, atol=1e-12)
    assert np.ptp(got) > 3 * period  # it did unwrap across many periods


def test_neighbour_median_is_numpys_nanmedian_of_the_neighbours():
    from rf_annotate_core.profiles import _neighbour_median

    rng = np.random.default_rng(5)
    for n, reach in ((1, 3), (2, 3), (5, 2), (9, 3), (60, 3), (61, 4)):
        values = rng.normal(size=n)
        padded = np.concatenate([np.full(reach, np.nan), values, np.full(reach, np.nan)])
        shifts = [k for k in range(-reach, reach + 1) if k != 0]
        stack = np.stack([padded[reach + k:reach + k + n] for k in shifts])
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', RuntimeWarning)  # all-NaN columns (n = 1)
            want = np.nanmedian(stack, axis=0)
        assert_allclose(_neighbour_median(values, reach), want, rtol=0, atol=1e-15,
                        equal_nan=True)
