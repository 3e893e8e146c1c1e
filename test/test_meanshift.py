"""Tests of the NumPy cosine mean shift against known clusterings and a plain reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy import ndimage

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.segmentation.meanshift import MeanShiftConfig, cluster_embeddings


def _regions(h: int = 40, w: int = 60) -> NDArray[np.int64]:
    """(h, w) ids: 0 background, 1 a large block, 2 a smaller block, 3 a small block."""
    ids = np.zeros((h, w), dtype=np.int64)
    ids[5:25, 5:30] = 1
    ids[20:35, 38:55] = 2
    ids[28:36, 8:16] = 3
    return ids


def _embed(ids: NDArray[np.int64], channels: int, noise: float, seed: int,
           protos: NDArray[np.float64] | None = None) -> NDArray[np.float32]:
    """(C, H, W) unit embeddings: one prototype per id (random orthonormal unless given) plus
    Gaussian noise of ``noise`` per channel."""
    rng = np.random.default_rng(seed)
    if protos is None:
        q, _ = np.linalg.qr(rng.normal(size=(channels, channels)))
        protos = q[:int(ids.max()) + 1]
    e = protos[ids] + rng.normal(scale=noise, size=(*ids.shape, protos.shape[1]))
    e /= np.linalg.norm(e, axis=-1, keepdims=True)
    return np.ascontiguousarray(e.transpose(2, 0, 1), dtype=np.float32)


def _same_partition(a: NDArray[np.integer], b: NDArray[np.integer]) -> bool:
    """True when a and b split the pixels identically (labels may be renamed)."""
    pairs = {(int(x), int(y)) for x, y in zip(a.ravel(), b.ravel())}
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def _reference(e: NDArray[np.float32], cfg: MeanShiftConfig, first: int) -> NDArray[np.int64]:
    """Plain UCN mean shift on every pixel: farthest-point seeds, climbing, linking, nearest."""
    x = e.reshape(e.shape[0], -1).T.astype(np.float64)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    chosen = [first]
    for _ in range(cfg.num_seeds - 1):
        d = np.min([0.5 * (1 - x @ x[i]) for i in chosen], axis=0)
        chosen.append(int(np.argmax(d)))
    z = x[chosen]
    for _ in range(cfg.max_iters):
        z = np.exp(cfg.kappa * (z @ x.T)) @ x
        z /= np.linalg.norm(z, axis=1, keepdims=True)
    near = 0.5 * (1 - z @ z.T) <= cfg.epsilon
    cluster = np.arange(len(z))
    for _ in range(len(z)):
        cluster = np.array([cluster[near[i]].min() for i in range(len(z))])
    seed_of_pixel = np.argmax(x @ z.T, axis=1)
    labels = cluster[seed_of_pixel]
    values, counts = np.unique(labels, return_counts=True)
    background = values[np.argmax(counts)]
    return np.where(labels == background, -1, labels).reshape(e.shape[1:])


def test_noisy_clusters_come_out_as_the_regions_with_the_largest_as_background():
    ids = _regions()
    labels = cluster_embeddings(_embed(ids, channels=16, noise=0.05, seed=1))
    assert labels.dtype == np.int32
    assert labels.shape == ids.shape
    assert _same_partition(labels, ids)
    assert np.all(labels[ids == 0] == 0)


def test_instances_are_numbered_by_decreasing_size():
    ids = _regions()
    labels = cluster_embeddings(_embed(ids, channels=8, noise=0.03, seed=2))
    for region, expected in ((1, 1), (2, 2), (3, 3)):
        assert np.all(labels[ids == region] == expected)


def test_it_matches_a_plain_reference_when_every_pixel_is_used_and_no_seed_is_merged():
    ids = _regions(16, 24)
    ids[2:6, 3:9] = 1
    e = _embed(ids, channels=6, noise=0.25, seed=3)
    cfg = MeanShiftConfig(num_seeds=20, max_points=ids.size, merge_tolerance=0.0,
                          assign_row_step=1, seed=4)
    first = int(np.random.default_rng(cfg.seed).integers(ids.size))
    reference = _reference(e, cfg, first)
    assert _same_partition(cluster_embeddings(e, config=cfg), reference)


def test_merging_seeds_that_climbed_together_changes_almost_no_label():
    ids = _regions()
    e = ndimage.uniform_filter(_embed(ids, channels=16, noise=0.1, seed=9), size=(1, 3, 3),
                               mode='nearest')  # blended boundaries, like a network's
    e /= np.linalg.norm(e, axis=0)
    exact = cluster_embeddings(e, config=MeanShiftConfig(merge_tolerance=0.0))
    fast = cluster_embeddings(e, config=MeanShiftConfig())
    assert np.mean(exact == fast) >= 0.999
    assert np.mean(fast == ids) >= 0.99


def test_assigning_every_other_row_gives_the_labels_of_assigning_every_row():
    ids = _regions(120, 160)
    ids[60:61, 20:100] = 3  # a one-pixel-high stripe on an in-between row is scored itself
    e = ndimage.uniform_filter(_embed(ids, channels=16, noise=0.1, seed=10), size=(1, 3, 3),
                               mode='nearest')
    e /= np.linalg.norm(e, axis=0)
    every_row = cluster_embeddings(e, config=MeanShiftConfig(assign_row_step=1))
    for step in (2, 3):
        assert np.array_equal(cluster_embeddings(e, config=MeanShiftConfig(assign_row_step=step)),
                              every_row)
    # Salt noise: only an in-between pixel unlike both its scored neighbours can differ, and
    # taking their cluster is right more often than not.
    noisy = _embed(ids, channels=8, noise=0.25, seed=11)
    exact = cluster_embeddings(noisy, config=MeanShiftConfig(assign_row_step=1))
    fast = cluster_embeddings(noisy, config=MeanShiftConfig(assign_row_step=2))
    assert _same_partition(fast[::2], exact[::2])  # scored rows: the same (up to numbering)
    assert _accuracy(exact, ids) < 0.99
    assert _accuracy(fast, ids) > _accuracy(exact, ids)


def _accuracy(labels: NDArray[np.integer], ids: NDArray[np.integer]) -> float:
    """Fraction of pixels whose label's majority region is their region."""
    majority = {k: np.bincount(ids[labels == k]).argmax() for k in np.unique(labels)}
    return float(np.mean(np.vectorize(majority.get)(labels) == ids))


def test_pixels_pointing_away_from_every_cluster_take_the_nearest_one():
    ids = np.zeros((20, 30), dtype=np.int64)
    ids[:, 20:] = 1
    e = _embed(ids, 3, 0.0, 0, protos=np.eye(3)[:2])
    # Off the seeds' grid (every 3rd row and column from (0, 1)), on scored rows.
    e[:, 4, 5] = [-0.9, -0.1, 0.0]  # scores -0.9 and -0.1: the second cluster is nearer
    e[:, 8, 5] = [-0.1, -0.9, 0.0]
    for step in (1, 2):
        labels = cluster_embeddings(e, config=MeanShiftConfig(max_points=100,
                                                              assign_row_step=step))
        assert labels.max() == 1
        assert labels[4, 5] == 1
        assert labels[8, 5] == 0


def test_more_clusters_than_rank_bits_use_a_plain_arg_max():
    ids = np.arange(300).reshape(15, 20).repeat(2, axis=0).repeat(2, axis=1)
    protos = np.linalg.qr(np.random.default_rng(12).normal(size=(300, 300)))[0]
    e = _embed(ids, 300, 0.0, 0, protos=protos)
    cfg = MeanShiftConfig(num_seeds=300, max_points=ids.size, merge_tolerance=0.0, max_iters=2)
    labels = cluster_embeddings(e, config=cfg)
    assert _same_partition(labels, ids)


def test_prototypes_closer_than_epsilon_merge_into_one_cluster():
    ids = np.zeros((30, 30), dtype=np.int64)
    ids[:, 18:] = 1
    a = np.array([1.0, 0.0, 0.0])
    close = np.array([np.cos(0.25), np.sin(0.25), 0.0])  # 0.5 * (1 - cos) = 0.016 < 0.04
    labels = cluster_embeddings(_embed(ids, 3, 0.0, 0, protos=np.stack([a, close])))
    assert np.all(labels == 0)
    far = np.array([0.0, 1.0, 0.0])
    labels = cluster_embeddings(_embed(ids, 3, 0.0, 0, protos=np.stack([a, far])))
    assert _same_partition(labels, ids)
    assert np.all(labels[ids == 0] == 0)  # the larger region is the background


def test_the_length_of_the_embeddings_does_not_matter():
    e = _embed(_regions(), channels=8, noise=0.1, seed=6)
    scale = np.random.default_rng(0).uniform(0.5, 3.0, size=e.shape[1:]).astype(np.float32)
    assert np.array_equal(cluster_embeddings(e), cluster_embeddings(e * scale))


def test_a_small_object_between_grid_samples_is_still_found_on_a_large_image():
    ids = np.zeros((240, 320), dtype=np.int64)
    ids[100:112, 150:162] = 1  # 144 px: about 3 points of the default grid (every 7th px)
    labels = cluster_embeddings(_embed(ids, channels=16, noise=0.05, seed=7))
    assert _same_partition(labels, ids)


def test_one_embedding_everywhere_is_all_background():
    e = np.zeros((4, 10, 12), dtype=np.float32)
    e[2] = 1.0
    assert np.all(cluster_embeddings(e) == 0)


def test_fixed_seed_gives_the_same_labels():
    e = _embed(_regions(), channels=8, noise=0.3, seed=8)
    cfg = MeanShiftConfig(seed=3)
    assert np.array_equal(cluster_embeddings(e, config=cfg), cluster_embeddings(e, config=cfg))


def test_nan_embeddings_raise_a_value_error_naming_the_cause():
    e = _embed(_regions(), channels=4, noise=0.1, seed=9)
    e[1, 4, 7] = np.nan  # off the sampling grid (every 2nd pixel)
    with pytest.raises(ValueError, match='NaN or infinite'):
        cluster_embeddings(e)
    # With every other row scored, an in-between row is checked where it is scored.
    with pytest.raises(ValueError, match='NaN or infinite'):
        cluster_embeddings(e, config=MeanShiftConfig(assign_row_step=1))
    e[1, 4, 7] = 1.0
    e[2, 6, 9] = -np.inf
    with pytest.raises(ValueError, match='NaN or infinite'):
        cluster_embeddings(e)


def test_embeddings_that_are_not_channels_by_height_by_width_raise():
    with pytest.raises(ValueError, match=r'\(C, H, W\)'):
        cluster_embeddings(np.ones((10, 12), dtype=np.float32))


@pytest.mark.parametrize(('option', 'value'), [('kappa', 0.0), ('num_seeds', 0),
                                              ('max_iters', -1), ('epsilon', 2.0),
                                              ('merge_tolerance', 0.1),
                                              ('assign_row_step', 0)])
def test_out_of_range_parameters_raise_config_errors(option, value):
    with pytest.raises(ConfigError, match=option):
        MeanShiftConfig(**{option: value})


@settings(max_examples=25, deadline=None)
@given(st.integers(min_value=0, max_value=2**31 - 1), st.integers(1, 5), st.integers(0, 7))
def test_labels_are_consecutive_with_the_most_frequent_as_background(seed, k, extra):
    channels = k + extra
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, k, size=(12, 15))
    labels = cluster_embeddings(_embed(ids, channels, 0.3, seed),
                                config=MeanShiftConfig(num_seeds=10))
    counts = np.bincount(labels.ravel())
    assert np.all(counts > 0)
    assert counts[0] == counts.max()
    assert np.all(np.diff(counts[1:]) <= 0)
