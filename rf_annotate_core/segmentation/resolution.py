"""Segmenting at a fraction of a frame's resolution and scaling the labels back up."""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.segmentation.base import LabelImage
from rf_annotate_core.types import CameraIntrinsics, RGBDFrame


def decimate_frame(frame: RGBDFrame, step: int, fill_within_m: float = 0.0) -> RGBDFrame:
    """The frame sampled at every ``step``-th pixel (block centres), intrinsics to match.

    Pixel (i, j) of the result is pixel (step * i + o, step * j + o) of ``frame`` with
    o = step // 2, so depth is never averaged across an object's edge. With
    ``fill_within_m`` > 0, a centre without depth takes that of the first of its block's
    pixels that has depth, where two or more of them have and they agree within
    ``fill_within_m`` (a dark face's dropouts: the depth camera saw the block's surface, not
    its centre pixel; one stray pixel at an edge is not enough).
    """
    o = step // 2
    k = frame.intrinsics
    depth = np.ascontiguousarray(np.asarray(frame.depth)[o::step, o::step])
    if fill_within_m > 0 and step > 1:
        depth = _fill_from_blocks(depth, np.asarray(frame.depth), step, fill_within_m)
    color = np.ascontiguousarray(np.asarray(frame.color)[o::step, o::step])
    intr = CameraIntrinsics(k.fx / step, k.fy / step, (k.cx - o) / step, (k.cy - o) / step,
                            depth.shape[1], depth.shape[0])
    return dataclasses.replace(frame, color=color, depth=depth, intrinsics=intr)


def _fill_from_blocks(depth: NDArray[np.floating], full: NDArray[np.floating], step: int,
                      within_m: float) -> NDArray[np.floating]:
    """``depth`` (the block centres of ``full``) with its holes filled from their blocks
    (:func:`decimate_frame`)."""
    rows, cols = np.nonzero(~(np.isfinite(depth) & (depth > 0)))
    if rows.size == 0:
        return depth
    h, w = full.shape
    blocks = []
    for dy in range(step):  # every pixel of each hole's block, in row-major order
        for dx in range(step):
            r, c = rows * step + dy, cols * step + dx
            inside = (r < h) & (c < w)
            v = np.zeros(rows.size, dtype=np.float64)
            v[inside] = full[r[inside], c[inside]]
            blocks.append(v)
    z = np.stack(blocks, axis=1)
    valid = np.isfinite(z) & (z > 0)
    lo = np.where(valid, z, np.inf).min(axis=1)
    hi = np.where(valid, z, -np.inf).max(axis=1)
    fill = (valid.sum(axis=1) >= 2) & (hi - lo <= within_m)
    first = np.argmax(valid, axis=1)
    out = depth.copy()
    out[rows[fill], cols[fill]] = z[np.flatnonzero(fill), first[fill]]
    return out


def upsample_labels(labels: LabelImage, frame: RGBDFrame, small: RGBDFrame,
                    step: int) -> LabelImage:
    """(H, W) labels of ``frame`` from those of ``small``, its :func:`decimate_frame` by
    ``step`` (joint upsampling).

    Each pixel takes the label of one of the (up to) four samples around it; where those
    disagree (a band along every edge) it takes the sample closest in depth and colour, so
    edges follow the full-resolution image rather than the sample grid. The four samples of
    a pixel depend only on its cell of the sample grid, so whether they disagree is decided
    once per cell and only the band's pixels are looked at in full resolution.
    """
    lab = np.asarray(labels)
    h, w = np.asarray(frame.depth).shape
    o = step // 2
    hs, ws = lab.shape
    r0 = np.clip((np.arange(h) - o) // step, 0, hs - 1)
    c0 = np.clip((np.arange(w) - o) // step, 0, ws - 1)
    next_row = np.minimum(np.arange(hs) + 1, hs - 1)
    next_col = np.minimum(np.arange(ws) + 1, ws - 1)
    out = np.ascontiguousarray(np.take(np.take(lab, r0, axis=0), c0, axis=1))
    # flat indices (one nonzero over a 1-D view: a 2-D nonzero costs about 8x as much)
    flat = np.flatnonzero(np.take(np.take(_mixed_cells(lab), r0, axis=0), c0, axis=1))
    if flat.size == 0:
        return out
    vv, uu = np.divmod(flat, w)
    r, c = r0[vv], c0[uu]
    rows = np.stack([r, r, next_row[r], next_row[r]]) * ws
    corners = rows + np.stack([c, next_col[c], c, next_col[c]])  # (4, n) flat sample ids
    z = np.asarray(frame.depth, dtype=np.float32).reshape(-1)[flat]
    zs = np.asarray(small.depth, dtype=np.float32).reshape(-1).take(corners)
    seen, seen_s = z > 0, zs > 0
    dz = np.where(seen & seen_s, np.abs(z - zs),
                  np.where(seen == seen_s, np.float32(0.0), np.float32(_UPSAMPLE_MISSING_DEPTH_M)))
    # colour distance channel by channel (gathers of bytes, not triples; whole numbers, so
    # the same sums in any order)
    rgb = np.ascontiguousarray(frame.color).reshape(-1)
    rgb_s = np.ascontiguousarray(small.color).reshape(-1)
    at, at_s = flat * 3, corners * 3
    dc16 = np.zeros(corners.shape, dtype=np.int16)
    for ch in range(3):
        dc16 += np.abs(rgb[at + ch].astype(np.int16) - rgb_s[at_s + ch])
    dc = dc16.astype(np.float32)
    cost = dz / np.float32(_UPSAMPLE_DEPTH_UNIT_M) + dc / np.float32(_UPSAMPLE_COLOUR_UNIT)
    best = np.argmin(cost, axis=0)  # the first of equal costs, as before
    out.reshape(-1)[flat] = lab.reshape(-1).take(np.take_along_axis(corners, best[None], 0)[0])
    return out


def _mixed_cells(lab: LabelImage) -> NDArray[np.bool_]:
    """Cells of the sample grid whose four corners (the sample, right, below, diagonal;
    clamped at the last row and column) do not all carry the same label."""
    right = np.empty_like(lab)
    right[:, :-1] = lab[:, 1:]
    right[:, -1] = lab[:, -1]
    mixed = right != lab
    mixed[:-1] |= lab[1:] != lab[:-1]
    mixed[:-1] |= right[1:] != lab[:-1]
    return mixed

_UPSAMPLE_DEPTH_UNIT_M = 0.01
_UPSAMPLE_COLOUR_UNIT = 60.0
_UPSAMPLE_MISSING_DEPTH_M = 0.05
