"""Reading recordings per the input contract, and clear errors on bad input."""

from __future__ import annotations

import numpy as np
import pytest
from bagtools import CAMERA, INTR, TOPICS, write_bag
from rosbags.rosbag2 import StoragePlugin

from rf_annotate_core.bagio import Recording
from rf_annotate_core.errors import BagError, MissingTopicError, TransformError


@pytest.mark.parametrize('storage', [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_recording_yields_synced_frames_with_world_poses(tmp_path, storage):
    bag = write_bag(tmp_path / 'bag', storage=storage)
    with Recording(bag) as rec:
        frames = list(rec.frames())
        assert rec.stats.tag_reads == 6
    assert len(frames) == 6
    f = frames[2]
    assert f.color.shape == (INTR.height, INTR.width, 3)
    np.testing.assert_allclose(f.depth, 0.8, atol=1e-3)
    # camera: tracker pose (x = 2.5e-4 m per 5 ms) + chain of two static transforms
    tracker_x = 0.01 * 0.005 * (f.stamp_ns - frames[0].stamp_ns + 10_000_000) / 5_000_000
    np.testing.assert_allclose(f.t_world_camera[:3, 3], [tracker_x, 0.015, 0.02], atol=1e-9)
    np.testing.assert_allclose(f.t_world_antenna[:3, 3], [tracker_x, 0.0, -0.1], atol=1e-9)
    np.testing.assert_allclose(f.t_world_camera[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)


def test_missing_topic_is_named_with_the_topics_present(tmp_path):
    bag = write_bag(tmp_path / 'bag', skip_topics=(TOPICS.camera_info,))
    with Recording(bag) as rec, pytest.raises(MissingTopicError, match=(
            r"topic '/camera/camera/aligned_depth_to_color/camera_info' is missing "
            r'\(topics present: .*/camera/camera/color/image_raw')):
        rec.static_scene()


def test_a_path_that_is_not_a_bag_is_rejected(tmp_path):
    (tmp_path / 'notabag').mkdir()
    (tmp_path / 'notabag' / 'x.txt').write_text('hello')
    with pytest.raises(BagError, match='not a readable rosbag2 recording'):
        Recording(tmp_path / 'notabag')
    with pytest.raises(BagError, match='no such file'):
        Recording(tmp_path / 'nothing')


def test_no_tag_reads_is_a_clear_error(tmp_path):
    bag = write_bag(tmp_path / 'bag', edit=lambda t, m, s: None if t == TOPICS.tag_reads else m)
    with Recording(bag) as rec, pytest.raises(MissingTopicError, match='/rfid/tag_reads'):
        rec.static_scene()


def test_unsupported_encoding_frames_are_skipped_and_counted(tmp_path):
    def edit(topic, msg, stamp):
        if topic == TOPICS.color and (stamp // 66_666_667) % 2 == 0:
            msg.encoding = 'yuv422'
        return msg

    with Recording(write_bag(tmp_path / 'bag', edit=edit)) as rec:
        frames = list(rec.frames())
        skipped = dict(rec.stats.skipped)
    assert 0 < len(frames) < 6
    (reason, n), = skipped.items()
    assert "colour encoding 'yuv422' is not supported" in reason
    assert n == 6 - len(frames)


def test_empty_and_nan_depth_frames_are_skipped(tmp_path):
    def edit(topic, msg, stamp):
        if topic == TOPICS.depth:
            msg.data = np.zeros_like(msg.data)
        return msg

    with Recording(write_bag(tmp_path / 'bag', edit=edit)) as rec, \
            pytest.raises(BagError, match='no colour frame could be paired'):
        list(rec.frames())
    assert rec.stats.skipped['empty depth'] == 6


def test_out_of_order_colour_stamps_are_skipped(tmp_path):
    def edit(topic, msg, stamp):
        if topic in (TOPICS.color, TOPICS.depth, TOPICS.camera_info) and \
                stamp == 1_700_000_000_000_000_000 + 10_000_000 + 3 * 66_666_667:
            msg.header.stamp.sec -= 1
        return msg

    with Recording(write_bag(tmp_path / 'bag', edit=edit)) as rec:
        frames = list(rec.frames())
        assert rec.stats.skipped['colour stamp out of order'] >= 1
    stamps = [f.stamp_ns for f in frames]
    assert stamps == sorted(stamps)


def test_a_broken_tf_chain_names_the_frame(tmp_path):
    def edit(topic, msg, stamp):
        if topic == TOPICS.tf_static:
            msg.transforms = msg.transforms[:1]
        return msg

    with Recording(write_bag(tmp_path / 'bag', edit=edit)) as rec, \
            pytest.raises(TransformError, match=f"'{CAMERA}' is not in /tf_static"):
        list(rec.frames())


def test_a_truncated_bag_file_is_a_clear_error(tmp_path):
    bag = write_bag(tmp_path / 'bag')
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=str(bag.name)), Recording(bag) as rec:
        list(rec.frames())


def test_one_pass_gives_the_frames_and_reads_of_two_passes(tmp_path):
    bag = write_bag(tmp_path / 'bag', frames=12)
    with Recording(bag) as rec:
        one_pass = list(rec.frames())
        reads_one = rec.static_scene().reads
    with Recording(bag) as rec:
        reads_two = rec.static_scene().reads
        two_pass = list(rec.frames())
    assert [f.stamp_ns for f in one_pass] == [f.stamp_ns for f in two_pass]
    assert len(one_pass) == 12
    for a, b in zip(one_pass, two_pass):
        np.testing.assert_array_equal(a.t_world_camera, b.t_world_camera)
        np.testing.assert_array_equal(a.t_world_antenna, b.t_world_antenna)
        np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(reads_one.stamp_ns, reads_two.stamp_ns)


def test_frames_waiting_for_late_tag_reads_come_from_a_second_pass(tmp_path):
    from bagtools import T0

    first_read = T0 + 70 * 66_666_667  # the reader starts after frame 70 of 75

    def edit(topic, msg, stamp):
        return None if topic == TOPICS.tag_reads and stamp < first_read else msg

    with Recording(write_bag(tmp_path / 'bag', frames=75, edit=edit)) as rec:
        frames = list(rec.frames())
        assert len(rec.static_scene().reads) == 5
    assert [f.index for f in frames] == list(range(75))
    assert len({f.stamp_ns for f in frames}) == 75


def test_unusable_poses_are_a_clear_error_in_one_pass(tmp_path):
    def edit(topic, msg, stamp):
        if topic == TOPICS.pose:
            msg.pose.pose.position.x = float('nan')
        return msg

    with Recording(write_bag(tmp_path / 'bag', edit=edit)) as rec, \
            pytest.raises(BagError, match='0 usable poses'):
        list(rec.frames())


def test_a_recording_without_tag_reads_gives_frames_when_reads_are_not_needed(tmp_path):
    bag = write_bag(tmp_path / 'bag', skip_topics=(TOPICS.tag_reads,))
    with Recording(bag) as rec, pytest.raises(MissingTopicError, match='/rfid/tag_reads'):
        list(rec.frames())
    with Recording(bag, tag_reads=False) as rec:
        frames = list(rec.frames())
        assert len(rec.static_scene().reads) == 0
    assert len(frames) == 6
    for f in frames:  # no antenna frame: the antenna pose is the camera's
        np.testing.assert_array_equal(f.t_world_antenna, f.t_world_camera)

