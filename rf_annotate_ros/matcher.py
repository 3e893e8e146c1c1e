"""matcher: tag reads + frame instances + tracks -> EPC-labelled masks and assignments.

The matching (paper III-B/C: spatial profiles, w(t), reward, Hungarian) is re-solved by the
pipeline every ``solve_every_frames`` frames on everything received so far, in a background
thread (or a low-priority child process) so that frames keep flowing while it runs; each frame's
instances are mapped to the tracks of the latest solve (III-D) and published at once as a
labelled mask (16UC1, 0 = unlabelled), its labelled instances and an overlay. The sequence
is finalised by the ``/rf_annotate/finalize`` service or after ``finalize_after_idle_s``
without frames: the final assignments then equal ``rf-annotate annotate`` on the same recording.
"""

from __future__ import annotations

import functools
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rclpy.node import Node

from rf_annotate_core import conversions as cv
from rf_annotate_core import output as out
from rf_annotate_core.errors import ConfigError, MessageError, WorkerError
from rf_annotate_core.pipeline import (
    FrameRecord,
    PipelineConfig,
    SceneAnnotator,
    SceneResult,
    match_scene,
    split_frame,
)
from rf_annotate_core.registration import FrameInstance, Track
from rf_annotate_core.reprojection import paint_epc_labels
from rf_annotate_ros import qos
from rf_annotate_ros._node_utils import (
    BackgroundWorker,
    DropCounter,
    declare_config,
    run_node,
)

MSGS = 'rf_annotate_msgs/msg/'


@dataclass(frozen=True)
class MatcherConfig:
    """Parameters of matcher (the pipeline's are under ``pipeline.``).

    Attributes:
        tag_reads_topic: Input TagReadArray topic.
        frame_instances_topic: Input FrameInstances topic.
        tracks_topic: Input TrackArray topic (latched).
        frame_topic: RGBDFrame topic, read for the overlay's colour image (subscribed only
            while the overlay has subscribers).
        labelled_mask_topic: Output 16UC1 EPC labels per pixel (colour header, 0 = none).
        labelled_instances_topic: Output labelled objects of each mask.
        overlay_topic: Output rgb8 picture for people.
        assignments_topic: Output tag -> track assignments (latched).
        reset_topic: Published (std_msgs/Empty) when a finalise asks for a reset.
        finalize_service: Service rf_annotate_msgs/srv/Finalize.
        final_labelled_mask_topic: With ``republish_final``: every frame's final mask.
        final_labelled_instances_topic: With ``republish_final``: every frame's final objects.
        solve_every_frames: Re-solve the matching after this many new frames (30: every 2 s at
            15 Hz). A live solve costs a few hundred ms of CPU, growing with the scene; solving
            more often makes the live masks follow the evidence sooner but competes with the
            segmentation for the cores (at 10 the graph fell behind 15 Hz on 2 cores).
        finalize_after_idle_s: Finalise when no frame arrived for this long (s); 0: never.
        republish_final: On finalising, publish every frame's mask again with the final
            assignments (what ``rf-annotate annotate`` writes).
        publish_overlay: Publish the overlay picture (drawn only while it has subscribers).
        label_map: JSON/YAML file {EPC or EPC prefix: class name}; empty: EPCs are classes.
        live_solve_worker: Where live solves run: ``thread`` or ``process`` (a child process
            at ``live_solve_nice``, off the interpreter lock of the callbacks: for a robot
            with a core to spare; see docs/ros.md).
        live_solve_nice: Niceness added to the live solves' process (0-19).
        queue_depth: Subscription queues (reliable).
        output_queue_depth: Publisher queues of the per-frame outputs.
    """

    tag_reads_topic: str = '/rfid/tag_reads'
    frame_instances_topic: str = '/rf_annotate/frame_instances'
    tracks_topic: str = '/rf_annotate/tracks'
    frame_topic: str = '/rf_annotate/frame'
    labelled_mask_topic: str = '/rf_annotate/labelled_mask'
    labelled_instances_topic: str = '/rf_annotate/labelled_instances'
    overlay_topic: str = '/rf_annotate/overlay'
    assignments_topic: str = '/rf_annotate/assignments'
    reset_topic: str = '/rf_annotate/reset'
    finalize_service: str = '/rf_annotate/finalize'
    final_labelled_mask_topic: str = '/rf_annotate/final/labelled_mask'
    final_labelled_instances_topic: str = '/rf_annotate/final/labelled_instances'
    solve_every_frames: int = 30
    finalize_after_idle_s: float = 3.0
    republish_final: bool = False
    publish_overlay: bool = True
    label_map: str = ''
    live_solve_worker: str = 'thread'
    live_solve_nice: int = 19
    queue_depth: int = 300
    output_queue_depth: int = 300

    def __post_init__(self) -> None:
        if self.solve_every_frames < 1 or self.finalize_after_idle_s < 0:
            msg = (f'solve_every_frames must be >= 1 and finalize_after_idle_s >= 0, got '
                   f'{self.solve_every_frames}, {self.finalize_after_idle_s}')
            raise ConfigError(msg)


@dataclass
class _Frame:
    """What the matcher keeps per frame besides the pipeline record."""

    header: Any
    frame_index: int


class MatcherNode(Node):
    """The node (see module docs)."""

    def __init__(self) -> None:
        super().__init__('matcher')
        from rf_annotate_msgs.msg import TagReadArray
        from rf_annotate_msgs.srv import Finalize
        from sensor_msgs.msg import Image
        from std_msgs.msg import Empty

        self.cfg = declare_config(self, MatcherConfig)
        self.pipeline = declare_config(self, PipelineConfig, 'pipeline.')
        self.label_map = out.LabelMap.load(self.cfg.label_map) if self.cfg.label_map \
            else out.LabelMap({})
        self.factory = cv.rclpy_factory()
        self.drops = DropCounter(self.get_logger())
        self.worker = BackgroundWorker('live solve', self.cfg.live_solve_worker,
                                       self.cfg.live_solve_nice)
        self._new_scene()
        c, internal = self.cfg, qos.internal(self.cfg.queue_depth)
        self.create_subscription(TagReadArray, c.tag_reads_topic, self._on_reads, internal)
        self.create_subscription(self.factory(cv.FRAME_INSTANCES), c.frame_instances_topic,
                                 self._on_instances, internal)
        self.create_subscription(self.factory(cv.TRACK_ARRAY), c.tracks_topic, self._on_tracks,
                                 qos.latched())
        self._frame_sub: Any = None  # RGBDFrame, only while the overlay has subscribers
        outq = qos.output(c.output_queue_depth)
        self.pub_mask = self.create_publisher(Image, c.labelled_mask_topic, outq)
        self.pub_instances = self.create_publisher(self.factory(MSGS + 'LabelledInstanceArray'),
                                                   c.labelled_instances_topic, outq)
        self.pub_overlay = self.create_publisher(Image, c.overlay_topic, outq)
        self.pub_assignments = self.create_publisher(self.factory(MSGS + 'AssignmentArray'),
                                                     c.assignments_topic, qos.latched())
        self.pub_final_mask = self.create_publisher(Image, c.final_labelled_mask_topic, outq)
        self.pub_final_instances = self.create_publisher(
            self.factory(MSGS + 'LabelledInstanceArray'), c.final_labelled_instances_topic, outq)
        self.pub_reset = self.create_publisher(Empty, c.reset_topic, qos.internal(10))
        self.create_service(Finalize, c.finalize_service, self._on_finalize)
        self.create_timer(0.25, self._check_idle)
        self._follow_overlay_subscribers()
        self.get_logger().info(f'matcher {self.pipeline.matcher!r}: labelled masks on '
                               f'{c.labelled_mask_topic}, assignments on {c.assignments_topic}')

    # --- scene state --------------------------------------------------------------------

    def _new_scene(self) -> None:
        self.annotator = SceneAnnotator(self.pipeline)
        self.latest_tracks: list[Track] = []
        self.latest_joined: dict[tuple[int, int], int] = {}
        self.track_frames = 0
        self.frames: list[_Frame] = []
        self.result: SceneResult | None = None
        self.solved_frames = 0
        self.final_frames = -1
        self.last_frame_time = time.monotonic()
        self.colours: OrderedDict[int, Any] = OrderedDict()
        self.world_frame = ''

    # --- callbacks ----------------------------------------------------------------------

    def _on_reads(self, msg: Any) -> None:
        reads = cv.tag_read_array_to_reads(msg, self.cfg.tag_reads_topic)
        stamp = cv.stamp_to_ns(msg.header.stamp)
        for _ in range(len(msg.reads) - len(reads)):
            self.drops.drop(self.cfg.tag_reads_topic, stamp,
                            'tag read without phase or frequency')
        self.annotator.add_reads(reads)

    def _on_tracks(self, msg: Any) -> None:
        try:
            tracks = cv.tracks_from_msg(msg, self.cfg.tracks_topic)
            joined = cv.joined_from_msg(msg, self.cfg.tracks_topic)
        except MessageError as err:
            self.drops.drop(self.cfg.tracks_topic, cv.stamp_to_ns(msg.header.stamp), str(err))
            return
        self.latest_tracks, self.latest_joined = tracks, joined
        self.track_frames = int(msg.frames)
        self.world_frame = str(msg.header.frame_id)

    def _on_frame(self, msg: Any) -> None:
        self.colours[cv.stamp_to_ns(msg.header.stamp)] = msg.color
        while len(self.colours) > 2 * self.cfg.solve_every_frames + 30:
            self.colours.popitem(last=False)

    def _on_instances(self, msg: Any) -> None:
        stamp = cv.stamp_to_ns(msg.header.stamp)
        try:
            labels, instances = cv.frame_labels_and_instances(msg, self.cfg.frame_instances_topic)
            poses = cv.pose_to_matrix(msg.camera_pose), cv.pose_to_matrix(msg.antenna_pose)
        except (MessageError, ConfigError) as err:  # ConfigError: a quaternion of norm 0
            self.drops.drop(self.cfg.frame_instances_topic, stamp, str(err).split(': ', 1)[-1])
            return
        index = len(self.annotator.records)
        self.frames.append(_Frame(msg.header, int(msg.frame_index)))
        self.last_frame_time = time.monotonic()
        self._adopt_live_solve()
        self._publish_frame(index, instances, labels, self.pub_mask, self.pub_instances,
                            overlay=True)
        # after the mask: compressing the labels for the record is off the latency path
        self.annotator.add_record(FrameRecord.of_labels(
            labels, index=index, stamp_ns=stamp, instances=instances, t_world_camera=poses[0],
            t_world_antenna=poses[1]))
        self._start_live_solve_if_due()  # until the first one is done, nothing is labelled

    def _follow_overlay_subscribers(self) -> None:
        """Subscribe to the colour frames only while someone subscribes to the overlay.

        An RGBDFrame at 640x480 is 1.5 MB to take in and the overlay 0.9 MB to draw and send:
        about a quarter of this node's CPU, spent for nobody when no one looks.
        """
        wanted = self.cfg.publish_overlay and self.pub_overlay.get_subscription_count() > 0
        if wanted and self._frame_sub is None:
            self._frame_sub = self.create_subscription(
                self.factory(cv.RGBD_FRAME), self.cfg.frame_topic, self._on_frame,
                qos.internal(self.cfg.queue_depth))
        elif not wanted and self._frame_sub is not None:
            self.destroy_subscription(self._frame_sub)
            self._frame_sub = None
            self.colours.clear()

    def _check_idle(self) -> None:
        self._follow_overlay_subscribers()
        self._adopt_live_solve()
        if self.frames and self.final_frames != len(self.frames):
            self._start_live_solve_if_due()  # frames that came in a burst
        idle = self.cfg.finalize_after_idle_s
        if idle > 0 and self.frames and self.final_frames != len(self.frames) and \
                time.monotonic() - self.last_frame_time >= idle:
            self.finalize()

    def _on_finalize(self, request: Any, response: Any) -> Any:
        if not self.frames:
            response.success = False
            response.message = 'nothing to finalise: no frame instances received yet'
            return response
        response.assignments = self.finalize()
        response.success = True
        response.message = (f'{len(self.frames)} frames, {len(self.latest_tracks)} tracks, '
                            f'{len(response.assignments.assignments)} tags')
        if request.reset:
            self.reset()
            response.message += '; reset for the next scene'
        return response

    # --- solving ------------------------------------------------------------------------

    def _solve(self, *, final: bool) -> Any:
        if final and self.track_frames != len(self.frames):
            self.get_logger().warning(
                f'finalising while the tracks cover {self.track_frames} frames and '
                f'{len(self.frames)} frame instances arrived: the result can differ from the '
                'offline one')
        self.result = self.annotator.solve(tracks=self.latest_tracks, joined=self.latest_joined)
        self.solved_frames = len(self.frames)
        msg = self._assignments_msg(self.result, final)
        self.pub_assignments.publish(msg)
        return msg

    def _start_live_solve_if_due(self) -> None:
        due = self.result is None or \
            len(self.frames) - self.solved_frames >= self.cfg.solve_every_frames
        if not due or self.worker.busy:
            return  # one at a time; the next frame (or the timer) asks again
        stamps, antenna = self.annotator.frame_geometry()
        solve = functools.partial(match_scene, antenna_axes=self.annotator.antenna_axes(),
                                  joined=self.latest_joined)
        self.worker.submit(len(self.frames), solve, self.pipeline, self.latest_tracks,
                           self.annotator.reads, stamps, antenna)

    def _adopt_live_solve(self) -> None:
        """Take over a finished background solve (in the executor's thread)."""
        try:
            done = self.worker.take()
        except WorkerError as err:  # keep labelling with the previous solve
            self.get_logger().error(f'live solve failed: {err}')
            return
        if done is None:
            return
        self.solved_frames, self.result = done
        self.pub_assignments.publish(self._assignments_msg(self.result, False))

    def finalize(self) -> Any:
        """Solve on everything received, publish the final assignments (and masks)."""
        self.worker.discard()  # the final solve covers everything
        msg = self._solve(final=True)
        self.final_frames = len(self.frames)
        result = self.result
        if result is not None:
            matched = sum(a.matched for a in msg.assignments)
            self.get_logger().info(f'final: {len(self.frames)} frames, {len(result.tracks)} '
                                   f'tracks, {matched}/{len(result.epcs)} tags matched')
        if self.cfg.republish_final:
            for record in self.annotator.records:
                self._publish_frame(record.index, record.instances, record.labels(),
                                    self.pub_final_mask, self.pub_final_instances, overlay=False)
        return msg

    def reset(self) -> None:
        """Forget the scene and tell the other nodes to do the same."""
        from std_msgs.msg import Empty

        self.get_logger().info(f'reset after {len(self.frames)} frames')
        self.pub_reset.publish(Empty())
        self.worker.discard()
        self._new_scene()

    # --- outputs ------------------------------------------------------------------------

    def _frame_labels(self, index: int, instances: tuple[FrameInstance, ...],
                      seg: NDArray[np.uint16], result: SceneResult | None) -> NDArray[np.uint16]:
        if result is None:
            return np.zeros(seg.shape, dtype=np.uint16)
        reproject = self.annotator.reprojection_of(result)
        tracks_of = (result.frame_tracks[index] if index < len(result.frame_tracks)
                     else reproject.assign(list(instances)))
        seg, tracks_of = split_frame(self.annotator.config, reproject, seg, instances, tracks_of)
        return paint_epc_labels(seg, tracks_of, result.label_of_track)

    def _publish_frame(self, index: int, instances: tuple[FrameInstance, ...],
                       seg: NDArray[np.uint16], pub_mask: Any, pub_instances: Any, *,
                       overlay: bool) -> None:
        """Publish a frame's labelled mask and objects (and overlay) from its instances and
        decoded segmentation ``seg``. Before the first solve is done the mask is all 0."""
        result = self.result
        info = self.frames[index]
        labels = self._frame_labels(index, instances, seg, result)
        stamp, frame_id = cv.stamp_to_ns(info.header.stamp), str(info.header.frame_id)
        pub_mask.publish(cv.labels_to_image(labels, stamp, frame_id, self.factory))
        pub_instances.publish(self._instances_msg(labels, result, info))
        if overlay and self.cfg.publish_overlay:
            colour = self.colours.pop(stamp, None)
            if colour is not None:
                self._publish_overlay(colour, labels, result, stamp, frame_id)

    def _publish_overlay(self, colour: Any, labels: NDArray[np.uint16],
                         result: SceneResult | None, stamp: int, frame_id: str) -> None:
        try:
            rgb = cv.image_to_rgb(colour, self.cfg.frame_topic)
        except MessageError as err:
            self.drops.drop(self.cfg.frame_topic, stamp, str(err).split(': ', 1)[-1])
            return
        epcs = result.epcs if result is not None else ()
        pic = out.overlay_image(rgb, labels, self.label_map.short_names(epcs), len(epcs))
        self.pub_overlay.publish(cv.rgb_to_image(pic, stamp, frame_id, self.factory))

    def _instances_msg(self, labels: NDArray[np.uint16], result: SceneResult | None,
                       info: _Frame) -> Any:
        f = self.factory
        items = [] if result is None else self._labelled_instances(labels, result)
        return f(MSGS + 'LabelledInstanceArray')(header=info.header,
                                                 frame_index=info.frame_index, instances=items)

    def _labelled_instances(self, labels: NDArray[np.uint16], result: SceneResult) -> list[Any]:
        f = self.factory
        cls = f(MSGS + 'LabelledInstance')
        track_of_epc = {epc: tid for tid, epc in result.epc_of_track.items()}
        centroid_of = {t.track_id: t.centroid for t in result.tracks}
        items = []
        for value, area, (x, y, w, h) in out.label_boxes(labels):
            epc = result.epcs[value - 1]
            tid = track_of_epc[epc]
            c = centroid_of[tid]
            items.append(cls(
                label=value, epc=epc, category=self.label_map.category_of(epc),
                confidence=float(result.confidence_of_track.get(tid, 0.0)), track_id=int(tid),
                area=area, bbox_x=x, bbox_y=y, bbox_width=w, bbox_height=h,
                centroid=f('geometry_msgs/msg/Point')(x=float(c[0]), y=float(c[1]),
                                                      z=float(c[2]))))
        return items

    def _assignments_msg(self, result: SceneResult, final: bool) -> Any:
        f = self.factory
        cls = f(MSGS + 'Assignment')
        reads = self.annotator.reads
        counts = dict(zip(*np.unique(reads.epc, return_counts=True))) if len(reads) else {}
        track_of_epc = {epc: tid for tid, epc in result.epc_of_track.items()}
        pair_of_tag = {p.tag_index: p for p in result.match.pairs}
        items = []
        for j, epc in enumerate(result.epcs):
            tid = track_of_epc.get(epc)
            pair = pair_of_tag.get(j)
            items.append(cls(
                epc=epc, label=result.label_of_epc(epc) if tid is not None else 0,
                category=self.label_map.category_of(epc), matched=tid is not None,
                track_id=int(tid or 0),
                confidence=float(result.confidence_of_track.get(tid, 0.0)) if tid else 0.0,
                reward=float(pair.reward) if pair else 0.0,
                normalised_reward=float(pair.normalised_reward) if pair else 0.0,
                reads=int(counts.get(epc, 0)),
                reason='' if tid is not None else (result.match.reason_of_tag(j) or 'no track')))
        stamp = cv.stamp_to_ns(self.frames[-1].header.stamp) if self.frames else 0
        matched_ids = set(result.epc_of_track)
        return f(MSGS + 'AssignmentArray')(
            header=cv.make_header(stamp, self.world_frame, f), frames=self.solved_frames,
            tracks=len(result.tracks), is_final=final, matcher=result.matcher,
            assignments=items,
            unmatched_tracks=[int(t.track_id) for t in result.tracks
                              if t.track_id not in matched_ids])

    def close(self) -> None:
        """Stop the live solves; log what was labelled and dropped."""
        self.worker.close()
        self.get_logger().info(f'received {len(self.frames)} frames and '
                               f'{len(self.annotator.reads)} tag reads; {self.drops.summary()}')


def main(args: list[str] | None = None) -> None:
    """Run matcher."""
    run_node(MatcherNode, args)


if __name__ == '__main__':
    main()
