"""The ``surface`` RGB-D segmenter: surface patches joined by geometry; colour cuts only where
a faint seam lies beside it.

Printed packaging has strong colour edges inside one surface, so colour must not cut a
surface that geometry holds together. This segmenter works as locally convex connected
patches do (LCCP, Stein et al. 2014), on a depth image of up to ``max_rows`` rows:

1. speckles of missing depth are filled from agreeing neighbours; the support plane is found
   (RANSAC, :mod:`~rf_annotate_core.segmentation.plane`) and what stands on it is kept;
2. that surface is cut along depth jumps and concave creases, and along colour edges only
   where a faint crease or depth step lies beside them (two objects meeting almost flush);
3. the uncut surface is parted at narrow necks into patches; patches whose seam is
   depth-continuous and not concave (LCCP's convexity test on the bands either side of the
   seam) are one surface, and so are patches that border one hole in the depth on one plane
   and in one colour (a dark or glossy face seen in blobs);
4. surfaces meeting at a concave seam are one object when the smaller is an appendage (it
   does not stand on the support, is much smaller, under ``appendage_max_m`` across, and is
   not a top face: a handle, a cap);
   they stay two otherwise (both stand on the support, one stands on the other's top face,
   or one is held by the other: a can on a box whose top is hidden); in either round a scrap
   that would join two much larger neighbours joins only one of them, and two surfaces that
   only scraps' short contacts would join stay apart; no join makes an object larger than
   ``max_object_extent_m``;
5. an object's concave inside (a bowl's, seen over its rim) joins the object around it, and
   what stands on a top face inside one object is cut off there; an object that is nearly
   all a few large pieces of different flat colours, each of which could stand as an object
   of its own, is parted by colour (two plain boxes standing flush: where geometry cannot
   decide, colour does, as region statistics; print leaves many small pieces and never is);
6. noise (low bumps, flying-pixel strips, specks), things larger than any tabletop object and
   things off the table's outline are dropped; holes are filled (also those an outline
   encloses once closed over narrow gaps) and cut pixels, pixels without depth and the thin
   band above the plane are grown back; what is then still small and low (a drifting patch
   of the support, the bevel of its edge) is dropped; last, a pixel
   without depth that lies between two pixels of one object along its row or its column is
   that object's (a glossy or dark face that the depth camera sees only in blobs), and so is
   one with depth on the line between theirs (print on one face).

``docs/segmentation.md`` has the measurements and what was tried.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Any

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
    crease_levels,
    depth_edge_levels,
    dot,
    drop_large,
    drop_small,
    filled_holes,
    kept_labels,
    regrow,
    relabel,
    row_percentiles,
    scaled_pixels,
    smoothed_depth,
    split_standing,
    surface_normals,
)
from rf_annotate_core.segmentation.plane import Plane, fit_support_plane
from rf_annotate_core.segmentation.resolution import decimate_frame, upsample_labels
from rf_annotate_core.types import FloatArray, RGBDFrame


@dataclass(frozen=True)
class SurfaceConfig:
    """Parameters of the ``surface`` segmenter (lengths in m, pixel sizes at 480 rows).

    Attributes:
        depth_cutoff_m: Depth beyond this is ignored (the paper culls beyond 1.5 m).
        depth_noise_m: Depth noise sigma at 1 m; it grows with z^2.
        speckle_share: A pixel without depth gets the mean depth of its 5x5 neighbours when at
            least this share of them have depth and they agree (0: no filling).
        plane_distance_m: RANSAC inlier distance to the support plane.
        plane_iterations: RANSAC plane hypotheses.
        plane_max_points: Points sampled from the cloud for RANSAC.
        up_world: The world's up axis; level planes are preferred as the support. None: the
            largest plane whatever its tilt.
        max_plane_tilt_deg: Largest tilt of a preferred support plane from ``up_world`` (deg).
        min_height_m: Points less than this (plus 2.5 noise sigmas) above the plane are support.
        depth_edge_m: Depth jump between neighbouring pixels that cuts, at z = 0 ...
        depth_edge_per_m2: ... plus this times z^2 (m per m^2).
        normal_window_px: Box filter size for smoothing depth before normals are taken.
        normal_step_px: Half baseline of the central differences giving the normals.
        crease_step_px: Distance between the two pixels whose normals are compared.
        crease_threshold: Concavity below minus this cuts (about 2 sin(theta / 2) for a
            crease of angle theta).
        weak_crease_threshold: A faint concave seam (concavity below minus this, about 9
            degrees) or depth step (``weak_depth_share`` of a cutting jump) lets a colour edge
            within ``weak_reach_px`` of it cut; 0 lets colour never cut.
        weak_depth_share: See ``weak_crease_threshold``.
        weak_reach_px: See ``weak_crease_threshold`` (px).
        min_patch_fraction: Patches smaller than this fraction of the image are not joined;
            their pixels are grown into a neighbour at the end.
        neck_px: The surface is parted at necks narrower than about twice this (px), where
            two objects touch; their seam then decides whether they are one.
        min_area_fraction: Objects smaller than this fraction of the image are dropped (123
            pixels of 640x480, about 1.4 cm square at 0.8 m: a sliver of a can's edge parted
            from it along its shadow is smaller).
        max_object_extent_m: Objects whose 3-D bounding box diagonal exceeds this are
            background (walls, furniture).
        min_object_height_m: Patches whose median height above the plane is lower are not
            objects (bumps of depth noise, flying pixels at the support's edges).
        scrap_fraction: Objects of at most this share of the image whose valid pixels stay
            (90th percentile) under ``scrap_height_m`` above the plane are dropped at the end
            (the support where its plane fit drifts, the bevel of its edge); 0 keeps them (and
            with them small flat things such as a matchbox lying down).
        scrap_height_m: See ``scrap_fraction``.
        min_object_extent_m: Objects whose 3-D extent (the diagonal between the 10th and 90th
            percentiles of their points) is under this are specks of noise, not objects.
        min_thickness_px: Objects with no pixel this far inside their outline are strips of
            flying pixels, not objects (px at 480 rows).
        touch_height_m: A patch whose lowest points are this close to the plane stands on it.
        touch_min_px: Fewest pixels within ``touch_height_m`` for a patch to stand on the plane.
        touch_share: ... and their least share of the patch's pixels.
        appendage_ratio: Surfaces meeting at a concave seam are one object when the smaller
            does not stand on the support and its extent is at most this share of the
            larger's (a handle, a cap); else two objects.
        appendage_max_m: ... and at most this across (m; 0: no limit): a handle or a cap is
            small, a larger surface so joined is an object seen behind another.
        top_face_share: A surface that is mostly level (this share of its pixels) is a top
            face, never a handle or a cap of its neighbour.
        scrap_share: A patch or surface smaller than this share of two or more of those it
            would join (a few pixels of print cut off at the seam between two objects) joins
            only the one of them it meets along the longest seam (0: it joins them all).
        scrap_bridge_px: ... and two surfaces of their own that only such scraps would join,
            along fewer than this many seam pixels in all, stay apart (0: they are joined).
        hole_angle_deg: Patches bordering one hole in the depth (a dark or glossy face seen
            in blobs) are one surface when their bands along it face the same way within
            this (deg; 0: never joined across holes), ...
        hole_offset_m: ... each band lies within this of the other's plane (m), ...
        hole_colour: ... and their mean colours are within this in every channel (0-255).
        min_stacked_extent_m: A surface standing on another's top face is an object of its own
            only when its 3-D extent reaches this (a cap, a knob, a block's studs do not).
        stack_margin_m: Widening of the lower surface's footprint for ``stack_share``.
        stack_share: Least share of a standing surface's points over the lower surface's
            footprint for it to be an object stacked there (not overhanging, as a drill's
            body over its battery).
        level_tilt_deg: A face whose normals are within this of the plane's is level (a top
            face another object can stand on) (deg).
        seam_step_m: Depth step between two pixels across a seam beyond which the pair is a
            jump (one surface in front of another), at z = 0 ...
        seam_step_per_m2: ... plus this times z^2 (m per m^2).
        inside_share: An object that meets mostly (this share) one other object within
            ``inside_reach_px`` of its outline may be its inside ...
        inside_concavity: ... when its surface is concave by more than this (the mean cosine
            between its normals and the direction away from its middle is below minus this).
        inside_reach_px: See ``inside_share`` (px at 480 rows).
        inside_rise_m: ... and when its highest points are at most this above that object's
            (the far rim, seen over the near one, belongs to the inside; a can in a bowl rises
            further), and that object's highest points are at most ``inside_host_rise_m``
            above its own (a bowl's rim tops both its inside and its outside; the inside of
            a bowl beside a taller can is not the can's). A concave surface of
            ``inside_min_extent_m`` or more below another's top by more than this is no
            appendage of it either.
        inside_host_rise_m: See ``inside_rise_m`` (m).
        inside_min_extent_m: See ``inside_rise_m``: the 3-D extent (the diagonal between the
            10th and 90th percentiles of its points) from which a concave surface is an inside
            and no scrap of one (m): low scraps of a mug's inside still join as appendages.
        uniform_cover: An object is parted by colour (two plain objects standing flush)
            when its large pieces between colour edges cover this share of it (0 turns
            parting off) ...
        uniform_piece_share: ... a piece being large from this share of the object on ...
        uniform_spread: ... each of one colour: its chromaticity's spread (standard
            deviation of r, g and b over r + g + b) within this plus the sensor noise allowed
            at its brightness ...
        uniform_gap: ... and pieces whose mean chromaticities differ by more than this (plus
            that noise) being of two colours.
        uniform_stack_height_m: A colour group over another's footprint must rise this much
            (10th to 90th percentile of its height) to be an object standing on it (a box,
            not a lid or a cap).
        seam_min_px: Fewest depth-continuous pixel pairs for a seam to join two patches.
        seam_angle_deg: Surfaces either side of a seam whose normals differ by less than this
            are one smooth surface whatever the sign of the angle (depth noise) (deg).
        seam_share: Least share of depth-continuous pairs among a seam's pairs for it to join
            (an object seen in front of another meets it mostly across a depth jump).
        table_margin_m: How far outside the table's outline (the support plane's inliers)
            an object may reach before it counts as beyond the table.
        regrow_radius_px: Cut, invalid and near-plane pixels this close to an object may join it.
        regrow_colour_tolerance: Largest per-channel colour difference (0..255) of a grown pixel.
        regrow_depth_m: Largest depth difference of a grown pixel (with depth).
        hole_close_px: An object also gets the holes that its outline encloses once closed
            over gaps up to about twice this wide (px at 480 rows; a bowl's floor seen past a
            broken rim), not the pixels of the gaps themselves; 0 fills only the holes of
            the outline as it is.
        hole_span_px: An unlabelled pixel without depth whose nearest labelled pixels before
            and after it along its column, or else along its row, belong to one object and
            lie at most this far (px at 480 rows) is that object's: the holes a glossy or
            dark face leaves in the depth, which growing from the edges does not reach; 0
            turns it off.
        print_span_px: The same for an unlabelled pixel with depth above the support, up to
            this far (px at 480 rows), when the depth of both labelled pixels is known and its
            own lies within ``print_depth_m`` of the line between theirs: print (letters, thin
            bands) on one face whose colour growing from the edges did not take and that the
            outline does not enclose; the table seen between two parts of one object lies
            behind that line; 0 turns it off.
        print_depth_m: See ``print_span_px`` (m).
        seed: Seed of the RANSAC sampling (deterministic per frame).
        max_rows: Frames with more rows are segmented at an integer fraction of their
            resolution (k = ceil(rows / max_rows)) and the labels scaled back up along the
            full-resolution edges; 0 segments at full resolution.
        decimate_fill_m: There, a sample (a block's centre pixel) without depth takes the
            depth of another pixel of its block where two or more of them have depth and
            agree within this (m; 0, the default: centre pixels only). 0.01 keeps more of a
            dark face's depth, but also fills the dropouts that part touching objects
            (``docs/segmentation.md``).
    """

    depth_cutoff_m: float = 1.5
    depth_noise_m: float = 0.0015
    speckle_share: float = 0.3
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
    weak_crease_threshold: float = 0.15
    weak_depth_share: float = 0.4
    weak_reach_px: int = 2
    min_patch_fraction: float = 4e-5
    neck_px: int = 4
    min_area_fraction: float = 4e-4
    max_object_extent_m: float = 0.6
    min_object_extent_m: float = 0.04
    min_thickness_px: float = 2.0
    touch_height_m: float = 0.015
    touch_min_px: int = 4
    touch_share: float = 0.005
    appendage_ratio: float = 0.6
    appendage_max_m: float = 0.08
    top_face_share: float = 0.6
    scrap_share: float = 0.05
    scrap_bridge_px: int = 10
    hole_angle_deg: float = 10.0
    hole_offset_m: float = 0.01
    hole_colour: float = 40.0
    min_stacked_extent_m: float = 0.05
    stack_margin_m: float = 0.01
    stack_share: float = 0.7
    min_object_height_m: float = 0.01
    scrap_fraction: float = 0.005
    scrap_height_m: float = 0.04
    level_tilt_deg: float = 20.0
    seam_min_px: int = 3
    inside_share: float = 0.6
    inside_concavity: float = 0.1
    inside_reach_px: int = 12
    inside_rise_m: float = 0.02
    inside_host_rise_m: float = 0.03
    inside_min_extent_m: float = 0.025
    uniform_cover: float = 0.95
    uniform_piece_share: float = 0.04
    uniform_spread: float = 0.02
    uniform_gap: float = 0.05
    uniform_stack_height_m: float = 0.02
    seam_step_m: float = 0.008
    seam_step_per_m2: float = 0.012
    seam_share: float = 0.6
    seam_angle_deg: float = 15.0
    table_margin_m: float = 0.03
    regrow_radius_px: int = 6
    regrow_colour_tolerance: int = 40
    regrow_depth_m: float = 0.03
    hole_close_px: int = 8
    hole_span_px: int = 32
    print_span_px: int = 12
    print_depth_m: float = 0.01
    seed: int = 0
    max_rows: int = 240
    decimate_fill_m: float = 0.0
    # colour edges (they cut only beside a faint seam, see weak_crease_threshold)
    chroma_edge: float = 0.035
    chroma_noise: float = 5.0
    intensity_edge: float = 0.25
    flat_angle_deg: float = 15.0

    def __post_init__(self) -> None:
        check_config(self)
        for name in ('decimate_fill_m', 'appendage_max_m', 'scrap_share', 'scrap_bridge_px',
                     'hole_angle_deg', 'hole_offset_m', 'hole_colour', 'hole_span_px',
                     'hole_close_px', 'print_span_px', 'print_depth_m', 'inside_host_rise_m',
                     'inside_min_extent_m'):
            if getattr(self, name) < 0:
                msg = f'SurfaceConfig.{name} must be >= 0, got {getattr(self, name)}'
                raise ConfigError(msg)
        if not (0.0 <= self.uniform_cover <= 1.0 and 0.0 < self.uniform_piece_share <= 1.0
                and min(self.uniform_spread, self.uniform_gap,
                        self.uniform_stack_height_m) >= 0.0):
            msg = ('SurfaceConfig: uniform_cover must be in [0, 1], uniform_piece_share in '
                   '(0, 1] and uniform_spread, uniform_gap and uniform_stack_height_m >= 0, got '
                   f'{self.uniform_cover}, {self.uniform_piece_share}, {self.uniform_spread}, '
                   f'{self.uniform_gap}, {self.uniform_stack_height_m}')
            raise ConfigError(msg)

    def scaled_to(self, height: int) -> SurfaceConfig:
        """The parameters for images of ``height`` rows: pixel sizes scale from 480 rows."""
        return _scaled(self, int(height))


@functools.lru_cache(maxsize=16)
def _scaled(config: SurfaceConfig, height: int) -> SurfaceConfig:
    return scaled_pixels(config, height, {'normal_window_px': 2, 'normal_step_px': 1,
                                          'crease_step_px': 1, 'regrow_radius_px': 1,
                                          'neck_px': 1, 'inside_reach_px': 1,
                                          'hole_span_px': 0, 'hole_close_px': 0,
                                          'print_span_px': 0},
                         proportional=('min_thickness_px',))


class SurfaceSegmenter:
    """Surface patches joined by geometry (see the module docstring)."""

    name = 'surface'

    def __init__(self, config: SurfaceConfig | None = None) -> None:
        self.config = config if config is not None else SurfaceConfig()

    def segment(self, frame: RGBDFrame) -> LabelImage:
        """(H, W) int32 instance labels of ``frame`` (0 = background)."""
        rows = np.asarray(frame.depth).shape[0]
        step = -(-rows // self.config.max_rows) if self.config.max_rows else 1
        if step <= 1:
            return self._segment(frame)
        small = decimate_frame(frame, step, self.config.decimate_fill_m)
        return upsample_labels(self._segment(small), frame, small, step)

    def _segment(self, frame: RGBDFrame) -> LabelImage:
        depth = np.asarray(frame.depth, dtype=np.float32)
        out = np.zeros(depth.shape, dtype=np.int32)
        prepared = _prepare(frame, self.config.scaled_to(depth.shape[0]))
        if prepared is None:
            return out
        scene, box, cfg = prepared
        out[box] = _segment_scene(scene, cfg, *_min_sizes(cfg, depth.size))
        return out


def _min_sizes(cfg: SurfaceConfig, pixels: int) -> tuple[int, int, int]:
    """Fewest pixels of a patch and of an object, and most of a scrap (see
    :func:`_drop_scraps`), in an image of ``pixels`` pixels."""
    return (max(1, round(cfg.min_patch_fraction * pixels)),
            max(1, round(cfg.min_area_fraction * pixels)), round(cfg.scrap_fraction * pixels))


def _prepare(frame: RGBDFrame, cfg: SurfaceConfig,
             ) -> tuple[_Scene, tuple[slice, slice], SurfaceConfig] | None:
    """The support plane and the surface standing on it, cropped to where that surface is;
    None when there is no plane or nothing on it."""
    depth = np.asarray(frame.depth, dtype=np.float32)
    color = np.asarray(frame.color)
    if depth.ndim != 2 or color.shape != (*depth.shape, 3):
        msg = (f'Frame {frame.index}: colour {color.shape} and depth {depth.shape} must be '
               '(H, W, 3) and (H, W) of the same size')
        raise ConfigError(msg)
    valid = np.isfinite(depth) & (depth > 0) & (depth <= cfg.depth_cutoff_m)
    z, valid = _fill_speckle(np.where(valid, depth, np.float32(0.0)), valid, cfg)
    rays = Rays.of(frame.intrinsics, depth.shape)
    plane = fit_support_plane(z, valid, frame.intrinsics, frame.t_world_camera, cfg)
    if plane is None:
        return None
    height = rays.height(z, plane)
    above = valid & (height > cfg.min_height_m + 2.5 * cfg.depth_noise_m * z * z)
    near_plane = valid & ~above & (height > -cfg.plane_distance_m)
    box = bounding_box(above, pad=cfg.regrow_radius_px + cfg.normal_window_px)
    if box is None:
        return None
    border = np.zeros(depth.shape, dtype=bool)  # the image's bottom and sides, not its top
    border[-1, :] = border[:, 0] = border[:, -1] = True
    scene = _Scene(z[box], valid[box], above[box], near_plane[box], color[box], rays.crop(box),
                   height[box], plane, border[box])
    return scene, box, cfg


def _fill_speckle(z: NDArray[np.float32], valid: NDArray[np.bool_], cfg: SurfaceConfig,
                  ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Depth for pixels missing in speckles: the mean of the valid pixels of a 5x5 window
    where at least ``speckle_share`` of them are valid and they agree within a depth-jump
    limit (a dark or shadowed face seen through dropout stays one surface; holes larger than
    the window and depth edges stay as they are)."""
    if cfg.speckle_share <= 0:
        return z, valid
    size = 5
    m = valid.astype(np.float32)
    weight = ndimage.uniform_filter(m, size=size, mode='constant')
    at = np.flatnonzero(~valid & (weight >= cfg.speckle_share))
    if at.size == 0:
        return z, valid
    # the valid depths' range over each candidate's window, pixels beyond the image at depth
    # 0 (a window over the edge never agrees); a gather of the candidates' windows, not
    # filters over the whole image
    h = size // 2
    padded = np.pad(z, h)
    ok = np.pad(valid, h, constant_values=True)
    rows, cols = np.divmod(at, z.shape[1])
    win = (rows * padded.shape[1] + cols)[:, None] + (
        np.arange(size)[:, None] * padded.shape[1] + np.arange(size)).reshape(1, -1)
    zw = padded.reshape(-1)[win]
    okw = ok.reshape(-1)[win]
    hi = np.where(okw, zw, np.float32(0.0)).max(axis=1)
    lo = np.where(okw, zw, np.float32(np.inf)).min(axis=1)
    limit = cfg.depth_edge_m + cfg.depth_edge_per_m2 * hi * hi
    at = at[hi - lo <= limit]
    mean = ndimage.uniform_filter(z, size=size, mode='constant') / np.maximum(weight, 1e-6)
    out = z.copy()
    out.reshape(-1)[at] = mean.reshape(-1)[at]
    filled = valid.copy()
    filled.reshape(-1)[at] = True
    return out.astype(np.float32, copy=False), filled


@dataclass(frozen=True)
class _Scene:
    z: NDArray[np.float32]
    valid: NDArray[np.bool_]
    above: NDArray[np.bool_]
    near_plane: NDArray[np.bool_]
    color: NDArray[np.uint8]
    rays: Rays
    height: NDArray[np.float32]
    plane: Plane
    border: NDArray[np.bool_]

    def crop(self, box: tuple[slice, slice]) -> _Scene:
        """The part of the scene inside ``box`` (views, no copies)."""
        return _Scene(self.z[box], self.valid[box], self.above[box], self.near_plane[box],
                      self.color[box], self.rays.crop(box), self.height[box], self.plane,
                      self.border[box])


def _segment_scene(s: _Scene, cfg: SurfaceConfig, min_patch: int, min_area: int,
                   max_scrap: int = 0, trace: dict[str, Any] | None = None) -> LabelImage:
    """Objects of a prepared scene (module docs); ``trace`` collects the stages."""
    zs = smoothed_depth(s.z, s.above, cfg.normal_window_px)
    pts = s.rays.points(zs)
    normals = surface_normals(zs, s.rays, cfg.normal_step_px)
    weak = cfg.weak_crease_threshold > 0
    # the faint seams' cues (:func:`_colour_seams`) come from the same passes
    crease, *weak_crease = crease_levels(
        pts, normals, s.above, cfg.crease_step_px,
        [cfg.crease_threshold] + ([cfg.weak_crease_threshold] if weak else []))
    jumps, *weak_jumps = depth_edge_levels(
        s.z, s.above, [(cfg.depth_edge_m, cfg.depth_edge_per_m2)]
        + ([(cfg.depth_edge_m * cfg.weak_depth_share,
             cfg.depth_edge_per_m2 * cfg.weak_depth_share)] if weak else []))
    cut = jumps | crease
    colour = None
    if weak or cfg.uniform_cover > 0:
        colour = colour_edges(s.color, normals, s.above, cfg)
    if weak and colour is not None:
        crease |= _colour_seams(weak_crease[0] | weak_jumps[0], cfg, colour)
        cut |= crease
    patches = _drop_low(_patches(s.above & ~cut, min_patch, cfg.neck_px), s, cfg)
    objects = _join_patches(patches, s, pts, normals, cfg, trace)
    objects = split_standing(objects, pts, normals, s.height, s.plane.normal.astype(np.float32),
                             min_area=min_area, top_tilt_deg=cfg.level_tilt_deg,
                             stand_margin_m=cfg.stack_margin_m,
                             min_extent_m=cfg.min_stacked_extent_m)
    for _ in range(3):  # an inside in pieces joins itself first, then its host
        joined = _join_insides(objects, s, pts, normals, cfg)
        if int(joined.max()) == int(objects.max()):
            break
        objects = joined
    if cfg.uniform_cover > 0 and colour is not None:
        objects = _part_uniform(objects, s, pts, normals, colour, cfg, min_area)
    objects = drop_small(objects, min_area)
    objects = drop_large(objects, s.z, s.rays, cfg.max_object_extent_m)
    objects = _drop_tiny(objects, s, cfg.min_object_extent_m)
    objects = _drop_thin(objects, cfg.min_thickness_px)
    objects = _drop_off_table(objects, s, cfg)
    objects = _fill_holes(objects, cfg.hole_close_px)
    grow = (s.above | s.near_plane | ~s.valid) & (objects == 0)
    out = relabel(_drop_scraps(regrow(objects, grow, s.z, s.valid, s.color, cfg), s, cfg,
                               max_scrap))
    if cfg.hole_span_px > 0:
        out = _fill_between(out, ~s.valid, cfg.hole_span_px)
    if cfg.print_span_px > 0:  # on one face: depth on the line between the two ends
        out = _fill_between(out, s.valid & s.above, cfg.print_span_px,
                            (s.z, cfg.print_depth_m))
    if trace is not None:
        trace.update(scene=s, pts=pts, normals=normals, cut=cut, patches=patches,
                     kept=objects, objects=out)
    return out


def _part_uniform(objects: LabelImage, s: _Scene, pts: NDArray[np.float32],
                  normals: NDArray[np.float32], colour: NDArray[np.bool_], cfg: SurfaceConfig,
                  min_area: int) -> LabelImage:
    """Part objects made of a few large pieces of different flat colours, each of which
    could stand as an object of its own (two plain boxes standing flush, one on another).

    Colour decides only where the pieces say that it may: an object is parted when its
    colour edges (``colour``) leave a few large pieces (``uniform_piece_share`` of it or
    more) that cover nearly all of it (``uniform_cover``), each of one colour (chromaticity
    spread within ``uniform_spread`` plus the sensor's noise at its brightness); printed
    packaging, whose lettering, logos and gradients leave many small pieces and mixed
    colours, never is. Pieces of one colour stay together; each colour group must stand on
    its own (``_stands_alone``: a lid or a cap does not) and not be concave (the inside of a
    bowl or a mug of another colour stays with it).
    """
    out = objects.copy()
    next_label = int(objects.max()) + 1
    for k, box in enumerate(ndimage.find_objects(objects), start=1):
        if box is None:
            continue
        mine = objects[box] == k
        if np.count_nonzero(mine) < 2 * min_area:
            continue
        part = s.crop(box)
        groups = _colour_groups(mine, colour[box], part.color, cfg, min_area)
        if groups is None:
            continue
        near, n = groups
        crop = (slice(None), *box)
        if not _stands_alone(near * mine, n, part, normals[crop], cfg) or any(
                _bulge(mine & (near == g), pts[crop], normals[crop], part.valid)
                < -cfg.inside_concavity for g in range(1, n + 1)):
            continue
        region = out[box]
        for g in range(2, n + 1):
            region[mine & (near == g)] = next_label
            next_label += 1
    return out


def _colour_groups(mine: NDArray[np.bool_], edges: NDArray[np.bool_],
                   color: NDArray[np.uint8], cfg: SurfaceConfig,
                   min_area: int) -> tuple[LabelImage, int] | None:
    """The colour groups of one object (``_part_uniform``): every pixel of the crop labelled
    with the group (1..n) of its nearest large piece, and n >= 2; None when the object is
    not a few large uniform pieces of two or more colours."""
    area = int(np.count_nonzero(mine))
    pieces, n = ndimage.label(mine & ~edges)
    if n < 2:
        return None
    flat = pieces.reshape(-1)
    sizes = np.bincount(flat, minlength=n + 1)
    sizes[0] = 0
    big = np.flatnonzero(sizes >= max(min_area, cfg.uniform_piece_share * area))
    if big.size < 2 or sizes[big].sum() < cfg.uniform_cover * area:
        return None
    count = sizes[big].astype(np.float64)
    rgb = color.reshape(-1, 3).astype(np.float64)
    total = rgb.sum(axis=1) + 3.0
    c = rgb / total[:, None]
    mean = np.stack([np.bincount(flat, weights=c[:, i], minlength=n + 1)[big] / count
                     for i in range(3)], axis=1)
    square = np.stack([np.bincount(flat, weights=c[:, i] ** 2, minlength=n + 1)[big] / count
                       for i in range(3)], axis=1)
    spread = np.sqrt(np.maximum(square - mean * mean, 0.0)).max(axis=1)
    brightness = np.bincount(flat, weights=total, minlength=n + 1)[big] / count
    noise = cfg.chroma_noise / brightness
    if np.any(spread > cfg.uniform_spread + noise):
        return None
    group = list(range(big.size))  # pieces of one colour (within the gap) form one group
    for i in range(big.size):
        for j in range(i + 1, big.size):
            if np.max(np.abs(mean[i] - mean[j])) <= cfg.uniform_gap + max(noise[i], noise[j]):
                gi, gj = group[i], group[j]
                group = [gi if g == gj else g for g in group]
    names = sorted(set(group))
    if len(names) < 2:
        return None
    lut = np.zeros(n + 1, dtype=np.int32)
    lut[big] = [names.index(g) + 1 for g in group]
    seeds = lut.take(pieces)
    rows, cols = ndimage.distance_transform_edt(seeds == 0, return_distances=False,
                                                return_indices=True)
    return seeds.reshape(-1).take(rows * seeds.shape[1] + cols), len(names)


def _level(normals: NDArray[np.float32], s: _Scene, cfg: SurfaceConfig) -> NDArray[np.bool_]:
    """Pixels on a level face: normals within ``level_tilt_deg`` of the plane's."""
    return dot(normals, s.plane.normal.astype(np.float32)) > np.float32(
        np.cos(np.deg2rad(cfg.level_tilt_deg)))


def _stands_alone(groups: LabelImage, n: int, s: _Scene, normals: NDArray[np.float32],
                  cfg: SurfaceConfig) -> bool:
    """Whether each of the ``n`` groups (labels 1..n of ``groups``, over the scene ``s``, a
    crop) could be an object of its own. Where one lies over another's footprint, one of the
    two stands on the other: above its top, ``uniform_stack_height_m`` tall or more (a box
    on a box, not a can's lid or a bottle's cap), and the lower one is over the upper's
    footprint too if it is the one asked about. Each group stands on the support, on top of
    another, or is ``min_stacked_extent_m`` across or more (a box whose foot is hidden
    behind another, one standing on something outside the object)."""
    level = _level(normals, s, cfg)
    trial = groups.astype(np.int32, copy=False)
    touches = _touches_support(trial, s, n, cfg)
    shapes = _Shapes(trial, s, level)
    height, valid = s.height, s.valid
    low, high = np.zeros(n + 1), np.zeros(n + 1)
    for g in range(1, n + 1):
        hg = height[(groups == g) & valid]
        if hg.size < cfg.seam_min_px:
            return False
        low[g], high[g] = row_percentiles(hg.reshape(1, -1), (10.0, 90.0))[:, 0]
    overs = {g: [o for o in range(1, n + 1) if o != g
                 and shapes.share_over(g, o, cfg.stack_margin_m) >= cfg.stack_share]
             for g in range(1, n + 1)}
    margin = cfg.stack_margin_m
    for g, over in overs.items():
        tall = high[g] - low[g] >= cfg.uniform_stack_height_m
        on_top = False
        for o in over:  # sharing a footprint, one must stand on the other
            if tall and low[g] >= high[o] - margin:
                on_top = True
            elif not (g in overs[o] and low[o] >= high[g] - margin):
                return False
        if not (touches[g] or on_top or shapes.points(g)[1] >= cfg.min_stacked_extent_m):
            return False
    return True


def _drop_scraps(labels: LabelImage, s: _Scene, cfg: SurfaceConfig,
                 max_pixels: int) -> LabelImage:
    """Remove small objects that stay low over the support: at most ``max_pixels`` pixels
    (``scrap_fraction`` of the image) with 90 % of their valid pixels less than
    ``scrap_height_m`` above the plane (a bump of the support where the plane fit drifts, a
    bevel at the table's edge)."""
    n = int(labels.max())
    if n == 0 or max_pixels <= 0:
        return labels
    area = np.bincount(labels.ravel(), minlength=n + 1)
    small = area <= max_pixels
    small[0] = False
    if not small.any():
        return labels
    p90 = np.full(n + 1, np.nan)
    q = _label_quantile(np.where(s.valid, labels, 0), s.height, 0.9)
    p90[:q.size] = q
    drop = small & (p90 < cfg.scrap_height_m)  # NaN (no valid pixel): kept
    drop[0] = False
    return kept_labels(labels, ~drop)


def _extents(labels: LabelImage, s: _Scene, trim: float = 10.0,
             max_samples: int = 2000) -> NDArray[np.float64]:
    """(N + 1,) 3-D extent of each label: the diagonal between the ``trim`` and
    100 - ``trim`` percentiles of its points along x, y, z (m; flying pixels do not count),
    from up to ``max_samples`` of its pixels; 0 for label 0 and absent labels."""
    out = np.zeros(int(labels.max()) + 1)
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        inside = np.flatnonzero((labels[box] == k) & s.valid[box])
        if inside.size == 0:
            continue
        inside = inside[::max(1, inside.size // max_samples)]
        rows, cols = np.divmod(inside, box[1].stop - box[1].start)
        rows += box[0].start
        cols += box[1].start
        zk = s.z[rows, cols]
        p = s.rays.points_at(rows, cols, zk)
        lo, hi = row_percentiles(p, (trim, 100.0 - trim))
        out[k] = float(np.linalg.norm(hi - lo))
    return out


def _drop_tiny(labels: LabelImage, s: _Scene, min_extent: float) -> LabelImage:
    """Remove labels whose 3-D extent is under ``min_extent`` (m): specks of depth noise and
    flying pixels, not objects."""
    if labels.max() == 0:
        return labels
    keep = _extents(labels, s) >= min_extent
    keep[0] = False
    return kept_labels(labels, keep)


def _drop_thin(labels: LabelImage, min_thickness_px: float) -> LabelImage:
    """Remove labels with no pixel farther than ``min_thickness_px`` from their outline:
    strips of flying pixels along an object's edge, not objects."""
    if labels.max() == 0 or min_thickness_px <= 0:
        return labels
    # the outline: both pixels of every pair of 4-neighbours with different labels (label 0
    # included), so labels touching each other each end at their common outline; the
    # background pixel nearest a labelled pixel neighbours a labelled pixel, so it lies on
    # the outline and the distance to the outline is also the distance to the background
    edge = np.zeros(labels.shape, dtype=bool)
    edge[:-1] |= labels[:-1] != labels[1:]
    edge[1:] |= labels[:-1] != labels[1:]
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    edge[:, 1:] |= labels[:, :-1] != labels[:, 1:]
    # a pixel lies ``min_thickness_px`` or farther from the outline when no outline pixel is
    # nearer: the inner pixels eroded by the disc of the offsets nearer than that (pixels
    # beyond the image are not outline), the Euclidean distance transform's test without
    # computing every distance
    r = int(np.ceil(min_thickness_px)) - 1
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
    disc = oy * oy + ox * ox < min_thickness_px * min_thickness_px
    inner = ~edge
    if disc.sum() > 1:
        inner = ndimage.binary_erosion(inner, structure=disc, border_value=1)
    keep = np.bincount(labels[inner], minlength=int(labels.max()) + 1) > 0
    keep[0] = False
    return kept_labels(labels, keep)


def _fill_holes(labels: LabelImage, close_px: int = 0) -> LabelImage:
    """Give each object the unlabelled pixels it encloses (a bowl's bottom, print the depth
    camera could not see), but not another object inside it; with ``close_px``, also those
    it encloses once its outline is closed (``close_px`` steps of dilation, then of erosion)
    over gaps up to about twice that wide where the outline beside them is thicker (a bowl's
    floor seen past a broken rim). The pixels the closing itself adds (the gap, notches in the
    outline, where the table shows) are not given."""
    out = labels.copy()
    r = close_px
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        box = _grown(box, r)
        mine = labels[box] == k
        holes = filled_holes(mine)
        if r > 0:  # padded, so that the image's edge does not erode the closing
            closed = ndimage.binary_closing(np.pad(mine, r), iterations=r)[r:-r, r:-r]
            holes |= filled_holes(closed) & ~closed  # not the notches
        out[box][holes & ~mine & (labels[box] == 0)] = k
    return out


def _grown(box: tuple[slice, slice], r: int) -> tuple[slice, slice]:
    """A box from :func:`scipy.ndimage.find_objects` grown by ``r`` pixels on every side
    (slicing stops at the image's far edges by itself)."""
    return (slice(max(box[0].start - r, 0), box[0].stop + r),
            slice(max(box[1].start - r, 0), box[1].stop + r))


def _fill_between(labels: LabelImage, holes: NDArray[np.bool_], span: int,
                  on_line: tuple[NDArray[np.float32], float] | None = None) -> LabelImage:
    """Give each unlabelled ``holes`` pixel the object it lies between: the nearest labelled
    pixels before and after it along its column, or else along its row, carry one label
    and are each at most ``span`` pixels away. A hole beside an object (its depth shadow, the
    room beyond it) or between two objects stays unlabelled. With ``on_line`` = (depth,
    tolerance), the two pixels must have depth and the pixel's own must lie within the
    tolerance of the straight line between theirs (one face between them)."""
    box = bounding_box(labels > 0, pad=0)
    if box is None:
        return labels
    todo = np.ascontiguousarray(holes[box] & (labels[box] == 0))
    if not todo.any():
        return labels
    lab = np.ascontiguousarray(labels[box])
    z, tolerance = (None, 0.0) if on_line is None else (
        np.ascontiguousarray(on_line[0][box]), on_line[1])
    filled = lab.copy()
    for axis in (0, 1):  # along the columns first, then along the rows
        along = np.ascontiguousarray(lab.T) if axis == 0 else lab
        at = np.flatnonzero(todo.T if axis == 0 else todo)
        if at.size == 0:
            break
        line = None if z is None else (np.ascontiguousarray(z.T) if axis == 0 else z,
                                       tolerance)
        got = _between_along(along, at, span, line)
        at, got = at[got > 0], got[got > 0]
        if axis == 0:  # flat indices of the transposed image back to the image's
            at = (at % lab.shape[0]) * lab.shape[1] + at // lab.shape[0]
        filled.reshape(-1)[at] = got
        todo.reshape(-1)[at] = False
    out = labels.copy()
    out[box] = filled
    return out


def _between_along(lab: LabelImage, at: NDArray[np.intp], span: int,
                   on_line: tuple[NDArray[np.float32], float] | None = None) -> LabelImage:
    """(len(at),) for the unlabelled pixels at flat indices ``at`` of ``lab`` (C order): the
    label of the nearest labelled pixels before and after each along its row where both
    carry it and lie at most ``span`` away (with ``on_line`` = (depth, tolerance), where also
    both have depth and the pixel's lies within the tolerance of the line between theirs),
    else 0."""
    n = lab.shape[1]
    idx = np.arange(n, dtype=np.int32)
    has = lab > 0
    before = np.maximum.accumulate(np.where(has, idx, np.int32(-1)), axis=1).reshape(-1)[at]
    after = np.minimum.accumulate(np.where(has, idx, np.int32(n))[:, ::-1],
                                  axis=1)[:, ::-1].reshape(-1)[at]
    col = at % n
    ok = (before >= 0) & (after < n) & (col - before <= span) & (after - col <= span)
    flat = lab.reshape(-1)
    start = at - col
    first, last = start + np.maximum(before, 0), start + np.minimum(after, n - 1)
    lb = flat[first]
    ok &= lb == flat[last]
    if on_line is not None:
        z, tolerance = on_line[0].reshape(-1), on_line[1]
        z0, z1 = z[first], z[last]
        t = (col - before) / np.maximum(after - before, 1)
        ok &= (z0 > 0) & (z1 > 0) & (np.abs(z[at] - (z0 + (z1 - z0) * t)) <= tolerance)
    return np.where(ok, lb, 0)


def _patches(core: NDArray[np.bool_], min_patch: int, neck_px: int) -> LabelImage:
    """Over-segment the uncut surface into patches that do not leak through narrow contacts.

    Connected regions of ``core`` join two objects wherever they touch. Eroding ``core`` by
    ``neck_px`` parts it at necks narrower than about twice that; each part seeds a patch,
    and every pixel of ``core`` joins the nearest seed of its own connected region (a region
    too thin to hold a seed is a patch of its own). Long objects may come out in chunks,
    which their smooth seams join again.
    """
    pieces, n_pieces = ndimage.label(core)
    if n_pieces == 0 or neck_px <= 0:
        return relabel(drop_small(pieces.astype(np.int32), min_patch))
    seeds, n_seeds = ndimage.label(ndimage.binary_erosion(core, iterations=neck_px))
    _, (iy, ix) = ndimage.distance_transform_edt(seeds == 0, return_indices=True)
    at = iy * core.shape[1] + ix  # flat gathers: (row, column) ones cost about 4x as much
    nearest = seeds.reshape(-1).take(at)
    same = pieces.reshape(-1).take(at) == pieces
    # a pixel whose nearest seed lies in another region keeps its region (offset past seeds)
    patches = np.where(core, np.where(same & (nearest > 0), nearest, n_seeds + pieces), 0)
    return relabel(drop_small(patches.astype(np.int32), min_patch))


def _tops(labels: LabelImage, s: _Scene) -> NDArray[np.float64]:
    """(N + 1,) height over the support of each label's highest pixel with depth."""
    return _label_quantile(labels, np.where(s.valid, s.height, -np.inf), 1.0)


def _label_quantile(labels: LabelImage, values: NDArray[np.floating], q: float,
                    ) -> NDArray[np.float64]:
    """(N + 1,) the ``q`` quantile (0..1, lower value) of ``values`` over each label's pixels;
    NaN for label 0 and for absent labels."""
    if q == 1.0:
        return _label_max(labels, values)
    return _label_quantiles(labels, values, (q,))[0]


def _label_max(labels: LabelImage, values: NDArray[np.floating]) -> NDArray[np.float64]:
    """:func:`_label_quantile` at 1 (each label's largest value), without sorting values."""
    n = int(labels.max())
    out = np.full(n + 1, np.nan)
    inside = np.flatnonzero(labels)
    if inside.size == 0:
        return out
    labs = labels.reshape(-1)[inside].astype(np.uint16 if n < 1 << 16 else np.int64)
    order = np.argsort(labs, kind='stable')  # a radix sort on 16-bit labels
    sorted_lab = labs[order]
    starts = np.flatnonzero(np.r_[True, sorted_lab[1:] != sorted_lab[:-1]])
    vals = np.asarray(values).reshape(-1)[inside[order]]
    out[sorted_lab[starts]] = np.maximum.reduceat(vals, starts)
    return out


def _label_quantiles(labels: LabelImage, values: NDArray[np.floating],
                     qs: tuple[float, ...]) -> list[NDArray[np.float64]]:
    """:func:`_label_quantile` for each of ``qs``, from one sort."""
    inside = np.flatnonzero(labels)
    vals = np.asarray(values).reshape(-1)[inside]
    return _sorted_quantiles(labels.reshape(-1)[inside], int(labels.max()), vals,
                             np.argsort(vals), qs)


def _sorted_quantiles(labels: NDArray[np.integer[Any]], n: int, vals: NDArray[np.floating],
                      by_value: NDArray[np.int64],
                      qs: tuple[float, ...]) -> list[NDArray[np.float64]]:
    """:func:`_label_quantiles` of ``vals`` at the labelled pixels whose labels (1..``n``)
    are ``labels``, given ``by_value``, the order that sorts ``vals``."""
    outs = [np.full(n + 1, np.nan) for _ in qs]
    if labels.size == 0:
        return outs
    # sorted by value (any order among equal values: the quantile is a value), then stably
    # by label, which NumPy does as a radix sort on 16-bit labels: the order of lexsort's
    # (label, value) at a tenth of its cost
    labs = labels.astype(np.uint16 if n < 1 << 16 else np.int64)
    order = by_value[np.argsort(labs[by_value], kind='stable')]
    sorted_lab = labs[order]
    sorted_vals = vals[order]
    starts = np.searchsorted(sorted_lab, np.arange(1, n + 1))
    ends = np.searchsorted(sorted_lab, np.arange(1, n + 1), side='right')
    present = ends > starts
    for out, q in zip(outs, qs):
        pick = starts + np.floor(q * np.maximum(ends - starts - 1, 0)).astype(np.int64)
        out[1:][present] = sorted_vals[pick[present]]
    return outs


def _colour_seams(weak: NDArray[np.bool_], cfg: SurfaceConfig,
                  colour: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Colour edges where the geometry shows a faint seam too: touching objects of different
    colours whose faces meet almost flush (a groove of a millimetre or two, a shallow
    crease). A colour edge on a smooth or convex surface (print on a box, a label round a
    can) has no such seam beside it and never cuts. ``weak``: the scene's creases at
    ``weak_crease_threshold`` and depth edges at ``weak_depth_share`` of the depth-jump
    limits; ``colour``: its colour edges."""
    near = ndimage.binary_dilation(weak, iterations=cfg.weak_reach_px)
    return near & colour


def _drop_low(labels: LabelImage, s: _Scene, cfg: SurfaceConfig) -> LabelImage:
    """Remove patches whose median height above the plane is under ``min_object_height_m``:
    bumps of depth noise on the support and flying pixels at its edges, not objects."""
    if labels.max() == 0:
        return labels
    keep = _label_quantile(labels, s.height, 0.5) >= cfg.min_object_height_m
    keep[0] = False
    return relabel(kept_labels(labels, keep))


def _join_patches(patches: LabelImage, s: _Scene, pts: NDArray[np.float32],
                  normals: NDArray[np.float32], cfg: SurfaceConfig,
                  trace: dict[str, Any] | None = None) -> LabelImage:
    """Objects from patches (module docs), in two rounds: patches whose seam is smooth or
    convex, or that continue one surface across a hole in the depth, are one surface; then
    surfaces meeting at a concave seam are one object unless they stand side by side on the
    support or one stands on the other. In both rounds a scrap joins one neighbour only."""
    n_patches = int(patches.max())
    if n_patches <= 1:
        return patches
    # surfaces are unions of patches and cover the same pixels: the seam pixel pairs and the
    # points' order along each axis are found once and read through each round's label map
    pairs = _seam_pairs(patches, s, cfg)
    order = _PointOrder(patches, s)
    patch_lut = np.arange(n_patches + 1)
    seams = _seams(pairs, patch_lut, pts, normals, cfg)
    smooth = sorted((k for k, seam in seams.items() if _continuous(seam, cfg) and not seam.concave),
                    key=lambda k: -seams[k].continuous)  # the strongest seams first
    pixels = {k: seams[k].continuous for k in smooth}
    across: dict[tuple[int, int], int] = {}  # then those across holes (a pair once)
    for k, px in _across_holes(patches, s, pts, normals, cfg):
        if k not in pixels:
            across[k] = max(px, across.get(k, 0))
    smooth += list(across)
    pixels.update(across)
    smooth = _scraps_join_one(smooth, pixels, np.bincount(patches.reshape(-1)), cfg.scrap_share,
                              cfg.scrap_bridge_px)
    lut = _union_lut(patches, smooth, order.bounds(patch_lut), cfg.max_object_extent_m)
    surfaces = lut.astype(np.int32).take(patches)
    n = int(lut.max())
    if trace is not None:
        trace['surfaces'] = surfaces
    if n <= 1:
        return surfaces
    touches = _touches_support(surfaces, s, n, cfg)
    level = _level(normals, s, cfg)
    shapes = _Shapes(surfaces, s, level, pts=pts, normals=normals)
    seams = _seams(pairs, lut, pts, normals, cfg)
    joined = [(a, b) for (a, b), seam in seams.items()
              if _continuous(seam, cfg) and _one_object(seam, a, b, s, touches, level, shapes, cfg)]
    joined = _scraps_join_one(joined, {k: seams[k].continuous for k in joined},
                              np.bincount(surfaces.reshape(-1)), cfg.scrap_share,
                              cfg.scrap_bridge_px)
    if not joined:
        return surfaces
    return _union(surfaces, joined, order.bounds(lut), cfg.max_object_extent_m)


def _across_holes(patches: LabelImage, s: _Scene, pts: NDArray[np.float32],
                  normals: NDArray[np.float32], cfg: SurfaceConfig, band_px: int = 2,
                  min_contact: int = 6) -> list[tuple[tuple[int, int], int]]:
    """Pairs (a < b) of patches that border one hole in the depth (a dark or glossy face
    seen in blobs) and continue one surface across it, with the pixels of the smaller of
    their bands along the hole.

    Each patch's band is its pixels within ``band_px`` of the hole (``min_contact`` or
    more); two bands continue one surface when their mean normals are within
    ``hole_angle_deg``, each band's mean point lies within ``hole_offset_m`` of the other's
    plane (mean point and normal) and their mean colours are within ``hole_colour`` in every
    channel.
    """
    if cfg.hole_angle_deg <= 0:
        return []
    holes, n_holes = ndimage.label(~s.valid)
    if n_holes == 0:
        return []
    # a hole within band_px (of two, the one labelled last)
    near = ndimage.maximum_filter(holes, size=2 * band_px + 1)
    at = np.flatnonzero((patches > 0) & (near > 0))
    n = int(patches.max()) + 1
    key = near.reshape(-1)[at].astype(np.int64) * n + patches.reshape(-1)[at]
    keys, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()

    def band_mean(values: NDArray[np.floating]) -> NDArray[np.float64]:
        """(3, bands) mean of (3, pixels) ``values`` over each band."""
        return np.stack([np.bincount(inverse, weights=v, minlength=keys.size)
                         for v in values]) / counts

    normal = band_mean(normals.reshape(3, -1).take(at, axis=1))
    normal /= np.maximum(np.linalg.norm(normal, axis=0), 1e-9)
    point = band_mean(pts.reshape(3, -1).take(at, axis=1))
    colour = band_mean(s.color.reshape(-1, 3).take(at, axis=0).T.astype(np.float64))
    # every two bands of one hole
    bands = np.flatnonzero(counts >= min_contact)
    hole = keys[bands] // n
    starts = np.flatnonzero(np.r_[True, hole[1:] != hole[:-1]])
    ends = np.r_[starts[1:], bands.size]
    firsts, seconds = [], []
    for i, j in zip(starts.tolist(), ends.tolist()):
        if j - i >= 2:
            u, v = _pairs_of(j - i)
            firsts.append(bands[i + u])
            seconds.append(bands[i + v])
    if not firsts:
        return []
    g, h = np.concatenate(firsts), np.concatenate(seconds)
    d = point[:, h] - point[:, g]
    same = ((normal[:, g] * normal[:, h]).sum(axis=0) >= np.cos(np.deg2rad(cfg.hole_angle_deg)))
    same &= np.abs((normal[:, g] * d).sum(axis=0)) <= cfg.hole_offset_m
    same &= np.abs((normal[:, h] * d).sum(axis=0)) <= cfg.hole_offset_m
    same &= np.abs(colour[:, g] - colour[:, h]).max(axis=0) <= cfg.hole_colour
    out = []
    for x, y in zip(g[same].tolist(), h[same].tolist()):
        a, b = keys[x] % n, keys[y] % n
        out.append(((int(min(a, b)), int(max(a, b))), int(min(counts[x], counts[y]))))
    return out


@functools.lru_cache(maxsize=64)
def _pairs_of(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``np.triu_indices(n, 1)``: every two of ``n`` things, kept (holes border a few
    patches each, and a frame has dozens of holes)."""
    u, v = np.triu_indices(n, 1)
    u.flags.writeable = v.flags.writeable = False
    return u, v


def _scraps_join_one(pairs: list[tuple[int, int]], pixels: dict[tuple[int, int], int],
                     area: NDArray[np.int64], scrap_share: float,
                     bridge_px: int = 0) -> list[tuple[int, int]]:
    """``pairs`` (a < b) to join, less the bridges through scraps.

    A pair that joins a label to one ``scrap_share`` or more times its size (``area``) is a
    scrap's link. A scrap keeps only its link to the one label it meets along the most
    pixels (``pixels`` of each pair's seam; the first of equals): a few pixels of print cut
    off at the seam between two objects are a piece of one of them, not a bridge that joins
    both; a piece of comparable size joins all its neighbours. And where the other pairs make
    a surface of its own (``scrap_share`` of the other's size or more) that the links join
    to another along fewer than ``bridge_px`` pixels in all, those links are dropped: two
    surfaces are not joined over a scrap's short contact.
    """
    if not pairs:
        return []
    ab = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    a_small = area[ab[:, 0]] < scrap_share * area[ab[:, 1]]
    b_small = area[ab[:, 1]] < scrap_share * area[ab[:, 0]]
    larger: dict[int, list[int]] = {}  # scrap -> the larger labels it links to, in pair order
    for i in np.flatnonzero(a_small | b_small).tolist():
        scrap, other = (ab[i, 0], ab[i, 1]) if a_small[i] else (ab[i, 1], ab[i, 0])
        larger.setdefault(int(scrap), []).append(int(other))
    drop: set[tuple[int, int]] = set()
    for scrap, others in larger.items():
        if len(others) >= 2:
            keep = max(others, key=lambda q: pixels[(min(scrap, q), max(scrap, q))])
            drop.update((min(scrap, q), max(scrap, q)) for q in others if q != keep)
    kept = np.array([pair not in drop for pair in pairs], dtype=bool)
    pairs = [pair for pair, k in zip(pairs, kept.tolist()) if k]
    is_link = (a_small | b_small)[kept]
    if bridge_px <= 0 or not is_link.any():
        return pairs
    return _without_weak_bridges(pairs, ab[kept], is_link, pixels, area, scrap_share,
                                 bridge_px)


def _without_weak_bridges(pairs: list[tuple[int, int]], ab: NDArray[np.int64],
                          is_link: NDArray[np.bool_], pixels: dict[tuple[int, int], int],
                          area: NDArray[np.int64], scrap_share: float,
                          bridge_px: int) -> list[tuple[int, int]]:
    """:func:`_scraps_join_one`'s second test: ``pairs`` (``ab``: the same as an (n, 2)
    array) less the links (``is_link``) that join two surfaces of their own (made by the
    other pairs) along fewer than ``bridge_px`` pixels."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    joined = ab[~is_link]
    graph = coo_matrix((np.ones(joined.shape[0]), (joined[:, 0], joined[:, 1])),
                       shape=(area.size, area.size))
    _, surface = connected_components(graph, directed=False)
    size = np.bincount(surface, weights=area, minlength=area.size)
    links = np.flatnonzero(is_link)
    sa, sb = surface[ab[links, 0]], surface[ab[links, 1]]
    lo, hi = np.minimum(sa, sb), np.maximum(sa, sb)
    contact: dict[tuple[int, int], int] = {}
    for i, x, y in zip(links.tolist(), lo.tolist(), hi.tolist()):
        if x != y:
            contact[(x, y)] = contact.get((x, y), 0) + pixels[pairs[i]]
    weak = {k for k, px in contact.items() if px < bridge_px
            and min(size[k[0]], size[k[1]]) >= scrap_share * max(size[k[0]], size[k[1]])}
    if not weak:
        return pairs
    gone = {int(i) for i, x, y in zip(links.tolist(), lo.tolist(), hi.tolist())
            if (x, y) in weak}
    return [pair for i, pair in enumerate(pairs) if i not in gone]


def _one_object(seam: _Seam, a: int, b: int, s: _Scene, touches: NDArray[np.bool_],
                level: NDArray[np.bool_], shapes: _Shapes, cfg: SurfaceConfig) -> bool:
    """Whether two surfaces meeting at a depth-continuous concave seam are one object."""
    if _stacked(seam, a, b, s, level, shapes, cfg) or _stacked(seam, b, a, s, level, shapes, cfg):
        return False
    return _appendage(a, b, touches, shapes, cfg) or _appendage(b, a, touches, shapes, cfg)


def _appendage(part: int, whole: int, touches: NDArray[np.bool_], shapes: _Shapes,
               cfg: SurfaceConfig) -> bool:
    """Whether surface ``part`` is a piece of ``whole`` that meets it at a concave seam (a
    mug's handle, a bottle's cap, a block's studs): it does not stand on the support, is
    much smaller and at most ``appendage_max_m`` across, and is not mostly a level face (the
    top of a box behind another, of which little else shows), nor a concave surface below
    the other's top (see ``inside_host_rise_m``). Two objects meeting at a concave seam
    otherwise stay apart."""
    return (not touches[part]
            and shapes.points(part)[1] <= cfg.appendage_ratio * shapes.points(whole)[1]
            and (cfg.appendage_max_m <= 0 or shapes.points(part)[1] <= cfg.appendage_max_m)
            and shapes.level_share(part) < cfg.top_face_share
            and not _towered_inside(part, whole, shapes, cfg))


def _towered_inside(part: int, whole: int, shapes: _Shapes, cfg: SurfaceConfig) -> bool:
    """Whether ``part`` is an inside (concave, and no scrap) and ``whole`` rises
    more than ``inside_host_rise_m`` above it: the inside of a bowl beside a taller can."""
    return (shapes.top(whole) > shapes.top(part) + cfg.inside_host_rise_m
            and shapes.points(part)[1] >= cfg.inside_min_extent_m
            and shapes.bulge(part) < -cfg.inside_concavity)


def _join_insides(objects: LabelImage, s: _Scene, pts: NDArray[np.float32],
                  normals: NDArray[np.float32], cfg: SurfaceConfig) -> LabelImage:
    """Join the inside of a bowl, a mug or a box to the object around it.

    An object that meets mostly one other object within ``inside_reach_px`` of its outline,
    whose points stay below that object's highest, and whose surface is concave (its
    normals point towards its middle) is that object's inside seen over its near rim; a can
    standing in a bowl is convex, or rises above the rim, and stays. The other object's
    highest points stand at most ``inside_host_rise_m`` above the inside's (a bowl's rim is
    the top of both its inside and its outside): a bowl's inside meeting a taller can behind
    it more than its own outside stays apart from the can.
    """
    n = int(objects.max())
    if n <= 1:
        return objects
    # only a concave object can be an inside: the bulge of every object at once, roughly
    # (:func:`_bulges`), with a margin (:func:`_bulge` decides)
    concave = _bulges(objects, pts, normals, s.valid) < -cfg.inside_concavity + 0.02
    if not concave.any():
        return objects
    top = _tops(objects, s)
    pairs = []
    for k, box in enumerate(ndimage.find_objects(objects), start=1):
        if box is None or not concave[k]:
            continue
        r = cfg.inside_reach_px
        grown = _grown(box, r)
        near = objects[grown]
        mine = near == k
        rim = ndimage.binary_dilation(mine, iterations=r) & ~mine
        around = near[rim & (near > 0)]
        if around.size == 0:
            continue
        host = int(np.bincount(around).argmax())
        if np.mean(around == host) < cfg.inside_share:
            continue
        if not top[k] <= top[host] + cfg.inside_rise_m:
            continue
        if top[host] > top[k] + cfg.inside_host_rise_m:  # a taller object beside it
            continue
        if _bulge(mine, pts[:, grown[0], grown[1]], normals[:, grown[0], grown[1]],
                  s.valid[grown]) < -cfg.inside_concavity:
            pairs.append((k, host))
    return _union(objects, pairs) if pairs else objects


def _bulge(mask: NDArray[np.bool_], pts: NDArray[np.float32], normals: NDArray[np.float32],
           valid: NDArray[np.bool_]) -> float:
    """Mean of n . (x - c) / |x - c| over a region (c its centroid): > 0 convex (normals
    point away from its middle), < 0 concave, about 0 flat."""
    at = mask & valid
    if at.sum() < 3:
        return 0.0
    x = pts[:, at].astype(np.float64)
    nrm = normals[:, at].astype(np.float64)
    d = x - x.mean(axis=1, keepdims=True)
    return float(np.mean((nrm * d).sum(axis=0) / np.maximum(np.linalg.norm(d, axis=0), 1e-9)))


def _bulges(labels: LabelImage, pts: NDArray[np.float32], normals: NDArray[np.float32],
            valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(N + 1,) :func:`_bulge` of every label at once, in single precision (within 1e-4
    for an object of a centimetre or more); 0 for label 0."""
    lab = np.where(valid, labels, 0).reshape(-1)
    at = np.flatnonzero(lab)
    n = int(labels.max()) + 1
    out = np.zeros(n)
    if at.size == 0:
        return out
    lab = lab[at]
    count = np.bincount(lab, minlength=n)
    dot = np.zeros(at.size, dtype=np.float32)
    norm2 = np.zeros(at.size, dtype=np.float32)
    for axis in range(3):
        x = pts[axis].reshape(-1)[at]
        centre = (np.bincount(lab, weights=x, minlength=n) / np.maximum(count, 1)).astype(
            np.float32)
        d = x - centre[lab]
        dot += normals[axis].reshape(-1)[at] * d
        norm2 += d * d
    cos = dot / np.maximum(np.sqrt(norm2), np.float32(1e-9))
    np.divide(np.bincount(lab, weights=cos, minlength=n), count, out=out, where=count >= 3)
    return out


def _continuous(seam: _Seam, cfg: SurfaceConfig) -> bool:
    """A seam mostly without a depth jump (else one object is seen in front of another)."""
    return seam.continuous >= max(cfg.seam_min_px,
                                  cfg.seam_share * (seam.continuous + seam.jump))


def _union(labels: LabelImage, pairs: list[tuple[int, int]],
           bounds: tuple[FloatArray, FloatArray] | None = None,
           max_extent: float = np.inf) -> LabelImage:
    """Labels renumbered 1..N after joining the given pairs (:func:`_union_lut`)."""
    return _union_lut(labels, pairs, bounds, max_extent).astype(np.int32).take(labels)


def _union_lut(labels: LabelImage, pairs: list[tuple[int, int]],
               bounds: tuple[FloatArray, FloatArray] | None = None,
               max_extent: float = np.inf) -> NDArray[np.int64]:
    """(N + 1,) new label of each of ``labels``' after joining the given pairs (union-find,
    in the given order), the labels present renumbered 1..N in order of their first
    appearance id (:func:`relabel`).

    With ``bounds`` ((N + 1, 3) low and high corners of each label's points), a pair is not
    joined when the joined bounding box's diagonal would exceed ``max_extent``: no object
    grows larger than a tabletop object by leaking into the furniture behind it.
    """
    size = int(labels.max()) + 1
    parent = list(range(size))
    # the corners as Python floats: a few operations on three numbers per pair
    lo: list[list[float]] = bounds[0].tolist() if bounds is not None else []
    hi: list[list[float]] = bounds[1].tolist() if bounds is not None else []

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in pairs:
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        keep, gone = min(ra, rb), max(ra, rb)
        if bounds is not None:
            new_lo = [min(x, y) for x, y in zip(lo[ra], lo[rb])]
            new_hi = [max(x, y) for x, y in zip(hi[ra], hi[rb])]
            if math.dist(new_hi, new_lo) > max_extent:
                continue
            lo[keep], hi[keep] = new_lo, new_hi
        parent[gone] = keep
    roots = np.array([find(k) for k in range(size)])
    present = np.zeros(size, dtype=bool)
    present[roots[np.bincount(labels.ravel(), minlength=size) > 0]] = True
    present[0] = False
    return (np.cumsum(present) * present)[roots]


class _PointOrder:
    """The valid pixels of a set of patches sorted by each coordinate of their points, for
    the bounds of the patches and of any unions of them (:meth:`bounds`)."""

    def __init__(self, patches: LabelImage, s: _Scene) -> None:
        labels = np.where(s.valid, patches, 0)
        self.inside = np.flatnonzero(labels)
        self.labels = labels.reshape(-1)[self.inside]  # the patch of each of them
        rows, cols = np.divmod(self.inside, patches.shape[1])
        pts = s.rays.points_at(rows, cols, s.z.reshape(-1)[self.inside])
        self.values = list(pts)
        self.by_value = [np.argsort(v) for v in self.values]

    def bounds(self, lut: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
        """(N + 1, 3) low and high corners of the points of each label of ``lut[patches]``
        (their 2nd and 98th percentiles along x, y, z, so that flying pixels do not count; 0
        for absent labels)."""
        labels = lut[self.labels]
        n = int(labels.max()) if labels.size else 0
        lo_hi = [_sorted_quantiles(labels, n, v, o, (0.02, 0.98))
                 for v, o in zip(self.values, self.by_value)]
        lo = np.stack([q[0] for q in lo_hi], axis=1)
        hi = np.stack([q[1] for q in lo_hi], axis=1)
        return np.nan_to_num(lo), np.nan_to_num(hi)


class _Seam:
    """The pixel pairs across the seam between two patches ``a`` < ``b``.

    Attributes:
        continuous: Pairs without a depth jump.
        jump: Pairs across a depth jump.
        concave: Whether the surfaces meet at a concave angle: the mean normals and points
            of the bands either side of the seam (``crease_step_px`` from it) are not convex,
            (n_a - n_b) . (x_a - x_b) <= 0, and the normals differ by more than
            ``seam_angle_deg`` (LCCP's convexity and sanity test, on seam bands).

    The pairs themselves are entries ``start:stop`` of arrays shared by all the seams of
    one round (flat pixel index on the ``a`` side and on the ``b`` side, whether each is
    continuous), read only where a seam's pixels are asked for (a few hundred seams a frame,
    most never asked).
    """

    __slots__ = ('_cont', '_side_a', '_side_b', '_start', '_stop', 'concave', 'continuous',
                 'jump')

    def __init__(self, continuous: int, jump: int, concave: bool, side_a: NDArray[np.int64],
                 side_b: NDArray[np.int64], cont: NDArray[np.bool_], start: int,
                 stop: int) -> None:
        self.continuous, self.jump, self.concave = continuous, jump, concave
        self._side_a, self._side_b, self._cont = side_a, side_b, cont
        self._start, self._stop = start, stop

    @property
    def pixels_a(self) -> NDArray[np.int64]:
        """Flat pixel index on the ``a`` side of each continuous pair."""
        at = slice(self._start, self._stop)
        return self._side_a[at][self._cont[at]]

    @property
    def pixels_b(self) -> NDArray[np.int64]:
        """Flat pixel index on the ``b`` side of each continuous pair."""
        at = slice(self._start, self._stop)
        return self._side_b[at][self._cont[at]]


@dataclass(frozen=True)
class _SeamPairs:
    """The 4-neighbour pixel pairs across the seams between patches (:func:`_seam_pairs`).

    Attributes:
        p: Flat index of each pair's first pixel (above, or left of, ``q``).
        q: Flat index of each pair's second pixel.
        p_far: Flat index ``crease_step_px`` beyond ``p``, away from ``q`` (or the image's
            edge).
        q_far: The same beyond ``q``.
        cont: Whether the pair is depth-continuous.
        la: Patch of ``p``.
        lb: Patch of ``q``.
    """

    p: NDArray[np.int64]
    q: NDArray[np.int64]
    p_far: NDArray[np.int64]
    q_far: NDArray[np.int64]
    cont: NDArray[np.bool_]
    la: NDArray[np.int64]
    lb: NDArray[np.int64]


def _seam_pairs(patches: LabelImage, s: _Scene, cfg: SurfaceConfig) -> _SeamPairs:
    """The pixel pairs across the seams between neighbouring patches.

    Every surface pixel (cut ones included) takes the patch of the nearest patch pixel within
    a few pixels whose depth it continues (within a continuous step for each pixel between
    them); two 4-neighbours of different patches are a pair across the seam between those
    patches: depth-continuous or a jump.
    """
    dist, (iy, ix) = ndimage.distance_transform_cdt(patches == 0, metric='chessboard',
                                                    return_indices=True)
    # a pixel takes its nearest patch only where its depth agrees with that patch's pixel
    # within a continuous step per pixel between them: the cut pixels of the surface behind
    # an occluding edge do not become the front patch's (which would make the pairs between
    # them and the patch behind continuous, a seam that is not there)
    h, w = patches.shape
    nearest = iy * w + ix  # flat gathers: (row, column) ones cost about 4x as much
    zf = s.z.reshape(-1)
    z_near = zf.take(nearest)
    agree = (np.abs(s.z - z_near) <= np.maximum(dist, 1)
             * _seam_step(cfg, np.maximum(s.z, z_near)))
    owner = np.where(s.above & (dist <= cfg.crease_step_px + 1) & agree,
                     patches.reshape(-1).take(nearest), 0)
    flat_owner = owner.reshape(-1)
    parts: list[tuple[NDArray[np.int64], ...]] = []
    reach = max(1, cfg.crease_step_px)
    for axis in (0, 1):
        a = owner[:-1, :] if axis == 0 else owner[:, :-1]
        b = owner[1:, :] if axis == 0 else owner[:, 1:]
        rows, cols = np.nonzero((a != b) & (a > 0) & (b > 0))
        stride = w if axis == 0 else 1
        along = rows if axis == 0 else cols
        size = h if axis == 0 else w
        p = (rows * w + cols).astype(np.int64)
        q = p + stride
        parts.append((p, q, p - np.minimum(along, reach) * stride,
                      q + np.minimum(size - 2 - along, reach) * stride))
    p, q, p_far, q_far = (np.concatenate(x) for x in zip(*parts))
    cont = np.abs(zf[p] - zf[q]) <= _seam_step(cfg, np.maximum(zf[p], zf[q]))
    return _SeamPairs(p, q, p_far, q_far, cont, flat_owner[p].astype(np.int64),
                      flat_owner[q].astype(np.int64))


def _seams(pairs: _SeamPairs, lut: NDArray[np.int64], pts: NDArray[np.float32],
           normals: NDArray[np.float32], cfg: SurfaceConfig) -> dict[tuple[int, int], _Seam]:
    """Neighbouring labels of ``lut[patches]`` and what the pixel pairs across their seam
    say (:func:`_seam_pairs`); the continuous pairs' bands either side tell whether the seam
    is concave (:class:`_Seam`)."""
    out: dict[tuple[int, int], _Seam] = {}
    la, lb = lut[pairs.la], lut[pairs.lb]
    between = np.flatnonzero(la != lb)
    if between.size == 0:
        return out
    la, lb = la[between], lb[between]
    p, q, p_far, q_far = (x[between] for x in (pairs.p, pairs.q, pairs.p_far, pairs.q_far))
    swap = la > lb
    key = np.where(swap, lb, la) * (1 << 20) + np.where(swap, la, lb)
    pa, pb = np.where(swap, q, p), np.where(swap, p, q)
    fa, fb = np.where(swap, q_far, p_far), np.where(swap, p_far, q_far)
    order = np.argsort(key, kind='stable')
    key, pa, pb, fa, fb = (x[order] for x in (key, pa, pb, fa, fb))
    cont = pairs.cont[between][order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    nf, xf = normals.reshape(3, -1), pts.reshape(3, -1)
    w_cont = cont.astype(np.float64)

    def band_sum(values: NDArray[np.float32], at: NDArray[np.int64]) -> NDArray[np.float64]:
        """(3, seams) sums over each seam's continuous pairs of ``values`` at ``at``."""
        return np.add.reduceat(values.take(at, axis=1) * w_cont, starts, axis=1)

    na, nb = band_sum(nf, fa), band_sum(nf, fb)
    na /= np.maximum(np.linalg.norm(na, axis=0), 1e-9)
    nb /= np.maximum(np.linalg.norm(nb, axis=0), 1e-9)
    n_cont = np.add.reduceat(cont.astype(np.int64), starts)
    dx = (band_sum(xf, fa) - band_sum(xf, fb)) / np.maximum(n_cont, 1)
    concave = (((na - nb) * dx).sum(axis=0) <= 0) & ((na * nb).sum(axis=0)
                                                     < np.cos(np.deg2rad(cfg.seam_angle_deg)))
    # Python numbers for the loop over the seams (a few hundred a frame)
    for k, i, j, nc, cv in zip(key[starts].tolist(), starts.tolist(), ends.tolist(),
                               n_cont.tolist(), concave.tolist()):
        out[(k >> 20, k & ((1 << 20) - 1))] = _Seam(nc, j - i - nc, cv and nc > 0, pa, pb,
                                                     cont, i, j)
    return out


def _seam_step(cfg: SurfaceConfig, zm: NDArray[np.floating]) -> NDArray[np.floating]:
    """Largest depth step between neighbouring pixels of one surface at depth ``zm``."""
    return cfg.seam_step_m + cfg.seam_step_per_m2 * zm * zm


def _touches_support(patches: LabelImage, s: _Scene, n: int,
                     cfg: SurfaceConfig) -> NDArray[np.bool_]:
    """Which patches reach down to the support plane: enough of their pixels (a few, and a
    small share) lie within ``touch_height_m`` of it, so that a few flying pixels at an
    edge do not count."""
    lab = patches.reshape(-1)
    area = np.bincount(lab, minlength=n + 1)
    low = np.bincount(lab, weights=(s.height.reshape(-1) <= cfg.touch_height_m) & (lab > 0),
                      minlength=n + 1)
    return (low >= cfg.touch_min_px) & (low >= cfg.touch_share * area)


class _Shapes:
    """Per-label points on the support plane (a sample), extent and footprint, on demand."""

    def __init__(self, labels: LabelImage, s: _Scene, level: NDArray[np.bool_],
                 max_points: int = 800, pts: NDArray[np.float32] | None = None,
                 normals: NDArray[np.float32] | None = None) -> None:
        self.labels, self.s, self.level, self.max_points = labels, s, level, max_points
        self.pts, self.normals = pts, normals
        self._level: NDArray[np.float64] | None = None
        self._top: NDArray[np.float64] | None = None
        self._bulge: NDArray[np.float64] | None = None
        self.boxes = ndimage.find_objects(labels)
        self.axes = _plane_axes(s.plane.normal)
        self._cache: dict[int, tuple[NDArray[np.float64], float]] = {}
        self._hulls: dict[int, NDArray[np.float64] | None] = {}

    def points(self, k: int) -> tuple[NDArray[np.float64], float]:
        """(n, 2) plane coordinates of a sample of label ``k``'s points, and its 3-D extent."""
        if k not in self._cache:
            box = self.boxes[k - 1]
            inside = np.flatnonzero((self.labels[box] == k) & self.s.valid[box])
            inside = inside[::max(1, inside.size // self.max_points)]
            rows, cols = np.divmod(inside, box[1].stop - box[1].start)
            rows += box[0].start
            cols += box[1].start
            zk = self.s.z[rows, cols].astype(np.float64)
            p = self.s.rays.points_at(rows, cols, zk)
            extent = 0.0
            if inside.size:
                lo, hi = row_percentiles(p, (10.0, 90.0))
                extent = float(np.linalg.norm(hi - lo))
            self._cache[k] = ((self.axes @ p).T, extent)
        return self._cache[k]

    def top(self, k: int) -> float:
        """Height of label ``k``'s highest point over the support (every label's at once, on
        first use)."""
        if self._top is None:
            self._top = _tops(self.labels, self.s)
        return float(self._top[k])

    def bulge(self, k: int) -> float:
        """:func:`_bulges` of label ``k`` (every label's at once, on first use; needs the
        points and normals)."""
        if self._bulge is None:
            if self.pts is None or self.normals is None:
                raise ValueError('_Shapes.bulge needs the points and normals')
            self._bulge = _bulges(self.labels, self.pts, self.normals, self.s.valid)
        return float(self._bulge[k])

    def level_share(self, k: int) -> float:
        """Share of label ``k``'s pixels on a level face (every label's at once, on first
        use)."""
        if self._level is None:
            lab = self.labels.reshape(-1)
            area = np.bincount(lab)
            on = np.bincount(lab, weights=self.level.reshape(-1), minlength=area.size)
            self._level = np.divide(on, area, out=np.zeros(area.size), where=area > 0)
        return float(self._level[k]) if k < self._level.size else 0.0

    def share_over(self, upper: int, lower: int, margin: float) -> float:
        """Share of ``upper``'s points whose place on the plane lies over ``lower``'s
        footprint (the convex hull of its points on the plane, widened by ``margin``)."""
        up, _ = self.points(upper)
        if up.shape[0] == 0:
            return 0.0
        eq = self.footprint(lower)
        if eq is None:
            return 0.0
        return float(np.mean(np.all(up @ eq[:, :2].T + eq[:, 2] <= margin, axis=1)))

    def footprint(self, k: int) -> NDArray[np.float64] | None:
        """(facets, 3) half-planes of the convex hull of label ``k``'s points on the plane
        (kept: a label is the lower one of several pairs); None when there is no hull."""
        from scipy.spatial import ConvexHull, QhullError

        if k not in self._hulls:
            low, _ = self.points(k)
            try:
                self._hulls[k] = ConvexHull(low).equations if low.shape[0] >= 3 else None
            except QhullError:
                self._hulls[k] = None
        return self._hulls[k]


def _stacked(seam: _Seam, upper: int, lower: int, s: _Scene, level: NDArray[np.bool_],
             shapes: _Shapes, cfg: SurfaceConfig) -> bool:
    """Whether surface ``upper`` is an object of its own standing on a level face of
    ``lower``: the seam lies on that face, ``upper`` is higher there, large enough to be an
    object (a cap or a knob is not) and stands over ``lower``'s footprint (a drill's body
    overhangs the battery it is joined to; a can on a box does not)."""
    pix_upper = seam.pixels_a if upper < lower else seam.pixels_b
    pix_lower = seam.pixels_b if upper < lower else seam.pixels_a
    if pix_upper.size == 0:
        return False
    h = s.height.reshape(-1)
    if float(np.mean(level.reshape(-1)[pix_lower])) < 0.5:
        return False
    if float(np.median(h[pix_upper]) - np.median(h[pix_lower])) <= -0.005:
        return False
    if shapes.points(upper)[1] < cfg.min_stacked_extent_m:
        return False
    return shapes.share_over(upper, lower, cfg.stack_margin_m) >= cfg.stack_share


def _plane_axes(normal: NDArray[np.float64]) -> NDArray[np.float64]:
    """(2, 3) orthonormal axes spanning the plane with this normal."""
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1)])


def _table_region(near_plane: NDArray[np.bool_], share: float = 0.2) -> NDArray[np.bool_]:
    """The support's own pixels: the large connected regions on the plane (a chair seat or a
    shelf at the table's height elsewhere in the view is a small region of its own)."""
    regions, n = ndimage.label(near_plane)
    if n <= 1:
        return near_plane
    area = np.bincount(regions.reshape(-1))
    area[0] = 0
    keep = area >= share * area.max()
    return keep.take(regions)


def _drop_off_table(objects: LabelImage, s: _Scene, cfg: SurfaceConfig,
                    max_points: int = 3000) -> LabelImage:
    """Remove objects most of whose footprint lies outside the table's outline (the convex
    hull of the support plane's inliers and of the footprints of what the image cuts off,
    widened by ``table_margin_m``), unless the image cuts them off at its
    bottom or sides (their base, and the table under it, may lie out of view there; what the
    top edge cuts off stands far away, beyond the table, or on something the table holds)."""
    from scipy.spatial import ConvexHull, QhullError

    if objects.max() == 0:
        return objects
    axes = _plane_axes(s.plane.normal)
    table = np.flatnonzero(_table_region(s.near_plane).reshape(-1))
    if table.size < 10:
        return objects
    lab = objects.reshape(-1)
    n = int(objects.max()) + 1
    cut_off = np.bincount(lab, weights=s.border.reshape(-1), minlength=n) > 0
    cut_off[0] = False
    # the table runs on under what the image cuts off (hidden by it, or out of view)
    under = np.flatnonzero(cut_off[lab])
    table = np.concatenate([table[::max(1, table.size // max_points)],
                            under[::max(1, under.size // max_points)]])
    try:
        hull = ConvexHull((axes @ _points_at(s, table)).T)
    except QhullError:
        return objects
    at = np.flatnonzero(lab)
    at = at[::max(1, at.size // (4 * max_points))]
    u, v = axes @ _points_at(s, at)
    eq = hull.equations
    # inside every facet's half-plane, facet by facet (a (facets, n) product would be
    # reduced across its short axis)
    inside = np.ones(at.size, dtype=bool)
    for a, b, c in eq:
        inside &= a * u + b * v + c <= cfg.table_margin_m
    share = np.bincount(lab[at], weights=inside, minlength=n) / np.maximum(
        np.bincount(lab[at], minlength=n), 1)
    keep = (share >= 0.5) | cut_off  # an object the image cuts off may stand beyond the view
    keep[0] = False
    return kept_labels(objects, keep)


def _points_at(s: _Scene, at: NDArray[np.int64]) -> NDArray[np.floating]:
    """(3, n) camera-frame points of the pixels at flat indices ``at``."""
    rows, cols = np.divmod(at, s.z.shape[1])
    return s.rays.points_at(rows, cols, s.z.reshape(-1)[at])


def _make_surface(**options: object) -> SurfaceSegmenter:
    known = {f.name for f in fields(SurfaceConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        msg = (f'Unknown surface segmenter options {unknown}; known options: '
               f'{", ".join(sorted(known))}')
        raise ConfigError(msg)
    return SurfaceSegmenter(SurfaceConfig(**options))  # type: ignore[arg-type]


register_segmenter('surface', _make_surface)
