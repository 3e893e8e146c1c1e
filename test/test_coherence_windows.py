"""The ``coherent`` matcher's capped windows: a multipath bump in a long fixed-channel stretch."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from test_coherence import cube_cloud
from test_facing import antenna_poses

from rf_annotate_core.coherence import CoherenceConfig, CoherentMatcher, _windows, prepare_tag
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.matching import MatchConfig, MatchInputs, build_match_inputs
from rf_annotate_core.simulation.rfid import ReaderConfig, simulate_reads
from rf_annotate_core.simulation.scene import TagSpec

ROW = np.array([[-0.06, 0.0, 0.03], [0.0, 0.0, 0.03], [0.06, 0.0, 0.03]])
"""Three 6 cm cubes in a row, touching."""

WHOLE = CoherenceConfig(cap_window_s=100.0)
"""One window per stretch: a 4 s fixed-channel stretch is capped as a whole."""


def test_windows_cut_each_stretch_into_equal_parts_no_longer_than_the_width():
    t = np.r_[np.arange(0.0, 4.0, 0.01), 5.0 + np.arange(0.0, 0.3, 0.01), 6.0]
    segment = np.r_[np.zeros(400, np.int64), np.ones(30, np.int64), 2]
    window, n = _windows(segment, 3, t, 0.5)
    assert n == 8 + 1 + 1
    assert np.all(np.diff(window) >= 0)
    for w in range(n):
        inside = window == w
        assert len(np.unique(segment[inside])) == 1  # a window never spans two stretches
        assert np.ptp(t[inside]) <= 0.5
    counts = np.bincount(window[:400])
    assert counts.min() >= 49  # equal parts of the 4 s stretch
    assert counts.max() <= 51
    assert _windows(np.zeros(0, np.int64), 0, np.zeros(0), 0.5) == (pytest.approx([]), 0)


def test_a_hopping_dwell_is_one_window_and_a_fixed_channel_stretch_several():
    inputs, _ = row_of_tags(1, hopping=True)
    ev = prepare_tag(inputs, 0, CoherenceConfig())
    assert ev.windows[1] == ev.n_segments
    inputs, _ = row_of_tags(1, hopping=False)
    ev = prepare_tag(inputs, 0, CoherenceConfig())
    window, n = ev.windows
    assert n >= 4 * ev.n_segments  # 10 s on one channel: stretches of up to 4 s
    for w in range(n):
        assert np.ptp(ev.time_s[window == w]) <= 0.5
    assert prepare_tag(inputs, 0, WHOLE).windows[1] == ev.n_segments


@cache
def row_of_tags(seed: int, *, hopping: bool = False,
                n_frames: int = 150) -> tuple[MatchInputs, tuple[TagSpec, ...]]:
    """The reader model's reads (phase noise, outliers, multipath bumps, dropouts) of a tag
    on the front face of each cube of ROW, and the cubes' clouds."""
    rng = np.random.default_rng(seed)
    tags = tuple(
        TagSpec(f'E2000000000000000000000{i}',
                c + np.array([rng.uniform(-0.02, 0.02), -0.03, rng.uniform(-0.02, 0.02)]),
                np.array([0.0, -1.0, 0.0]), object_id=i + 1)
        for i, c in enumerate(ROW))
    stamps, centres, poses_at = antenna_poses(n_frames)
    reads, _ = simulate_reads(tags, int(stamps[0]), int(stamps[-1]), poses_at,
                              hopping=hopping, rng=rng)
    inputs = build_match_inputs(
        track_ids=[1, 2, 3], track_centroids=ROW,
        track_points=[cube_cloud(c, seed=i) for i, c in enumerate(ROW)],
        antenna_positions=centres, frame_stamps_ns=stamps, reads=reads)
    return inputs, tags


def test_capped_windows_keep_multipath_bumps_from_pulling_a_fixed_channel_tag_away():
    """Each tag's free position, fixed channel: a bump (0.3-1 rad for 0.3-1 s, one every 4 s
    on average, see ReaderConfig) bends a window or two of a 4 s stretch; capped as a whole,
    the stretch lets it pull the fit. Measured over seeds 1-8 (24 tags, 10 s): median error
    0.5 cm with windows, 1.8 cm without; largest 2.3 cm and 6.1 cm."""
    assert ReaderConfig().bump_rate_hz > 0
    errors: dict[str, list[float]] = {'windows': [], 'whole': []}
    for seed in range(1, 9):
        inputs, tags = row_of_tags(seed)
        for name, cfg in (('windows', CoherenceConfig()), ('whole', WHOLE)):
            fits = CoherentMatcher(config=cfg).scores(inputs).fits
            errors[name] += [float(np.linalg.norm(f.position - t.position))
                             for f, t in zip(fits, tags) if f is not None]
        result = CoherentMatcher().match(inputs, MatchConfig())
        assert sorted((p.track_index, p.tag_index) for p in result.pairs) == [
            (0, 0), (1, 1), (2, 2)]
    assert len(errors['windows']) == len(errors['whole']) == 24
    windows, whole = np.median(errors['windows']), np.median(errors['whole'])
    assert windows < 0.007
    assert windows < 0.6 * whole
    assert max(errors['windows']) < 0.6 * max(errors['whole'])


def test_invalid_window_is_refused_with_the_bad_value():
    with pytest.raises(ConfigError, match='cap_window_s'):
        CoherenceConfig(cap_window_s=0.0)
