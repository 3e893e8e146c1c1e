"""Static transform chains, pose interpolation and stamp pairing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rf_annotate_core.errors import ConfigError, TransformError
from rf_annotate_core.frames import FrameSynchronizer, PoseBuffer, TransformTree
from rf_annotate_core.geometry import interpolate_poses, invert, transform_from


def _tf(xyz, rpy_deg):
    q = Rotation.from_euler('xyz', rpy_deg, degrees=True).as_quat()
    return transform_from(xyz, q)


def test_tree_resolves_a_two_link_chain_in_both_directions():
    tree = TransformTree()
    a_b = _tf([0.1, 0.0, 0.0], [0, 0, 90])
    b_c = _tf([0.0, 0.2, 0.05], [-90, 0, -90])
    tree.add('pose', 'link', a_b)
    tree.add('link', 'optical', b_c)
    np.testing.assert_allclose(tree.lookup('pose', 'optical'), a_b @ b_c, atol=1e-12)
    np.testing.assert_allclose(tree.lookup('optical', 'pose'), invert(a_b @ b_c), atol=1e-12)


def test_tree_links_siblings_through_their_parent():
    tree = TransformTree()
    cam = _tf([0.0, 0.0, 0.1], [0, 0, 0])
    ant = _tf([0.0, -0.1, 0.0], [0, 0, 0])
    tree.add('pose', 'camera', cam)
    tree.add('pose', 'antenna', ant)
    np.testing.assert_allclose(tree.lookup('camera', 'antenna')[:3, 3], [0.0, -0.1, -0.1])


def test_tree_names_the_missing_frame_and_the_known_ones():
    tree = TransformTree()
    tree.add('a', 'b', np.eye(4))
    with pytest.raises(TransformError, match=r"'c' is not in /tf_static \(known frames: a, b\)"):
        tree.lookup('a', 'c')
    tree.add('c', 'd', np.eye(4))
    with pytest.raises(TransformError, match='No /tf_static chain'):
        tree.lookup('a', 'd')


def test_pose_interpolation_is_linear_in_position_and_slerp_in_rotation():
    p0 = _tf([0.0, 0.0, 0.0], [0, 0, 0])
    p1 = _tf([1.0, 2.0, -1.0], [0, 0, 90])
    out = interpolate_poses(np.array([0, 100]), np.stack([p0, p1]), np.array([25]))[0]
    np.testing.assert_allclose(out[:3, 3], [0.25, 0.5, -0.25], atol=1e-12)
    yaw = Rotation.from_matrix(out[:3, :3]).as_euler('xyz', degrees=True)[2]
    assert yaw == pytest.approx(22.5, abs=1e-9)


def test_pose_buffer_refuses_gaps_and_stamps_outside():
    buf = PoseBuffer(max_gap_ns=50)
    for stamp, x in ((0, 0.0), (40, 0.4), (200, 2.0)):
        buf.add(stamp, _tf([x, 0, 0], [0, 0, 0]))
    assert buf.at(20)[0, 3] == pytest.approx(0.2)
    assert buf.at(100) is None  # 40 -> 200 is a gap of 160 ns
    assert buf.at(-1) is None
    assert buf.at(201) is None
    assert buf.at(200)[0, 3] == pytest.approx(2.0)


def test_pose_buffer_accepts_out_of_order_poses():
    buf = PoseBuffer(max_gap_ns=1000)
    buf.add(100, _tf([1, 0, 0], [0, 0, 0]))
    buf.add(0, _tf([0, 0, 0], [0, 0, 0]))
    assert buf.at(50)[0, 3] == pytest.approx(0.5)


def test_synchronizer_pairs_nearest_stamps_within_tolerance():
    sync: FrameSynchronizer[str] = FrameSynchronizer(tolerance_ns=5)
    assert sync.push('color', 100, 'c100') == []
    assert sync.push('depth', 103, 'd103') == []
    out = sync.push('info', 98, 'i98')
    assert [(o.stamp_ns, o.color, o.depth, o.info) for o in out] == [(100, 'c100', 'd103', 'i98')]


def test_synchronizer_drops_a_colour_frame_whose_depth_never_comes():
    sync: FrameSynchronizer[str] = FrameSynchronizer(tolerance_ns=5)
    sync.push('color', 100, 'c100')
    sync.push('info', 100, 'i100')
    sync.push('color', 200, 'c200')
    sync.push('info', 200, 'i200')
    out = sync.push('depth', 201, 'd201')
    assert [o.color for o in out] == ['c200']
    assert sync.dropped['color'] == 1


def test_synchronizer_rejects_unknown_streams():
    with pytest.raises(ConfigError, match='Unknown stream'):
        FrameSynchronizer().push('imu', 0, None)
