"""Rigid transforms, pose interpolation and pinhole (back-)projection.

Quaternions are (x, y, z, w) as in geometry_msgs; poses are 4x4 ``T_parent_child``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.types import CameraIntrinsics, FloatArray


def transform_from(translation: ArrayLike, quaternion_xyzw: ArrayLike,
                   ) -> FloatArray:
    """4x4 transform from a translation (m) and a unit quaternion (x, y, z, w)."""
    q = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(4)
    x, y, z, w = (float(c) for c in q)
    n2 = x * x + y * y + z * z + w * w
    if not math.isfinite(n2) or n2 < 1e-18:
        msg = f'Quaternion {q.tolist()} has no rotation (zero or NaN norm)'
        raise ConfigError(msg)
    s = 2.0 / n2  # the unit quaternion's rotation matrix, without normalising first
    t = np.array([
        [1.0 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w), 0.0],
        [s * (x * y + z * w), 1.0 - s * (x * x + z * z), s * (y * z - x * w), 0.0],
        [s * (x * z - y * w), s * (y * z + x * w), 1.0 - s * (x * x + y * y), 0.0],
        [0.0, 0.0, 0.0, 1.0]])
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def quaternion_of(t: FloatArray) -> FloatArray:
    """Unit quaternion (x, y, z, w) of the rotation part of a 4x4 transform.

    The method of scipy's ``Rotation.from_matrix`` (from the largest of the diagonal and the
    trace, then normalised, the largest component kept positive), which gives the same
    quaternion within rounding, in a tenth of its time.
    """
    m = np.asarray(t, dtype=np.float64)[:3, :3].tolist()
    trace = m[0][0] + m[1][1] + m[2][2]
    largest = max(range(4), key=[m[0][0], m[1][1], m[2][2], trace].__getitem__)
    q = [0.0, 0.0, 0.0, 0.0]
    if largest == 3:
        q = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1.0 + trace]
    else:
        i = largest
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1.0 - trace + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    out = np.array(q)
    return out / np.linalg.norm(out)


def invert(t: FloatArray) -> FloatArray:
    """Inverse of a rigid 4x4 transform."""
    inv = np.eye(4)
    r = t[:3, :3]
    inv[:3, :3] = r.T
    inv[:3, 3] = -r.T @ t[:3, 3]
    return inv


def apply(t: FloatArray, points: NDArray[np.floating]) -> FloatArray:
    """Apply a 4x4 transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]


def look_at(eye: NDArray[np.floating], target: NDArray[np.floating],
            up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> FloatArray:
    """Pose of an optical frame (z forward, x right, y down) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        msg = 'look_at: viewing direction is parallel to up'
        raise ConfigError(msg)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye
    return t


def interpolate_poses(stamps_ns: NDArray[np.integer], poses: NDArray[np.floating],
                      query_ns: NDArray[np.integer]) -> FloatArray:
    """Interpolate poses at query stamps: position linear, rotation slerp.

    Args:
        stamps_ns: (N,) strictly increasing stamps of the known poses (ns).
        poses: (N, 4, 4) known poses.
        query_ns: (M,) stamps to interpolate at; must lie within [stamps[0], stamps[-1]].

    Returns:
        (M, 4, 4) interpolated poses.
    """
    s = np.asarray(stamps_ns, dtype=np.int64)
    q = np.asarray(query_ns, dtype=np.int64)
    if s.ndim != 1 or s.size < 2 or np.any(np.diff(s) <= 0):
        msg = 'interpolate_poses needs at least 2 poses with strictly increasing stamps'
        raise ConfigError(msg)
    if q.size and (q.min() < s[0] or q.max() > s[-1]):
        msg = 'interpolate_poses: query stamps lie outside the pose stamps'
        raise ConfigError(msg)
    ts = (s - s[0]).astype(np.float64) * 1e-9
    tq = (q - s[0]).astype(np.float64) * 1e-9
    p = np.asarray(poses, dtype=np.float64)
    out = np.tile(np.eye(4), (q.size, 1, 1))
    for axis in range(3):
        out[:, axis, 3] = np.interp(tq, ts, p[:, axis, 3])
    out[:, :3, :3] = Slerp(ts, Rotation.from_matrix(p[:, :3, :3]))(tq).as_matrix()
    return out


def backproject(depth: NDArray[np.floating], intrinsics: CameraIntrinsics,
                mask: NDArray[np.bool_] | None = None) -> FloatArray:
    """Back-project depth pixels into (N, 3) camera-frame points (m).

    Pixels with depth <= 0 or NaN are skipped; with ``mask`` only its true pixels are used.
    Points are in row-major pixel order.
    """
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        valid &= mask
    v, u = np.divmod(np.flatnonzero(valid), valid.shape[1])  # 4x faster than a 2-D nonzero
    z = d[v, u]
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1)


def xyz_image(depth: NDArray[np.floating], intrinsics: CameraIntrinsics) -> NDArray[np.float32]:
    """(H, W, 3) camera-frame XYZ image (m); zeros where depth is missing."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    d = np.where(d > 0, d, 0.0).astype(np.float32)
    h, w = d.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - intrinsics.cx) * d / intrinsics.fx
    y = (v - intrinsics.cy) * d / intrinsics.fy
    return np.stack([x, y, d], axis=-1).astype(np.float32)


def image_positions(points_world: NDArray[np.floating], t_camera_world: FloatArray,
                    intrinsics: CameraIntrinsics) -> NDArray[np.float32]:
    """(N, 2) pixel (u, v) of world points seen by a camera at ``t_camera_world`` (the inverse
    of its pose), float32; points behind the camera get NaN."""
    uv, front = project(apply(t_camera_world, np.reshape(points_world, (-1, 3))), intrinsics)
    uv[~front] = np.nan
    return uv.astype(np.float32)


def project(points_camera: NDArray[np.floating], intrinsics: CameraIntrinsics,
            ) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Project (N, 3) camera-frame points to pixel (u, v); also a mask of points in front."""
    p = np.asarray(points_camera, dtype=np.float64)
    z = p[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = intrinsics.fx * p[:, 0] / zs + intrinsics.cx
    v = intrinsics.fy * p[:, 1] / zs + intrinsics.cy
    return np.stack([u, v], axis=1), front
