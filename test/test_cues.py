"""The image cues computed in place give what their formulas written out give.

The cues of :mod:`rf_annotate_core.segmentation.cues` reuse their buffers (for speed); each is
compared here with the same formula written plainly, one temporary per operation, on random
float32 images with holes. Both evaluate the same float32 operations in the same order, so
they agree to the bit; the tolerance stated is therefore 0 (``np.array_equal``). The joints of
a frame are compared between a frame and the same scene padded with empty margins (only the
labelled part of a frame is read).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from rf_annotate_core.joints import frame_joints
from rf_annotate_core.registration import RegistrationConfig
from rf_annotate_core.segmentation import cues
from rf_annotate_core.types import CameraIntrinsics

CFG = SimpleNamespace(depth_edge_m=0.01, depth_edge_per_m2=0.01, chroma_edge=0.05,
                      chroma_noise=5.0, intensity_edge=0.1, flat_angle_deg=8.0,
                      crease_step_px=3, regrow_radius_px=4, regrow_colour_tolerance=30,
                      regrow_depth_m=0.02)
K = CameraIntrinsics(300.0, 300.0, 79.5, 59.5, 160, 120)


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, mask, colour): a tilted plane with boxes of other depths and colours, holes."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    rows, cols = np.mgrid[0:h, 0:w]
    z = (0.8 + 0.001 * rows + 0.0005 * cols).astype(np.float32)
    colour = np.empty((h, w, 3), dtype=np.uint8)
    colour[:] = rng.integers(60, 200, 3)
    for _ in range(6):
        r0, c0 = rng.integers(0, h - 20), rng.integers(0, w - 20)
        r1, c1 = r0 + rng.integers(8, 30), c0 + rng.integers(8, 40)
        z[r0:r1, c0:c1] -= np.float32(rng.uniform(0.02, 0.2))
        colour[r0:r1, c0:c1] = rng.integers(0, 256, 3)
    z += rng.normal(0, 0.001, z.shape).astype(np.float32)
    colour = np.clip(colour + rng.normal(0, 6, colour.shape), 0, 255).astype(np.uint8)
    mask = rng.random((h, w)) > 0.05
    return np.where(mask, z, np.float32(0.0)), mask, colour


def _plain_smoothed(z, mask, window):
    m = mask.astype(np.float32)
    weight = ndimage.uniform_filter(m, size=window, mode='nearest')
    total = ndimage.uniform_filter(z * m, size=window, mode='nearest')
    return np.where(weight > 0, total / np.maximum(weight, np.float32(1e-6)), z)


def _plain_normals(z, rays, step):
    a = np.zeros_like(z)
    b = np.zeros_like(z)
    a[:, step:-step] = (z[:, 2 * step:] - z[:, :-2 * step]) * np.float32(rays.fx / (2 * step))
    b[step:-step] = (z[2 * step:] - z[:-2 * step]) * np.float32(rays.fy / (2 * step))
    c = -(rays.ru * a + rays.rv * b + z)
    inv = np.float32(1.0) / np.maximum(np.sqrt(a * a + b * b + c * c), np.float32(1e-12))
    return np.stack([a * inv, b * inv, c * inv])


def _plain_depth_edges(z, mask, cfg):
    pairs = cues.pairs
    cut = np.zeros(z.shape, dtype=bool)
    for axis in (-2, -1):
        zp, zq = pairs(z, 1, axis)
        mp, mq = pairs(mask, 1, axis)
        both = mp & mq
        step = np.where(both, zq - zp, np.float32(0.0))
        slope_sum = np.zeros_like(step)
        slope_n = np.zeros_like(step)
        before_s, after_s = pairs(step, 1, axis)
        before_b, after_b = pairs(both.astype(np.float32), 1, axis)
        sb, sa = pairs(slope_sum, 1, axis)
        nb, na = pairs(slope_n, 1, axis)
        sa += before_s
        na += before_b
        sb += after_s
        nb += after_b
        slope = slope_sum / np.maximum(slope_n, np.float32(1.0))
        zm = np.maximum(zp, zq)
        limit = np.float32(cfg.depth_edge_m) + np.float32(cfg.depth_edge_per_m2) * zm * zm
        jump = both & (np.abs(step - slope) > limit)
        cp, cq = pairs(cut, 1, axis)
        cp |= jump
        cq |= jump
    return cut


def _plain_colour_edges(color, normals, mask, cfg):
    pairs, middle = cues.pairs, cues.middle
    rgb = np.moveaxis(color, -1, 0).astype(np.float32)
    total = rgb[0] + rgb[1] + rgb[2] + np.float32(3.0)
    chroma = rgb / total
    log_i = np.log(total + np.float32(30.0))
    noise = np.float32(cfg.chroma_noise) / total
    cut = np.zeros(mask.shape, dtype=bool)
    cos_same = np.float32(np.cos(np.deg2rad(cfg.flat_angle_deg)))
    for axis in (-2, -1):
        cp_, cq_ = pairs(chroma, 2, axis)
        np_, nq_ = pairs(noise, 2, axis)
        lp, lq = pairs(log_i, 2, axis)
        mp, mq = pairs(mask, 2, axis)
        diff = np.abs(cp_ - cq_)
        dchroma = np.maximum(np.maximum(diff[0], diff[1]), diff[2])
        edge = dchroma > np.maximum(np_, nq_) + np.float32(cfg.chroma_edge)
        flat = middle(cues.flat_across(normals, cfg.crease_step_px, axis, cos_same), axis)
        edge |= flat & (np.abs(lp - lq) > np.float32(cfg.intensity_edge))
        centre = middle(cut, axis)
        centre |= mp & mq & edge
    return cut


def _plain_regrow(seeds, grow, z, valid, color, cfg):
    dist, (iy, ix) = ndimage.distance_transform_cdt(seeds == 0, metric='chessboard',
                                                    return_indices=True)
    at = np.flatnonzero(grow & (dist <= cfg.regrow_radius_px))
    src = iy.reshape(-1)[at] * seeds.shape[1] + ix.reshape(-1)[at]
    rgb = color.reshape(-1, 3)
    diff = np.abs(rgb[at].astype(np.int16) - rgb[src].astype(np.int16)).max(axis=-1)
    ok = diff <= cfg.regrow_colour_tolerance
    zf = z.reshape(-1)
    ok &= ~valid.reshape(-1)[at] | (np.abs(zf[at] - zf[src]) <= cfg.regrow_depth_m)
    out = seeds.copy()
    out.reshape(-1)[at[ok]] = seeds.reshape(-1)[src[ok]]
    return out


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_in_place_cues_equal_their_plain_formulas(seed: int) -> None:
    z, mask, colour = _scene(seed)
    rays = cues.Rays.of(K, z.shape)
    zs = cues.smoothed_depth(z, mask, 5)
    assert np.array_equal(zs, _plain_smoothed(z, mask, 5))
    normals = cues.surface_normals(zs, rays, 2)
    assert np.array_equal(normals, _plain_normals(zs, rays, 2))
    pts = rays.points(zs)
    assert np.array_equal(pts, np.stack([rays.ru * zs, rays.rv * zs, zs]))
    assert np.array_equal(cues.dot(normals, pts),
                          normals[0] * pts[0] + normals[1] * pts[1] + normals[2] * pts[2])
    edges = cues.depth_edges(z, mask, CFG)
    assert np.array_equal(edges, _plain_depth_edges(z, mask, CFG))
    assert edges.any()  # the boxes' outlines,
    assert not edges.all()  # not every pixel
    colour_cut = cues.colour_edges(colour, normals, mask, CFG)
    assert np.array_equal(colour_cut, _plain_colour_edges(colour, normals, mask, CFG))
    assert colour_cut.any()
    assert not colour_cut.all()


@pytest.mark.parametrize('seed', [0, 1])
def test_edges_at_several_limits_equal_one_pass_at_each(seed: int) -> None:
    # the surface segmenter takes its strong and its faint seams from one pass each
    z, mask, _colour = _scene(seed)
    rays = cues.Rays.of(K, z.shape)
    zs = cues.smoothed_depth(z, mask, 5)
    normals = cues.surface_normals(zs, rays, 2)
    pts = rays.points(zs)
    thresholds = [0.2, 0.05, 0.0]
    creases = cues.crease_levels(pts, normals, mask, 2, thresholds)
    for got, threshold in zip(creases, thresholds):
        assert np.array_equal(got, cues.crease_edges(pts, normals, mask, 2, threshold))
    assert creases[0].sum() < creases[1].sum() < creases[2].sum()  # the limits differ
    limits = [(0.01, 0.01), (0.004, 0.002)]
    jumps = cues.depth_edge_levels(z, mask, limits)
    for got, (edge, per_m2) in zip(jumps, limits):
        cfg = SimpleNamespace(depth_edge_m=edge, depth_edge_per_m2=per_m2)
        assert np.array_equal(got, _plain_depth_edges(z, mask, cfg))
    assert jumps[0].sum() < jumps[1].sum()


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_regrow_and_small_parts_equal_their_plain_formulas(seed: int) -> None:
    z, mask, colour = _scene(seed)
    core = mask & ~cues.depth_edges(z, mask, CFG)
    seeds, _ = ndimage.label(ndimage.binary_erosion(core, iterations=2))
    seeds = seeds.astype(np.int32)
    area = np.bincount(seeds.ravel())
    kept = cues.drop_small(seeds, 40)
    assert np.array_equal(kept, np.where((area >= 40)[seeds] & (seeds > 0), seeds, 0))
    assert kept.dtype == np.int32
    grow = kept == 0
    grown = cues.regrow(kept, grow, z, mask, colour, CFG)
    assert np.array_equal(grown, _plain_regrow(kept, grow, z, mask, colour, CFG))
    assert np.count_nonzero(grown) > np.count_nonzero(kept)


@pytest.mark.parametrize('pad', [(0, 0), (7, 3), (40, 61)])
def test_joints_read_only_the_labelled_part_of_a_frame(pad: tuple[int, int]) -> None:
    z, mask, _colour = _scene(5)
    labels = np.zeros(z.shape, dtype=np.int32)
    labels[20:60, 30:70] = 1
    labels[20:60, 70:110] = 2  # on one plane with 1: joined
    labels[60:100, 30:110] = 3
    labels[~mask] = 0
    base = frame_joints(z, K, labels)
    assert base  # the known answer below is not the empty list
    top, left = pad
    zp = np.pad(z, ((top, 11), (left, 5)))
    lp = np.pad(labels, ((top, 11), (left, 5)))
    kp = CameraIntrinsics(K.fx, K.fy, K.cx + left, K.cy + top, zp.shape[1], zp.shape[0])
    assert frame_joints(zp, kp, lp) == base


def test_registration_trees_give_the_distances_of_a_balanced_tree() -> None:
    rng = np.random.default_rng(3)
    cloud = rng.random((3000, 3)) * [0.1, 0.08, 0.12]
    queries = cloud[:400] + rng.normal(0, 0.01, (400, 3))
    fast = RegistrationConfig().index(cloud).query(queries, distance_upper_bound=0.05)[0]
    plain = cKDTree(cloud).query(queries, distance_upper_bound=0.05)[0]
    np.testing.assert_allclose(fast, plain, rtol=0, atol=1e-12)
    assert np.isfinite(fast).sum() > 300


@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_row_percentiles_are_numpys_to_the_bit(dtype: type) -> None:
    rng = np.random.default_rng(7)
    for trial in range(400):
        n = int(rng.integers(1, 2500))
        values = (rng.normal(size=(3, n)) * rng.uniform(0.01, 3.0)).astype(dtype)
        if trial % 5 == 0:  # ties, as depths quantised to the millimetre give
            values = np.round(values, 1)
        trim = float(rng.integers(1, 30))
        for qs in ((10.0, 90.0), (2.0, 98.0), (trim, 100.0 - trim)):
            want = np.percentile(values, list(qs), axis=1)
            got = cues.row_percentiles(values, qs)
            assert got.dtype == want.dtype
            assert np.array_equal(got, want), (trial, n, qs)


def test_filled_holes_are_scipys() -> None:
    rng = np.random.default_rng(8)
    for trial in range(300):
        h, w = (int(v) for v in rng.integers(1, 70, 2))
        mask = rng.random((h, w)) < rng.uniform(0.05, 0.95)
        if trial % 2:
            mask = ndimage.binary_closing(mask)
        assert np.array_equal(cues.filled_holes(mask), ndimage.binary_fill_holes(mask)), trial
    ring = np.zeros((9, 9), dtype=bool)
    ring[2:7, 2:7] = True
    ring[4, 4] = False
    assert cues.filled_holes(ring).sum() == 25  # the hole is filled
    assert not cues.filled_holes(np.zeros((4, 5), dtype=bool)).any()


def test_kept_labels_zero_the_labels_left_out() -> None:
    rng = np.random.default_rng(9)
    labels = rng.integers(0, 40, (50, 60)).astype(np.int32)
    keep = rng.random(40) < 0.5
    keep[0] = True  # label 0 stays 0 whatever keep says of it
    got = cues.kept_labels(labels, keep)
    assert got.dtype == np.int32
    assert np.array_equal(got, np.where(keep[labels], labels, 0))
