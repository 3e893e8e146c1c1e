"""camera_pose_bridge: colour + depth + camera_info + pose + /tf_static -> /rf_annotate/frame.

Colour, depth and camera_info are paired by header stamp; the tracker pose is interpolated
at the colour stamp (a frame waits until a pose after its stamp has arrived) and resolved
through /tf_static to the colour optical frame and the antenna frame, both in the world
frame. The logic is the offline reader's (``rf_annotate_core.frames``), so the frames are
the ones ``rf-annotate annotate`` reads from the same recording.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.node import Node

from rf_annotate_core import conversions as cv
from rf_annotate_core.errors import ConfigError, MessageError, TransformError
from rf_annotate_core.frames import FrameSynchronizer, PoseBuffer, Synchronised, TransformTree
from rf_annotate_core.types import FloatArray
from rf_annotate_ros import qos
from rf_annotate_ros._node_utils import (
    DropCounter,
    declare_config,
    run_node,
)

POSE_TYPES = {'odometry': ('nav_msgs.msg', 'Odometry'),
              'pose_stamped': ('geometry_msgs.msg', 'PoseStamped')}


@dataclass(frozen=True)
class BridgeConfig:
    """Parameters of camera_pose_bridge.

    Attributes:
        color_topic: Colour image (rgb8 or bgr8).
        depth_topic: Depth aligned to colour (16UC1 mm or 32FC1 m).
        camera_info_topic: CameraInfo of the aligned images.
        pose_topic: Tracker pose in the world frame.
        pose_type: 'odometry' (nav_msgs/Odometry) or 'pose_stamped' (geometry_msgs/PoseStamped).
        tf_static_topic: Static transforms (transient local).
        tag_reads_topic: Tag reads, only read to learn the antenna frame from header.frame_id.
        frame_topic: Output RGBDFrame topic.
        tracker_frame: Frame of the pose; empty uses Odometry's child_frame_id.
        antenna_frame: Antenna frame; empty learns it from the tag reads' header.frame_id.
        sync_tolerance_ms: Largest stamp difference of colour, depth and camera_info (ms).
        sync_queue_size: Unpaired messages kept per stream.
        max_pose_gap_ms: Largest gap between two poses interpolated across (ms).
        pose_buffer_s: Poses kept behind the newest one (s).
        max_pending_frames: Paired frames waiting for a pose or /tf_static; older are dropped.
        sensor_reliability: 'reliable' or 'best_effort', as the camera driver publishes.
        sensor_queue_depth: Subscription queue of the image and camera_info topics.
        pose_queue_depth: Subscription queue of the pose topic.
        frame_queue_depth: Publisher queue of the frame topic.
    """

    color_topic: str = '/camera/camera/color/image_raw'
    depth_topic: str = '/camera/camera/aligned_depth_to_color/image_raw'
    camera_info_topic: str = '/camera/camera/aligned_depth_to_color/camera_info'
    pose_topic: str = '/camera/odom/sample'
    pose_type: str = 'odometry'
    tf_static_topic: str = '/tf_static'
    tag_reads_topic: str = '/rfid/tag_reads'
    frame_topic: str = '/rf_annotate/frame'
    tracker_frame: str = ''
    antenna_frame: str = ''
    sync_tolerance_ms: float = 20.0
    sync_queue_size: int = 30
    max_pose_gap_ms: float = 200.0
    pose_buffer_s: float = 30.0
    max_pending_frames: int = 90
    sensor_reliability: str = 'reliable'
    sensor_queue_depth: int = 30
    pose_queue_depth: int = 400
    frame_queue_depth: int = 300

    def __post_init__(self) -> None:
        if self.pose_type not in POSE_TYPES:
            msg = f'pose_type {self.pose_type!r} is unknown; use one of {", ".join(POSE_TYPES)}'
            raise ConfigError(msg)
        if self.pose_type == 'pose_stamped' and not self.tracker_frame:
            msg = 'pose_type pose_stamped carries no child frame: set tracker_frame'
            raise ConfigError(msg)
        if self.max_pending_frames < 1 or self.pose_buffer_s <= 0:
            msg = (f'max_pending_frames must be >= 1 and pose_buffer_s > 0, got '
                   f'{self.max_pending_frames}, {self.pose_buffer_s}')
            raise ConfigError(msg)


class _Wait(Exception):  # noqa: N818
    """A paired frame cannot be completed yet (reason in the message)."""


class CameraPoseBridge(Node):
    """The node (see module docs)."""

    def __init__(self) -> None:
        super().__init__('camera_pose_bridge')
        self.cfg = declare_config(self, BridgeConfig)
        self.factory = cv.rclpy_factory()
        self.drops = DropCounter(self.get_logger())
        self.sync: FrameSynchronizer[Any] = FrameSynchronizer(
            int(self.cfg.sync_tolerance_ms * 1e6), self.cfg.sync_queue_size)
        self.poses = PoseBuffer(max_gap_ns=int(self.cfg.max_pose_gap_ms * 1e6),
                                max_age_ns=int(self.cfg.pose_buffer_s * 1e9))
        self.tree = TransformTree()
        self.tracker_frame = self.cfg.tracker_frame
        self.antenna_frame = self.cfg.antenna_frame
        self.world_frame = ''
        self.pending: deque[Synchronised[Any]] = deque()
        self.published = 0
        self.last_stamp = -1
        self._subscribe()
        self.pub = self.create_publisher(self.factory(cv.RGBD_FRAME), self.cfg.frame_topic,
                                         qos.internal(self.cfg.frame_queue_depth))
        self.get_logger().info(f'bridging {self.cfg.color_topic} + {self.cfg.pose_topic} -> '
                               f'{self.cfg.frame_topic}')

    def _subscribe(self) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks
        from sensor_msgs.msg import CameraInfo, Image

        c = self.cfg
        events = SubscriptionEventCallbacks(incompatible_qos=self._incompatible)
        sensor = qos.sensor(c.sensor_queue_depth, c.sensor_reliability)
        for topic, typ, stream in ((c.color_topic, Image, 'color'), (c.depth_topic, Image, 'depth'),
                                   (c.camera_info_topic, CameraInfo, 'info')):
            self.create_subscription(typ, topic, self._on_sensor(stream, topic), sensor,
                                     event_callbacks=events)
        module, name = POSE_TYPES[c.pose_type]
        pose_cls = getattr(__import__(module, fromlist=[name]), name)
        self._pose_has_child = c.pose_type == 'odometry'
        # serialized (raw=True): _on_pose reads the pose from the CDR bytes
        self.create_subscription(pose_cls, c.pose_topic, self._on_pose,
                                 qos.sensor(c.pose_queue_depth, c.sensor_reliability),
                                 event_callbacks=events, raw=True)
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:
            msg = ('tf2_msgs is not importable: install it (ros-jazzy-tf2-msgs) or build it with '
                   'scripts/build_ros.sh and source install/setup.bash')
            raise ConfigError(msg) from None
        self.create_subscription(TFMessage, c.tf_static_topic, self._on_tf, qos.tf_static())
        if not self.antenna_frame:
            from rf_annotate_msgs.msg import TagReadArray

            self._reads_sub = self.create_subscription(TagReadArray, c.tag_reads_topic,
                                                       self._on_reads, qos.internal())

    def _incompatible(self, event: Any) -> None:
        self.get_logger().warning(
            f'a publisher offers a QoS incompatible with this subscription '
            f'(policy {event.last_policy_kind}); if the driver publishes best effort set '
            f'sensor_reliability:=best_effort')

    # --- callbacks ---------------------------------------------------------------------

    def _on_sensor(self, stream: str, topic: str) -> Any:
        def callback(msg: Any) -> None:
            stamp = cv.stamp_to_ns(msg.header.stamp)
            for item in self.sync.push(stream, stamp, msg):
                self._enqueue(item)
            self._process()
        return callback

    def _on_pose(self, raw: bytes) -> None:
        """One pose, read straight from its CDR bytes (cv.pose_from_cdr says why)."""
        try:
            stamp, parent, child, pose = cv.pose_from_cdr(raw, self._pose_has_child,
                                                          self.cfg.pose_topic)
        except MessageError as err:
            self.drops.drop(self.cfg.pose_topic, None, str(err).split(': ', 1)[-1])
            return
        if not np.all(np.isfinite(pose)):
            self.drops.drop(self.cfg.pose_topic, stamp, 'pose with NaN')
            return
        self.tracker_frame = self.tracker_frame or child
        self.world_frame = self.world_frame or parent
        self.poses.add(stamp, pose)
        self._process()

    def _on_tf(self, msg: Any) -> None:
        for parent, child, t in cv.tf_message_to_edges(msg):
            try:
                self.tree.add(parent, child, t)
            except TransformError as err:
                self.drops.drop(self.cfg.tf_static_topic, None, str(err))
        self._process()

    def _on_reads(self, msg: Any) -> None:
        frame = str(msg.header.frame_id)
        if frame and not self.antenna_frame:
            self.antenna_frame = frame
            self.get_logger().info(f'antenna frame {frame!r} (from {self.cfg.tag_reads_topic})')
            self.destroy_subscription(self._reads_sub)
            self._process()

    # --- frames ------------------------------------------------------------------------

    def _enqueue(self, item: Synchronised[Any]) -> None:
        """Check a paired frame's images once, then queue it for its pose."""
        where = self.cfg.color_topic
        try:  # checked in place: converting the images cost 2-3 ms a frame
            has_depth = cv.depth_image_has_data(item.depth, self.cfg.depth_topic)
            size = cv.check_color_image(item.color, self.cfg.color_topic)
            intr = cv.camera_info_to_intrinsics(item.info, self.cfg.camera_info_topic)
        except MessageError as err:
            self.drops.drop(where, item.stamp_ns, str(err).split(':', 1)[-1].strip())
            return
        depth_size = (int(item.depth.height), int(item.depth.width))
        if size != depth_size or (intr.height, intr.width) != depth_size:
            self.drops.drop(where, item.stamp_ns, 'colour, depth and camera_info sizes differ')
        elif not has_depth:
            self.drops.drop(where, item.stamp_ns, 'empty depth')
        else:
            self.pending.append(item)

    def _process(self) -> None:
        while self.pending:
            item = self.pending[0]
            try:
                t_cam, t_ant = self._poses_at(item)
            except _Wait as wait:
                if len(self.pending) > self.cfg.max_pending_frames:
                    self.pending.popleft()
                    self.drops.drop(self.cfg.color_topic, item.stamp_ns, str(wait))
                    continue
                return
            self.pending.popleft()
            if t_cam is None or t_ant is None:
                continue
            self._publish(item, t_cam, t_ant)

    def _poses_at(self, item: Synchronised[Any]) -> tuple[FloatArray | None, FloatArray | None]:
        """World poses of camera and antenna at the frame, (None, None) if it is dropped."""
        stamp = item.stamp_ns
        latest = self.poses.latest_ns
        if latest is None or latest < stamp:
            msg = 'no pose after the image stamp arrived in time'
            raise _Wait(msg)
        if stamp <= self.last_stamp:
            self.drops.drop(self.cfg.color_topic, stamp, 'colour stamp out of order')
            return None, None
        pose = self.poses.at(stamp)
        if pose is None:
            self.drops.drop(self.cfg.color_topic, stamp,
                            f'no pose at the image stamp (gap over {self.cfg.max_pose_gap_ms} ms '
                            'or before the first pose)')
            return None, None
        if not self.antenna_frame:
            msg = f'antenna frame unknown (no tag reads on {self.cfg.tag_reads_topic} yet)'
            raise _Wait(msg)
        cam_frame = str(item.color.header.frame_id)
        try:
            t_tracker_cam = self.tree.lookup(self.tracker_frame, cam_frame)
            t_tracker_ant = self.tree.lookup(self.tracker_frame, self.antenna_frame)
        except TransformError as err:
            raise _Wait(f'missing TF: {err}') from None
        return pose @ t_tracker_cam, pose @ t_tracker_ant

    def _publish(self, item: Synchronised[Any], t_cam: FloatArray, t_ant: FloatArray) -> None:
        color = cv.as_rgb8(item.color, self.cfg.color_topic, self.factory)
        msg = cv.rgbd_frame_msg(color=color, depth=item.depth, camera_info=item.info,
                             t_world_camera=t_cam, t_world_antenna=t_ant,
                             world_frame=self.world_frame, frame_index=self.published,
                             factory=self.factory)
        self.pub.publish(msg)
        self.published += 1
        self.last_stamp = item.stamp_ns

    def close(self) -> None:
        """Log what was published and dropped."""
        unpaired = {s: n for s, n in self.sync.dropped.items() if n}
        waiting = f', {len(self.pending)} still waiting for a pose or TF' if self.pending else ''
        self.get_logger().info(
            f'published {self.published} frames{waiting}; {self.drops.summary()}; unpaired '
            f'{unpaired or 0}')


def main(args: list[str] | None = None) -> None:
    """Run camera_pose_bridge."""
    run_node(CameraPoseBridge, args)


if __name__ == '__main__':
    main()
