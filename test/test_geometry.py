"""Pinhole back-projection and projection, rigid transforms."""

from __future__ import annotations

import numpy as np
import pytest

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import (
    apply,
    backproject,
    invert,
    look_at,
    project,
    transform_from,
    xyz_image,
)
from rf_annotate_core.types import CameraIntrinsics

INTR = CameraIntrinsics(fx=300.0, fy=310.0, cx=160.0, cy=120.0, width=320, height=240)


def test_backprojection_of_a_fronto_parallel_plane_keeps_its_depth_and_extent():
    depth = np.full((240, 320), 0.8, dtype=np.float32)
    pts = backproject(depth, INTR)
    assert pts.shape == (240 * 320, 3)
    np.testing.assert_allclose(pts[:, 2], 0.8)
    assert pts[:, 0].min() == pytest.approx(-160 * 0.8 / 300)
    assert pts[:, 1].max() == pytest.approx(119 * 0.8 / 310)


def test_projection_inverts_backprojection():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, (240, 320)).astype(np.float32)
    depth[rng.random((240, 320)) < 0.1] = 0.0
    pts = backproject(depth, INTR)
    uv, front = project(pts, INTR)
    v, u = np.nonzero(depth > 0)
    assert front.all()
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-4)
    np.testing.assert_allclose(xyz_image(depth, INTR)[v, u], pts, atol=1e-5)


def test_transform_inverse_and_apply_agree():
    t = transform_from([0.1, -0.2, 0.3], [0.1, 0.2, 0.3, 0.9])
    p = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0]])
    np.testing.assert_allclose(apply(invert(t), apply(t, p)), p, atol=1e-12)


def test_look_at_points_the_optical_axis_at_the_target():
    t = look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    z = t[:3, 2]
    np.testing.assert_allclose(z, -np.array([1.0, 0.0, 0.5]) / np.linalg.norm([1.0, 0.0, 0.5]))
    assert t[2, 1] < 0  # image y (down) points down in a z-up world


def test_zero_quaternion_is_rejected():
    with pytest.raises(ConfigError, match='no rotation'):
        transform_from([0, 0, 0], [0, 0, 0, 0])


def test_quaternion_of_a_transform_is_scipys_within_rounding():
    from scipy.spatial.transform import Rotation

    from rf_annotate_core.geometry import quaternion_of

    half_turns = [np.diag(d) for d in ([1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    # each branch of the method: the trace largest, or one of the three diagonal entries
    matrices = [np.eye(3), *half_turns, *Rotation.random(500, random_state=3).as_matrix()]
    branches = set()
    for m in matrices:
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = m, [0.3, -2.0, 5.0]
        q = quaternion_of(t)
        # A few ulps of another library's arithmetic may differ between its releases; a wrong
        # sign (q and -q are one rotation) or branch (NaN at a half turn) is off by far more.
        np.testing.assert_allclose(q, Rotation.from_matrix(m).as_quat(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, rtol=0, atol=1e-14)
        np.testing.assert_allclose(transform_from([0, 0, 0], q)[:3, :3], m, atol=1e-14)
        branches.add(int(np.argmax([*np.diag(m), np.trace(m)])))
    assert branches == {0, 1, 2, 3}


def test_quaternion_of_a_transform_keeps_the_sign_of_its_largest_component():
    from rf_annotate_core.geometry import quaternion_of

    # the half turn about x is (1, 0, 0, 0), never (-1, 0, 0, 0); a quarter turn about z has w > 0
    np.testing.assert_allclose(quaternion_of(np.diag([1.0, -1, -1, 1])), [1, 0, 0, 0], atol=1e-15)
    c = np.sqrt(0.5)
    quarter = np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(quaternion_of(quarter), [0, 0, c, c], atol=1e-15)


def test_transform_from_a_quaternion_of_any_norm_is_scipys_rotation_of_the_unit_one():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(17)
    for _ in range(200):
        q = rng.normal(size=4) * rng.uniform(0.01, 100.0)
        t = transform_from(rng.normal(size=3), q)
        np.testing.assert_allclose(t[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-14)
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-14)
        assert t[3].tolist() == [0.0, 0.0, 0.0, 1.0]
    np.testing.assert_array_equal(transform_from([1, 2, 3], [0, 0, 0, 1]),
                                  [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
