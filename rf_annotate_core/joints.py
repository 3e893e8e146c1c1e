"""Joints between the segments of one frame: where two adjacent segments meet on one smooth,
convex surface (for instance along a printed edge on a box), they are likely pieces of one
object; where they meet at a concave crease or a step in depth, two objects.

Registration (:mod:`rf_annotate_core.registration`) counts, for every pair of tracks, the
frames in which their segments are joined, and merges the pairs that are joined in at least
``RegistrationConfig.join_min_share`` (30 %) of the frames where both are seen.

The test at one border pixel pair (p in segment A, q in segment B, 4-neighbours): the points
P', Q' and camera-facing normals n_P', n_Q' ``band_px`` pixels inside either segment (on the
depth smoothed over 5 x 5 pixels) are convex or flat when (n_P' - n_Q') . (P' - Q') / |P' - Q'|
>= -``convex_tolerance`` (the local convexity criterion of LCCP), and continuous when the
depth steps by less than ``depth_step_m`` + ``depth_step_per_m2`` z^2 from p to q. A pair of
segments is joined in the frame when at least ``min_border_px`` such pairs are usable, at least
``min_convex`` of them are convex or flat and at least ``min_continuous`` continuous. Frames
taller than ``max_rows`` are sampled at every n-th pixel first (block centres), so the pixel
thresholds mean the same at every resolution and a 640x480 frame costs what a 320x240 one does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.segmentation.cues import Rays, smoothed_depth, surface_normals
from rf_annotate_core.types import CameraIntrinsics

SMOOTH_PX = 5
NORMAL_STEP_PX = 2
_KEY = 1 << 16


@dataclass(frozen=True)
class JointParams:
    """Thresholds of :func:`frame_joints` (see the module docs)."""

    band_px: int = 4
    convex_tolerance: float = 0.05
    depth_step_m: float = 0.01
    depth_step_per_m2: float = 0.01
    min_border_px: int = 4
    min_convex: float = 0.6
    min_continuous: float = 0.7
    max_rows: int = 240


def _border_pairs(labels: NDArray[np.int64], axis: int, band: int,
                  ) -> tuple[NDArray[np.intp], ...]:
    """Rows and columns of p, q (neighbours along ``axis`` in different segments) and of p', q'
    (``band`` pixels further into p's and q's segments), where all four lie in the image."""
    h, w = labels.shape
    a = labels[:-1, :] if axis == 0 else labels[:, :-1]
    b = labels[1:, :] if axis == 0 else labels[:, 1:]
    r, c = np.nonzero((a != b) & (a > 0) & (b > 0))
    dr, dc = (1, 0) if axis == 0 else (0, 1)
    rq, cq = r + dr, c + dc
    rp2, cp2 = r - band * dr, c - band * dc
    rq2, cq2 = rq + band * dr, cq + band * dc
    ok = (rp2 >= 0) & (cp2 >= 0) & (rq2 < h) & (cq2 < w)
    return tuple(x[ok] for x in (r, c, rq, cq, rp2, cp2, rq2, cq2))


def _labelled_box(z: NDArray[np.float32], lab: NDArray[np.int64], k: CameraIntrinsics,
                  band: int) -> tuple[NDArray[np.float32], NDArray[np.int64], CameraIntrinsics]:
    """The part of the image around its labelled pixels that the test reads: every point and
    normal it uses lies ``band`` pixels inside a segment, and those read the depth within
    ``NORMAL_STEP_PX + SMOOTH_PX // 2`` pixels (the rest of the frame is not smoothed)."""
    rows = np.flatnonzero(lab.any(axis=1))
    if rows.size == 0:
        return z[:0, :0], lab[:0, :0], k
    cols = np.flatnonzero(lab.any(axis=0))
    pad = band + NORMAL_STEP_PX + SMOOTH_PX // 2 + 2
    r0, r1 = max(0, int(rows[0]) - pad), min(z.shape[0], int(rows[-1]) + pad + 1)
    c0, c1 = max(0, int(cols[0]) - pad), min(z.shape[1], int(cols[-1]) + pad + 1)
    crop = CameraIntrinsics(k.fx, k.fy, k.cx - c0, k.cy - r0, c1 - c0, r1 - r0)
    return z[r0:r1, c0:c1], lab[r0:r1, c0:c1], crop


def frame_joints(depth: NDArray[np.floating], intrinsics: CameraIntrinsics,
                 labels: NDArray[np.integer], params: JointParams | None = None,
                 ) -> list[tuple[int, int]]:
    """The pairs of segment labels (a < b) of one frame that are joined (module docs).

    Args:
        depth: (H, W) depth (m), 0 where unknown.
        intrinsics: The camera's intrinsics.
        labels: (H, W) segment labels (0: background), aligned with ``depth``.
        params: Thresholds.
    """
    p = params or JointParams()
    z = np.asarray(depth, dtype=np.float32)
    lab = np.asarray(labels, dtype=np.int64)
    step = max(1, -(-z.shape[0] // p.max_rows)) if p.max_rows else 1
    if step > 1:  # block centres, as the segmenters decimate: no depth averaged across edges
        o = step // 2
        z, lab = z[o::step, o::step], lab[o::step, o::step]
        k = intrinsics
        intrinsics = CameraIntrinsics(k.fx / step, k.fy / step, (k.cx - o) / step,
                                      (k.cy - o) / step, z.shape[1], z.shape[0])
    z, lab, intrinsics = _labelled_box(z, lab, intrinsics, p.band_px)
    if z.size == 0:
        return []
    valid = z > 0
    rays = Rays.of(intrinsics, z.shape)
    zs = smoothed_depth(z, valid, SMOOTH_PX)
    pts = rays.points(zs)
    normals = surface_normals(zs, rays, NORMAL_STEP_PX)
    keys, convex, continuous = [], [], []
    for axis in (0, 1):
        r, c, rq, cq, rp2, cp2, rq2, cq2 = _border_pairs(lab, axis, p.band_px)
        la, lb = lab[r, c], lab[rq, cq]
        ok = ((lab[rp2, cp2] == la) & (lab[rq2, cq2] == lb) & valid[r, c] & valid[rq, cq]
              & valid[rp2, cp2] & valid[rq2, cq2])
        if not ok.any():
            continue
        la, lb = la[ok], lb[ok]
        zp, zq = z[r[ok], c[ok]], z[rq[ok], cq[ok]]
        d = pts[:, rp2[ok], cp2[ok]] - pts[:, rq2[ok], cq2[ok]]
        dn = normals[:, rp2[ok], cp2[ok]] - normals[:, rq2[ok], cq2[ok]]
        length = np.sqrt((d * d).sum(axis=0)) + np.float32(1e-9)
        convex.append((dn * d).sum(axis=0) / length >= -p.convex_tolerance)
        zm = np.maximum(zp, zq)
        continuous.append(np.abs(zp - zq) < p.depth_step_m + p.depth_step_per_m2 * zm * zm)
        keys.append(np.minimum(la, lb) * _KEY + np.maximum(la, lb))
    if not keys:
        return []
    key = np.concatenate(keys)
    uniq, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    convex_share = np.bincount(inverse, weights=np.concatenate(convex)) / count
    continuous_share = np.bincount(inverse, weights=np.concatenate(continuous)) / count
    joined = ((count >= p.min_border_px) & (convex_share >= p.min_convex)
              & (continuous_share >= p.min_continuous))
    return [(int(k // _KEY), int(k % _KEY)) for k in uniq[joined]]
