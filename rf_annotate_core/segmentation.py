"""Instance segmentation of RGB-D frames: a segmenter protocol, a registry and a classical default.

Every segmenter turns one :class:`~rf_annotate_core.types.RGBDFrame` into an ``(H, W)`` int32
label image: 0 is background (support surface, far or invalid depth), 1..N are object instances
whose numbering is arbitrary per frame. Segmenters are looked up by name
(:func:`make_segmenter`); a learned model (for example an ONNX one) plugs in with
:func:`register_segmenter`.

The ``classical`` segmenter needs no model weights. It works on a tabletop scene:

1. depth beyond the cut-off (1.5 m, as in the paper's experiments) or missing is ignored;
2. the support plane is found with RANSAC on a sub-sampled cloud (preferring planes whose normal
   is close to the world's up axis) and removed together with everything below it;
3. what stands on the plane is cut along depth jumps, concave creases (where the surface
   normals of two nearby pixels converge, as at the seam between two touching objects or
   between a stacked object and the top face it stands on) and colour edges (chromaticity
   jumps, and brightness jumps across a surface whose normal does not change);
4. the remaining pixels form 4-connected components; small ones are dropped, components larger
   than any tabletop object (walls, furniture) are dropped, a component that holds a top face
   and more surface standing on it (higher, inside the face's outline) is cut in two at the
   face's height (an object on another one of a similar colour whose seam shows no crease),
   and cut pixels, small fragments,
   the thin band just above the plane and pixels without depth are grown back into the
   neighbouring instance whose colour (and depth, where known) they match, so masks are not
   eroded.

What it cannot do: it assumes the objects are convex pieces on one dominant plane. Two touching
objects of the same colour whose visible faces are coplanar (two equal boxes side by side, seen
from above) merge into one instance; a concave object (a bowl, a mug's handle) is split along
its creases; an object that is thinner than about a centimetre above the plane is mistaken for
the plane; with no visible support plane (a close-up of one object) the largest face is taken
for the support.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.plugins import import_plugins
from rf_annotate_core.types import CameraIntrinsics, RGBDFrame

LabelImage = NDArray[np.int32]
_REFERENCE_ROWS = 480
_PREVIEW_POINTS = 300
_PREVIEW_KEEP = 12


@runtime_checkable
class Segmenter(Protocol):
    """Anything that labels object instances in an RGB-D frame."""

    name: str

    def segment(self, frame: RGBDFrame) -> LabelImage:
        """Label image of ``frame``.

        Args:
            frame: One colour + depth frame.

        Returns:
            (H, W) int32 labels: 0 background/support/invalid, 1..N instances.
        """
        ...


SegmenterFactory = Callable[..., Segmenter]
SEGMENTERS: dict[str, SegmenterFactory] = {}
"""Segmenter factories by name; each takes keyword options and returns a :class:`Segmenter`."""


def register_segmenter(name: str, factory: SegmenterFactory | None = None,
                       ) -> Callable[[SegmenterFactory], SegmenterFactory] | SegmenterFactory:
    """Register a segmenter factory under ``name`` (directly or as a decorator).

    Args:
        name: Registry key, e.g. ``'classical'`` or ``'onnx'``.
        factory: Callable taking keyword options and returning a :class:`Segmenter`; when
            omitted, a decorator that registers the decorated callable is returned.

    Returns:
        The factory itself, or the decorator.
    """
    if not name or not name.isidentifier():
        msg = f'Segmenter name {name!r} must be a non-empty identifier such as "classical"'
        raise ConfigError(msg)

    def _register(f: SegmenterFactory) -> SegmenterFactory:
        SEGMENTERS[name] = f
        return f

    if factory is not None:
        return _register(factory)
    return _register


PLUGIN_MODULES: tuple[str, ...] = ('rf_annotate_core.onnx_segmenter',)
"""Modules that register segmenters when imported; imported on demand by
:func:`make_segmenter` (they import this module, so this one cannot import them)."""



def make_segmenter(name: str, **options: object) -> Segmenter:
    """Build the segmenter registered as ``name`` with keyword ``options``.

    Raises:
        ConfigError: The name is unknown (the message lists the known ones) or an option is
            not accepted by that segmenter.
    """
    factory = SEGMENTERS.get(name)
    if factory is None:
        import_plugins(PLUGIN_MODULES)
        factory = SEGMENTERS.get(name)
    if factory is None:
        msg = f'Unknown segmenter {name!r}; known segmenters: {", ".join(sorted(SEGMENTERS))}'
        raise ConfigError(msg)
    try:
        return factory(**options)
    except TypeError as err:
        msg = f'Segmenter {name!r} does not accept options {sorted(options)}: {err}'
        raise ConfigError(msg) from None


@dataclass(frozen=True)
class ClassicalConfig:
    """Parameters of the classical RGB-D segmenter (lengths in m, sizes in px at 640x480).

    Pixel sizes are given for 480-row images and scale with the image height.

    Attributes:
        depth_cutoff_m: Depth beyond this is ignored (the paper culls beyond 1.5 m).
        depth_noise_m: Depth noise sigma at 1 m; it grows with z^2 (D435-like: 1.5 mm).
        plane_distance_m: RANSAC inlier distance to the support plane.
        plane_iterations: RANSAC plane hypotheses.
        plane_max_points: Points sampled from the cloud for RANSAC.
        up_world: The world's up axis; planes whose normal is within ``max_plane_tilt_deg`` of
            it are preferred as the support. None: take the largest plane whatever its tilt.
        max_plane_tilt_deg: Largest tilt of a preferred support plane from ``up_world`` (deg).
        min_height_m: Points less than this (plus 2.5 noise sigmas) above the plane are support.
        depth_edge_m: Depth jump between neighbouring pixels that cuts, at z = 0 ...
        depth_edge_per_m2: ... plus this times z^2 (m per m^2).
        normal_window_px: Box filter size for smoothing depth before normals are taken.
        normal_step_px: Half baseline of the central differences giving the normals.
        crease_step_px: Distance between the two pixels whose normals are compared.
        crease_threshold: Concavity (n_q - n_p) . (X_q - X_p) / |X_q - X_p| below minus this
            cuts; about 2 sin(theta / 2) for a crease of angle theta.
        chroma_edge: Jump of chromaticity rgb / (r + g + b) that cuts, on bright pixels ...
        chroma_noise: ... plus this divided by r + g + b (0..765) of the darker pixel.
        intensity_edge: Jump of log brightness that cuts where the surface normals a few
            pixels either side agree within ``flat_angle_deg`` (an albedo edge, not shading).
        flat_angle_deg: See ``intensity_edge`` (deg).
        erode_px: The uncut pixels are eroded by this many pixels before connected components
            are taken, so objects touching in a narrow neck (tangent cylinder tops) separate.
        min_area_fraction: Components smaller than this fraction of the image are not
            instances (their pixels may be grown into a neighbour).
        max_object_extent_m: Components whose 3-D bounding box diagonal exceeds this are
            background (walls, furniture), not objects.
        regrow_radius_px: Cut, invalid and near-plane pixels this close to an instance may join
            it.
        regrow_colour_tolerance: Largest per-channel colour difference (0..255) of a grown pixel
            to the instance pixel it joins.
        regrow_depth_m: Largest depth difference of a grown pixel (with depth) to that pixel.
        stand_margin_m: An instance that holds a horizontal top face and, above it by more
            than this and inside the face's outline, more surface is cut in two there: an
            object standing on another one of a similar colour whose seam shows no crease
            (0 disables the cut).
        top_tilt_deg: Largest tilt from the support plane of a top face's normals (deg).
        seed: Seed of the RANSAC sampling (each frame uses the same seed: deterministic).
        max_rows: Frames with more rows are segmented at an integer fraction of their
            resolution (every k-th pixel, k = ceil(rows / max_rows)) and the labels are
            scaled back up along the full-resolution edges: 240 halves the cost of a 640x480
            frame, at the price of the finest seams (two touching objects of one colour);
            0 (the default) segments at full resolution.
    """

    depth_cutoff_m: float = 1.5
    depth_noise_m: float = 0.0015
    plane_distance_m: float = 0.01
    plane_iterations: int = 200
    plane_max_points: int = 2000
    up_world: tuple[float, float, float] | None = (0.0, 0.0, 1.0)
    max_plane_tilt_deg: float = 30.0
    min_height_m: float = 0.007
    depth_edge_m: float = 0.008
    depth_edge_per_m2: float = 0.012
    normal_window_px: int = 5
    normal_step_px: int = 2
    crease_step_px: int = 4
    crease_threshold: float = 0.35
    chroma_edge: float = 0.035
    chroma_noise: float = 5.0
    intensity_edge: float = 0.25
    flat_angle_deg: float = 15.0
    erode_px: int = 1
    min_area_fraction: float = 2.5e-4
    max_object_extent_m: float = 0.6
    regrow_radius_px: int = 6
    regrow_colour_tolerance: int = 40
    regrow_depth_m: float = 0.03
    stand_margin_m: float = 0.01
    top_tilt_deg: float = 12.0
    seed: int = 0
    max_rows: int = 0

    def __post_init__(self) -> None:
        if self.max_rows < 0:
            msg = f'ClassicalConfig.max_rows must be >= 0 (0 = full size), got {self.max_rows}'
            raise ConfigError(msg)
        positive = ('depth_cutoff_m', 'plane_distance_m', 'plane_iterations', 'plane_max_points',
                    'normal_window_px', 'normal_step_px', 'crease_step_px', 'max_object_extent_m')
        for name in positive:
            if not getattr(self, name) > 0:
                msg = f'ClassicalConfig.{name} must be > 0, got {getattr(self, name)!r}'
                raise ConfigError(msg)
        if not 0.0 <= self.min_area_fraction < 1.0:
            msg = ('ClassicalConfig.min_area_fraction must be in [0, 1), '
                   f'got {self.min_area_fraction}')
            raise ConfigError(msg)
        if self.erode_px < 0 or self.regrow_radius_px < 0:
            msg = (f'ClassicalConfig.erode_px and regrow_radius_px must be >= 0, got '
                   f'{self.erode_px} and {self.regrow_radius_px}')
            raise ConfigError(msg)
        if self.up_world is not None and len(self.up_world) != 3:
            msg = f'ClassicalConfig.up_world must be 3 numbers or None, got {self.up_world!r}'
            raise ConfigError(msg)


    def scaled_to(self, height: int) -> ClassicalConfig:
        """The parameters for images of ``height`` rows: pixel sizes scale from 480 rows."""
        return _scaled(self, int(height))


@functools.lru_cache(maxsize=16)
def _scaled(config: ClassicalConfig, height: int) -> ClassicalConfig:
    if height == _REFERENCE_ROWS:
        return config
    k = height / _REFERENCE_ROWS

    def px(value: int, least: int) -> int:
        return max(least, round(value * k))

    return dataclasses.replace(
        config, normal_window_px=px(config.normal_window_px, 2),
        normal_step_px=px(config.normal_step_px, 1), crease_step_px=px(config.crease_step_px, 1),
        regrow_radius_px=px(config.regrow_radius_px, 1), erode_px=px(config.erode_px, 0))


@dataclass(frozen=True)
class Plane:
    """A plane n . x + d = 0 in the camera frame, n unit, oriented towards the camera (d > 0).

    Attributes:
        normal: (3,) unit normal.
        offset: d (m), the camera's height above the plane.
        inlier_fraction: Share of the sampled valid points within the RANSAC distance.
    """

    normal: NDArray[np.float64]
    offset: float
    inlier_fraction: float


class ClassicalSegmenter:
    """Geometric + colour instance segmenter for tabletop RGB-D frames (no model weights).

    See the module docstring for the method and its limits.
    """

    name = 'classical'

    def __init__(self, config: ClassicalConfig | None = None) -> None:
        self.config = config if config is not None else ClassicalConfig()

    def segment(self, frame: RGBDFrame) -> LabelImage:
        """(H, W) int32 instance labels of ``frame`` (0 = background)."""
        rows = np.asarray(frame.depth).shape[0]
        step = -(-rows // self.config.max_rows) if self.config.max_rows else 1
        if step <= 1:
            return self._segment(frame)
        small = decimate_frame(frame, step)
        return upsample_labels(self._segment(small), frame, small, step)

    def _segment(self, frame: RGBDFrame) -> LabelImage:
        depth = np.asarray(frame.depth, dtype=np.float32)
        cfg = self.config.scaled_to(depth.shape[0])
        color = np.asarray(frame.color)
        if depth.ndim != 2 or color.shape != (*depth.shape, 3):
            msg = (f'Frame {frame.index}: colour {color.shape} and depth {depth.shape} must be '
                   '(H, W, 3) and (H, W) of the same size')
            raise ConfigError(msg)
        out = np.zeros(depth.shape, dtype=np.int32)
        valid = np.isfinite(depth) & (depth > 0) & (depth <= cfg.depth_cutoff_m)
        z = np.where(valid, depth, np.float32(0.0))
        rays = _Rays.of(frame.intrinsics, depth.shape)
        plane = fit_support_plane(z, valid, frame.intrinsics, frame.t_world_camera, cfg)
        if plane is None:
            return out
        height = rays.height(z, plane)
        above = valid & (height > cfg.min_height_m + 2.5 * cfg.depth_noise_m * z * z)
        near_plane = valid & ~above & (height > -cfg.plane_distance_m)
        box = _bounding_box(above, pad=cfg.regrow_radius_px + cfg.normal_window_px)
        if box is None:
            return out
        crop = _Crop(z[box], valid[box], above[box], near_plane[box], color[box],
                     rays.crop(box), height[box], plane.normal.astype(np.float32))
        min_area = max(1, round(cfg.min_area_fraction * depth.size))
        out[box] = _segment_crop(crop, cfg, min_area)
        return out


def decimate_frame(frame: RGBDFrame, step: int) -> RGBDFrame:
    """The frame sampled at every ``step``-th pixel (block centres), intrinsics to match.

    Pixel (i, j) of the result is pixel (step * i + o, step * j + o) of ``frame`` with
    o = step // 2, so depth is never averaged across an object's edge.
    """
    o = step // 2
    k = frame.intrinsics
    depth = np.ascontiguousarray(np.asarray(frame.depth)[o::step, o::step])
    color = np.ascontiguousarray(np.asarray(frame.color)[o::step, o::step])
    intr = CameraIntrinsics(k.fx / step, k.fy / step, (k.cx - o) / step, (k.cy - o) / step,
                            depth.shape[1], depth.shape[0])
    return dataclasses.replace(frame, color=color, depth=depth, intrinsics=intr)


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
    zs = np.asarray(small.depth, dtype=np.float32).reshape(-1)[corners]
    seen, seen_s = z > 0, zs > 0
    dz = np.where(seen & seen_s, np.abs(z - zs),
                  np.where(seen == seen_s, np.float32(0.0), np.float32(_UPSAMPLE_MISSING_DEPTH_M)))
    rgb = np.asarray(frame.color).reshape(-1, 3)[flat].astype(np.float32)
    dc = np.abs(rgb - np.asarray(small.color).reshape(-1, 3)[corners]).sum(axis=2)
    cost = dz / np.float32(_UPSAMPLE_DEPTH_UNIT_M) + dc / np.float32(_UPSAMPLE_COLOUR_UNIT)
    best = np.argmin(cost, axis=0)  # the first of equal costs, as before
    out.reshape(-1)[flat] = lab.reshape(-1)[corners[best, np.arange(flat.size)]]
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


@dataclass(frozen=True)
class _Rays:
    """Per-column x/z and per-row y/z of the pixel rays: X = ru * Z, Y = rv * Z."""

    ru: NDArray[np.float32]
    rv: NDArray[np.float32]
    fx: float
    fy: float

    @classmethod
    def of(cls, intrinsics: CameraIntrinsics, shape: tuple[int, ...]) -> _Rays:
        h, w = shape[:2]
        ru = ((np.arange(w) - intrinsics.cx) / intrinsics.fx).astype(np.float32)[None, :]
        rv = ((np.arange(h) - intrinsics.cy) / intrinsics.fy).astype(np.float32)[:, None]
        return cls(ru, rv, intrinsics.fx, intrinsics.fy)

    def crop(self, box: tuple[slice, slice]) -> _Rays:
        return _Rays(self.ru[:, box[1]], self.rv[box[0], :], self.fx, self.fy)

    def points(self, z: NDArray[np.float32]) -> NDArray[np.float32]:
        """(3, h, w) camera-frame points of a depth image."""
        return np.stack([self.ru * z, self.rv * z, z])

    def height(self, z: NDArray[np.float32], plane: Plane) -> NDArray[np.float32]:
        n = plane.normal.astype(np.float32)
        return z * (n[0] * self.ru + n[1] * self.rv + n[2]) + np.float32(plane.offset)


@dataclass(frozen=True)
class _Crop:
    z: NDArray[np.float32]
    valid: NDArray[np.bool_]
    above: NDArray[np.bool_]
    near_plane: NDArray[np.bool_]
    color: NDArray[np.uint8]
    rays: _Rays
    height: NDArray[np.float32]
    up: NDArray[np.float32]


def _segment_crop(c: _Crop, cfg: ClassicalConfig, min_area: int) -> LabelImage:
    zs = _smoothed_depth(c.z, c.above, cfg.normal_window_px)
    pts = c.rays.points(zs)
    normals = _normals(zs, c.rays, cfg.normal_step_px)
    cut = _depth_edges(c.z, c.above, cfg)
    cut |= _crease_edges(pts, normals, c.above, cfg.crease_step_px, cfg.crease_threshold)
    cut |= _colour_edges(c.color, normals, c.above, cfg)
    core = c.above & ~cut
    if cfg.erode_px > 0:
        core = ndimage.binary_erosion(core, iterations=cfg.erode_px)
    seeds, _ = ndimage.label(core)
    seeds = _drop_small(seeds.astype(np.int32), min_area)
    seeds = _drop_large(seeds, c.z, c.rays, cfg.max_object_extent_m)
    if cfg.stand_margin_m > 0:
        seeds = _split_standing(seeds, pts, normals, c, cfg, min_area)
    grow = (c.above | c.near_plane | ~c.valid) & (seeds == 0)
    labels = _regrow(seeds, grow, c.z, c.valid, c.color, cfg)
    return _relabel(labels)


def fit_support_plane(depth: NDArray[np.float32], valid: NDArray[np.bool_],
                      intrinsics: CameraIntrinsics, t_world_camera: NDArray[np.float64],
                      config: ClassicalConfig) -> Plane | None:
    """Fit the supporting plane of a tabletop scene with RANSAC.

    Hypotheses come from random point triplets of a sub-sample of the valid pixels; the one
    with most inliers wins, preferring planes within ``config.max_plane_tilt_deg`` of
    ``config.up_world`` (expressed in the camera with ``t_world_camera``); the winner is refined
    by least squares on its inliers.

    Args:
        depth: (H, W) depth (m).
        valid: (H, W) pixels with usable depth.
        intrinsics: Camera intrinsics of the depth image.
        t_world_camera: (4, 4) camera pose in the world.
        config: Segmenter parameters.

    Returns:
        The plane in the camera frame, or None when there are fewer than 3 points.
    """
    rng = np.random.default_rng(config.seed)
    idx = np.flatnonzero(valid)
    if idx.size < 3:
        return None
    if idx.size > config.plane_max_points:
        idx = idx[rng.integers(0, idx.size, size=config.plane_max_points)]
    v, u = np.divmod(idx, depth.shape[1])
    pts = backproject_pixels(u, v, depth.ravel()[idx], intrinsics)
    normals, offsets = _plane_hypotheses(pts, config.plane_iterations, rng)
    level = _level(normals, t_world_camera, config)
    preview = _prefer(_inlier_counts(pts[:_PREVIEW_POINTS], normals, offsets, config), level)
    keep = np.argsort(-preview, kind='stable')[:_PREVIEW_KEEP]
    normals, offsets, level = normals[keep], offsets[keep], level[keep]
    best = int(np.argmax(_prefer(_inlier_counts(pts, normals, offsets, config), level)))
    normal, offset = normals[best], float(offsets[best])
    for _ in range(2):
        inliers = pts[np.abs(pts @ normal + offset) < config.plane_distance_m]
        if inliers.shape[0] < 3:
            break
        normal, offset = _least_squares_plane(inliers, normal)
    fraction = float(np.mean(np.abs(pts @ normal + offset) < config.plane_distance_m))
    return Plane(normal, offset, fraction)


def _inlier_counts(pts: NDArray[np.float64], normals: NDArray[np.float64],
                   offsets: NDArray[np.float64], config: ClassicalConfig) -> NDArray[np.int64]:
    return (np.abs(pts @ normals.T + offsets) < config.plane_distance_m).sum(axis=0)


def _level(normals: NDArray[np.float64], t_world_camera: NDArray[np.float64],
           config: ClassicalConfig) -> NDArray[np.bool_]:
    """Which plane normals (camera frame) lie within the tilt limit of the world's up axis."""
    if config.up_world is None:
        return np.ones(normals.shape[0], dtype=bool)
    up = np.asarray(t_world_camera, dtype=np.float64)[:3, :3].T @ np.asarray(config.up_world)
    up /= max(float(np.linalg.norm(up)), 1e-12)
    return np.abs(normals @ up) >= np.cos(np.deg2rad(config.max_plane_tilt_deg))


def _prefer(counts: NDArray[np.int64], level: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Inlier counts with non-level planes ranked last, if a level plane has any support."""
    if np.any(level & (counts >= 3)):
        return np.where(level, counts, -1)
    return counts


def backproject_pixels(u: NDArray[np.integer], v: NDArray[np.integer],
                       z: NDArray[np.floating], intrinsics: CameraIntrinsics,
                       ) -> NDArray[np.float64]:
    """(N, 3) camera-frame points (m) of pixels (u, v) (px) at depths z (m)."""
    zf = np.asarray(z, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - intrinsics.cx) * zf / intrinsics.fx
    y = (np.asarray(v, dtype=np.float64) - intrinsics.cy) * zf / intrinsics.fy
    return np.stack([x, y, zf], axis=1)


def _plane_hypotheses(pts: NDArray[np.float64], n: int, rng: np.random.Generator,
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    tri = pts[rng.integers(0, pts.shape[0], size=(n, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    good = norm > 1e-12
    if not np.any(good):
        return np.array([[0.0, 0.0, -1.0]]), np.array([float(pts[:, 2].max())])
    normals = normals[good] / norm[good, None]
    offsets = -np.einsum('ij,ij->i', normals, tri[good, 0])
    sign = np.where(offsets < 0, -1.0, 1.0)
    return normals * sign[:, None], offsets * sign


def _least_squares_plane(pts: NDArray[np.float64], hint: NDArray[np.float64],
                         ) -> tuple[NDArray[np.float64], float]:
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
    normal = vt[2] if float(vt[2] @ hint) >= 0 else -vt[2]
    offset = -float(normal @ centre)
    if offset < 0:
        normal, offset = -normal, -offset
    return normal, offset


def _bounding_box(mask: NDArray[np.bool_], pad: int) -> tuple[slice, slice] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)))


def _smoothed_depth(z: NDArray[np.float32], mask: NDArray[np.bool_], window: int,
                    ) -> NDArray[np.float32]:
    """Box-filtered depth over ``mask`` only (normalised convolution), so noise averages out."""
    m = mask.astype(np.float32)
    weight = ndimage.uniform_filter(m, size=window, mode='nearest')
    total = ndimage.uniform_filter(z * m, size=window, mode='nearest')
    return np.where(weight > 0, total / np.maximum(weight, np.float32(1e-6)), z)


def _normals(z: NDArray[np.float32], rays: _Rays, step: int) -> NDArray[np.float32]:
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
    inv = np.float32(1.0) / np.maximum(np.sqrt(a * a + b * b + c * c), np.float32(1e-12))
    return np.stack([a * inv, b * inv, c * inv])


def _pairs(a: NDArray[Any], step: int, axis: int) -> tuple[NDArray[Any], NDArray[Any]]:
    """Views of ``a`` at p and at p + step along image ``axis`` (-2 rows, -1 columns)."""
    if axis == -2:
        return a[..., :-step, :], a[..., step:, :]
    return a[..., :-step], a[..., step:]


def _depth_edges(z: NDArray[np.float32], mask: NDArray[np.bool_], cfg: ClassicalConfig,
                 ) -> NDArray[np.bool_]:
    """Both pixels of neighbouring pairs whose depth jumps.

    The step between p and p + 1 is compared with the mean step of the pairs either side, so a
    steep but smooth surface (a face seen at a grazing angle, where each pixel steps far in
    depth) is not cut, while an occluding contour is.
    """
    cut = np.zeros(z.shape, dtype=bool)
    for axis in (-2, -1):
        zp, zq = _pairs(z, 1, axis)
        mp, mq = _pairs(mask, 1, axis)
        both = mp & mq
        step = np.where(both, zq - zp, np.float32(0.0))
        slope_sum = np.zeros_like(step)
        slope_n = np.zeros_like(step)
        before_s, after_s = _pairs(step, 1, axis)
        before_b, after_b = _pairs(both.astype(np.float32), 1, axis)
        sb, sa = _pairs(slope_sum, 1, axis)
        nb, na = _pairs(slope_n, 1, axis)
        sa += before_s
        na += before_b
        sb += after_s
        nb += after_b
        slope = slope_sum / np.maximum(slope_n, np.float32(1.0))
        zm = np.maximum(zp, zq)
        limit = cfg.depth_edge_m + cfg.depth_edge_per_m2 * zm * zm
        jump = both & (np.abs(step - slope) > limit)
        cp, cq = _pairs(cut, 1, axis)
        cp |= jump
        cq |= jump
    return cut


def _dot(a: NDArray[np.float32], b: NDArray[np.float32]) -> NDArray[np.float32]:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _crease_edges(pts: NDArray[np.float32], normals: NDArray[np.float32],
                  mask: NDArray[np.bool_], step: int, threshold: float) -> NDArray[np.bool_]:
    """Pixels p whose normal converges with that of p + step (a concave seam lies between)."""
    cut = np.zeros(mask.shape, dtype=bool)
    for axis in (-2, -1):
        xp, xq = _pairs(pts, step, axis)
        np_, nq = _pairs(normals, step, axis)
        mp, mq = _pairs(mask, step, axis)
        dx = xq - xp
        length = np.sqrt(_dot(dx, dx))
        concave = _dot(nq - np_, dx) < -threshold * length
        cp, _ = _pairs(cut, step, axis)
        cp |= mp & mq & concave
    return cut


def _colour_edges(color: NDArray[np.uint8], normals: NDArray[np.float32],
                  mask: NDArray[np.bool_], cfg: ClassicalConfig) -> NDArray[np.bool_]:
    """Pixels p where chromaticity, or brightness on a smooth surface, differs between the
    pixels either side of p.

    Chromaticity rgb / (r + g + b) does not change with shading under white light, so only a
    change of albedo moves it; the threshold grows as the pixels darken, where sensor noise
    moves it more. Comparing p - 1 with p + 1 sees the whole jump of an edge blurred over two
    pixels.
    """
    rgb = np.moveaxis(color, -1, 0).astype(np.float32)
    total = rgb[0] + rgb[1] + rgb[2] + np.float32(3.0)
    chroma = rgb / total
    log_i = np.log(total + np.float32(30.0))
    noise = np.float32(cfg.chroma_noise) / total
    cut = np.zeros(mask.shape, dtype=bool)
    cos_same = np.float32(np.cos(np.deg2rad(cfg.flat_angle_deg)))
    for axis in (-2, -1):
        cp_, cq_ = _pairs(chroma, 2, axis)
        np_, nq_ = _pairs(noise, 2, axis)
        lp, lq = _pairs(log_i, 2, axis)
        mp, mq = _pairs(mask, 2, axis)
        diff = np.abs(cp_ - cq_)
        dchroma = np.maximum(np.maximum(diff[0], diff[1]), diff[2])
        edge = dchroma > np.maximum(np_, nq_) + np.float32(cfg.chroma_edge)
        flat = _middle(_flat_across(normals, cfg.crease_step_px, axis, cos_same), axis)
        edge |= flat & (np.abs(lp - lq) > cfg.intensity_edge)
        middle = _middle(cut, axis)
        middle |= mp & mq & edge
    return cut


def _middle(a: NDArray[Any], axis: int) -> NDArray[Any]:
    """View of ``a`` at p + 1 for the pairs (p, p + 2) along image ``axis``."""
    if axis == -2:
        return a[..., 1:-1, :]
    return a[..., 1:-1]


def _flat_across(normals: NDArray[np.float32], step: int, axis: int, cos_limit: np.float32,
                 ) -> NDArray[np.bool_]:
    """Pixels p whose normals at p - step - 1 and p + step + 1 agree within ``cos_limit``.

    Normals are taken from smoothed depth, so right at a crease both neighbours see the same
    blurred normal; comparing normals further out tells a brightness change on one smooth
    surface (an albedo edge) from shading that changes across a crease.
    """
    out = np.zeros(normals.shape[1:], dtype=bool)
    a, b = _pairs(normals, 2 * step + 2, axis)
    agree = _dot(a, b) > cos_limit
    if axis == -2:
        out[step + 1:step + 1 + agree.shape[0]] = agree
    else:
        out[:, step + 1:step + 1 + agree.shape[1]] = agree
    return out


def _split_standing(seeds: LabelImage, pts: NDArray[np.float32], normals: NDArray[np.float32],
                    c: _Crop, cfg: ClassicalConfig, min_area: int) -> LabelImage:
    """Cut off what stands on the top face of another object inside one instance.

    An instance's lowest horizontal face (normals within ``top_tilt_deg`` of the support
    plane's, at one height) is a top face. Its surface higher than that face by more than
    ``stand_margin_m``, most of it (80 %) over the face's outline on the plane (its oriented
    rectangle, 1 cm wider), stands on it: an object of its own, whose seam with the face
    showed no crease or colour edge. A box's own sides lie below its top face, so a single
    object is not cut.
    """
    out = seeds
    flat = _dot(normals, c.up) > np.float32(np.cos(np.deg2rad(cfg.top_tilt_deg)))
    for k, box in enumerate(ndimage.find_objects(seeds), start=1):
        if box is None:
            continue
        mine = seeds[box] == k
        upper = _standing_part(mine, flat[box], c.height[box], pts[:, box[0], box[1]], c.up,
                               cfg, min_area)
        if upper is None:
            continue
        if out is seeds:
            out = seeds.copy()
        parts, n = ndimage.label(upper)
        top = int(out.max())
        for part in range(1, n + 1):
            piece = parts == part
            out[box][piece] = top + part if piece.sum() >= min_area else 0
    return out


def _standing_part(mine: NDArray[np.bool_], flat: NDArray[np.bool_], height: NDArray[np.float32],
                   pts: NDArray[np.float32], up: NDArray[np.float32], cfg: ClassicalConfig,
                   min_area: int) -> NDArray[np.bool_] | None:
    """Pixels of one instance (``mine``) that stand on its lowest top face, or None."""
    face_h = height[mine & flat]
    if face_h.size < min_area or height[mine].max() <= face_h.min() + cfg.stand_margin_m:
        return None  # no face, or nothing above the lowest one: one object
    face_h = np.sort(face_h)
    window = np.searchsorted(face_h, face_h + np.float32(0.01), side='right') - np.arange(
        face_h.size)
    dense = np.flatnonzero(window >= min_area)
    if dense.size == 0:
        return None
    level = float(np.median(face_h[dense[0]:dense[0] + window[dense[0]]]))
    face = mine & flat & (np.abs(height - level) <= 0.005)
    upper = mine & (height > level + cfg.stand_margin_m)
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


def _drop_small(labels: LabelImage, min_area: int) -> LabelImage:
    if labels.max() == 0:
        return labels
    area = np.bincount(labels.ravel())
    keep = area >= min_area
    keep[0] = False
    return np.where(keep[labels], labels, 0).astype(np.int32)


def _drop_large(labels: LabelImage, z: NDArray[np.float32], rays: _Rays, max_extent: float,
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
        p = np.stack([rays.ru[0, cols] * zk, rays.rv[rows, 0] * zk, zk])
        if float(np.linalg.norm(p.max(axis=1) - p.min(axis=1))) > max_extent:
            if out is labels:
                out = labels.copy()
            out[box][labels[box] == k] = 0
    return out


def _regrow(seeds: LabelImage, grow: NDArray[np.bool_], z: NDArray[np.float32],
            valid: NDArray[np.bool_], color: NDArray[np.uint8], cfg: ClassicalConfig,
            ) -> LabelImage:
    """Give ``grow`` pixels the label of the nearest seed pixel they resemble."""
    if seeds.max() == 0:
        return seeds
    dist, (iy, ix) = ndimage.distance_transform_cdt(seeds == 0, metric='chessboard',
                                                    return_indices=True)
    # flat indices throughout: 2-D nonzero and (row, column) gathers cost about 4x as much
    at = np.flatnonzero(grow & (dist <= cfg.regrow_radius_px))
    src = iy.reshape(-1)[at] * seeds.shape[1] + ix.reshape(-1)[at]
    rgb = color.reshape(-1, color.shape[-1])
    diff = np.abs(rgb[at].astype(np.int16) - rgb[src].astype(np.int16)).max(axis=-1)
    ok = diff <= cfg.regrow_colour_tolerance
    zf = z.reshape(-1)
    ok &= ~valid.reshape(-1)[at] | (np.abs(zf[at] - zf[src]) <= cfg.regrow_depth_m)
    out = seeds.copy()
    out.reshape(-1)[at[ok]] = seeds.reshape(-1)[src[ok]]
    return out


def _relabel(labels: LabelImage) -> LabelImage:
    """Renumber the labels present as 1..N in order of their first appearance id."""
    present = np.bincount(labels.ravel()) > 0
    present[0] = False
    lut = np.cumsum(present, dtype=np.int32) * present
    return lut[labels].astype(np.int32)


def _make_classical(**options: object) -> ClassicalSegmenter:
    known = {f.name for f in fields(ClassicalConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        msg = (f'Unknown classical segmenter options {unknown}; known options: '
               f'{", ".join(sorted(known))}')
        raise ConfigError(msg)
    return ClassicalSegmenter(ClassicalConfig(**options))  # type: ignore[arg-type]


register_segmenter('classical', _make_classical)
