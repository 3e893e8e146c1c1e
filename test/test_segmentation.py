"""Tests of the segmenter registry and the classical RGB-D segmenter on ray-cast tabletops.

The helpers at the top (``Box``, ``Cylinder``, ``Tabletop``) render small synthetic scenes with
known objects; the registration and reprojection tests import them too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pytest
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import apply, invert, look_at
from rf_annotate_core.segmentation import (
    SEGMENTERS,
    ClassicalConfig,
    ClassicalSegmenter,
    Segmenter,
    fit_support_plane,
    make_segmenter,
    register_segmenter,
)
from rf_annotate_core.types import CameraIntrinsics, RGBDFrame

LIGHT = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])


@dataclass(frozen=True)
class Box:
    """A cuboid standing on z = base (world, z up), turned by yaw about its vertical axis."""

    size: tuple[float, float, float]
    xy: tuple[float, float]
    colour: tuple[float, float, float]
    yaw: float = 0.0
    base: float = 0.0

    def mesh(self) -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh.create_box(*self.size)
        m.translate((-self.size[0] / 2, -self.size[1] / 2, 0.0))
        m.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, self.yaw)),
                 center=(0.0, 0.0, 0.0))
        m.translate((*self.xy, self.base))
        return m

    @property
    def centre(self) -> NDArray[np.float64]:
        return np.array([*self.xy, self.base + self.size[2] / 2])


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder standing on z = base."""

    radius: float
    height: float
    xy: tuple[float, float]
    colour: tuple[float, float, float]
    base: float = 0.0

    def mesh(self) -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh.create_cylinder(self.radius, self.height, resolution=64)
        m.translate((*self.xy, self.base + self.height / 2))
        return m

    @property
    def centre(self) -> NDArray[np.float64]:
        return np.array([*self.xy, self.base + self.height / 2])


class Tabletop:
    """A table top (z = 0) with objects, ray-cast into RGB-D frames; object k has label k."""

    def __init__(self, objects: list[Box | Cylinder], *, wall_y: float | None = None,
                 table_colour: tuple[float, float, float] = (0.55, 0.45, 0.35)) -> None:
        self.objects = objects
        self.scene = o3d.t.geometry.RaycastingScene()
        table = o3d.geometry.TriangleMesh.create_box(1.6, 1.2, 0.02)
        table.translate((-0.8, -0.6, -0.02))
        meshes = [table]
        if wall_y is not None:
            wall = o3d.geometry.TriangleMesh.create_box(3.0, 0.02, 1.5)
            wall.translate((-1.5, wall_y, -0.5))
            meshes.append(wall)
        self.n_background = len(meshes)
        meshes += [o.mesh() for o in objects]
        for m in meshes:
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
        self.albedo = np.array([table_colour] * self.n_background
                               + [o.colour for o in objects] + [(0.0, 0.0, 0.0)])

    def render(self, t_world_camera: NDArray[np.float64], intrinsics: CameraIntrinsics, *,
               index: int = 0, seed: int = 0, noise: bool = True,
               ) -> tuple[RGBDFrame, NDArray[np.int32]]:
        """The frame seen from ``t_world_camera`` and its (H, W) ground-truth labels."""
        rng = np.random.default_rng([seed, index])
        k = o3d.core.Tensor(intrinsics.k, dtype=o3d.core.float64)
        rays = self.scene.create_rays_pinhole(k, o3d.core.Tensor(invert(t_world_camera)),
                                              intrinsics.width, intrinsics.height)
        hit = self.scene.cast_rays(rays)
        t = hit['t_hit'].numpy()
        r = rays.numpy()
        found = np.isfinite(t)
        pts = r[..., :3] + r[..., 3:] * np.where(found, t, 0.0)[..., None]
        z = np.where(found, apply(invert(t_world_camera), pts.reshape(-1, 3))[:, 2]
                     .reshape(t.shape), 0.0)
        geom = np.where(found, hit['geometry_ids'].numpy().astype(np.int64), -1)
        labels = np.where(geom >= self.n_background, geom - self.n_background + 1, 0)
        shade = 0.35 + 0.65 * np.abs(hit['primitive_normals'].numpy() @ LIGHT)
        rgb = self.albedo[geom] * shade[..., None] * 255.0
        if noise:
            rgb += rng.normal(0.0, 2.0, rgb.shape)
            z = z + rng.normal(0.0, 1.0, z.shape) * 0.0015 * z * z
            z = np.round(z * 1000.0) / 1000.0
            edge = np.zeros(z.shape, dtype=bool)
            edge[:, 1:] |= geom[:, 1:] != geom[:, :-1]
            edge[1:] |= geom[1:] != geom[:-1]
            z[(edge & (rng.random(z.shape) < 0.5)) | (rng.random(z.shape) < 0.005)] = 0.0
        frame = RGBDFrame(index, index * 66_666_667,
                          np.clip(rgb, 0, 255).astype(np.uint8), z.astype(np.float32),
                          intrinsics, t_world_camera, t_world_camera)
        return frame, labels.astype(np.int32)


def intrinsics(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """D435-like pinhole intrinsics (615 px focal length at 480 rows)."""
    f = 615.0 * height / 480.0
    return CameraIntrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def camera_at(azimuth: float, *, distance: float = 0.8, elevation: float = 0.9,
              target: tuple[float, float, float] = (0.0, 0.0, 0.05)) -> NDArray[np.float64]:
    """Optical-frame pose on a sphere around ``target`` (angles in radians)."""
    eye = distance * np.array([np.cos(elevation) * np.cos(azimuth),
                               np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return look_at(eye + np.asarray(target), np.asarray(target))


def iou(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def best_iou(pred: NDArray[np.int32], truth: NDArray[np.bool_]) -> float:
    """IoU of ``truth`` with the predicted instance overlapping it most."""
    ids, counts = np.unique(pred[truth & (pred > 0)], return_counts=True)
    if ids.size == 0:
        return 0.0
    return iou(pred == ids[np.argmax(counts)], truth)


RED, GREEN, BLUE, YELLOW = (0.8, 0.15, 0.1), (0.15, 0.7, 0.2), (0.15, 0.25, 0.8), (0.85, 0.8, 0.1)


# -- registry ----------------------------------------------------------------------------------

def test_make_segmenter_builds_the_classical_segmenter_with_options() -> None:
    seg = make_segmenter('classical', depth_cutoff_m=1.2)
    assert isinstance(seg, ClassicalSegmenter)
    assert isinstance(seg, Segmenter)
    assert seg.name == 'classical'
    assert seg.config.depth_cutoff_m == 1.2


def test_make_segmenter_names_the_known_segmenters_for_an_unknown_name() -> None:
    with pytest.raises(ConfigError, match=r"Unknown segmenter 'maskrcnn'.*classical"):
        make_segmenter('maskrcnn')


def test_make_segmenter_rejects_an_unknown_option_naming_it() -> None:
    with pytest.raises(ConfigError, match='depth_cut_off'):
        make_segmenter('classical', depth_cut_off=1.0)


def test_register_segmenter_decorator_adds_a_factory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr('rf_annotate_core.segmentation.base.SEGMENTERS', dict(SEGMENTERS))

    @register_segmenter('constant')
    class Constant:
        name = 'constant'

        def __init__(self, value: int = 1) -> None:
            self.value = value

        def segment(self, frame: RGBDFrame) -> NDArray[np.int32]:
            return np.full(frame.depth.shape, self.value, dtype=np.int32)

    seg = make_segmenter('constant', value=3)
    frame, _ = Tabletop([]).render(camera_at(0.0), intrinsics(32, 24), noise=False)
    assert int(seg.segment(frame)[0, 0]) == 3
    assert 'constant' not in SEGMENTERS


def test_register_segmenter_rejects_a_name_that_is_not_an_identifier() -> None:
    with pytest.raises(ConfigError, match='identifier'):
        register_segmenter('two words', ClassicalSegmenter)


def test_classical_config_rejects_a_non_positive_cutoff() -> None:
    with pytest.raises(ConfigError, match='depth_cutoff_m'):
        ClassicalConfig(depth_cutoff_m=0.0)


# -- support plane -----------------------------------------------------------------------------

def test_fit_support_plane_recovers_a_known_tilted_plane_from_noisy_depth() -> None:
    intr = intrinsics(320, 240)
    normal = np.array([0.1, -0.8, -0.5])
    normal /= np.linalg.norm(normal)
    offset = 0.7
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    depth = -offset / (rays @ normal)
    rng = np.random.default_rng(3)
    depth = (depth + rng.normal(0.0, 0.0015, depth.shape) * depth**2).astype(np.float32)
    valid = (depth > 0) & (depth < 1.5)
    plane = fit_support_plane(depth, valid, intr, np.eye(4), ClassicalConfig(up_world=None))
    assert plane is not None
    np.testing.assert_allclose(plane.normal, normal, atol=np.deg2rad(0.5))
    assert plane.offset == pytest.approx(offset, abs=0.002)
    assert plane.inlier_fraction > 0.95


# -- segmentation ------------------------------------------------------------------------------

def test_segment_of_a_frame_without_depth_is_all_background() -> None:
    frame, _ = Tabletop([]).render(camera_at(0.0), intrinsics(64, 48), noise=False)
    empty = RGBDFrame(0, 0, frame.color, np.zeros_like(frame.depth), frame.intrinsics,
                      frame.t_world_camera, frame.t_world_antenna)
    labels = ClassicalSegmenter().segment(empty)
    assert labels.shape == (48, 64)
    assert labels.dtype == np.int32
    assert not labels.any()


def test_segment_rejects_colour_and_depth_of_different_sizes() -> None:
    frame, _ = Tabletop([]).render(camera_at(0.0), intrinsics(64, 48), noise=False)
    bad = RGBDFrame(0, 0, frame.color[:10], frame.depth, frame.intrinsics,
                    frame.t_world_camera, frame.t_world_antenna)
    with pytest.raises(ConfigError, match='same size'):
        ClassicalSegmenter().segment(bad)


def test_free_objects_are_each_found_with_iou_above_0_9() -> None:
    scene = Tabletop([Box((0.12, 0.08, 0.10), (-0.15, 0.05), RED, yaw=0.4),
                      Cylinder(0.04, 0.15, (0.1, 0.12), GREEN),
                      Box((0.06, 0.06, 0.06), (0.05, -0.15), BLUE, yaw=-0.2)])
    seg = ClassicalSegmenter()
    for azimuth in (0.3, 2.0, 4.0):
        frame, truth = scene.render(camera_at(azimuth), intrinsics(), index=int(azimuth * 10))
        labels = seg.segment(frame)
        assert int(labels.max()) == 3
        for k in (1, 2, 3):
            assert best_iou(labels, truth == k) > 0.9, (azimuth, k)
        assert not labels[truth == 0].sum() > 0.01 * (truth > 0).sum()


def test_touching_boxes_of_different_colours_with_coplanar_tops_are_split() -> None:
    scene = Tabletop([Box((0.10, 0.10, 0.08), (-0.05, 0.0), RED),
                      Box((0.10, 0.10, 0.08), (0.05, 0.0), BLUE)])
    frame, truth = scene.render(camera_at(-1.2, elevation=1.0), intrinsics())
    labels = ClassicalSegmenter().segment(frame)
    assert best_iou(labels, truth == 1) > 0.85
    assert best_iou(labels, truth == 2) > 0.85
    assert labels[truth == 1].max() != labels[truth == 2].max()


def test_touching_cylinders_of_the_same_colour_are_split_at_their_concave_seam() -> None:
    scene = Tabletop([Cylinder(0.04, 0.12, (0.0, -0.04), GREEN),
                      Cylinder(0.04, 0.12, (0.0, 0.04), GREEN)])
    frame, truth = scene.render(camera_at(0.2, elevation=0.6), intrinsics())
    labels = ClassicalSegmenter().segment(frame)
    assert best_iou(labels, truth == 1) > 0.85
    assert best_iou(labels, truth == 2) > 0.85


def test_a_box_stacked_on_a_larger_box_of_the_same_colour_is_split_from_it() -> None:
    scene = Tabletop([Box((0.20, 0.16, 0.08), (0.0, 0.0), YELLOW, yaw=0.3),
                      Box((0.08, 0.06, 0.06), (0.01, 0.0), YELLOW, yaw=0.7, base=0.08)])
    frame, truth = scene.render(camera_at(0.9, elevation=0.8), intrinsics())
    labels = ClassicalSegmenter().segment(frame)
    assert best_iou(labels, truth == 1) > 0.85
    assert best_iou(labels, truth == 2) > 0.85


def test_a_cylinder_standing_on_a_box_of_its_hue_is_cut_off_above_the_top_face() -> None:
    # At 224x168 the crease at the cylinder's foot fades where its sides meet the top face,
    # and the two shades of green leave no colour edge: only the top face's height cuts.
    scene = Tabletop([Box((0.12, 0.10, 0.10), (0.0, 0.0), (0.15, 0.35, 0.18), yaw=0.3),
                      Cylinder(0.03, 0.16, (0.01, 0.0), (0.30, 0.62, 0.35), base=0.10)])
    frame, truth = scene.render(camera_at(1.6, elevation=0.5, distance=0.9), intrinsics(224, 168))
    merged = ClassicalSegmenter(ClassicalConfig(stand_margin_m=0.0)).segment(frame)
    assert best_iou(merged, truth == 1) < 0.7  # without the cut: one instance
    labels = ClassicalSegmenter().segment(frame)
    assert best_iou(labels, truth == 1) > 0.9
    assert best_iou(labels, truth == 2) > 0.9


def test_a_taller_box_beside_a_lower_one_is_not_cut_at_the_lower_top() -> None:
    # Same colour, front faces coplanar: one instance either way (a documented limit). The
    # tall box rises above the low top face but beside it, so it must not be cut there.
    scene = Tabletop([Box((0.12, 0.10, 0.06), (-0.06, 0.0), GREEN),
                      Box((0.08, 0.10, 0.16), (0.04, 0.0), GREEN)])
    for azimuth in (-1.2, 2.0):
        frame, _ = scene.render(camera_at(azimuth, elevation=0.8), intrinsics(224, 168))
        labels = ClassicalSegmenter().segment(frame)
        uncut = ClassicalSegmenter(ClassicalConfig(stand_margin_m=0.0)).segment(frame)
        assert np.array_equal(labels, uncut)


def test_a_wall_behind_the_table_is_background() -> None:
    scene = Tabletop([Box((0.10, 0.10, 0.10), (0.0, 0.0), RED)], wall_y=0.45)
    frame, truth = scene.render(camera_at(-np.pi / 2, distance=0.9, elevation=0.5),
                                intrinsics(), seed=1)
    labels = ClassicalSegmenter().segment(frame)
    assert int(labels.max()) == 1
    assert best_iou(labels, truth == 1) > 0.9


def test_depth_beyond_the_cutoff_is_ignored() -> None:
    scene = Tabletop([Box((0.10, 0.10, 0.10), (0.0, 0.0), RED)])
    frame, _ = scene.render(camera_at(0.0, distance=1.0), intrinsics(), seed=2)
    assert not ClassicalSegmenter(ClassicalConfig(depth_cutoff_m=0.6)).segment(frame).any()


# -- reduced-resolution segmentation -----------------------------------------------------------

def test_a_decimated_frame_projects_world_points_to_the_sampled_pixels() -> None:
    from rf_annotate_core.geometry import project
    from rf_annotate_core.segmentation import decimate_frame

    scene = Tabletop([Box((0.10, 0.10, 0.10), (0.0, 0.0), RED)])
    frame, _ = scene.render(camera_at(0.3), intrinsics())
    small = decimate_frame(frame, 2)
    assert small.depth.shape == (240, 320)
    assert small.color.shape == (240, 320, 3)
    np.testing.assert_array_equal(small.depth, frame.depth[1::2, 1::2])
    point = np.array([[0.03, -0.02, 0.7]])
    full_uv = project(point, frame.intrinsics)[0][0]
    small_uv = project(point, small.intrinsics)[0][0]
    np.testing.assert_allclose(2 * small_uv + 1, full_uv, atol=1e-9)


def test_a_decimated_sample_without_depth_takes_its_blocks_where_they_agree() -> None:
    from rf_annotate_core.segmentation import decimate_frame
    from rf_annotate_core.types import CameraIntrinsics, RGBDFrame

    full = np.zeros((4, 6), dtype=np.float32)  # three 2x2 blocks a row, centres at (1, 1)
    full[0, 0], full[0, 1] = 0.600, 0.605  # block (0, 0): two agree within 1 cm
    full[0, 2] = 0.700  # block (0, 1): one pixel alone
    full[0, 4], full[1, 4] = 0.500, 0.530  # block (0, 2): two that disagree
    full[3, 3] = 0.800  # block (1, 1): its centre has depth
    full[2, 0] = np.nan
    full[2, 1] = full[3, 0] = 0.650  # block (1, 0): two agree, a NaN beside them
    frame = RGBDFrame(0, 0, np.zeros((4, 6, 3), np.uint8), full,
                      CameraIntrinsics(5.0, 5.0, 2.5, 1.5, 6, 4), np.eye(4), np.eye(4))
    plain = decimate_frame(frame, 2).depth
    np.testing.assert_array_equal(plain, full[1::2, 1::2])
    filled = decimate_frame(frame, 2, fill_within_m=0.01).depth
    want = full[1::2, 1::2].copy()
    want[0, 0] = 0.600  # the first of the block's pixels with depth, in row order
    want[1, 0] = 0.650
    np.testing.assert_array_equal(filled, want)
    assert filled.dtype == np.float32


def reference_upsample(labels, frame, small, step):
    """Joint upsampling written out per pixel: the four samples around each pixel, the one
    closest in depth (1 cm units) and colour (60 units of summed |RGB|) where they differ."""
    depth = frame.depth.astype(np.float32)
    colour = frame.color.astype(np.float32)
    h, w = depth.shape
    hs, ws = labels.shape
    out = np.zeros((h, w), dtype=labels.dtype)
    for v in range(h):
        for u in range(w):
            r = min(max((v - step // 2) // step, 0), hs - 1)
            c = min(max((u - step // 2) // step, 0), ws - 1)
            corners = [(r, c), (r, min(c + 1, ws - 1)), (min(r + 1, hs - 1), c),
                       (min(r + 1, hs - 1), min(c + 1, ws - 1))]
            values = [labels[a, b] for a, b in corners]
            if len(set(values)) == 1:
                out[v, u] = values[0]
                continue
            costs = []
            for a, b in corners:
                z, zs = depth[v, u], float(small.depth[a, b])
                dz = abs(z - zs) if z > 0 and zs > 0 else (0.0 if (z > 0) == (zs > 0) else 0.05)
                dc = float(np.abs(colour[v, u] - small.color[a, b].astype(np.float32)).sum())
                costs.append(np.float32(dz / 0.01 + dc / 60.0))
            out[v, u] = values[int(np.argmin(costs))]
    return out


@pytest.mark.parametrize('step', [2, 3, 4])
def test_joint_upsampling_equals_the_per_pixel_rule(step) -> None:
    from rf_annotate_core.segmentation import decimate_frame, upsample_labels

    scene = Tabletop([Box((0.10, 0.10, 0.10), (0.0, 0.0), RED),
                      Cylinder(0.04, 0.12, (0.0, 0.12), BLUE)])
    frame, truth = scene.render(camera_at(0.4), intrinsics(70, 53), seed=3)
    small = decimate_frame(frame, step)
    rng = np.random.default_rng(step)
    labels = truth[step // 2::step, step // 2::step][:small.depth.shape[0], :small.depth.shape[1]]
    labels = np.where(rng.random(labels.shape) < 0.1, rng.integers(0, 5, labels.shape), labels)
    np.testing.assert_array_equal(upsample_labels(labels.astype(np.int32), frame, small, step),
                                  reference_upsample(labels.astype(np.int32), frame, small, step))


def test_labels_scaled_up_follow_the_full_resolution_edges() -> None:
    from rf_annotate_core.segmentation import decimate_frame, upsample_labels

    scene = Tabletop([Box((0.10, 0.10, 0.10), (0.0, 0.0), RED),
                      Cylinder(0.04, 0.12, (0.0, 0.12), BLUE)])
    frame, truth = scene.render(camera_at(0.4), intrinsics())
    small = decimate_frame(frame, 2)
    up = upsample_labels(truth[1::2, 1::2], frame, small, 2)
    nearest = np.repeat(np.repeat(truth[1::2, 1::2], 2, axis=0), 2, axis=1)
    wrong_joint = int(np.sum(up != truth))
    wrong_nearest = int(np.sum(nearest != truth))
    assert small.depth.shape == (240, 320)
    assert wrong_joint < 0.5 * wrong_nearest, (wrong_joint, wrong_nearest)


def test_segmenting_at_half_resolution_still_finds_free_objects() -> None:
    scene = Tabletop([Box((0.10, 0.08, 0.10), (-0.12, 0.0), RED, yaw=0.3),
                      Cylinder(0.04, 0.12, (0.10, 0.08), GREEN),
                      Box((0.06, 0.06, 0.08), (0.08, -0.12), BLUE, yaw=-0.4)])
    frame, truth = scene.render(camera_at(0.5), intrinsics(), seed=4)
    labels = ClassicalSegmenter(ClassicalConfig(max_rows=240)).segment(frame)
    assert labels.shape == truth.shape
    for k in range(1, int(truth.max()) + 1):
        assert best_iou(labels, truth == k) > 0.9, k
    with pytest.raises(ConfigError, match='max_rows'):
        ClassicalConfig(max_rows=-1)
