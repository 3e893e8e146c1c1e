"""Ray-cast RGB-D rendering of a layout with D435-like depth artefacts.

Open3D's ``RaycastingScene`` gives, per pixel, the depth along the optical axis, the hit
geometry (-> object id, 0 for the table and the room) and the surface normal. Colour is
Lambert + ambient shading with a cast shadow, a weak head light and a texture fixed to each
surface. Depth gets the artefacts of an active-stereo camera: Gaussian noise with sigma
growing with z^2, millimetre quantisation, missing depth at depth discontinuities, shadow
bands beside foreground objects (points hidden from a second, rectified view ``baseline_m``
to the right), random missing pixels and nothing beyond ``max_range_m``.

A renderer built with a :class:`TexturedLook` (scenes of appearance ``textured``) paints
each object's printed artwork (``artwork.paint``, in object-local surface coordinates found
from the hit point and, on bowls, mugs and bottles, the hit triangle's part), gives the
room's boxes their finishes (wood, carpet, concrete, paint, metal), shades round surfaces
with normals turned to the hit point's azimuth (no facets), adds Blinn-Phong highlights of
the overhead light and the head light on glossy surfaces, and adds the depth faults of
:class:`DepthFaultConfig`: holes on dark surfaces, under strong highlights and at grazing
angles, in blobs. Without one, rendering is exactly the plain renderer's (flat albedo per
surface with faint noise), random draw for random draw.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.simulation.artwork import FINISH_GLOSS, ArtworkConfig, paint, room_albedo
from rf_annotate_core.simulation.scene import SimObject, Slab, color_array
from rf_annotate_core.simulation.shapes import (
    NEW_KINDS,
    PART_BOTTOM,
    PART_HANDLE,
    PART_SIDE,
    PART_TOP,
    ROUND_KINDS,
    shape_mesh,
)
from rf_annotate_core.types import CameraIntrinsics, FloatArray

_LIGHT_DIRECTION = np.array([0.35, -0.25, 1.0]) / np.linalg.norm([0.35, -0.25, 1.0])
_CYLINDER_RESOLUTION = 64
_HEAD_SPECULAR = 0.5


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
class DepthFaultConfig:
    """Depth faults of a D435 on dark and glossy surfaces and at grazing angles (textured
    scenes; added to those of :class:`DepthNoiseConfig`).

    A pixel's chance to lose its depth combines three causes; the holes come in blobs about
    ``patch_px`` wide (a smooth random field per frame, thresholded by the chance).

    Attributes:
        dark_albedo: Below this albedo (luminance of the surface colour) depth starts to go
            missing.
        dark_dropout: Chance of a hole at albedo 0, growing linearly from 0 at
            ``dark_albedo``.
        glossy_threshold: A specular highlight stronger than this (share of white) blinds
            the stereo matcher.
        glossy_dropout: Chance of a hole under such a highlight.
        grazing_deg: Incidence angle (deg, 0 = facing the camera) beyond which depth goes
            missing.
        grazing_dropout: Chance of a hole at 90 degrees, growing linearly from 0 at
            ``grazing_deg``.
        patch_px: Size of the holes (px).
    """

    dark_albedo: float = 0.2
    dark_dropout: float = 0.75
    glossy_threshold: float = 0.3
    glossy_dropout: float = 0.9
    grazing_deg: float = 70.0
    grazing_dropout: float = 0.85
    patch_px: float = 5.0

    def __post_init__(self) -> None:
        problems = []
        for name in ('dark_dropout', 'glossy_dropout', 'grazing_dropout'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f'{name} = {getattr(self, name)} (need 0..1)')
        if not 0.0 < self.dark_albedo <= 1.0:
            problems.append(f'dark_albedo = {self.dark_albedo} (need 0 < a <= 1)')
        if not self.glossy_threshold > 0.0:
            problems.append(f'glossy_threshold = {self.glossy_threshold} (need > 0)')
        if not 0.0 <= self.grazing_deg < 90.0:
            problems.append(f'grazing_deg = {self.grazing_deg} (need 0 <= deg < 90)')
        if not 1.0 <= self.patch_px <= 64.0:
            problems.append(f'patch_px = {self.patch_px} (need 1..64)')
        if problems:
            msg = 'Impossible depth-fault parameters: ' + '; '.join(problems)
            raise ConfigError(msg)


@dataclass(frozen=True)
class TexturedLook:
    """What a renderer needs to draw a textured scene.

    Attributes:
        artwork: Artwork parameters (the room textures' contrast).
        depth_faults: Depth faults on dark and glossy surfaces and at grazing angles.
    """

    artwork: ArtworkConfig = field(default_factory=ArtworkConfig)
    depth_faults: DepthFaultConfig = field(default_factory=DepthFaultConfig)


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
                 color: ColorConfig = ColorConfig(),
                 textured: TexturedLook | None = None) -> None:
        """Build the ray-casting scene.

        Args:
            objects: Objects (their ids go into the id image).
            slabs: Surroundings (id 0).
            intrinsics: Pinhole intrinsics of the colour camera.
            depth_noise: Depth artefacts.
            color: Shading.
            textured: Paint artwork, room finishes and highlights and add the depth faults
                of a textured scene (None: the plain renderer).
        """
        import open3d as o3d

        self._o3d = o3d
        self.intrinsics = intrinsics
        self.depth_noise = depth_noise
        self.color_config = color
        self.textured = textured
        self._objects = list(objects)
        self._slabs = list(slabs)
        self._scene = o3d.t.geometry.RaycastingScene()
        ids, albedo, poses, kinds = [], [], [], []
        self._parts: list[NDArray[np.int8] | None] = []
        for obj in objects:
            mesh, parts = self._object_mesh(obj)
            self._add(mesh, obj.t_world_object)
            self._parts.append(parts)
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

    def _object_mesh(self, obj: SimObject) -> tuple[object, NDArray[np.int8] | None]:
        """Open3D mesh of an object and the part code of each triangle (revolved kinds)."""
        o3d = self._o3d
        if obj.kind == 'cuboid':
            return o3d.geometry.TriangleMesh.create_box(*obj.size).translate(
                -np.asarray(obj.size) / 2), None
        if obj.kind in NEW_KINDS:
            data = shape_mesh(obj.kind, obj.size)
            mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(data.vertices),
                                             o3d.utility.Vector3iVector(data.triangles))
            return mesh, data.parts
        return o3d.geometry.TriangleMesh.create_cylinder(
            radius=obj.size[0], height=obj.size[1], resolution=_CYLINDER_RESOLUTION,
            split=1), None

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

    def render(self, t_world_camera: FloatArray, rng: np.random.Generator,
               fault_rng: np.random.Generator | None = None) -> RenderedFrame:
        """Colour, measured depth, true depth and ids from the camera pose T_world_optical.

        Args:
            t_world_camera: (4, 4) pose of the colour optical frame in the world frame.
            rng: Random generator for the sensor noise of this frame.
            fault_rng: Random generator for the depth faults of a textured renderer
                (default: one spawned from ``rng``, leaving its draws as they are).
        """
        if self.textured is not None:
            return self._render_textured(t_world_camera, rng, fault_rng)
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

    def _local_points(self, points: FloatArray, geom: NDArray[np.int64],
                      ) -> tuple[FloatArray, NDArray[np.int64], list[tuple[int, int, int]]]:
        """Hit points in the frame of the geometry they hit, the order that sorts the pixels
        by geometry and the (geometry, start, end) runs of that order."""
        order = np.argsort(geom, kind='stable')
        sorted_geom = geom[order]
        sorted_points = points[order]
        local_sorted = np.empty_like(sorted_points)
        bounds = np.flatnonzero(np.diff(sorted_geom)) + 1
        runs = []
        for a, b in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [geom.size]])):
            inv = self._inv_poses[sorted_geom[a]]
            local_sorted[a:b] = _transform(sorted_points[a:b], inv[:3, :3], inv[:3, 3])
            runs.append((int(sorted_geom[a]), int(a), int(b)))
        local = np.empty_like(points)
        local[order] = local_sorted
        return local, order, runs

    def _texture(self, points: FloatArray, geom: NDArray[np.int64]) -> FloatArray:
        """Relative albedo variation fixed to each surface (wood grain on the table)."""
        local = self._local_points(points, geom)[0]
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

    # --- textured scenes ----------------------------------------------------------------

    def _render_textured(self, t_world_camera: FloatArray, rng: np.random.Generator,
                         fault_rng: np.random.Generator | None) -> RenderedFrame:
        look = self.textured
        assert look is not None
        h, w = self.intrinsics.height, self.intrinsics.width
        r, eye = t_world_camera[:3, :3], t_world_camera[:3, 3]
        dirs = _transform(self._dirs_cam, r)
        cast = self._cast(np.broadcast_to(eye, dirs.shape), dirs)
        depth = cast['t_hit'].astype(np.float64)
        hit = np.isfinite(depth)
        geom = np.where(hit, cast['geometry_ids'], len(self._ids) - 1).astype(np.int64)
        prim = np.where(hit, cast['primitive_ids'], 0).astype(np.int64)
        normals = cast['primitive_normals'].astype(np.float64)
        normals[np.einsum('nd,nd->n', normals, dirs) > 0] *= -1
        points = eye + dirs * np.where(hit, depth, 0.0)[:, None]
        surface = self._surfaces(points, geom, prim, normals)
        view = eye - points
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)
        color, spec = self._shade_textured(points, surface, geom, hit, view, rng)
        depth_true = np.where(hit, depth, 0.0).reshape(h, w)
        measured = self._measure_depth(depth_true, self._shadow_band(depth_true), rng)
        cos_incidence = np.abs(np.einsum('nd,nd->n', surface.normals, view))
        faults = self._fault_chance(surface.albedo, spec, cos_incidence, look.depth_faults)
        if fault_rng is None:
            fault_rng = rng.spawn(1)[0]
        holes = _blobs(faults.reshape(h, w), look.depth_faults.patch_px, fault_rng)
        measured = np.where(holes, 0.0, measured).astype(np.float32)
        return RenderedFrame(color, measured, depth_true.astype(np.float32),
                             self._ids[geom].reshape(h, w))

    def _surfaces(self, points: FloatArray, geom: NDArray[np.int64], prim: NDArray[np.int64],
                  normals: FloatArray) -> _Surface:
        """Albedo, gloss and shading normals of every pixel, surface by surface."""
        local, order, runs = self._local_points(points, geom)
        n = geom.size
        albedo = np.zeros((n, 3))
        gloss = np.zeros(n)
        shininess = np.full(n, 40.0)
        shading = normals.copy()
        n_objects = len(self._objects)
        contrast = self.textured.artwork.room_contrast if self.textured else 1.0
        for g, a, b in runs:
            idx = order[a:b]
            if g >= len(self._ids) - 1:
                continue
            pts = local[idx]
            if g < n_objects:
                obj = self._objects[g]
                albedo[idx], gloss[idx], shininess[idx] = self._object_surface(
                    obj, pts, prim[idx], g)
                if obj.kind in ROUND_KINDS:
                    shading[idx] = self._smooth_normals(g, pts, normals[idx], prim[idx])
            else:
                slab = self._slabs[g - n_objects]
                if slab.finish:
                    albedo[idx] = room_albedo(slab.finish, slab.color, pts, slab.pattern_seed,
                                              contrast)
                    gloss[idx], shininess[idx] = FINISH_GLOSS.get(slab.finish, (0.0, 10.0))
                else:
                    albedo[idx] = self._albedo[g]
        return _Surface(albedo, gloss, shininess, shading)

    def _object_surface(self, obj: SimObject, pts: FloatArray, prim: NDArray[np.int64],
                        g: int) -> tuple[FloatArray, float, float]:
        """Albedo (N, 3), gloss and shininess of an object's hit points (object frame)."""
        art = obj.artwork
        if art is None:
            return np.broadcast_to(self._albedo[g], (pts.shape[0], 3)), 0.0, 40.0
        parts = self._parts[g]
        if parts is not None:
            part = parts[prim]
        elif obj.kind == 'cylinder':
            half = obj.size[1] / 2
            part = np.where(pts[:, 2] > half - 1e-5, PART_TOP,
                            np.where(pts[:, 2] < -half + 1e-5, PART_BOTTOM, PART_SIDE))
        else:
            part = np.full(pts.shape[0], PART_SIDE)
        fine = _hash_noise(np.floor(pts / 0.004).astype(np.int64))
        grain = 1.0 + self.color_config.texture * 0.6 * fine
        albedo = paint(art, obj.kind, obj.size, pts, part.astype(np.int8)) * grain[:, None]
        return np.clip(albedo, 0.0, 1.0), art.gloss, art.shininess

    def _smooth_normals(self, g: int, pts: FloatArray, normals: FloatArray,
                        prim: NDArray[np.int64]) -> FloatArray:
        """World normals of a round object's facets turned round its axis to the hit point's
        azimuth (the normal of the smooth surface the facets approximate); handles keep
        theirs."""
        inv = self._inv_poses[g]
        n_local = _transform(normals, inv[:3, :3])
        phi = np.arctan2(pts[:, 1], pts[:, 0])
        c, s = np.cos(phi), np.sin(phi)
        radial = np.hypot(n_local[:, 0], n_local[:, 1]) * np.sign(
            n_local[:, 0] * c + n_local[:, 1] * s)
        smooth = np.stack([radial * c, radial * s, n_local[:, 2]], axis=1)
        parts = self._parts[g]
        if parts is not None:
            keep = parts[prim] == PART_HANDLE
            smooth[keep] = n_local[keep]
        rot = np.linalg.inv(inv[:3, :3])
        out = _transform(smooth, rot)
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)

    def _shade_textured(self, points: FloatArray, surface: _Surface, geom: NDArray[np.int64],
                        hit: NDArray[np.bool_], view: FloatArray,
                        rng: np.random.Generator) -> tuple[NDArray[np.uint8], FloatArray]:
        """Colour image and (H*W,) specular strength: Lambert + ambient + head light on the
        painted albedo, cast shadows, and Blinn-Phong highlights on glossy surfaces."""
        from scipy.ndimage import gaussian_filter

        cfg = self.color_config
        h, w = self.intrinsics.height, self.intrinsics.width
        normals = surface.normals
        sun = np.clip(_transform(normals, _LIGHT_DIRECTION[None])[:, 0], 0.0, None)
        lit = hit & (sun > 0)
        in_shadow = self._occluded_towards(points, lit, points + 10.0 * _LIGHT_DIRECTION)
        sun_vis = lit & ~in_shadow
        sun = np.where(in_shadow, sun * cfg.shadow, sun)
        head = np.clip(np.einsum('nd,nd->n', normals, view), 0.0, None)
        light = cfg.ambient + cfg.diffuse * sun + cfg.head_light * head
        rgb = surface.albedo * light[:, None]
        spec = np.zeros(geom.size)
        glossy = hit & (surface.gloss > 0)
        if glossy.any():
            spec[glossy] = self._specular(normals[glossy], view[glossy], sun_vis[glossy],
                                          surface.gloss[glossy], surface.shininess[glossy])
        rgb = rgb + spec[:, None]
        rgb = np.where(hit[:, None], rgb, 0.05)
        gain = self._vignette * (1.0 + rng.normal(0.0, cfg.exposure_jitter))
        img = gaussian_filter(rgb.reshape(h, w, 3) * 255.0, sigma=(0.5, 0.5, 0.0)) * gain
        img += rng.normal(0.0, cfg.pixel_noise, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8), spec

    def _specular(self, normals: FloatArray, view: FloatArray, sun_vis: NDArray[np.bool_],
                  gloss: FloatArray, shininess: FloatArray) -> FloatArray:
        """Blinn-Phong highlights of the overhead light (where it is not shadowed) and,
        ``_HEAD_SPECULAR`` as strong, of the head light (whose half vector is the view
        direction); both move over a surface as the camera moves."""
        half = view + _LIGHT_DIRECTION[None]
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-9)
        n_h = np.clip(np.einsum('nd,nd->n', normals, half), 0.0, 1.0)
        n_v = np.clip(np.einsum('nd,nd->n', normals, view), 0.0, 1.0)
        sun = np.where(sun_vis, n_h ** shininess, 0.0)
        head = _HEAD_SPECULAR * n_v ** (2.0 * shininess)
        return gloss * (sun + head)

    @staticmethod
    def _fault_chance(albedo: FloatArray, spec: FloatArray, cos_incidence: FloatArray,
                      cfg: DepthFaultConfig) -> FloatArray:
        """(N,) chance that a pixel loses its depth: dark albedo, strong highlight, grazing
        incidence (independent causes)."""
        lum = albedo @ np.array([0.2126, 0.7152, 0.0722])
        dark = cfg.dark_dropout * np.clip((cfg.dark_albedo - lum) / cfg.dark_albedo, 0.0, 1.0)
        glossy = np.where(spec > cfg.glossy_threshold, cfg.glossy_dropout, 0.0)
        grazing = np.zeros_like(lum)
        steep = cos_incidence < np.cos(np.radians(cfg.grazing_deg))
        angle = np.degrees(np.arccos(np.clip(cos_incidence[steep], 0.0, 1.0)))
        grazing[steep] = cfg.grazing_dropout * np.clip(
            (angle - cfg.grazing_deg) / (90.0 - cfg.grazing_deg), 0.0, 1.0)
        return 1.0 - (1.0 - dark) * (1.0 - glossy) * (1.0 - grazing)


@dataclass(frozen=True)
class _Surface:
    """Per-pixel surface properties of a textured frame: (N, 3) albedo in [0, 1], (N,)
    gloss and shininess, (N, 3) unit shading normals facing the camera (world)."""

    albedo: FloatArray
    gloss: FloatArray
    shininess: FloatArray
    normals: FloatArray


def _blobs(chance: FloatArray, patch_px: float, rng: np.random.Generator,
           ) -> NDArray[np.bool_]:
    """(H, W) holes: a smooth random field with uniform marginals, below ``chance``.

    A coarse grid of standard normals (one every ``patch_px`` pixels, randomly offset) is
    interpolated bilinearly and divided by the interpolation's standard deviation, so every
    pixel's value is standard normal; its normal CDF is uniform, and a pixel is a hole with
    probability ``chance`` while neighbours within a patch tend to agree. The field is only
    evaluated where ``chance`` > 0.
    """
    from scipy.special import ndtr

    h, w = chance.shape
    gy, gx = int(np.ceil(h / patch_px)) + 2, int(np.ceil(w / patch_px)) + 2
    grid = rng.normal(size=(gy, gx))
    oy, ox = rng.random(2)
    holes = np.zeros(chance.shape, dtype=bool)
    rows, cols = np.nonzero(chance > 0)
    if rows.size == 0:
        return holes
    y, x = rows / patch_px + oy, cols / patch_px + ox
    y0, x0 = np.floor(y).astype(np.int64), np.floor(x).astype(np.int64)
    fy, fx = y - y0, x - x0
    field = ((grid[y0, x0] * (1 - fx) + grid[y0, x0 + 1] * fx) * (1 - fy)
             + (grid[y0 + 1, x0] * (1 - fx) + grid[y0 + 1, x0 + 1] * fx) * fy)
    std = np.sqrt(((1 - fy) ** 2 + fy ** 2) * ((1 - fx) ** 2 + fx ** 2))
    holes[rows, cols] = ndtr(field / std) < chance[rows, cols]
    return holes
