"""The support plane of a tabletop scene: RANSAC with a preference for level planes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.types import CameraIntrinsics

_PREVIEW_POINTS = 300
_PREVIEW_KEEP = 12



class PlaneParams(Protocol):
    """The settings :func:`fit_support_plane` reads (a segmenter's config)."""

    @property
    def seed(self) -> int: ...
    @property
    def plane_max_points(self) -> int: ...
    @property
    def plane_iterations(self) -> int: ...
    @property
    def plane_distance_m(self) -> float: ...
    @property
    def up_world(self) -> tuple[float, float, float] | None: ...
    @property
    def max_plane_tilt_deg(self) -> float: ...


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


def fit_support_plane(depth: NDArray[np.float32], valid: NDArray[np.bool_],
                      intrinsics: CameraIntrinsics, t_world_camera: NDArray[np.float64],
                      config: PlaneParams) -> Plane | None:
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
                   offsets: NDArray[np.float64], config: PlaneParams) -> NDArray[np.int64]:
    return (np.abs(pts @ normals.T + offsets) < config.plane_distance_m).sum(axis=0)


def _level(normals: NDArray[np.float64], t_world_camera: NDArray[np.float64],
           config: PlaneParams) -> NDArray[np.bool_]:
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


@dataclass(frozen=True)
class PlaneFit:
    """Plain RANSAC settings (the :class:`PlaneParams` of a segmenter's config, defaults)."""

    seed: int = 0
    plane_max_points: int = 2000
    plane_iterations: int = 200
    plane_distance_m: float = 0.01
    up_world: tuple[float, float, float] | None = None
    max_plane_tilt_deg: float = 30.0


def dominant_up(depth: NDArray[np.floating], intrinsics: CameraIntrinsics,
                depth_cutoff_m: float = 1.5) -> NDArray[np.float64] | None:
    """The normal of the largest plane in a depth image, pointing to the camera's side: the
    world's up in the camera frame for a frame without a pose that looks at a table.

    Args:
        depth: (H, W) depth (m), 0 where unknown.
        intrinsics: Camera intrinsics of the depth image.
        depth_cutoff_m: Depth beyond this is ignored (m).

    Returns:
        (3,) unit normal in the camera's optical frame, or None with fewer than 3 points.
    """
    z = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(z) & (z > 0) & (z <= depth_cutoff_m)
    plane = fit_support_plane(np.where(valid, z, np.float32(0.0)), valid, intrinsics,
                              np.eye(4), PlaneFit())
    return None if plane is None else np.asarray(plane.normal, dtype=np.float64)

