"""The ``classical`` RGB-D segmenter: geometry and colour edges, no model weights.

It works on a tabletop scene:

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

import functools
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.segmentation.base import LabelImage, register_segmenter
from rf_annotate_core.segmentation.cues import (
    Rays,
    bounding_box,
    check_config,
    colour_edges,
    crease_edges,
    depth_edges,
    drop_large,
    drop_small,
    regrow,
    relabel,
    scaled_pixels,
    smoothed_depth,
    split_standing,
    surface_normals,
)
from rf_annotate_core.segmentation.plane import fit_support_plane
from rf_annotate_core.segmentation.resolution import decimate_frame, upsample_labels
from rf_annotate_core.types import RGBDFrame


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
        check_config(self)
        if not 0.0 <= self.min_area_fraction < 1.0:
            msg = ('ClassicalConfig.min_area_fraction must be in [0, 1), '
                   f'got {self.min_area_fraction}')
            raise ConfigError(msg)
        if self.erode_px < 0 or self.regrow_radius_px < 0:
            msg = (f'ClassicalConfig.erode_px and regrow_radius_px must be >= 0, got '
                   f'{self.erode_px} and {self.regrow_radius_px}')
            raise ConfigError(msg)

    def scaled_to(self, height: int) -> ClassicalConfig:
        """The parameters for images of ``height`` rows: pixel sizes scale from 480 rows."""
        return _scaled(self, int(height))


@functools.lru_cache(maxsize=16)
def _scaled(config: ClassicalConfig, height: int) -> ClassicalConfig:
    return scaled_pixels(config, height, {'normal_window_px': 2, 'normal_step_px': 1,
                                          'crease_step_px': 1, 'regrow_radius_px': 1,
                                          'erode_px': 0})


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
        rays = Rays.of(frame.intrinsics, depth.shape)
        plane = fit_support_plane(z, valid, frame.intrinsics, frame.t_world_camera, cfg)
        if plane is None:
            return out
        height = rays.height(z, plane)
        above = valid & (height > cfg.min_height_m + 2.5 * cfg.depth_noise_m * z * z)
        near_plane = valid & ~above & (height > -cfg.plane_distance_m)
        box = bounding_box(above, pad=cfg.regrow_radius_px + cfg.normal_window_px)
        if box is None:
            return out
        crop = _Crop(z[box], valid[box], above[box], near_plane[box], color[box],
                     rays.crop(box), height[box], plane.normal.astype(np.float32))
        min_area = max(1, round(cfg.min_area_fraction * depth.size))
        out[box] = _segment_crop(crop, cfg, min_area)
        return out


@dataclass(frozen=True)
class _Crop:
    z: NDArray[np.float32]
    valid: NDArray[np.bool_]
    above: NDArray[np.bool_]
    near_plane: NDArray[np.bool_]
    color: NDArray[np.uint8]
    rays: Rays
    height: NDArray[np.float32]
    up: NDArray[np.float32]


def _segment_crop(c: _Crop, cfg: ClassicalConfig, min_area: int) -> LabelImage:
    zs = smoothed_depth(c.z, c.above, cfg.normal_window_px)
    pts = c.rays.points(zs)
    normals = surface_normals(zs, c.rays, cfg.normal_step_px)
    cut = depth_edges(c.z, c.above, cfg)
    cut |= crease_edges(pts, normals, c.above, cfg.crease_step_px, cfg.crease_threshold)
    cut |= colour_edges(c.color, normals, c.above, cfg)
    core = c.above & ~cut
    if cfg.erode_px > 0:
        core = ndimage.binary_erosion(core, iterations=cfg.erode_px)
    seeds, _ = ndimage.label(core)
    seeds = drop_small(seeds.astype(np.int32), min_area)
    seeds = drop_large(seeds, c.z, c.rays, cfg.max_object_extent_m)
    if cfg.stand_margin_m > 0:
        seeds = split_standing(seeds, pts, normals, c.height, c.up, min_area=min_area,
                               top_tilt_deg=cfg.top_tilt_deg, stand_margin_m=cfg.stand_margin_m)
    grow = (c.above | c.near_plane | ~c.valid) & (seeds == 0)
    labels = regrow(seeds, grow, c.z, c.valid, c.color, cfg)
    return relabel(labels)


def _make_classical(**options: object) -> ClassicalSegmenter:
    known = {f.name for f in fields(ClassicalConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        msg = (f'Unknown classical segmenter options {unknown}; known options: '
               f'{", ".join(sorted(known))}')
        raise ConfigError(msg)
    return ClassicalSegmenter(ClassicalConfig(**options))  # type: ignore[arg-type]


register_segmenter('classical', _make_classical)
