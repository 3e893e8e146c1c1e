"""Image cues shared by the geometric segmenters: normals, depth jumps, creases, colour
edges, and the clean-up of connected components (drop, regrow, renumber)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.segmentation.base import LabelImage
from rf_annotate_core.segmentation.plane import Plane
from rf_annotate_core.types import CameraIntrinsics


class EdgeParams(Protocol):
    """The settings the edge and regrowth cues read (a segmenter's config)."""

    @property
    def depth_edge_m(self) -> float: ...
    @property
    def depth_edge_per_m2(self) -> float: ...
    @property
    def chroma_edge(self) -> float: ...
    @property
    def chroma_noise(self) -> float: ...
    @property
    def intensity_edge(self) -> float: ...
    @property
    def flat_angle_deg(self) -> float: ...
    @property
    def crease_step_px(self) -> int: ...
    @property
    def regrow_radius_px(self) -> int: ...
    @property
    def regrow_colour_tolerance(self) -> int: ...
    @property
    def regrow_depth_m(self) -> float: ...


@dataclass(frozen=True)
class Rays:
    """Per-column x/z and per-row y/z of the pixel rays: X = ru * Z, Y = rv * Z."""

    ru: NDArray[np.float32]
    rv: NDArray[np.float32]
    fx: float
    fy: float

    @classmethod
    def of(cls, intrinsics: CameraIntrinsics, shape: tuple[int, ...]) -> Rays:
        h, w = shape[:2]
        ru = ((np.arange(w) - intrinsics.cx) / intrinsics.fx).astype(np.float32)[None, :]
        rv = ((np.arange(h) - intrinsics.cy) / intrinsics.fy).astype(np.float32)[:, None]
        return cls(ru, rv, intrinsics.fx, intrinsics.fy)

    def crop(self, box: tuple[slice, slice]) -> Rays:
        return Rays(self.ru[:, box[1]], self.rv[box[0], :], self.fx, self.fy)

    def points(self, z: NDArray[np.float32]) -> NDArray[np.float32]:
        """(3, h, w) camera-frame points of a depth image."""
        out = np.empty((3, *z.shape), dtype=np.result_type(self.ru, z))
        np.multiply(self.ru, z, out=out[0])
        np.multiply(self.rv, z, out=out[1])
        out[2] = z
        return out

    def points_at(self, rows: NDArray[np.intp], cols: NDArray[np.intp],
                  z: NDArray[np.floating]) -> NDArray[np.floating]:
        """(3, n) camera-frame points of the pixels (``rows``, ``cols``) at depths ``z``
        (those of :meth:`points` there, in ``z``'s precision, without the rest)."""
        return np.stack([self.ru[0].take(cols) * z, self.rv[:, 0].take(rows) * z, z])

    def height(self, z: NDArray[np.float32], plane: Plane) -> NDArray[np.float32]:
        n = plane.normal.astype(np.float32)
        return z * (n[0] * self.ru + n[1] * self.rv + n[2]) + np.float32(plane.offset)


def bounding_box(mask: NDArray[np.bool_], pad: int) -> tuple[slice, slice] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)))


def smoothed_depth(z: NDArray[np.float32], mask: NDArray[np.bool_], window: int,
                    ) -> NDArray[np.float32]:
    """Box-filtered depth over ``mask`` only (normalised convolution), so noise averages out."""
    m = mask.astype(np.float32)
    total = ndimage.uniform_filter(z * m, size=window, mode='nearest')
    weight = ndimage.uniform_filter(m, size=window, mode='nearest')
    empty = weight <= 0
    total /= np.maximum(weight, np.float32(1e-6), out=weight)
    np.copyto(total, z, where=empty)
    return total


def surface_normals(z: NDArray[np.float32], rays: Rays, step: int) -> NDArray[np.float32]:
    """(3, h, w) unit normals of a depth image, facing the camera.

    For P = z (x', y', 1) with x' = (u - cx) / fx, y' = (v - cy) / fy, the cross product of
    dP/du and dP/dv is parallel to (a, b, -(x' a + y' b + z)) with a = fx dz/du and
    b = fy dz/dv; the depth gradient comes from central differences over ``step`` pixels.
    """
    a = np.zeros_like(z)
    b = np.zeros_like(z)
    a[:, step:-step] = (z[:, 2 * step:] - z[:, :-2 * step]) * np.float32(rays.fx / (2 * step))
    b[step:-step] = (z[2 * step:] - z[:-2 * step]) * np.float32(rays.fy / (2 * step))
    c = -(rays.ru * a + rays.rv * b + z)
    norm = a * a
    norm += b * b
    norm += c * c
    np.sqrt(norm, out=norm)
    np.maximum(norm, np.float32(1e-12), out=norm)
    inv = np.divide(np.float32(1.0), norm, out=norm)
    out = np.empty((3, *z.shape), dtype=inv.dtype)
    np.multiply(a, inv, out=out[0])
    np.multiply(b, inv, out=out[1])
    np.multiply(c, inv, out=out[2])
    return out


def pairs(a: NDArray[Any], step: int, axis: int) -> tuple[NDArray[Any], NDArray[Any]]:
    """Views of ``a`` at p and at p + step along image ``axis`` (-2 rows, -1 columns)."""
    if axis == -2:
        return a[..., :-step, :], a[..., step:, :]
    return a[..., :-step], a[..., step:]


def depth_edges(z: NDArray[np.float32], mask: NDArray[np.bool_], cfg: EdgeParams,
                ) -> NDArray[np.bool_]:
    """Both pixels of neighbouring pairs whose depth jumps.

    The step between p and p + 1 is compared with the mean step of the pairs either side, so a
    steep but smooth surface (a face seen at a grazing angle, where each pixel steps far in
    depth) is not cut, while an occluding contour is.
    """
    return depth_edge_levels(z, mask, [(cfg.depth_edge_m, cfg.depth_edge_per_m2)])[0]


def depth_edge_levels(z: NDArray[np.float32], mask: NDArray[np.bool_],
                      limits: Sequence[tuple[float, float]]) -> list[NDArray[np.bool_]]:
    """:func:`depth_edges` at each of several limits (``depth_edge_m``,
    ``depth_edge_per_m2``), from one pass over the steps."""
    cuts = [np.zeros(z.shape, dtype=bool) for _ in limits]
    for axis in (-2, -1):
        zp, zq = pairs(z, 1, axis)
        mp, mq = pairs(mask, 1, axis)
        both = mp & mq
        step = np.subtract(zq, zp)
        np.copyto(step, np.float32(0.0), where=~both)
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
        # in place, in the order of limit = edge + per_m2 * zm * zm and |step - slope| > limit
        slope = np.divide(slope_sum, np.maximum(slope_n, np.float32(1.0), out=slope_n),
                          out=slope_sum)
        zm = np.maximum(zp, zq)
        np.subtract(step, slope, out=slope)
        np.abs(slope, out=slope)
        limit = np.empty_like(zm)
        for cut, (edge_m, per_m2) in zip(cuts, limits):
            np.multiply(zm, np.float32(per_m2), out=limit)
            limit *= zm
            limit += np.float32(edge_m)
            jump = slope > limit
            jump &= both
            cp, cq = pairs(cut, 1, axis)
            cp |= jump
            cq |= jump
    return cuts


def dot(a: NDArray[np.float32], b: NDArray[np.float32]) -> NDArray[np.float32]:
    """Per-pixel dot product of two (3, ...) vector images: a0 b0 + a1 b1 + a2 b2, in that
    order."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def crease_edges(pts: NDArray[np.float32], normals: NDArray[np.float32],
                 mask: NDArray[np.bool_], step: int, threshold: float) -> NDArray[np.bool_]:
    """Pixels p whose normal converges with that of p + step (a concave seam lies between)."""
    return crease_levels(pts, normals, mask, step, [threshold])[0]


def crease_levels(pts: NDArray[np.float32], normals: NDArray[np.float32],
                  mask: NDArray[np.bool_], step: int, thresholds: Sequence[float],
                  ) -> list[NDArray[np.bool_]]:
    """:func:`crease_edges` at each of several thresholds, from one pass over the pairs."""
    cuts = [np.zeros(mask.shape, dtype=bool) for _ in thresholds]
    for axis in (-2, -1):
        xp, xq = pairs(pts, step, axis)
        np_, nq = pairs(normals, step, axis)
        mp, mq = pairs(mask, step, axis)
        dx = xq - xp
        length = np.sqrt(dot(dx, dx))
        converge = dot(nq - np_, dx)
        both = mp & mq
        for cut, threshold in zip(cuts, thresholds):
            cp, _ = pairs(cut, step, axis)
            cp |= both & (converge < -threshold * length)
    return cuts


def colour_edges(color: NDArray[np.uint8], normals: NDArray[np.float32],
                  mask: NDArray[np.bool_], cfg: EdgeParams) -> NDArray[np.bool_]:
    """Pixels p where chromaticity, or brightness on a smooth surface, differs between the
    pixels either side of p.

    Chromaticity rgb / (r + g + b) does not change with shading under white light, so only a
    change of albedo moves it; the threshold grows as the pixels darken, where sensor noise
    moves it more. Comparing p - 1 with p + 1 sees the whole jump of an edge blurred over two
    pixels.
    """
    # in place where a temporary would be the same size (the arithmetic, and so every bit, as
    # written out: total = r + g + b + 3, chroma = rgb / total, ...)
    rgb = np.moveaxis(color, -1, 0).astype(np.float32)
    total = rgb[0] + rgb[1]
    total += rgb[2]
    total += np.float32(3.0)
    chroma = np.divide(rgb, total, out=rgb)
    log_i = np.log(total + np.float32(30.0))
    noise = np.divide(np.float32(cfg.chroma_noise), total, out=total)
    cut = np.zeros(mask.shape, dtype=bool)
    cos_same = np.float32(np.cos(np.deg2rad(cfg.flat_angle_deg)))
    for axis in (-2, -1):
        cp_, cq_ = pairs(chroma, 2, axis)
        np_, nq_ = pairs(noise, 2, axis)
        lp, lq = pairs(log_i, 2, axis)
        mp, mq = pairs(mask, 2, axis)
        diff = np.subtract(cp_, cq_)
        np.abs(diff, out=diff)
        dchroma = np.maximum(diff[0], diff[1], out=diff[0])
        np.maximum(dchroma, diff[2], out=dchroma)
        limit = np.maximum(np_, nq_)
        limit += np.float32(cfg.chroma_edge)
        edge = dchroma > limit
        dlog = np.subtract(lp, lq, out=limit)
        np.abs(dlog, out=dlog)
        flat = middle(flat_across(normals, cfg.crease_step_px, axis, cos_same), axis)
        flat &= dlog > cfg.intensity_edge
        edge |= flat
        edge &= mp
        edge &= mq
        centre = middle(cut, axis)
        centre |= edge
    return cut


def middle(a: NDArray[Any], axis: int) -> NDArray[Any]:
    """View of ``a`` at p + 1 for the pairs (p, p + 2) along image ``axis``."""
    if axis == -2:
        return a[..., 1:-1, :]
    return a[..., 1:-1]


def flat_across(normals: NDArray[np.float32], step: int, axis: int, cos_limit: np.float32,
                 ) -> NDArray[np.bool_]:
    """Pixels p whose normals at p - step - 1 and p + step + 1 agree within ``cos_limit``.

    Normals are taken from smoothed depth, so right at a crease both neighbours see the same
    blurred normal; comparing normals further out tells a brightness change on one smooth
    surface (an albedo edge) from shading that changes across a crease.
    """
    out = np.zeros(normals.shape[1:], dtype=bool)
    a, b = pairs(normals, 2 * step + 2, axis)
    agree = dot(a, b) > cos_limit
    if axis == -2:
        out[step + 1:step + 1 + agree.shape[0]] = agree
    else:
        out[:, step + 1:step + 1 + agree.shape[1]] = agree
    return out


def row_percentiles(values: NDArray[np.floating], qs: Sequence[float]) -> NDArray[np.float64]:
    """(len(qs), rows) percentiles ``qs`` of each row of the (rows, n) ``values`` (n >= 1):
    ``np.percentile(values, qs, axis=1)`` with its default linear method, the same
    arithmetic and so the same bits, at about half its cost on a few hundred values (it is
    called for every patch of every frame)."""
    n = values.shape[1]
    at = []
    for q in qs:
        virtual = (n - 1) * (q / 100)
        below = math.floor(virtual)
        at.append((below, min(below + 1, n - 1), virtual - below))
    kth = sorted({0, n - 1, *(i for lo, hi, _ in at for i in (lo, hi))})
    part = np.partition(values, kth, axis=1)
    rows = []
    for lo, hi, gamma in at:
        a, b = part.take(lo, axis=1), part.take(hi, axis=1)
        diff = (b - a).astype(np.float64)  # the difference in the values' own precision
        rows.append(b.astype(np.float64) - diff * (1 - gamma) if gamma >= 0.5
                    else a.astype(np.float64) + diff * gamma)
    return np.stack(rows)


def filled_holes(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``mask`` with the pixels it encloses: ``scipy.ndimage.binary_fill_holes`` with its
    default (4-connected) structure, as one labelling of the pixels outside the mask instead
    of a dilation from the border repeated until nothing changes."""
    outside, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    reaches_border = np.zeros(n + 1, dtype=bool)
    for edge in (outside[0], outside[-1], outside[:, 0], outside[:, -1]):
        reaches_border[edge] = True
    reaches_border[0] = False  # label 0: the mask itself
    return ~reaches_border.take(outside)


def kept_labels(labels: LabelImage, keep: NDArray[np.bool_]) -> LabelImage:
    """``labels`` with those where ``keep`` (indexed by label) is False set to 0, as int32:
    one gather through a lookup table (``np.where(keep[labels], labels, 0)`` takes two
    passes and an index gather that costs about twice as much)."""
    lut = np.where(keep, np.arange(keep.size, dtype=np.int32), np.int32(0))
    lut[0] = 0
    return lut.take(labels)


def drop_small(labels: LabelImage, min_area: int) -> LabelImage:
    if labels.max() == 0:
        return labels
    return kept_labels(labels, np.bincount(labels.ravel()) >= min_area)


def drop_large(labels: LabelImage, z: NDArray[np.float32], rays: Rays, max_extent: float,
                max_samples: int = 2000) -> LabelImage:
    """Remove components whose 3-D bounding box diagonal exceeds ``max_extent`` (m), judged
    on up to about ``max_samples`` of their pixels (back-projected alone, not the image)."""
    out = labels
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        inside = np.flatnonzero(labels[box] == k)
        inside = inside[::max(1, inside.size // max_samples)]
        rows, cols = np.divmod(inside, box[1].stop - box[1].start)
        rows += box[0].start
        cols += box[1].start
        zk = z[rows, cols]
        p = rays.points_at(rows, cols, zk)
        if float(np.linalg.norm(p.max(axis=1) - p.min(axis=1))) > max_extent:
            if out is labels:
                out = labels.copy()
            out[box][labels[box] == k] = 0
    return out


def regrow(seeds: LabelImage, grow: NDArray[np.bool_], z: NDArray[np.float32],
            valid: NDArray[np.bool_], color: NDArray[np.uint8], cfg: EdgeParams,
            ) -> LabelImage:
    """Give ``grow`` pixels the label of the nearest seed pixel they resemble."""
    if seeds.max() == 0:
        return seeds
    dist, (iy, ix) = ndimage.distance_transform_cdt(seeds == 0, metric='chessboard',
                                                    return_indices=True)
    # flat indices throughout: 2-D nonzero and (row, column) gathers cost about 4x as much
    at = np.flatnonzero(grow & (dist <= cfg.regrow_radius_px))
    src = iy.reshape(-1)[at] * seeds.shape[1] + ix.reshape(-1)[at]
    ok = np.ones(at.size, dtype=bool)
    for ch in range(color.shape[-1]):  # one channel at a time: gathers of bytes, not triples
        plane = color[..., ch].reshape(-1)
        ok &= np.abs(plane[at].astype(np.int16) - plane[src]) <= cfg.regrow_colour_tolerance
    zf = z.reshape(-1)
    ok &= ~valid.reshape(-1)[at] | (np.abs(zf[at] - zf[src]) <= cfg.regrow_depth_m)
    out = seeds.copy()
    out.reshape(-1)[at[ok]] = seeds.reshape(-1)[src[ok]]
    return out


def relabel(labels: LabelImage) -> LabelImage:
    """Renumber the labels present as 1..N in order of their first appearance id."""
    present = np.bincount(labels.ravel()) > 0
    present[0] = False
    lut = np.cumsum(present, dtype=np.int32) * present
    return lut.take(labels)


def split_standing(seeds: LabelImage, pts: NDArray[np.float32], normals: NDArray[np.float32],
                   height: NDArray[np.float32], up: NDArray[np.float32], *, min_area: int,
                   top_tilt_deg: float, stand_margin_m: float,
                   min_extent_m: float = 0.0) -> LabelImage:
    """Cut off what stands on the top face of another object inside one instance.

    An instance's lowest horizontal face (normals within ``top_tilt_deg`` of the support
    plane's, at one height) is a top face. Its surface higher than that face by more than
    ``stand_margin_m``, most of it (80 %) over the face's outline on the plane (its oriented
    rectangle, 1 cm wider), stands on it: an object of its own, whose seam with the face
    showed no crease or colour edge. A box's own sides lie below its top face, so a single
    object is not cut; nor is a part smaller than ``min_extent_m`` across (a knob, a stud).

    Args:
        seeds: (h, w) instance labels.
        pts: (3, h, w) camera-frame points (m).
        normals: (3, h, w) unit normals.
        height: (h, w) height above the support plane (m).
        up: (3,) the support plane's normal in the camera frame.
        min_area: Fewest pixels of a face and of a part standing on it.
        top_tilt_deg: Largest tilt of a top face's normals from ``up`` (deg).
        stand_margin_m: How much higher than the face a part must reach (m).
        min_extent_m: Least extent of a standing part (m, its bounding box diagonal).
    """
    out = seeds
    flat = dot(normals, up) > np.float32(np.cos(np.deg2rad(top_tilt_deg)))
    for k, box in enumerate(ndimage.find_objects(seeds), start=1):
        if box is None:
            continue
        mine = seeds[box] == k
        local = pts[:, box[0], box[1]]
        upper = _standing_part(mine, flat[box], height[box], local, up, stand_margin_m,
                               min_area)
        if upper is None or _extent(local[:, upper]) < min_extent_m:
            continue
        if out is seeds:
            out = seeds.copy()
        parts, n = ndimage.label(upper)
        top = int(out.max())
        for part in range(1, n + 1):
            piece = parts == part
            out[box][piece] = top + part if piece.sum() >= min_area else 0
    return out


def _extent(points: NDArray[np.float32]) -> float:
    """Bounding box diagonal of (3, n) points (m)."""
    return float(np.linalg.norm(points.max(axis=1) - points.min(axis=1))) if points.size else 0.0


def _standing_part(mine: NDArray[np.bool_], flat: NDArray[np.bool_], height: NDArray[np.float32],
                   pts: NDArray[np.float32], up: NDArray[np.float32], stand_margin_m: float,
                   min_area: int) -> NDArray[np.bool_] | None:
    """Pixels of one instance (``mine``) that stand on its lowest top face, or None."""
    face_h = height[mine & flat]
    if face_h.size < min_area or height[mine].max() <= face_h.min() + stand_margin_m:
        return None  # no face, or nothing above the lowest one: one object
    face_h = np.sort(face_h)
    window = np.searchsorted(face_h, face_h + np.float32(0.01), side='right') - np.arange(
        face_h.size)
    dense = np.flatnonzero(window >= min_area)
    if dense.size == 0:
        return None
    level = float(np.median(face_h[dense[0]:dense[0] + window[dense[0]]]))
    face = mine & flat & (np.abs(height - level) <= 0.005)
    upper = mine & (height > level + stand_margin_m)
    if face.sum() < min_area or upper.sum() < min_area:
        return None
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    on_plane = np.stack([e1, np.cross(up, e1)]).astype(np.float32)  # (2, 3) plane axes
    f = on_plane @ pts[:, face]
    centre = f.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.cov(f))
    local = vecs.T @ (f - centre)
    lo, hi = local.min(axis=1) - 0.01, local.max(axis=1) + 0.01
    u = vecs.T @ (on_plane @ pts[:, upper] - centre)
    inside = np.all((u >= lo[:, None]) & (u <= hi[:, None]), axis=0)
    if inside.mean() < 0.8:
        return None  # a taller neighbour beside the face, not on it
    return upper


REFERENCE_ROWS = 480
"""Pixel sizes of the geometric segmenters' configs are given for images of this many rows."""

_POSITIVE = ('depth_cutoff_m', 'plane_distance_m', 'plane_iterations', 'plane_max_points',
             'normal_window_px', 'normal_step_px', 'crease_step_px', 'max_object_extent_m')


def check_config(config: Any) -> None:
    """Check the settings the geometric segmenters share (their configs' ``__post_init__``).

    Raises:
        ConfigError: ``max_rows`` < 0, a size that must be positive is not, or ``up_world`` is
            neither 3 numbers nor None.
    """
    name = type(config).__name__
    if config.max_rows < 0:
        msg = f'{name}.max_rows must be >= 0 (0 = full size), got {config.max_rows}'
        raise ConfigError(msg)
    for field in _POSITIVE:
        if not getattr(config, field) > 0:
            msg = f'{name}.{field} must be > 0, got {getattr(config, field)!r}'
            raise ConfigError(msg)
    if config.up_world is not None and len(config.up_world) != 3:
        msg = f'{name}.up_world must be 3 numbers or None, got {config.up_world!r}'
        raise ConfigError(msg)


def scaled_pixels(config: Any, height: int, least: dict[str, int],
                  proportional: tuple[str, ...] = ()) -> Any:
    """``config`` for images of ``height`` rows: each field of ``least`` (pixels at
    ``REFERENCE_ROWS``) scaled and rounded, at least its value there; each field of
    ``proportional`` scaled as a float."""
    if height == REFERENCE_ROWS:
        return config
    k = height / REFERENCE_ROWS
    changes: dict[str, Any] = {f: max(low, round(getattr(config, f) * k))
                               for f, low in least.items()}
    changes.update({f: getattr(config, f) * k for f in proportional})
    return dataclasses.replace(config, **changes)
