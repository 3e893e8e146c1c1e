"""Reading a recording per the input contract (design.md) with rosbags' AnyReader.

One pass over the bag streams the images frame by frame, paired by header stamp, with the
tracker pose interpolated at the colour stamp and resolved to camera and antenna poses through
/tf_static, while the small topics (poses, /tf_static, tag reads) are collected; a frame waits
until the poses have passed its stamp. :meth:`Recording.static_scene` reads the small topics
alone (a pass of its own when called before :meth:`Recording.frames`).
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rf_annotate_core import conversions as cv
from rf_annotate_core.errors import BagError, MessageError, MissingTopicError, TransformError
from rf_annotate_core.frames import FrameSynchronizer, PoseBuffer, TransformTree
from rf_annotate_core.salvage import STORAGE_SUFFIXES, Salvage, open_salvage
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
    """The small topics of a recording: poses, transforms, tag reads and frame names."""

    poses: PoseBuffer
    tree: TransformTree
    reads: TagReads
    tracker_frame: str
    antenna_frame: str


class Recording:
    """A recording opened for reading; use as a context manager."""

    def __init__(self, path: str | Path, topics: TopicConfig | None = None,
                 sync: SyncConfig | None = None, *, strict: bool = False,
                 tag_reads: bool = True) -> None:
        """Open ``path`` (a rosbag2 directory, or one ``.mcap`` / ``.db3`` file).

        A recording that was not closed (no ``metadata.yaml``, an MCAP file cut short) is
        read up to its last complete chunk, and :attr:`salvage` says what was read;
        ``strict`` refuses it instead. ``tag_reads=False`` reads the camera and poses alone
        (a recording made without a reader, to look at the frames): no tag reads are
        needed, and the antenna pose of each frame is the camera's.
        """
        self.path = Path(path)
        self.with_reads = tag_reads
        self.topics = topics or TopicConfig()
        self.sync = sync or SyncConfig()
        self.stats = ReadStats()
        self._reader, self.salvage = _open_reader(self.path, strict)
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
        if self.with_reads:
            self._connections(t.tag_reads, (TAG_READ_ARRAY,))

    def static_scene(self) -> StaticScene:
        """Poses, /tf_static and every tag read (cached; read with the frames when
        :meth:`frames` ran first, else in a pass of their own)."""
        if self._static is None:
            self.check()
            self._static = self._read_static()
        return self._static

    def _read_static(self) -> StaticScene:
        acc = _StaticReader(self)
        # one pass over the bag for all three topics (each pass decompresses every chunk)
        for conn, msg in self._messages(acc.connections):
            acc.add(conn.topic, msg)
        return acc.finish()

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
        """Synchronised RGB-D frames with world poses, in colour-stamp order.

        If :meth:`static_scene` was not read yet, poses, transforms and tag reads are read in
        the same pass (a frame waits until the poses reach ``_POSE_LEAD_NS`` past its stamp);
        should more than ``_MAX_PENDING`` frames wait (poses or tag reads start late), the pass
        reads only those topics and the frames come from a second pass.
        """
        t = self.topics
        acc = None if self._static is not None else _StaticReader(self)
        if acc is not None:
            self.check()
        frame_conns = (self._connections(t.color, ('sensor_msgs/msg/Image',))
                       + self._connections(t.depth, ('sensor_msgs/msg/Image',))
                       + self._connections(t.camera_info, ('sensor_msgs/msg/CameraInfo',)))
        stream_of = {t.color: 'color', t.depth: 'depth', t.camera_info: 'info'}
        sync: FrameSynchronizer[Any] = FrameSynchronizer(self.sync.tolerance_ns)
        out = _FrameEmitter(self)
        pending: deque[Any] = deque()
        conns = frame_conns + (acc.connections if acc is not None else [])
        static_only = False
        for conn, msg in self._messages(conns):
            if acc is not None and conn.topic in acc.kinds:
                acc.add(conn.topic, msg)
            elif not static_only:
                stamp = cv.stamp_to_ns(msg.header.stamp)
                pending.extend(sync.push(stream_of[conn.topic], stamp, msg))
            while pending and (acc is None or acc.covers(pending[0].stamp_ns)):
                static = self._static if acc is None else acc.view()
                frame = out.emit(pending.popleft(), static)
                if frame is not None:
                    yield frame
            if len(pending) > _MAX_PENDING:
                pending.clear()
                static_only = True
        if acc is not None:
            self._static = acc.finish()
        if static_only:
            yield from self._second_pass(out, frame_conns, stream_of)
            return
        for item in pending:
            frame = out.emit(item, self._static)
            if frame is not None:
                yield frame
        self._finish_frames(sync, out.index)

    def _second_pass(self, out: _FrameEmitter, conns: list[Any],
                     stream_of: dict[str, str]) -> Iterator[RGBDFrame]:
        sync: FrameSynchronizer[Any] = FrameSynchronizer(self.sync.tolerance_ns)
        already = out.last_stamp
        for conn, msg in self._messages(conns):
            stamp = cv.stamp_to_ns(msg.header.stamp)
            for item in sync.push(stream_of[conn.topic], stamp, msg):
                if item.stamp_ns <= already:
                    continue  # given out by the first pass
                frame = out.emit(item, self._static)
                if frame is not None:
                    yield frame
        self._finish_frames(sync, out.index)

    def _finish_frames(self, sync: FrameSynchronizer[Any], frames: int) -> None:
        for stream, n in sync.dropped.items():
            if n:
                self.stats.skipped[f'unpaired {stream}'] += n
        if frames == 0:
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
            camera = static.tree.lookup(static.tracker_frame, cam_frame)
            if not static.antenna_frame:
                return camera, camera
            return camera, static.tree.lookup(static.tracker_frame, static.antenna_frame)
        except TransformError as err:
            msg = f'{self.path}: {err}'
            raise TransformError(msg) from None


def _open_reader(path: Path, strict: bool) -> tuple[Any, Salvage | None]:
    """rosbags' AnyReader, or a salvage reader for a recording that was not closed."""
    from rosbags.highlevel import AnyReader

    if not path.exists():
        msg = f'{path}: no such file or directory'
        raise BagError(msg)
    closed = path.is_dir() and (path / 'metadata.yaml').is_file()
    if closed:
        try:
            reader = AnyReader([path], default_typestore=typestore())
            reader.open()
        except Exception as err:
            problem = f'{type(err).__name__}: {err}'
            if strict or not _has_storage(path):
                msg = f'{path}: not a readable rosbag2 recording ({problem})'
                raise BagError(msg) from None
            log.warning('%s: rosbags cannot read it (%s); reading its storage files as they are',
                        path, problem)
            return _salvage(path, f'unreadable as written ({problem})')
        return reader, None
    problem = 'no metadata.yaml' if path.is_dir() else 'a storage file without metadata.yaml'
    if strict:
        msg = (f'{path}: {problem}: the recording was not closed (drop --strict to read it up '
               'to its last complete chunk)')
        raise BagError(msg)
    return _salvage(path, problem)


def _has_storage(path: Path) -> bool:
    return any(p.suffix in STORAGE_SUFFIXES for p in path.iterdir())


def _salvage(path: Path, problem: str) -> tuple[Any, Salvage]:
    reader = open_salvage(path, problem)
    log.warning('%s: %s', path, reader.salvage.describe())
    return reader, reader.salvage


_POSE_LEAD_NS = 100_000_000
"""In one pass, a frame is made once a pose this far past its stamp has arrived (poses that
arrive out of order within this lead are still used for it)."""

_MAX_PENDING = 64
"""Frames that may wait for poses, transforms or the first tag reads in one pass."""


class _StaticReader:
    """Collects /tf_static, the poses and the tag reads of a recording as they come."""

    def __init__(self, rec: Recording) -> None:
        t = rec.topics
        self.rec = rec
        self.connections = (rec._connections(t.tf_static, ('tf2_msgs/msg/TFMessage',))
                            + rec._connections(t.pose, POSE_TYPES)
                            + (rec._connections(t.tag_reads, (TAG_READ_ARRAY,))
                               if rec.with_reads else []))
        self.kinds = {t.tf_static: 'tf', t.pose: 'pose', t.tag_reads: 'tags'}
        self.tree = TransformTree()
        self.poses = PoseBuffer(max_gap_ns=rec.sync.max_pose_gap_ns)
        self.tracker = t.tracker_frame
        self.parts: list[TagReads] = []
        self.antenna = ''
        self.tf_seen = False

    def add(self, topic: str, msg: Any) -> None:
        what = self.kinds[topic]
        if what == 'tf':
            for parent, child, tf in cv.tf_message_to_edges(msg):
                self.tree.add(parent, child, tf)
            self.tf_seen = True
        elif what == 'pose':
            child = self.rec._add_pose(self.poses, msg)
            self.tracker = self.tracker or child
        else:
            self.antenna = self.antenna or str(msg.header.frame_id)
            self.parts.append(self.rec._tag_reads(msg))

    def covers(self, stamp_ns: int) -> bool:
        """Whether a frame at ``stamp_ns`` can be made now, as the whole recording would."""
        latest = self.poses.latest_ns
        return (latest is not None and latest >= stamp_ns + _POSE_LEAD_NS and self.tf_seen
                and bool(self.tracker) and (bool(self.antenna) or not self.rec.with_reads)
                and len(self.poses) >= 2)

    def view(self) -> StaticScene:
        """The scene so far (without the tag reads), for making frames."""
        return StaticScene(self.poses, self.tree, TagReads.empty(), self.tracker, self.antenna)

    def finish(self) -> StaticScene:
        """The whole scene; raises BagError for too few poses, no tag reads, no antenna."""
        rec, t = self.rec, self.rec.topics
        if len(self.poses) < 2:
            msg = f'{rec.path}: {t.pose} has {len(self.poses)} usable poses; at least 2 are needed'
            raise BagError(msg)
        if not self.tracker:
            msg = f'{rec.path}: {t.pose} carries no child frame; set the tracker frame'
            raise BagError(msg)
        reads = TagReads.concatenate(self.parts) if self.parts else TagReads.empty()
        if not rec.with_reads:
            return StaticScene(self.poses, self.tree, reads, self.tracker, '')
        if len(reads) == 0:
            msg = f'{rec.path}: no usable tag reads on {t.tag_reads}'
            raise BagError(msg)
        if not self.antenna:
            msg = f'{rec.path}: {t.tag_reads} header.frame_id (the antenna frame) is empty'
            raise BagError(msg)
        rec.stats.tag_reads = len(reads)
        return StaticScene(self.poses, self.tree, reads, self.tracker, self.antenna)


class _FrameEmitter:
    """Makes frames from synchronised items in order, numbering them and skipping bad ones."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self.index = 0
        self.last_stamp = -1
        self.extrinsics: dict[str, tuple[FloatArray, FloatArray]] = {}

    def emit(self, item: Any, static: StaticScene | None) -> RGBDFrame | None:
        rec = self.rec
        if item.stamp_ns <= self.last_stamp:
            rec.stats.skip('colour stamp out of order', f'{rec.topics.color} at {item.stamp_ns} ns')
            return None
        if static is None:
            return None
        frame = rec._frame(self.index, item.stamp_ns, item.color, item.depth, item.info,
                           static, self.extrinsics)
        if frame is None:
            return None
        self.last_stamp = item.stamp_ns
        self.index += 1
        rec.stats.frames = self.index
        return frame
