"""instance_registrar: /rf_annotate/frame -> /rf_annotate/frame_instances + /rf_annotate/tracks.

Each synchronised frame is segmented and its instances registered into tracks (paper III-A)
by the pipeline's segmenter and registrar, exactly as ``rf-annotate annotate`` does. Every
frame gives one FrameInstances message (segmentation, candidate mask, world clouds); the
current tracks (pruned and merged) are published latched, at most every ``tracks_period_s``
and once more after the last frame, so the matcher always gets the final state; their
merges run in a background thread (or a low-priority child process), off the frame path.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

from rclpy.node import Node

from rf_annotate_core import conversions as cv
from rf_annotate_core.errors import ConfigError, MessageError, WorkerError
from rf_annotate_core.pipeline import PipelineConfig, SceneAnnotator
from rf_annotate_core.registration import tracks_and_joints
from rf_annotate_ros import qos
from rf_annotate_ros._node_utils import (
    BackgroundWorker,
    DropCounter,
    declare_config,
    run_node,
)


@dataclass(frozen=True)
class RegistrarConfig:
    """Parameters of instance_registrar (the pipeline's are under ``pipeline.``).

    Attributes:
        frame_topic: Input RGBDFrame topic.
        frame_instances_topic: Output FrameInstances topic.
        tracks_topic: Output TrackArray topic (latched).
        reset_topic: std_msgs/Empty: forget the scene and start the next one.
        frame_queue_depth: Subscription queue of frames; deep, so that a backlog is not lost.
        output_queue_depth: Publisher queue of frame instances.
        tracks_period_s: Least time between two TrackArray messages (s).
        tracks_worker: Where the tracks' final merges run: ``thread`` or ``process`` (a
            child process at ``tracks_nice``, off the interpreter lock of the frame callback).
        tracks_nice: Niceness added to the tracks' process (0-19).
    """

    frame_topic: str = '/rf_annotate/frame'
    frame_instances_topic: str = '/rf_annotate/frame_instances'
    tracks_topic: str = '/rf_annotate/tracks'
    reset_topic: str = '/rf_annotate/reset'
    frame_queue_depth: int = 300
    output_queue_depth: int = 300
    tracks_period_s: float = 0.5
    tracks_worker: str = 'thread'
    tracks_nice: int = 19

    def __post_init__(self) -> None:
        if not self.tracks_period_s > 0:
            msg = f'tracks_period_s must be > 0 s, got {self.tracks_period_s}'
            raise ConfigError(msg)


class InstanceRegistrarNode(Node):
    """The node (see module docs)."""

    def __init__(self) -> None:
        super().__init__('instance_registrar')
        from std_msgs.msg import Empty

        self.cfg = declare_config(self, RegistrarConfig)
        self.pipeline = declare_config(self, PipelineConfig, 'pipeline.')
        self.factory = cv.rclpy_factory()
        self.drops = DropCounter(self.get_logger())
        self.worker = BackgroundWorker('tracks', self.cfg.tracks_worker, self.cfg.tracks_nice)
        self._new_scene()
        self.create_subscription(self.factory(cv.RGBD_FRAME), self.cfg.frame_topic, self._on_frame,
                                 qos.internal(self.cfg.frame_queue_depth))
        self.create_subscription(Empty, self.cfg.reset_topic, self._on_reset, qos.internal(10))
        self.pub_instances = self.create_publisher(
            self.factory(cv.FRAME_INSTANCES), self.cfg.frame_instances_topic,
            qos.internal(self.cfg.output_queue_depth))
        self.pub_tracks = self.create_publisher(self.factory(cv.TRACK_ARRAY), self.cfg.tracks_topic,
                                                qos.latched())
        self.create_timer(self.cfg.tracks_period_s / 2, self._publish_tracks_if_due)
        self.get_logger().info(f'segmenter {self.pipeline.segmenter!r}: {self.cfg.frame_topic} '
                               f'-> {self.cfg.frame_instances_topic}, {self.cfg.tracks_topic}')

    def _new_scene(self) -> None:
        self.annotator = SceneAnnotator(self.pipeline)
        self.frames = 0
        self.next_index: int | None = None
        self.world_frame = ''
        self.last_stamp_ns = 0
        self.tracks_published_at = 0
        self.tracks_time = 0.0

    def _on_reset(self, _msg: Any) -> None:
        self.get_logger().info(f'reset after {self.frames} frames')
        self.worker.discard()  # tracks of the scene that is over
        self._new_scene()

    def _on_frame(self, msg: Any) -> None:
        stamp = cv.stamp_to_ns(msg.header.stamp)
        try:
            frame = cv.rgbd_frame_from_msg(msg, self.cfg.frame_topic)
        except MessageError as err:
            self.drops.drop(self.cfg.frame_topic, stamp, str(err).split(': ', 1)[-1])
            return
        self._check_index(int(msg.frame_index), stamp)
        frame = dataclasses.replace(frame, index=self.frames)
        labels = self.annotator.segmenter.segment(frame)
        registrar = self.annotator.registrar
        matched = registrar.match_frame(frame, labels)
        kept = self.annotator.thinned(frame.index, [inst for inst, _cid in matched], frame)
        matched = [(inst, cid) for inst, (_full, cid) in zip(kept, matched)]
        self.world_frame = str(msg.world_frame)
        self.pub_instances.publish(cv.frame_instances_msg(
            header=msg.header, frame_index=self.frames, world_frame=self.world_frame,
            frame=frame, labels=labels, matched=matched, factory=self.factory))
        registrar.commit()  # after publishing: the candidates' update is off the latency path
        self.frames += 1
        self.last_stamp_ns = stamp
        self._publish_tracks_if_due()

    def _check_index(self, index: int, stamp: int) -> None:
        if self.next_index is not None and index > self.next_index:
            for _ in range(index - self.next_index):
                self.drops.drop(self.cfg.frame_topic, stamp, 'frame lost upstream (gap in '
                                'frame_index): the result can differ from the offline one')
        self.next_index = index + 1

    def _publish_tracks_if_due(self) -> None:
        """Publish the tracks that the worker finished; start the next ones when due.

        The merges of :func:`~rf_annotate_core.registration.final_tracks` take 15-20 ms at
        640x480 and grow with the scene: in the frame callback they would hold up the next
        frame's instances.
        """
        self._publish_finished_tracks()
        if self.worker.busy or self.frames == self.tracks_published_at or \
                time.monotonic() - self.tracks_time < self.cfg.tracks_period_s:
            return
        registrar = self.annotator.registrar
        self.tracks_time = time.monotonic()
        self.tracks_published_at = self.frames
        self.worker.submit((self.frames, self.last_stamp_ns, registrar.candidate_count),
                           tracks_and_joints, registrar.established(), registrar.config,
                           registrar.joints())

    def _publish_finished_tracks(self) -> None:
        try:
            done = self.worker.take()
        except WorkerError as err:
            self.get_logger().error(f'tracks failed: {err}')
            self.tracks_published_at = -1  # try again when due
            return
        if done is None:
            return
        (frames, stamp_ns, candidates), (tracks, joined) = done
        self.pub_tracks.publish(cv.tracks_msg(
            tracks, stamp_ns=stamp_ns, world_frame=self.world_frame, frames=frames,
            candidates=candidates, factory=self.factory, joined=joined))

    def close(self) -> None:
        """Stop the worker; log what was registered and dropped."""
        self.worker.close()
        self.get_logger().info(
            f'published {self.frames} frame instances, '
            f'{len(self.annotator.registrar.tracks()) if self.frames else 0} tracks; '
            f'{self.drops.summary()}')


def main(args: list[str] | None = None) -> None:
    """Run instance_registrar."""
    run_node(InstanceRegistrarNode, args)


if __name__ == '__main__':
    main()
