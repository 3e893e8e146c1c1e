"""Tiny hand-made recordings for input tests (rosbags' own writer, real rosbag2 files)."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from rf_annotate_core import conversions as cv
from rf_annotate_core.bagio import TopicConfig
from rf_annotate_core.geometry import transform_from
from rf_annotate_core.types import CameraIntrinsics, TagReads
from rf_annotate_core.typestore import typestore

T0 = 1_700_000_000_000_000_000
INTR = CameraIntrinsics(fx=40.0, fy=40.0, cx=16.0, cy=12.0, width=32, height=24)
TOPICS = TopicConfig()
CAMERA = 'camera_color_optical_frame'

Edit = Callable[[str, Any, int], Any | None]
"""(topic, message, stamp ns) -> message to write instead, or None to drop it."""


def write_bag(path: Path, *, frames: int = 6, edit: Edit | None = None,
              storage: StoragePlugin = StoragePlugin.MCAP, skip_topics: tuple[str, ...] = ()
              ) -> Path:
    """Write a small valid recording; ``edit`` may change or drop messages on the way."""
    store = typestore()
    f = cv.rosbags_factory(store)
    msgs: list[tuple[str, str, int, Any]] = []
    edges = [('camera_pose_frame', 'camera_link', transform_from([0, 0, 0.02], [0, 0, 0, 1])),
             ('camera_link', CAMERA, transform_from([0, 0.015, 0], [-0.5, 0.5, -0.5, 0.5])),
             ('camera_pose_frame', 'rfid_antenna', transform_from([0, 0, -0.1], [0, 0, 0, 1]))]
    msgs.append((TOPICS.tf_static, 'tf2_msgs/msg/TFMessage', T0, cv.tf_message(edges, T0, f)))
    for i in range(frames * 14 + 14):
        stamp = T0 + i * 5_000_000
        pose = transform_from([0.01 * i * 0.005, 0, 0], [0, 0, 0, 1])
        msgs.append((TOPICS.pose, 'nav_msgs/msg/Odometry', stamp,
                     cv.odometry_msg(pose, stamp, 'camera_odom_frame', 'camera_pose_frame', f)))
    rng = np.random.default_rng(0)
    for k in range(frames):
        stamp = T0 + 10_000_000 + k * 66_666_667
        rgb = rng.integers(0, 255, (INTR.height, INTR.width, 3), dtype=np.uint8)
        depth = np.full((INTR.height, INTR.width), 0.8)
        msgs.append((TOPICS.color, 'sensor_msgs/msg/Image', stamp,
                     cv.rgb_to_image(rgb, stamp, CAMERA, f)))
        msgs.append((TOPICS.depth, 'sensor_msgs/msg/Image', stamp,
                     cv.depth_to_image(depth, stamp, CAMERA, f)))
        msgs.append((TOPICS.camera_info, 'sensor_msgs/msg/CameraInfo', stamp,
                     cv.intrinsics_to_camera_info(INTR, stamp, CAMERA, f)))
        reads = TagReads(np.array([stamp - 1000], np.int64), np.array(['E200AA01']),
                         np.array([1], np.int64), np.array([-50.0]), np.array([0.5 + 0.1 * k]),
                         np.array([math.pi]), np.array([915250], np.int64))
        msgs.append((TOPICS.tag_reads, 'rf_annotate_msgs/msg/TagReadArray', stamp,
                     cv.reads_to_tag_read_array(reads, stamp, 'rfid_antenna', f)))
    msgs.sort(key=lambda m: m[2])
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns: dict[str, Any] = {}
        for topic, typ, stamp, msg in msgs:
            if topic in skip_topics:
                continue
            out = edit(topic, msg, stamp) if edit else msg
            if out is None:
                continue
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typ, typestore=store)
            writer.write(conns[topic], stamp, store.serialize_cdr(out, typ))
    return path
