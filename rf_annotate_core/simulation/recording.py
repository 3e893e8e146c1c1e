"""Write a simulated scene as a rosbag2 recording (input contract of design.md) + ground truth.

Messages are written in bag-time order (header stamp plus a small transport delay); colour
frames are rendered one at a time as their turn comes, so memory stays flat. The bag is
built in a hidden sibling directory and renamed into place at the end; on any error or
interruption the partial directory is removed.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.conversions import (
    depth_to_image,
    intrinsics_to_camera_info,
    odometry_msg,
    reads_to_tag_read_array,
    rgb_to_image,
    rosbags_factory,
    tf_message,
)
from rf_annotate_core.errors import ConfigError, OutputError
from rf_annotate_core.ground_truth import GroundTruth, GroundTruthObject, GroundTruthTag
from rf_annotate_core.ground_truth import write_ground_truth as _write_ground_truth
from rf_annotate_core.simulation.render import RenderedFrame, Renderer
from rf_annotate_core.simulation.sequence import (
    STREAM_FAULTS,
    STREAM_RENDER,
    STREAM_TRANSPORT,
    Scene,
    SceneConfig,
    simulate_scene,
    stream,
)
from rf_annotate_core.simulation.trajectory import (
    ANTENNA_FRAME,
    OPTICAL_FRAME,
    TRACKER_FRAME,
    WORLD_FRAME,
)
from rf_annotate_core.types import FloatArray
from rf_annotate_core.typestore import TAG_READ_ARRAY, typestore

log = logging.getLogger(__name__)

TOPIC_COLOR = '/camera/camera/color/image_raw'
TOPIC_DEPTH = '/camera/camera/aligned_depth_to_color/image_raw'
TOPIC_INFO = '/camera/camera/aligned_depth_to_color/camera_info'
TOPIC_POSE = '/camera/odom/sample'
TOPIC_TF_STATIC = '/tf_static'
TOPIC_TAG_READS = '/rfid/tag_reads'
STORAGES = ('mcap', 'sqlite3')

TOPIC_TYPES = {
    TOPIC_COLOR: 'sensor_msgs/msg/Image',
    TOPIC_DEPTH: 'sensor_msgs/msg/Image',
    TOPIC_INFO: 'sensor_msgs/msg/CameraInfo',
    TOPIC_POSE: 'nav_msgs/msg/Odometry',
    TOPIC_TF_STATIC: 'tf2_msgs/msg/TFMessage',
    TOPIC_TAG_READS: TAG_READ_ARRAY,
}

_DELAY_MS = {  # transport delay ranges (ms) from header stamp to bag time
    TOPIC_COLOR: (28.0, 36.0), TOPIC_POSE: (0.4, 1.6), TOPIC_TAG_READS: (2.0, 7.0)}
_DEPTH_AFTER_COLOR_NS = 1_800_000
_INFO_AFTER_DEPTH_NS = 60_000
_TF_STATIC_LEAD_NS = 100_000_000


@dataclass(frozen=True)
class RecordingSummary:
    """What :func:`write_recording` wrote.

    Attributes:
        path: The bag directory.
        storage: ``mcap`` or ``sqlite3``.
        n_frames: Colour frames.
        n_poses: Pose messages.
        n_reads: Tag reads (over all TagReadArray messages).
        n_tags: Tags in the scene (on objects and distractors).
        n_tags_read: Distinct EPCs read at least once.
        n_messages: Messages in the bag.
        size_bytes: Size of the bag directory, ground truth included (bytes).
        seconds: Wall-clock time to write it (s).
    """

    path: Path
    storage: str
    n_frames: int
    n_poses: int
    n_reads: int
    n_tags: int
    n_tags_read: int
    n_messages: int
    size_bytes: int
    seconds: float

    @property
    def size_mb(self) -> float:
        """Size in MB (10^6 bytes)."""
        return self.size_bytes / 1e6

    def line(self) -> str:
        """One-line description."""
        return (f'wrote {self.path}: {self.n_frames} frames, {self.n_poses} poses, '
                f'{self.n_reads} reads of {self.n_tags_read}/{self.n_tags} tags, '
                f'{self.size_mb:.1f} MB ({self.storage}) in {self.seconds:.1f} s')


def _qos(*, latched: bool) -> list[Any]:
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    default = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE,
                QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
                default, default, QosLiveliness.AUTOMATIC, default, False)]


@dataclass(frozen=True)
class _Event:
    bag_ns: int
    order: int
    topic: str
    index: int


def _delays(n: int, topic: str, rng: np.random.Generator) -> NDArray[np.int64]:
    lo, hi = _DELAY_MS[topic]
    return np.round(rng.uniform(lo, hi, n) * 1e6).astype(np.int64)


def _tf_static_stamp(scene: Scene) -> int:
    """The static transforms are stamped (and recorded) before every other message."""
    return scene.first_ns - _TF_STATIC_LEAD_NS


def _schedule(scene: Scene) -> list[_Event]:
    """Every message of the bag as (bag time, topic, index), sorted by bag time."""
    rng = stream(scene.config.seed, STREAM_TRANSPORT)
    frames, poses, batches = scene.frame_stamps_ns, scene.pose_stamps_ns, scene.batch_stamps_ns
    color_ns = frames + _delays(frames.size, TOPIC_COLOR, rng)
    events = [_Event(_tf_static_stamp(scene) + 50_000, 0, TOPIC_TF_STATIC, 0)]
    events += [_Event(int(t), 1, TOPIC_POSE, i)
               for i, t in enumerate(poses + _delays(poses.size, TOPIC_POSE, rng))]
    events += [_Event(int(t), 2, TOPIC_TAG_READS, i)
               for i, t in enumerate(batches + _delays(batches.size, TOPIC_TAG_READS, rng))]
    for i, t in enumerate(color_ns):
        events += [_Event(int(t), 3, TOPIC_COLOR, i),
                   _Event(int(t) + _DEPTH_AFTER_COLOR_NS, 4, TOPIC_DEPTH, i),
                   _Event(int(t) + _DEPTH_AFTER_COLOR_NS + _INFO_AFTER_DEPTH_NS, 5,
                          TOPIC_INFO, i)]
    return sorted(events, key=lambda e: (e.bag_ns, e.order, e.index))


def scene_ground_truth(scene: Scene) -> GroundTruth:
    """The ground truth of a scene (without masks)."""
    cfg = scene.config
    objects = tuple(GroundTruthObject(o.id, o.kind, o.size, o.t_world_object, o.color, o.epc,
                                      o.tag_position, o.tag_normal)
                    for o in scene.layout.objects)
    tags = tuple(GroundTruthTag(t.epc, t.position) for t in scene.layout.distractor_tags)
    return GroundTruth(cfg.seed, cfg.clutter, cfg.hopping, cfg.to_json(), objects, tags,
                       scene.frame_stamps_ns, scene.camera_poses, scene.antenna_poses,
                       scene.intrinsics, WORLD_FRAME)


class _BagWriter:
    """Serialises scene messages topic by topic into an open rosbags writer."""

    def __init__(self, writer: Any, scene: Scene) -> None:
        self.scene = scene
        self.store = typestore()
        self.factory = rosbags_factory(self.store)
        self.writer = writer
        self.connections = {
            topic: writer.add_connection(topic, msgtype, typestore=self.store,
                                         offered_qos_profiles=_qos(
                                             latched=topic == TOPIC_TF_STATIC))
            for topic, msgtype in TOPIC_TYPES.items()}
        self.tracker = scene.motion.tracker_poses(scene.pose_stamps_ns)
        self.batches = scene.batches()
        self.count = 0

    def write(self, event: _Event, msg: Any) -> None:
        data = self.store.serialize_cdr(msg, TOPIC_TYPES[event.topic])
        self.writer.write(self.connections[event.topic], event.bag_ns, data)
        self.count += 1

    def message(self, event: _Event, frame: RenderedFrame | None) -> Any:
        """Build the message of an event (``frame``: the rendered frame of image events)."""
        f, s, i = self.factory, self.scene, event.index
        if event.topic == TOPIC_TF_STATIC:
            return tf_message(s.rig.static_edges(), _tf_static_stamp(s), f)
        if event.topic == TOPIC_POSE:
            return odometry_msg(self.tracker[i], int(s.pose_stamps_ns[i]), WORLD_FRAME,
                                TRACKER_FRAME, f)
        if event.topic == TOPIC_TAG_READS:
            stamp, reads = self.batches[i]
            return reads_to_tag_read_array(reads, stamp, ANTENNA_FRAME, f)
        stamp = int(s.frame_stamps_ns[i])
        if event.topic == TOPIC_INFO:
            return intrinsics_to_camera_info(s.intrinsics, stamp, OPTICAL_FRAME, f)
        if frame is None:
            msg = f'No rendered frame for {event.topic} #{i}'
            raise ConfigError(msg)
        if event.topic == TOPIC_COLOR:
            return rgb_to_image(frame.color, stamp, OPTICAL_FRAME, f)
        return depth_to_image(frame.depth, stamp, OPTICAL_FRAME, f)


def render_frames(scene: Scene) -> Iterator[RenderedFrame]:
    """Render the scene's colour frames in order (one at a time)."""
    renderer = _renderer(scene)
    poses = scene.camera_poses
    for i in range(poses.shape[0]):
        yield _render(renderer, scene.config, poses[i], i)


def _render(renderer: Renderer, cfg: SceneConfig, pose: FloatArray, i: int) -> RenderedFrame:
    """Frame ``i`` with its sensor-noise stream (and, textured, its depth-fault stream)."""
    faults = stream(cfg.seed, STREAM_FAULTS, i) if cfg.textured else None
    return renderer.render(pose, stream(cfg.seed, STREAM_RENDER, i), faults)


def _renderer(scene: Scene) -> Renderer:
    cfg = scene.config
    return Renderer(scene.layout.objects, scene.layout.slabs, scene.intrinsics,
                    depth_noise=cfg.depth_noise, color=cfg.color, textured=cfg.look)


def _open_writer(path: Path, storage: str) -> Any:
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    writer = Writer(path, version=9, storage_plugin=plugin)
    if storage == 'mcap':
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    return writer


def _write_bag(scene: Scene, bag: Path, storage: str, progress: bool) -> tuple[int, Path]:
    """Write the messages and the ground truth into ``bag``; returns the message count."""
    from tqdm import tqdm

    cfg = scene.config
    shape = (cfg.n_frames, cfg.height, cfg.width)
    writer = _open_writer(bag, storage)
    scratch = bag.parent / 'masks.npy'
    masks = np.lib.format.open_memmap(scratch, mode='w+', dtype=np.uint8, shape=shape)
    renderer = _renderer(scene)
    poses = scene.camera_poses
    rendered: dict[int, RenderedFrame] = {}
    bar = tqdm(total=cfg.n_frames, desc=f'simulate {bag.name}', unit='frame',
               file=sys.stderr, disable=not progress, leave=False)
    with writer, bar:
        out = _BagWriter(writer, scene)
        for event in _schedule(scene):
            i = event.index
            if event.topic == TOPIC_COLOR:
                rendered[i] = _render(renderer, cfg, poses[i], i)
                masks[i] = rendered[i].ids
                bar.update(1)
            frame = rendered.get(i) if event.topic in (TOPIC_COLOR, TOPIC_DEPTH) else None
            out.write(event, out.message(event, frame))
            if event.topic == TOPIC_DEPTH:
                rendered.pop(i, None)
    masks.flush()
    _write_ground_truth(bag, scene_ground_truth(scene), masks)
    del masks
    scratch.unlink()
    return out.count, bag


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob('*') if p.is_file())


def _check_output(out: Path, storage: str) -> None:
    if storage not in STORAGES:
        msg = f'Unknown storage {storage!r}; use one of {", ".join(STORAGES)}'
        raise ConfigError(msg)
    if out.exists() or out.is_symlink():
        msg = f'Output {out} exists already; choose a new path or remove it'
        raise OutputError(msg)
    if not out.parent.is_dir():
        msg = f'Output directory {out.parent} does not exist; create it first'
        raise OutputError(msg)
    if not os.access(out.parent, os.W_OK):
        msg = f'Output directory {out.parent} is not writable'
        raise OutputError(msg)


def write_recording(scene_or_config: Scene | SceneConfig, out_path: str | Path, *,
                    storage: str = 'mcap', progress: bool = True) -> RecordingSummary:
    """Simulate (if given a config), render and write a bag directory with ground truth.

    The bag appears whole at ``out_path`` or not at all: it is written into a hidden
    temporary sibling and renamed at the end; the sibling is removed on any error or
    interruption.

    Args:
        scene_or_config: A simulated scene, or the parameters to simulate one.
        out_path: The bag directory to create (must not exist; its parent must).
        storage: ``mcap`` (zstd-compressed chunks) or ``sqlite3``.
        progress: Show a tqdm progress bar on stderr.

    Returns:
        What was written.

    Raises:
        OutputError: ``out_path`` exists, or its parent is missing or not writable.
        ConfigError: Unknown storage, or impossible scene parameters.
    """
    t0 = time.perf_counter()
    out = Path(out_path)
    _check_output(out, storage)
    scene = (scene_or_config if isinstance(scene_or_config, Scene)
             else simulate_scene(scene_or_config))
    tmp = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', suffix='.partial', dir=out.parent))
    try:
        count, bag = _write_bag(scene, tmp / out.name, storage, progress)
        if out.exists():
            msg = f'Output {out} appeared while simulating; it was left untouched'
            raise OutputError(msg)
        bag.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary = RecordingSummary(out, storage, scene.config.n_frames, int(scene.pose_stamps_ns.size),
                               len(scene.reads), len(scene.layout.tags), len(scene.reads.epcs),
                               count, _size(out), time.perf_counter() - t0)
    log.debug(summary.line())
    return summary
