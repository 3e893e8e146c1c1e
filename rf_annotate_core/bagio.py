"""Reading a recording per the input contract (design.md) with rosbags' AnyReader.

Small topics (poses, /tf_static, tag reads) are read whole in a first pass; images are then
streamed frame by frame, paired by header stamp, with the tracker pose interpolated at the
colour stamp and resolved to camera and antenna poses through /tf_static.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rf_annotate_core import conversions as cv
from rf_annotate_core.errors import BagError, MessageError, MissingTopicError, TransformError
from rf_annotate_core.frames import FrameSynchronizer, PoseBuffer, TransformTree
from rf_annotate_core.types import FloatArray, RGBDFrame, TagReads
from rf_annotate_core.typestore import TAG_READ_ARRAY, typestore

log = logging.getLogger(__name__)

POSE_TYPES = ('nav_msgs/msg/Odometry', 'geometry_msgs/msg/PoseStamped')


@dataclass(frozen=True)
class TopicConfig:
    """Topic names of the input contract; every one can be changed.

    Attributes:
        color: Colour image topic (rgb8 or bgr8).
        depth: Depth image aligned to colour (16UC1 mm or 32FC1 m).
        camera_info: CameraInfo of the aligned depth / colour image.
        pose: Tracker pose (nav_msgs/Odometry or geometry_msgs/PoseStamped).
        tf_static: Static transforms.
        tag_reads: rf_annotate_msgs/TagReadArray.
        tracker_frame: Frame of the pose; empty means Odometry's child_frame_id.
    """

    color: str = '/camera/camera/color/image_raw'
    depth: str = '/camera/camera/aligned_depth_to_color/image_raw'
    camera_info: str = '/camera/camera/aligned_depth_to_color/camera_info'
    pose: str = '/camera/odom/sample'
    tf_static: str = '/tf_static'
    tag_reads: str = '/rfid/tag_reads'
    tracker_frame: str = ''


@dataclass(frozen=True)
class SyncConfig:
    """How images and poses are paired.

    Attributes:
        tolerance_ns: Largest stamp difference between colour, depth and camera_info (ns).
        max_pose_gap_ns: Largest gap between two poses to interpolate across (ns).
    """

    tolerance_ns: int = 20_000_000
    max_pose_gap_ns: int = 200_000_000


@dataclass
class ReadStats:
    """What was read and what was skipped (reason -> count)."""

    frames: int = 0
    tag_reads: int = 0
    skipped: Counter[str] = field(default_factory=Counter)

    def skip(self, reason: str, where: str) -> None:
        """Count a skipped item and log it (first few of each reason)."""
        self.skipped[reason] += 1
        if self.skipped[reason] <= 3:
            log.warning('skipped %s: %s', where, reason)


@dataclass(frozen=True)
class StaticScene:
    """What the first pass learns: poses, transforms, tag reads and frame names."""

    poses: PoseBuffer
    tree: TransformTree
    reads: TagReads
    tracker_frame: str
    antenna_frame: str


class Recording:
    """A recording opened for reading; use as a context manager."""

    def __init__(self, path: str | Path, topics: TopicConfig | None = None,
                 sync: SyncConfig | None = None) -> None:
        self.path = Path(path)
        self.topics = topics or TopicConfig()
        self.sync = sync or SyncConfig()
        self.stats = ReadStats()
        self._reader = _open_reader(self.path)
        self._static: StaticScene | None = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()

    @property
    def topic_types(self) -> dict[str, str]:
        """Topics present in the bag and their message types."""
        return {c.topic: c.msgtype for c in self._reader.connections}

    @property
    def duration_s(self) -> float:
        """Recording length from the bag's first to last message (s)."""
        return max(0.0, (self._reader.end_time - self._reader.start_time) * 1e-9)

    def _connections(self, topic: str, allowed: tuple[str, ...]) -> list[Any]:
        conns = [c for c in self._reader.connections if c.topic == topic]
        if not conns:
            present = ', '.join(sorted(self.topic_types)) or 'none'
            msg = f'{self.path}: topic {topic!r} is missing (topics present: {present})'
            raise MissingTopicError(msg)
        bad = sorted({c.msgtype for c in conns if c.msgtype not in allowed})
        if bad:
            msg = f'{self.path}: topic {topic!r} has type {bad[0]}, expected {" or ".join(allowed)}'
            raise BagError(msg)
        return conns

    def _messages(self, conns: list[Any]) -> Iterator[tuple[Any, Any]]:
        try:
            for conn, _t, raw in self._reader.messages(connections=conns):
                try:
                    yield conn, self._reader.deserialize(raw, conn.msgtype)
                except Exception as err:
                    self.stats.skip('undecodable message', f'{conn.topic}: {err}')
        except BagError:
            raise
        except Exception as err:
            msg = f'{self.path}: cannot read messages ({type(err).__name__}: {err})'
            raise BagError(msg) from err

    def check(self) -> None:
        """Raise a clear error if a topic of the input contract is missing or mistyped."""
        t = self.topics
        self._connections(t.color, ('sensor_msgs/msg/Image',))
        self._connections(t.depth, ('sensor_msgs/msg/Image',))
        self._connections(t.camera_info, ('sensor_msgs/msg/CameraInfo',))
        self._connections(t.pose, POSE_TYPES)
        self._connections(t.tf_static, ('tf2_msgs/msg/TFMessage',))
        self._connections(t.tag_reads, (TAG_READ_ARRAY,))

    def static_scene(self) -> StaticScene:
        """First pass: poses, /tf_static and every tag read (cached)."""
        if self._static is None:
            self.check()
            self._static = self._read_static()
        return self._static

    def _read_static(self) -> StaticScene:
        t = self.topics
        tf_conns = self._connections(t.tf_static, ('tf2_msgs/msg/TFMessage',))
        pose_conns = self._connections(t.pose, POSE_TYPES)
        tag_conns = self._connections(t.tag_reads, (TAG_READ_ARRAY,))
        kind = {t.tf_static: 'tf', t.pose: 'pose', t.tag_reads: 'tags'}
        tree = TransformTree()
        poses = PoseBuffer(max_gap_ns=self.sync.max_pose_gap_ns)
        tracker = t.tracker_frame
        parts: list[TagReads] = []
        antenna = ''
        # one pass over the bag for all three topics (each pass decompresses every chunk)
        for conn, msg in self._messages(tf_conns + pose_conns + tag_conns):
            what = kind[conn.topic]
            if what == 'tf':
                for parent, child, tf in cv.tf_message_to_edges(msg):
                    tree.add(parent, child, tf)
            elif what == 'pose':
                child = self._add_pose(poses, msg)
                tracker = tracker or child
            else:
                antenna = antenna or str(msg.header.frame_id)
                parts.append(self._tag_reads(msg))
        if len(poses) < 2:
            msg_ = f'{self.path}: {t.pose} has {len(poses)} usable poses; at least 2 are needed'
            raise BagError(msg_)
        if not tracker:
            msg_ = f'{self.path}: {t.pose} carries no child frame; set the tracker frame'
            raise BagError(msg_)
        reads = TagReads.concatenate(parts)
        if len(reads) == 0:
            msg_ = f'{self.path}: no usable tag reads on {t.tag_reads}'
            raise BagError(msg_)
        if not antenna:
            msg_ = f'{self.path}: {t.tag_reads} header.frame_id (the antenna frame) is empty'
            raise BagError(msg_)
        self.stats.tag_reads = len(reads)
        return StaticScene(poses, tree, reads, tracker, antenna)

    def _add_pose(self, poses: PoseBuffer, msg: Any) -> str:
        """Add one pose message; its child frame (the tracker frame) or ''."""
        stamp, _parent, child, pose = cv.pose_message_to_matrix(msg)
        if not np.all(np.isfinite(pose)):
            self.stats.skip('pose with NaN', f'{self.topics.pose} at {stamp} ns')
            return ''
        poses.add(stamp, pose)
        return str(child or '')

    def _tag_reads(self, msg: Any) -> TagReads:
        t = self.topics
        got = cv.tag_read_array_to_reads(msg, t.tag_reads)
        for _ in range(len(msg.reads) - len(got)):
            self.stats.skip('tag read without phase or frequency', t.tag_reads)
        return got

    def frames(self) -> Iterator[RGBDFrame]:
        """Second pass: synchronised RGB-D frames with world poses, in colour-stamp order."""
        static = self.static_scene()
        t = self.topics
        conns = (self._connections(t.color, ('sensor_msgs/msg/Image',))
                 + self._connections(t.depth, ('sensor_msgs/msg/Image',))
                 + self._connections(t.camera_info, ('sensor_msgs/msg/CameraInfo',)))
        stream_of = {t.color: 'color', t.depth: 'depth', t.camera_info: 'info'}
        sync: FrameSynchronizer[Any] = FrameSynchronizer(self.sync.tolerance_ns)
        extrinsics: dict[str, tuple[FloatArray, FloatArray]] = {}
        last_stamp = -1
        index = 0
        for conn, msg in self._messages(conns):
            stamp = cv.stamp_to_ns(msg.header.stamp)
            for item in sync.push(stream_of[conn.topic], stamp, msg):
                if item.stamp_ns <= last_stamp:
                    self.stats.skip('colour stamp out of order', f'{t.color} at {item.stamp_ns} ns')
                    continue
                frame = self._frame(index, item.stamp_ns, item.color, item.depth, item.info,
                                    static, extrinsics)
                if frame is None:
                    continue
                last_stamp = item.stamp_ns
                index += 1
                self.stats.frames = index
                yield frame
        for stream, n in sync.dropped.items():
            if n:
                self.stats.skipped[f'unpaired {stream}'] += n
        if index == 0:
            msg_ = (f'{self.path}: no colour frame could be paired with depth, camera_info '
                    'and a pose')
            raise BagError(msg_)

    def _frame(self, index: int, stamp: int, color_msg: Any, depth_msg: Any, info_msg: Any,
               static: StaticScene, extrinsics: dict[str, tuple[FloatArray, FloatArray]],
               ) -> RGBDFrame | None:
        t = self.topics
        where = f'frame at {stamp} ns'
        try:
            color = cv.image_to_rgb(color_msg, t.color)
            depth = cv.image_to_depth(depth_msg, t.depth)
            intr = cv.camera_info_to_intrinsics(info_msg, t.camera_info)
        except MessageError as err:
            self.stats.skip(str(err).split(':', 1)[-1].strip(), where)
            return None
        if color.shape[:2] != depth.shape or (intr.height, intr.width) != depth.shape:
            self.stats.skip('colour, depth and camera_info sizes differ', where)
            return None
        if not np.any(depth > 0):
            self.stats.skip('empty depth', where)
            return None
        pose = static.poses.at(stamp)
        if pose is None:
            self.stats.skip('no pose at the image stamp', where)
            return None
        cam_frame = str(color_msg.header.frame_id)
        if cam_frame not in extrinsics:
            extrinsics[cam_frame] = self._extrinsics(static, cam_frame)
        t_tracker_camera, t_tracker_antenna = extrinsics[cam_frame]
        return RGBDFrame(index, stamp, color, depth, intr, pose @ t_tracker_camera,
                         pose @ t_tracker_antenna)

    def _extrinsics(self, static: StaticScene, cam_frame: str) -> tuple[FloatArray, FloatArray]:
        try:
            return (static.tree.lookup(static.tracker_frame, cam_frame),
                    static.tree.lookup(static.tracker_frame, static.antenna_frame))
        except TransformError as err:
            msg = f'{self.path}: {err}'
            raise TransformError(msg) from None


def _open_reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    if not path.exists():
        msg = f'{path}: no such file or directory'
        raise BagError(msg)
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as err:
        msg = f'{path}: not a readable rosbag2 recording ({type(err).__name__}: {err})'
        raise BagError(msg) from None
    return reader
