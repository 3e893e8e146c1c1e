"""The one place where ROS messages and numpy meet.

Works on rclpy messages and on rosbags dataclasses alike (same field names). Reading is
duck-typed; building takes a :class:`MessageFactory` that returns message classes by their
full name (``sensor_msgs/msg/Image``), so the same code fills a bag and a publisher.
Inputs are checked with exceptions that name the field and the fix, never ``assert``.
"""

from __future__ import annotations

import array
import importlib
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError, MessageError
from rf_annotate_core.geometry import quaternion_of, transform_from
from rf_annotate_core.types import CameraIntrinsics, FloatArray, RGBDFrame, TagReads

if TYPE_CHECKING:
    from rf_annotate_core.pipeline import FrameRecord
    from rf_annotate_core.registration import FrameInstance, Track

NS_PER_S = 1_000_000_000

COLOR_ENCODINGS = ('rgb8', 'bgr8')
DEPTH_ENCODINGS = ('16UC1', 'mono16', '32FC1')


class MessageFactory(Protocol):
    """Returns the message class for a full type name such as ``sensor_msgs/msg/Image``."""

    def __call__(self, name: str) -> Any: ...


def rosbags_factory(store: Any) -> MessageFactory:
    """Message classes from a rosbags typestore."""
    def factory(name: str) -> Any:
        return store.types[name]
    return factory


def rclpy_factory() -> MessageFactory:
    """Message classes from the installed rosidl Python packages (rclpy side)."""
    def factory(name: str) -> Any:
        pkg, kind, cls = name.split('/')
        return getattr(importlib.import_module(f'{pkg}.{kind}'), cls)
    return factory


def _is_rosbags(cls: Any) -> bool:
    return hasattr(cls, '__msgtype__')


# --- time -------------------------------------------------------------------------------

def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time to integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int, factory: MessageFactory) -> Any:
    """Integer nanoseconds to builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return factory('builtin_interfaces/msg/Time')(sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str, factory: MessageFactory) -> Any:
    """std_msgs/Header."""
    return factory('std_msgs/msg/Header')(stamp=ns_to_stamp(stamp_ns, factory), frame_id=frame_id)


# --- images -----------------------------------------------------------------------------

def _image_buffer(msg: Any, bytes_per_pixel: int, topic: str) -> NDArray[np.uint8]:
    """The image's (H, W * bytes_per_pixel) pixel bytes, a copy where the message's data is
    a mutable ``array('B')`` (rclpy), so that the pixels do not alias the message."""
    return _image_rows(msg, bytes_per_pixel, topic, copy=isinstance(msg.data, array.array))


def _image_rows(msg: Any, bytes_per_pixel: int, topic: str, *, copy: bool = False,
                ) -> NDArray[np.uint8]:
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data) if copy else msg.data, dtype=np.uint8)
    if height <= 0 or width <= 0:
        raise MessageError(f'{topic}: image has no pixels ({width}x{height})')
    if step < width * bytes_per_pixel:
        raise MessageError(f'{topic}: step {step} is less than width*{bytes_per_pixel}')
    if data.size != height * step:
        msg_ = f'{topic}: data has {data.size} bytes, expected height*step = {height * step}'
        raise MessageError(msg_)
    rows = data.reshape(height, step)[:, : width * bytes_per_pixel]
    return rows


def _color_encoding(msg: Any, topic: str) -> str:
    """The colour image's encoding; MessageError unless rgb8 or bgr8."""
    enc = str(msg.encoding)
    if enc not in COLOR_ENCODINGS:
        raise MessageError(f'{topic}: colour encoding {enc!r} is not supported; use rgb8 or bgr8')
    return enc


def _depth_bytes_per_pixel(msg: Any, topic: str) -> int:
    """2 for 16UC1 (mm) depth, 4 for 32FC1 (m); MessageError for any other encoding."""
    enc = str(msg.encoding)
    if enc in ('16UC1', 'mono16'):
        return 2
    if enc == '32FC1':
        return 4
    msg_ = f'{topic}: depth encoding {enc!r} is not supported; use 16UC1 (mm) or 32FC1 (m)'
    raise MessageError(msg_)


def check_color_image(msg: Any, topic: str = 'image') -> tuple[int, int]:
    """(H, W) of a colour image that :func:`image_to_rgb` accepts, checked in place (no copy).

    Raises:
        MessageError: As :func:`image_to_rgb`.
    """
    _color_encoding(msg, topic)
    _image_rows(msg, 3, topic)
    return int(msg.height), int(msg.width)


def depth_image_has_data(msg: Any, topic: str = 'depth') -> bool:
    """Whether a depth image that :func:`image_to_depth` accepts has a pixel with depth,
    checked in place: no copy, no conversion to metres.

    Raises:
        MessageError: As :func:`image_to_depth`.
    """
    size = _depth_bytes_per_pixel(msg, topic)
    rows = _image_rows(msg, size, topic)
    if size == 2:
        return bool(np.any(rows))  # a nonzero byte: a nonzero pixel
    metres = rows.view('>f4' if bool(msg.is_bigendian) else '<f4')
    return bool(np.any(np.isfinite(metres) & (metres > 0)))


def image_to_rgb(msg: Any, topic: str = 'image') -> NDArray[np.uint8]:
    """sensor_msgs/Image (rgb8 or bgr8) to an (H, W, 3) uint8 RGB array."""
    enc = _color_encoding(msg, topic)
    rgb = _image_buffer(msg, 3, topic).reshape(int(msg.height), int(msg.width), 3)
    return np.ascontiguousarray(rgb[..., ::-1] if enc == 'bgr8' else rgb)


def image_to_depth(msg: Any, topic: str = 'depth') -> NDArray[np.float32]:
    """sensor_msgs/Image depth (16UC1 mm or 32FC1 m) to (H, W) float32 metres, 0 = no data."""
    size = _depth_bytes_per_pixel(msg, topic)
    h, w = int(msg.height), int(msg.width)
    big = bool(msg.is_bigendian)
    if size == 2:
        raw = _image_buffer(msg, 2, topic).copy().view('>u2' if big else '<u2').reshape(h, w)
        return raw.astype(np.float32) * np.float32(1e-3)
    raw32 = _image_buffer(msg, 4, topic).copy().view('>f4' if big else '<f4').reshape(h, w)
    d = raw32.astype(np.float32)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def _image_msg(stamp_ns: int, frame_id: str, encoding: str, pixels: NDArray[Any],
               factory: MessageFactory) -> Any:
    cls = factory('sensor_msgs/msg/Image')
    h, w = pixels.shape[:2]
    row_bytes = w * pixels.itemsize * int(np.prod(pixels.shape[2:], dtype=np.int64))
    raw = np.ascontiguousarray(pixels).view(np.uint8).reshape(h, row_bytes)  # also 0 x W
    data: Any = raw.reshape(-1) if _is_rosbags(cls) else _byte_array(raw)
    return cls(header=make_header(stamp_ns, frame_id, factory), height=h, width=w,
               encoding=encoding, is_bigendian=0, step=raw.shape[1], data=data)


def _byte_array(raw: NDArray[np.uint8]) -> array.array[int]:
    """The bytes of ``raw`` as the ``array('B')`` that rclpy keeps a uint8[] field in: given
    ``bytes``, rclpy converts element by element when it publishes (0.7 ms more per 640x480
    colour image than this one copy)."""
    out = array.array('B')
    if raw.size:  # a memoryview with a 0 in its shape cannot be cast
        out.frombytes(np.ascontiguousarray(raw).data.cast('B'))
    return out


def rgb_to_image(rgb: NDArray[np.uint8], stamp_ns: int, frame_id: str,
                 factory: MessageFactory) -> Any:
    """(H, W, 3) uint8 RGB to sensor_msgs/Image rgb8."""
    return _image_msg(stamp_ns, frame_id, 'rgb8', rgb.astype(np.uint8, copy=False), factory)


def depth_to_image(depth_m: NDArray[np.floating], stamp_ns: int, frame_id: str,
                   factory: MessageFactory) -> Any:
    """(H, W) depth in metres to sensor_msgs/Image 16UC1 (mm, 0 = no data)."""
    mm = np.nan_to_num(np.asarray(depth_m, dtype=np.float64) * 1000.0, nan=0.0)
    mm = np.clip(np.round(mm), 0, 65535).astype('<u2')
    return _image_msg(stamp_ns, frame_id, '16UC1', mm, factory)


def labels_to_image(labels: NDArray[np.integer], stamp_ns: int, frame_id: str,
                    factory: MessageFactory) -> Any:
    """(H, W) label image to sensor_msgs/Image 16UC1."""
    return _image_msg(stamp_ns, frame_id, '16UC1', np.asarray(labels).astype('<u2'), factory)


# --- camera info ------------------------------------------------------------------------

def camera_info_to_intrinsics(msg: Any, topic: str = 'camera_info') -> CameraIntrinsics:
    """sensor_msgs/CameraInfo to intrinsics (``k`` row-major 3x3)."""
    k = np.asarray(msg.k, dtype=np.float64)
    if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise MessageError(f'{topic}: camera_info k {k.tolist()} is not a valid camera matrix')
    return CameraIntrinsics.from_k(k, int(msg.width), int(msg.height))


def intrinsics_to_camera_info(intr: CameraIntrinsics, stamp_ns: int, frame_id: str,
                              factory: MessageFactory) -> Any:
    """Intrinsics to sensor_msgs/CameraInfo (plumb_bob, zero distortion)."""
    cls = factory('sensor_msgs/msg/CameraInfo')
    k = intr.k
    p = np.zeros((3, 4))
    p[:, :3] = k
    roi = factory('sensor_msgs/msg/RegionOfInterest')(x_offset=0, y_offset=0, height=0, width=0,
                                                     do_rectify=False)
    vec: Callable[[Iterable[float]], Any] = (
        (lambda v: np.asarray(list(v), dtype=np.float64)) if _is_rosbags(cls) else list)
    return cls(header=make_header(stamp_ns, frame_id, factory), height=intr.height,
               width=intr.width, distortion_model='plumb_bob', d=vec([0.0] * 5),
               k=vec(k.reshape(-1)), r=vec(np.eye(3).reshape(-1)), p=vec(p.reshape(-1)),
               binning_x=0, binning_y=0, roi=roi)


# --- poses and transforms ----------------------------------------------------------------

def pose_to_matrix(pose: Any) -> FloatArray:
    """geometry_msgs/Pose to a 4x4 transform."""
    p, q = pose.position, pose.orientation
    return transform_from([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def transform_to_matrix(tf: Any) -> FloatArray:
    """geometry_msgs/Transform to a 4x4 transform."""
    t, q = tf.translation, tf.rotation
    return transform_from([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])


def _quat_msg(t: FloatArray, factory: MessageFactory) -> Any:
    x, y, z, w = quaternion_of(t)
    return factory('geometry_msgs/msg/Quaternion')(x=float(x), y=float(y), z=float(z), w=float(w))


def matrix_to_pose(t: FloatArray, factory: MessageFactory) -> Any:
    """4x4 transform to geometry_msgs/Pose."""
    pos = factory('geometry_msgs/msg/Point')(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3]))
    return factory('geometry_msgs/msg/Pose')(position=pos, orientation=_quat_msg(t, factory))


def matrix_to_transform(t: FloatArray, factory: MessageFactory) -> Any:
    """4x4 transform to geometry_msgs/Transform."""
    v = factory('geometry_msgs/msg/Vector3')(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3]))
    return factory('geometry_msgs/msg/Transform')(translation=v, rotation=_quat_msg(t, factory))


def pose_message_to_matrix(msg: Any) -> tuple[int, str, str, FloatArray]:
    """nav_msgs/Odometry or geometry_msgs/PoseStamped to (stamp ns, parent, child, T).

    For PoseStamped the child frame is unnamed (empty string).
    """
    stamp = stamp_to_ns(msg.header.stamp)
    if hasattr(msg, 'child_frame_id'):
        child = str(msg.child_frame_id)
        return stamp, str(msg.header.frame_id), child, pose_to_matrix(msg.pose.pose)
    return stamp, str(msg.header.frame_id), '', pose_to_matrix(msg.pose)


def pose_from_cdr(raw: bytes, has_child: bool, topic: str = 'pose',
                  ) -> tuple[int, str, str, FloatArray]:
    """Serialized nav_msgs/Odometry (``has_child``) or geometry_msgs/PoseStamped to (stamp ns,
    parent, child, T), as :func:`pose_message_to_matrix` gives for the decoded message.

    Reads only the header, the child frame and the pose from the CDR bytes: at 200 Hz,
    building the Python Odometry message (two 36-element covariances, a twist) costs the
    camera/pose bridge more than everything else it does with a pose.

    Raises:
        MessageError: The bytes are too short or not CDR.
    """
    try:
        order, stamp = _cdr_header_stamp(raw, topic)
        parent, at = _cdr_string(raw, 12, order)
        child = ''
        if has_child:
            child, at = _cdr_string(raw, at, order)
        at += -(at - 4) % 8  # doubles are aligned to 8 from the start of the payload
        px, py, pz, qx, qy, qz, qw = struct.unpack_from(order + '7d', raw, at)
        t = transform_from([px, py, pz], [qx, qy, qz, qw])
    except (struct.error, UnicodeDecodeError) as err:
        msg = f'{topic}: malformed pose message ({len(raw)} bytes: {err})'
        raise MessageError(msg) from None
    except ConfigError as err:
        raise MessageError(f'{topic}: {err}') from None
    return stamp, parent, child, t


def cdr_stamp_ns(raw: bytes, topic: str = 'message') -> int:
    """Header stamp (ns) of a serialized message that starts with a ``std_msgs/Header``,
    without decoding the rest of it.

    Raises:
        MessageError: The bytes are not CDR or too short for a header.
    """
    try:
        return _cdr_header_stamp(raw, topic)[1]
    except struct.error as err:
        msg = f'{topic}: malformed message ({len(raw)} bytes: {err})'
        raise MessageError(msg) from None


def _cdr_header_stamp(raw: bytes, topic: str) -> tuple[str, int]:
    """(struct byte order, header stamp ns) of CDR bytes: a 4-byte encapsulation header (its
    second byte 1 for little-endian), then the stamp's int32 seconds and uint32 nanoseconds.

    Raises:
        MessageError: Not CDR. struct.error: Too short.
    """
    if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
        msg = f'{topic}: not a CDR message (encapsulation {bytes(raw[:2]).hex()})'
        raise MessageError(msg)
    order = '<' if raw[1] else '>'
    sec, nanosec = struct.unpack_from(order + 'iI', raw, 4)
    return order, int(sec) * NS_PER_S + int(nanosec)


def _cdr_string(raw: bytes, at: int, order: str) -> tuple[str, int]:
    """A CDR string at ``at`` (aligned to 4 from the payload): (text, offset after it)."""
    at += -(at - 4) % 4
    (length,) = struct.unpack_from(order + 'I', raw, at)
    if length == 0 or at + 4 + length > len(raw):
        raise struct.error(f'string of {length} bytes at offset {at}')
    return bytes(raw[at + 4:at + 3 + length]).decode('utf-8'), at + 4 + length


def odometry_msg(t: FloatArray, stamp_ns: int, frame_id: str, child_frame_id: str,
                 factory: MessageFactory) -> Any:
    """4x4 pose to nav_msgs/Odometry (zero twist, zero covariance)."""
    cls = factory('nav_msgs/msg/Odometry')
    cov: Any = np.zeros(36) if _is_rosbags(cls) else [0.0] * 36
    pwc = factory('geometry_msgs/msg/PoseWithCovariance')(pose=matrix_to_pose(t, factory),
                                                         covariance=cov)
    zero = factory('geometry_msgs/msg/Vector3')(x=0.0, y=0.0, z=0.0)
    twist = factory('geometry_msgs/msg/Twist')(linear=zero, angular=zero)
    cov2: Any = np.zeros(36) if _is_rosbags(cls) else [0.0] * 36
    twc = factory('geometry_msgs/msg/TwistWithCovariance')(twist=twist, covariance=cov2)
    return cls(header=make_header(stamp_ns, frame_id, factory), child_frame_id=child_frame_id,
               pose=pwc, twist=twc)


def tf_message_to_edges(msg: Any) -> list[tuple[str, str, FloatArray]]:
    """tf2_msgs/TFMessage to (parent, child, T_parent_child) edges."""
    return [(str(ts.header.frame_id), str(ts.child_frame_id), transform_to_matrix(ts.transform))
            for ts in msg.transforms]


def tf_message(edges: list[tuple[str, str, FloatArray]], stamp_ns: int,
               factory: MessageFactory) -> Any:
    """(parent, child, T) edges to tf2_msgs/TFMessage."""
    tss = [factory('geometry_msgs/msg/TransformStamped')(
        header=make_header(stamp_ns, parent, factory), child_frame_id=child,
        transform=matrix_to_transform(t, factory)) for parent, child, t in edges]
    return factory('tf2_msgs/msg/TFMessage')(transforms=tss)


# --- tag reads ---------------------------------------------------------------------------

def tag_read_array_to_reads(msg: Any, topic: str = '/rfid/tag_reads') -> TagReads:
    """rf_annotate_msgs/TagReadArray to column-wise :class:`TagReads` (invalid reads dropped)."""
    reads = list(msg.reads)
    if not reads:
        return TagReads.empty()
    stamp = np.array([stamp_to_ns(r.stamp) for r in reads], dtype=np.int64)
    epc = np.array([str(r.epc).upper() for r in reads])
    antenna = np.array([int(r.antenna) for r in reads], dtype=np.int64)
    rssi = np.array([float(r.rssi) for r in reads], dtype=np.float64)
    phase = np.array([float(r.phase) for r in reads], dtype=np.float64)
    period = np.array([float(r.phase_period) for r in reads], dtype=np.float64)
    freq = np.array([int(r.frequency) for r in reads], dtype=np.int64)
    ok = (np.isfinite(phase) & np.isfinite(period) & (period > 0) & (freq > 0)
          & (np.char.str_len(epc) > 0))
    return TagReads(stamp, epc, antenna, rssi, phase, period, freq).select(ok)


def reads_to_tag_read_array(reads: TagReads, stamp_ns: int, frame_id: str,
                            factory: MessageFactory) -> Any:
    """Column-wise reads to rf_annotate_msgs/TagReadArray."""
    cls = factory('rf_annotate_msgs/msg/TagRead')
    items = [cls(stamp=ns_to_stamp(int(reads.stamp_ns[i]), factory), epc=str(reads.epc[i]),
                 antenna=int(reads.antenna[i]), rssi=float(reads.rssi[i]),
                 phase=float(reads.phase[i]), phase_period=float(reads.phase_period[i]),
                 frequency=int(reads.frequency_khz[i])) for i in range(len(reads))]
    return factory('rf_annotate_msgs/msg/TagReadArray')(
        header=make_header(stamp_ns, frame_id, factory), reads=items)


# --- rf_annotate_msgs graph messages ----------------------------------------------------------

RGBD_FRAME = 'rf_annotate_msgs/msg/RGBDFrame'


def rgbd_frame_msg(*, color: Any, depth: Any, camera_info: Any, t_world_camera: FloatArray,
                   t_world_antenna: FloatArray, world_frame: str, frame_index: int,
                   factory: MessageFactory) -> Any:
    """rf_annotate_msgs/RGBDFrame from the synchronised sensor messages and world poses.

    ``color`` must already be rgb8 (see :func:`as_rgb8`); its header becomes the frame's.
    """
    return factory(RGBD_FRAME)(
        header=color.header, color=color, depth=depth, camera_info=camera_info,
        world_frame=world_frame, camera_pose=matrix_to_pose(t_world_camera, factory),
        antenna_pose=matrix_to_pose(t_world_antenna, factory), frame_index=int(frame_index))


def as_rgb8(color: Any, topic: str, factory: MessageFactory) -> Any:
    """The colour message itself when it is tightly packed rgb8, else an rgb8 copy of it.

    Raises:
        MessageError: Unknown encoding or data size not matching height * step.
    """
    check_color_image(color, topic)
    if str(color.encoding) == 'rgb8' and int(color.step) == int(color.width) * 3:
        return color
    return rgb_to_image(image_to_rgb(color, topic), stamp_to_ns(color.header.stamp),
                        str(color.header.frame_id), factory)


def rgbd_frame_from_msg(msg: Any, topic: str = '/rf_annotate/frame') -> RGBDFrame:
    """rf_annotate_msgs/RGBDFrame to the core :class:`RGBDFrame`.

    Raises:
        MessageError: An image cannot be decoded or the sizes of colour, depth and
            camera_info differ.
    """
    color = image_to_rgb(msg.color, f'{topic} color')
    depth = image_to_depth(msg.depth, f'{topic} depth')
    intr = camera_info_to_intrinsics(msg.camera_info, f'{topic} camera_info')
    if color.shape[:2] != depth.shape or (intr.height, intr.width) != depth.shape:
        msg_ = (f'{topic}: colour {color.shape[:2]}, depth {depth.shape} and camera_info '
                f'{(intr.height, intr.width)} sizes differ')
        raise MessageError(msg_)
    return RGBDFrame(index=int(msg.frame_index), stamp_ns=stamp_to_ns(msg.header.stamp),
                     color=color, depth=depth, intrinsics=intr,
                     t_world_camera=pose_to_matrix(msg.camera_pose),
                     t_world_antenna=pose_to_matrix(msg.antenna_pose))


FRAME_INSTANCES = 'rf_annotate_msgs/msg/FrameInstances'
TRACK_ARRAY = 'rf_annotate_msgs/msg/TrackArray'
LABEL_ENCODINGS = ('16UC1', 'mono16')


def image_to_labels(msg: Any, topic: str) -> NDArray[np.uint16]:
    """sensor_msgs/Image 16UC1 to an (H, W) uint16 array.

    Raises:
        MessageError: Another encoding, or data size not matching height * step.
    """
    enc = str(msg.encoding)
    if enc not in LABEL_ENCODINGS:
        msg_ = f'{topic}: label encoding {enc!r} is not supported; use 16UC1'
        raise MessageError(msg_)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < 2 * w or data.size != h * step:
        msg_ = (f'{topic}: label image {w}x{h} with step {step} does not match its '
                f'{data.size} bytes of data')
        raise MessageError(msg_)
    rows = data.reshape(h, step)[:, : 2 * w].copy()
    return rows.view('>u2' if msg.is_bigendian else '<u2').reshape(h, w).astype(np.uint16)


def _cloud(points: NDArray[np.floating]) -> NDArray[np.float64]:
    return np.ascontiguousarray(points, dtype=np.float64).reshape(-1)


def _uv(pixels: NDArray[np.float32] | None) -> NDArray[np.float32]:
    if pixels is None:
        return np.zeros(0, dtype=np.float32)
    return np.ascontiguousarray(pixels, dtype=np.float32).reshape(-1)


def _pixels(flat: Any, points: int, where: str) -> NDArray[np.float32] | None:
    """A FrameInstance's ``pixels`` as (points, 2) u v, None where the message has none."""
    if not len(flat):
        return None
    arr = np.frombuffer(flat, dtype=np.float32)
    if arr.size != 2 * points:
        msg = f'{where}: {arr.size} pixel coordinates for {points} points (u v per point)'
        raise MessageError(msg)
    return arr.reshape(-1, 2).copy()


def _points(flat: Any, where: str) -> NDArray[np.float64]:
    arr = np.frombuffer(flat, dtype=np.float64) if len(flat) else np.zeros(0)
    if arr.size % 3:
        msg = f'{where}: {arr.size} coordinates is not a whole number of x y z points'
        raise MessageError(msg)
    return arr.reshape(-1, 3).copy()


def _point_msg(p: NDArray[np.floating], factory: MessageFactory) -> Any:
    return factory('geometry_msgs/msg/Point')(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def frame_instances_msg(*, header: Any, frame_index: int, world_frame: str, frame: RGBDFrame,
                        labels: NDArray[np.integer],
                        matched: Sequence[tuple[FrameInstance, int]],
                        factory: MessageFactory) -> Any:
    """rf_annotate_msgs/FrameInstances of one registered frame.

    Args:
        header: The colour image's header.
        frame_index: Position of the frame in the sequence.
        world_frame: Frame of poses and points.
        frame: The frame (for its poses).
        labels: (H, W) segmentation (0 background).
        matched: Each frame instance with the candidate id it was registered to.
        factory: Message classes.
    """
    from rf_annotate_core.reprojection import paint_labels

    stamp, frame_id = stamp_to_ns(header.stamp), str(header.frame_id)
    inst_cls = factory('rf_annotate_msgs/msg/FrameInstance')
    instances = [inst_cls(label=int(inst.label), candidate_id=int(cid),
                          pixel_count=int(inst.pixel_count),
                          centroid=_point_msg(inst.centroid, factory),
                          points=_cloud(inst.points_world),
                          pixels=_uv(inst.pixels_uv)) for inst, cid in matched]
    track_mask = paint_labels(labels, {int(inst.label): int(cid) for inst, cid in matched})
    return factory(FRAME_INSTANCES)(
        header=header, frame_index=int(frame_index), world_frame=world_frame,
        camera_pose=matrix_to_pose(frame.t_world_camera, factory),
        antenna_pose=matrix_to_pose(frame.t_world_antenna, factory),
        labels=labels_to_image(labels, stamp, frame_id, factory),
        track_mask=labels_to_image(track_mask, stamp, frame_id, factory),
        instances=instances)


def frame_record_from_msg(msg: Any, index: int,
                          topic: str = '/rf_annotate/frame_instances') -> FrameRecord:
    """rf_annotate_msgs/FrameInstances to the pipeline's :class:`FrameRecord`.

    Args:
        msg: The message.
        index: Position of the record in the scene (the record list's length).
        topic: For error messages.

    Raises:
        MessageError: The label image or a cloud is malformed.
    """
    from rf_annotate_core.pipeline import FrameRecord

    labels, instances = frame_labels_and_instances(msg, topic)
    return FrameRecord.of_labels(labels, index=index, stamp_ns=stamp_to_ns(msg.header.stamp),
                                 instances=instances,
                                 t_world_camera=pose_to_matrix(msg.camera_pose),
                                 t_world_antenna=pose_to_matrix(msg.antenna_pose))


def frame_labels_and_instances(msg: Any, topic: str = '/rf_annotate/frame_instances',
                               ) -> tuple[NDArray[np.uint16], tuple[FrameInstance, ...]]:
    """The (H, W) label image and the instances of rf_annotate_msgs/FrameInstances: what a
    frame's mask is painted from, before a record compresses the labels.

    Raises:
        MessageError: The label image or a cloud is malformed.
    """

    labels = image_to_labels(msg.labels, f'{topic} labels')
    instances = tuple(_frame_instance(msg, m, topic) for m in msg.instances)
    return labels, instances


def _frame_instance(msg: Any, m: Any, topic: str) -> FrameInstance:
    from rf_annotate_core.registration import FrameInstance

    where = f'{topic} instance {m.label}'
    points = _points(m.points, where)
    return FrameInstance(frame_index=int(msg.frame_index), label=int(m.label),
                         points_world=points,
                         centroid=np.array([m.centroid.x, m.centroid.y, m.centroid.z]),
                         pixel_count=int(m.pixel_count),
                         pixels_uv=_pixels(getattr(m, 'pixels', ()), points.shape[0], where))


def tracks_msg(tracks: Sequence[Track], *, stamp_ns: int, world_frame: str, frames: int,
               candidates: int, factory: MessageFactory,
               joined: Mapping[tuple[int, int], int] | None = None) -> Any:
    """rf_annotate_msgs/TrackArray of the registrar's current tracks (exact float64 clouds)
    and which of them were joined in how many frames (``joined``, as triples)."""
    track_cls = factory('rf_annotate_msgs/msg/Track')
    items = [track_cls(track_id=int(t.track_id), centroid=_point_msg(t.centroid, factory),
                       point_count=len(t.points), seen_count=int(t.seen_count),
                       expected_count=int(t.expected_count),
                       frame_indices=np.asarray(t.frame_indices, dtype=np.uint32),
                       frame_centroids=_cloud(t.frame_centroids), points=_cloud(t.points))
             for t in tracks]
    triples = [v for (a, b), n in sorted((joined or {}).items()) for v in (a, b, n)]
    return factory(TRACK_ARRAY)(header=make_header(stamp_ns, world_frame, factory),
                                frames=int(frames), candidates=int(candidates), tracks=items,
                                joined=np.asarray(triples, dtype=np.uint32))


def joined_from_msg(msg: Any, topic: str = '/rf_annotate/tracks') -> dict[tuple[int, int], int]:
    """The ``joined`` triples of an rf_annotate_msgs/TrackArray as track id pair -> frames.

    Raises:
        MessageError: Their count is not a multiple of 3.
    """
    flat = np.asarray(getattr(msg, 'joined', ()), dtype=np.int64).ravel()
    if flat.size % 3:
        msg_ = f'{topic}: joined holds {flat.size} numbers, not triples (track_a, track_b, frames)'
        raise MessageError(msg_)
    return {(int(min(a, b)), int(max(a, b))): int(n) for a, b, n in flat.reshape(-1, 3)}


def tracks_from_msg(msg: Any, topic: str = '/rf_annotate/tracks') -> list[Track]:
    """rf_annotate_msgs/TrackArray to the registrar's :class:`Track` list.

    Raises:
        MessageError: A cloud is malformed.
    """
    from rf_annotate_core.registration import Track

    out = []
    for m in msg.tracks:
        where = f'{topic} track {m.track_id}'
        out.append(Track(track_id=int(m.track_id), points=_points(m.points, where),
                         centroid=np.array([m.centroid.x, m.centroid.y, m.centroid.z]),
                         frame_indices=np.asarray(m.frame_indices, dtype=np.int64),
                         frame_centroids=_points(m.frame_centroids, where),
                         seen_count=int(m.seen_count), expected_count=int(m.expected_count)))
    return out
