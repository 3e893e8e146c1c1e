"""Ray-cast RGB-D rendering of a layout with D435-like depth artefacts.

Open3D's ``RaycastingScene`` gives, per pixel, the depth along the optical axis, the hit
geometry (-> object id, 0 for the table and the room) and the surface normal. Colour is
Lambert + ambient shading with a cast shadow, a weak head light and a texture fixed to each
surface. Depth gets the artefacts of an active-stereo camera: Gaussian noise with sigma
growing with z^2, millimetre quantisation, missing depth at depth discontinuities, shadow
bands beside foreground objects (points hidden from a second, rectified view ``baseline_m``
to the right), random missing pixels and nothing beyond ``max_range_m``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.simulation.scene import SimObject, Slab, color_array
from rf_annotate_core.types import CameraIntrinsics, FloatArray

_LIGHT_DIRECTION = np.array([0.35, -0.25, 1.0]) / np.linalg.norm([0.35, -0.25, 1.0])
_CYLINDER_RESOLUTION = 64


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Depth artefacts of a D435-like active-stereo camera.

    Attributes:
        sigma_at_1m_m: Noise standard deviation at 1 m (m); sigma(z) = sigma_at_1m_m * z^2.
        quantum_m: Output quantisation (m).
        min_range_m: Nearer depth is missing (m).
        max_range_m: Farther depth is missing (m).
        baseline_m: Offset of the second view that casts shadow bands (m, along +x).
        edge_jump_m: A 3x3 depth range above this marks a discontinuity (m).
        edge_dropout: Probability that a pixel at a discontinuity has no depth.
        edge_flying: Probability that it gets a depth between the near and far side instead.
        random_dropout: Probability that any pixel has no depth.
        noise_correlation_px: Spatial correlation of the noise (Gaussian sigma, px).
    """

    sigma_at_1m_m: float = 0.0015
    quantum_m: float = 0.001
    min_range_m: float = 0.17
    max_range_m: float = 3.0
    baseline_m: float = 0.05
    edge_jump_m: float = 0.02
    edge_dropout: float = 0.6
    edge_flying: float = 0.15
    random_dropout: float = 0.005
    noise_correlation_px: float = 0.8


@dataclass(frozen=True)
class ColorConfig:
    """Shading of the colour image.

    Attributes:
        ambient: Ambient light share.
        diffuse: Share of the overhead directional light.
        head_light: Share of a light at the camera.
        shadow: Remaining share of the directional light in cast shadows.
        texture: Amplitude of the surface texture (relative).
        pixel_noise: Standard deviation of the sensor noise (0-255 levels).
        exposure_jitter: Relative frame-to-frame gain change of the auto exposure.
        vignetting: Brightness falls as 1 / (1 + vignetting * r^2), r = tan(off-axis angle).
    """

    ambient: float = 0.38
    diffuse: float = 0.55
    head_light: float = 0.15
    shadow: float = 0.35
    texture: float = 0.05
    pixel_noise: float = 1.2
    exposure_jitter: float = 0.01
    vignetting: float = 0.35


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered view.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 measured depth along the optical axis (m), 0 = no data.
        depth_true: (H, W) float32 noise-free depth (m), 0 where no surface.
        ids: (H, W) uint8 object ids, 0 for the table and the room.
    """

    color: NDArray[np.uint8]
    depth: NDArray[np.float32]
    depth_true: NDArray[np.float32]
    ids: NDArray[np.uint8]


def depth_sigma(z_m: NDArray[np.floating] | float, config: DepthNoiseConfig) -> FloatArray:
    """Depth noise standard deviation (m) at depth ``z_m`` (m): sigma_1m * z^2."""
    return np.asarray(config.sigma_at_1m_m * np.square(z_m), dtype=np.float64)


def _transform(points: FloatArray, r: FloatArray, t: FloatArray | None = None) -> FloatArray:
    """(N, 3) points @ r.T + t without BLAS (its threads stall on a busy machine)."""
    out = np.einsum('nj,ij->ni', points, r)
    return out if t is None else out + t


def _hash_noise(cells: NDArray[np.int64]) -> FloatArray:
    """Deterministic noise in [-1, 1] per integer 3-D cell, (N, 3) -> (N,)."""
    h = (cells[:, 0] * 73856093) ^ (cells[:, 1] * 19349663) ^ (cells[:, 2] * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(np.float64) / 32767.5 - 1.0


class Renderer:
    """Renders colour, depth and instance ids of a static layout from any camera pose."""

    def __init__(self, objects: Sequence[SimObject], slabs: Sequence[Slab],
                 intrinsics: CameraIntrinsics, *,
                 depth_noise: DepthNoiseConfig = DepthNoiseConfig(),
                 color: ColorConfig = ColorConfig()) -> None:
        """Build the ray-casting scene.

        Args:
            objects: Objects (their ids go into the id image).
            slabs: Surroundings (id 0).
            intrinsics: Pinhole intrinsics of the colour camera.
            depth_noise: Depth artefacts.
            color: Shading.
        """
        import open3d as o3d

        self._o3d = o3d
        self.intrinsics = intrinsics
        self.depth_noise = depth_noise
        self.color_config = color
        self._scene = o3d.t.geometry.RaycastingScene()
        ids, albedo, poses, kinds = [], [], [], []
        for obj in objects:
            self._add(self._object_mesh(obj), obj.t_world_object)
            ids.append(obj.id)
            albedo.append(obj.color)
            poses.append(obj.t_world_object)
            kinds.append(0)
        for slab in slabs:
            self._add(o3d.geometry.TriangleMesh.create_box(*slab.size).translate(
                -np.asarray(slab.size) / 2), slab.t_world_box)
            ids.append(0)
            albedo.append(slab.color)
            poses.append(slab.t_world_box)
            kinds.append(1 if slab.name in ('table', 'leg') else 2)
        self._ids = np.asarray([*ids, 0], dtype=np.uint8)
        self._albedo = np.vstack([color_array(albedo), [[0.0, 0.0, 0.0]]])
        self._inv_poses = np.stack([*(np.linalg.inv(p) for p in poses), np.eye(4)])
        self._kinds = np.asarray([*kinds, 2])
        u = np.arange(intrinsics.width, dtype=np.float64)
        v = np.arange(intrinsics.height, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        self._dirs_cam = np.stack([(uu - intrinsics.cx) / intrinsics.fx,
                                   (vv - intrinsics.cy) / intrinsics.fy,
                                   np.ones_like(uu)], axis=-1).reshape(-1, 3)
        radius2 = (np.square(self._dirs_cam[:, :2]).sum(axis=1)).reshape(uu.shape)
        self._vignette = (1.0 / (1.0 + color.vignetting * radius2))[..., None]

    def _object_mesh(self, obj: SimObject) -> object:
        o3d = self._o3d
        if obj.kind == 'cuboid':
            return o3d.geometry.TriangleMesh.create_box(*obj.size).translate(
                -np.asarray(obj.size) / 2)
        return o3d.geometry.TriangleMesh.create_cylinder(
            radius=obj.size[0], height=obj.size[1], resolution=_CYLINDER_RESOLUTION, split=1)

    def _add(self, mesh: object, pose: FloatArray) -> None:
        legacy = mesh.transform(pose)  # type: ignore[attr-defined]
        self._scene.add_triangles(self._o3d.t.geometry.TriangleMesh.from_legacy(legacy))

    def _cast(self, origins: FloatArray, directions: FloatArray) -> dict[str, NDArray]:
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        result = self._scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        return {k: v.numpy() for k, v in result.items()}

    def geometry(self, t_world_camera: FloatArray) -> tuple[FloatArray, NDArray[np.uint8],
                                                            FloatArray, NDArray[np.int64]]:
        """Noise-free ray cast from a camera pose.

        Returns:
            (H*W,) depth along the optical axis (m, inf where nothing is hit), (H*W,) object
            ids, (H*W, 3) unit world normals facing the camera, (H*W,) geometry index (the
            last index means nothing was hit).
        """
        depth, geom, normals, _ = self._view(t_world_camera)
        return depth, self._ids[geom], normals, geom

    def _view(self, t_world_camera: FloatArray) -> tuple[FloatArray, NDArray[np.int64],
                                                         FloatArray, FloatArray]:
        r, eye = t_world_camera[:3, :3], t_world_camera[:3, 3]
        dirs = _transform(self._dirs_cam, r)
        hit = self._cast(np.broadcast_to(eye, dirs.shape), dirs)
        depth = hit['t_hit'].astype(np.float64)
        found = np.isfinite(depth)
        geom = np.where(found, hit['geometry_ids'], len(self._ids) - 1).astype(np.int64)
        normals = hit['primitive_normals'].astype(np.float64)
        normals[np.einsum('nd,nd->n', normals, dirs) > 0] *= -1
        points = eye + dirs * np.where(found, depth, 0.0)[:, None]
        return depth, geom, normals, points

    def render(self, t_world_camera: FloatArray, rng: np.random.Generator) -> RenderedFrame:
        """Colour, measured depth, true depth and ids from the camera pose T_world_optical.

        Args:
            t_world_camera: (4, 4) pose of the colour optical frame in the world frame.
            rng: Random generator for the sensor noise of this frame.
        """
        h, w = self.intrinsics.height, self.intrinsics.width
        depth, geom, normals, points = self._view(t_world_camera)
        hit = np.isfinite(depth)
        color = self._shade(points, normals, geom, hit, t_world_camera, rng)
        depth_true = np.where(hit, depth, 0.0).reshape(h, w)
        shadowed = self._shadow_band(depth_true)
        measured = self._measure_depth(depth_true, shadowed, rng)
        return RenderedFrame(color, measured, depth_true.astype(np.float32),
                             self._ids[geom].reshape(h, w))

    def _occluded_towards(self, points: FloatArray, hit: NDArray[np.bool_],
                          targets: FloatArray) -> NDArray[np.bool_]:
        """For hit points: is the segment to ``targets`` blocked (beyond 3 mm of the point)."""
        out = np.zeros(points.shape[0], dtype=bool)
        idx = np.flatnonzero(hit)
        if idx.size == 0:
            return out
        end = targets[idx] if targets.ndim == 2 else np.broadcast_to(targets, (idx.size, 3))
        seg = end - points[idx]
        unit = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-9)[:, None]
        start = points[idx] + 0.003 * unit
        rays = np.concatenate([start, end - start], axis=1).astype(np.float32)
        blocked = self._scene.test_occlusions(self._o3d.core.Tensor.from_numpy(rays), tnear=0.0,
                                              tfar=1.0)
        out[idx] = blocked.numpy()
        return out

    def _shadow_band(self, depth_true: FloatArray) -> NDArray[np.bool_]:
        """Pixels hidden from a second view ``baseline_m`` to the right (stereo shadow).

        In the rectified second view a pixel at column u and depth z lands at
        u - f b / z; it is hidden when some pixel to its right lands further left.

        Args:
            depth_true: (H, W) noise-free depth (m), 0 where nothing is hit.
        """
        disparity = np.where(depth_true > 0, self.intrinsics.fx * self.depth_noise.baseline_m
                             / np.where(depth_true > 0, depth_true, 1.0), 0.0)
        landing = np.arange(depth_true.shape[1], dtype=np.float64)[None, :] - disparity
        right_min = np.minimum.accumulate(landing[:, ::-1], axis=1)[:, ::-1]
        hidden = np.zeros(depth_true.shape, dtype=bool)
        hidden[:, :-1] = landing[:, :-1] > right_min[:, 1:]
        return hidden & (depth_true > 0)

    def _measure_depth(self, depth_true: FloatArray, shadowed: NDArray[np.bool_],
                       rng: np.random.Generator) -> NDArray[np.float32]:
        from scipy.ndimage import gaussian_filter, maximum_filter, minimum_filter

        cfg = self.depth_noise
        z = depth_true
        unit = rng.normal(size=z.shape)
        if cfg.noise_correlation_px > 0:
            unit = gaussian_filter(unit, cfg.noise_correlation_px)
            unit /= max(float(unit.std()), 1e-12)
        noisy = z + unit * depth_sigma(z, cfg)
        near = minimum_filter(np.where(z > 0, z, 10.0), size=3)
        far = maximum_filter(z, size=3)
        edge = (far - near > cfg.edge_jump_m) & (z > 0)
        draw = rng.random(z.shape)
        flying = edge & (draw >= cfg.edge_dropout) & (draw < cfg.edge_dropout + cfg.edge_flying)
        noisy = np.where(flying, near + rng.random(z.shape) * (far - near), noisy)
        noisy = np.round(noisy / cfg.quantum_m) * cfg.quantum_m
        missing = ((z <= 0) | (noisy < cfg.min_range_m) | (noisy > cfg.max_range_m) | shadowed
                   | (edge & (draw < cfg.edge_dropout))
                   | (rng.random(z.shape) < cfg.random_dropout))
        return np.where(missing, 0.0, noisy).astype(np.float32)

    def _texture(self, points: FloatArray, geom: NDArray[np.int64]) -> FloatArray:
        """Relative albedo variation fixed to each surface (wood grain on the table)."""
        order = np.argsort(geom, kind='stable')
        sorted_geom = geom[order]
        sorted_points = points[order]
        local_sorted = np.empty_like(sorted_points)
        bounds = np.flatnonzero(np.diff(sorted_geom)) + 1
        for a, b in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [geom.size]])):
            inv = self._inv_poses[sorted_geom[a]]
            local_sorted[a:b] = _transform(sorted_points[a:b], inv[:3, :3], inv[:3, 3])
        local = np.empty_like(points)
        local[order] = local_sorted
        kinds = self._kinds[geom]
        fine = _hash_noise(np.floor(local / 0.004).astype(np.int64))
        coarse = _hash_noise(np.floor(local / 0.03).astype(np.int64) + 7919)
        grain = np.sin(2 * np.pi * local[:, 0] / 0.011 + 2.5 * np.sin(local[:, 1] / 0.05))
        tex = np.where(kinds == 1, 0.6 * grain + 0.4 * fine, 0.6 * fine + 0.4 * coarse)
        tex = np.where(kinds == 2, 0.3 * fine, tex)
        return 1.0 + self.color_config.texture * tex

    def _shade(self, points: FloatArray, normals: FloatArray, geom: NDArray[np.int64],
               hit: NDArray[np.bool_], t_world_camera: FloatArray,
               rng: np.random.Generator) -> NDArray[np.uint8]:
        from scipy.ndimage import gaussian_filter

        cfg = self.color_config
        h, w = self.intrinsics.height, self.intrinsics.width
        sun = np.clip(_transform(normals, _LIGHT_DIRECTION[None])[:, 0], 0.0, None)
        lit = hit & (sun > 0)
        in_shadow = self._occluded_towards(points, lit, points + 10.0 * _LIGHT_DIRECTION)
        sun = np.where(in_shadow, sun * cfg.shadow, sun)
        view = t_world_camera[:3, 3] - points
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)
        head = np.clip(np.einsum('nd,nd->n', normals, view), 0.0, None)
        light = cfg.ambient + cfg.diffuse * sun + cfg.head_light * head
        rgb = self._albedo[geom] * (light * self._texture(points, geom))[:, None]
        rgb = np.where(hit[:, None], rgb, 0.05)
        gain = self._vignette * (1.0 + rng.normal(0.0, cfg.exposure_jitter))
        img = gaussian_filter(rgb.reshape(h, w, 3) * 255.0, sigma=(0.5, 0.5, 0.0)) * gain
        img += rng.normal(0.0, cfg.pixel_noise, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)
