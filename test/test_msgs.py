"""rf_annotate_msgs: rosidl naming rules, the rosbags typestore and rclpy agree."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from rf_annotate_core import conversions as cv
from rf_annotate_core.types import TagReads
from rf_annotate_core.typestore import MSG_PACKAGE, msg_files, typestore

FIELD_RE = re.compile(r'^[a-z][a-z0-9_]*$')
MESSAGE_RE = re.compile(r'^[A-Z][A-Za-z0-9]*$')
CONSTANT_RE = re.compile(r'^[A-Z][A-Z0-9_]*$')


def _definitions(text: str) -> list[tuple[str, str, str | None]]:
    """(type, name, constant value or None) for each line of a .msg file."""
    out = []
    for raw in text.splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line:
            continue
        typ, rest = line.split(None, 1)
        if '=' in rest:
            name, value = (s.strip() for s in rest.split('=', 1))
            out.append((typ, name, value))
        else:
            out.append((typ, rest.split()[0], None))
    return out


@pytest.mark.parametrize('path', msg_files(), ids=lambda p: p.name)
def test_every_msg_file_follows_rosidl_naming_rules(path):
    assert MESSAGE_RE.match(path.stem), f'{path.name}: message name breaks rosidl rules'
    for _typ, name, constant in _definitions(path.read_text()):
        if constant is not None:
            assert CONSTANT_RE.match(name), f'{path.name}: constant {name!r} must be upper case'
            continue
        assert FIELD_RE.match(name), f'{path.name}: field {name!r} must match {FIELD_RE.pattern}'
        assert '__' not in name, f'{path.name}: field {name!r} has a double underscore'
        assert not name.endswith('_'), f'{path.name}: field {name!r} ends with an underscore'


def test_naming_check_rejects_what_rosbags_accepts():
    bad = 'uint8 Bad__name_\n'
    (_typ, name, _c), = _definitions(bad)
    assert not (FIELD_RE.match(name) and '__' not in name and not name.endswith('_'))


def test_typestore_registers_every_message_of_the_package(store):
    for path in msg_files():
        assert f'{MSG_PACKAGE}/msg/{path.stem}' in store.types


def _sample_reads() -> TagReads:
    return TagReads(
        stamp_ns=np.array([1_700_000_000_123_456_789, 1_700_000_000_223_456_789], np.int64),
        epc=np.array(['E2801160600002086FD1A2B3', '300833B2DDD9014000000001']),
        antenna=np.array([1, 2], np.int64), rssi=np.array([-61.5, -48.0]),
        phase=np.array([0.25, 3.0]), phase_period=np.array([math.pi, math.pi]),
        frequency_khz=np.array([902750, 927250], np.int64))


def test_tag_read_array_round_trips_through_rosbags_cdr(store):
    reads = _sample_reads()
    msg = cv.reads_to_tag_read_array(reads, 1_700_000_000_300_000_000, 'rfid_antenna',
                                     cv.rosbags_factory(store))
    raw = store.serialize_cdr(msg, 'rf_annotate_msgs/msg/TagReadArray')
    decoded = store.deserialize_cdr(raw, 'rf_annotate_msgs/msg/TagReadArray')
    back = cv.tag_read_array_to_reads(decoded)
    back = cv.tag_read_array_to_reads(decoded)
    np.testing.assert_array_equal(back.stamp_ns, reads.stamp_ns)
    np.testing.assert_array_equal(back.epc, reads.epc)
    np.testing.assert_allclose(back.phase, reads.phase, atol=1e-6)  # float32 on the wire


def test_rosbags_cdr_bytes_deserialize_in_rclpy_to_the_same_values_and_back(store):
    serialization = pytest.importorskip('rclpy.serialization')
    msgs = pytest.importorskip('rf_annotate_msgs.msg', reason='msg_defs not built with rosidl')
    reads = _sample_reads()
    msg = cv.reads_to_tag_read_array(reads, 1_700_000_000_300_000_000, 'rfid_antenna',
                                     cv.rosbags_factory(store))
    raw = bytes(store.serialize_cdr(msg, 'rf_annotate_msgs/msg/TagReadArray'))
    ros_msg = serialization.deserialize_message(raw, msgs.TagReadArray)
    assert ros_msg.header.frame_id == 'rfid_antenna'
    assert [r.epc for r in ros_msg.reads] == list(reads.epc)
    assert [r.frequency for r in ros_msg.reads] == list(reads.frequency_khz)
    assert ros_msg.reads[1].stamp.nanosec == 223_456_789
    np.testing.assert_allclose([r.phase for r in ros_msg.reads], reads.phase, atol=1e-6)
    # CDR padding bytes are unspecified, so compare decoded values rather than raw bytes.
    again = bytes(serialization.serialize_message(ros_msg))
    assert len(again) == len(raw)
    _assert_same_reads(store, again, reads)
    built = cv.reads_to_tag_read_array(reads, 1_700_000_000_300_000_000, 'rfid_antenna',
                                       cv.rclpy_factory())
    _assert_same_reads(store, bytes(serialization.serialize_message(built)), reads)


def _assert_same_reads(store, raw: bytes, reads: TagReads) -> None:
    msg = store.deserialize_cdr(raw, 'rf_annotate_msgs/msg/TagReadArray')
    assert msg.header.frame_id == 'rfid_antenna'
    assert msg.header.stamp.sec == 1_700_000_000
    back = cv.tag_read_array_to_reads(msg)
    np.testing.assert_array_equal(back.stamp_ns, reads.stamp_ns)
    np.testing.assert_array_equal(back.epc, reads.epc)
    np.testing.assert_array_equal(back.antenna, reads.antenna)
    np.testing.assert_array_equal(back.frequency_khz, reads.frequency_khz)
    np.testing.assert_allclose(back.rssi, reads.rssi, atol=1e-5)
    np.testing.assert_allclose(back.phase, reads.phase, atol=1e-6)
    np.testing.assert_allclose(back.phase_period, reads.phase_period, atol=1e-6)


def test_typestore_is_cached_and_shared():
    assert typestore() is typestore()


def _image(factory, encoding: str, pixels: np.ndarray, *, pad: int = 0, big: bool = False,
           cut: int = 0):
    """sensor_msgs/Image of ``pixels`` (rows padded by ``pad`` bytes, ``cut`` bytes short)."""
    raw = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder('>' if big else '<')))
    rows = raw.view(np.uint8).reshape(pixels.shape[0], -1)
    rows = np.concatenate([rows, np.full((rows.shape[0], pad), 7, np.uint8)], axis=1)
    data = rows.reshape(-1)[:rows.size - cut]
    rosbags = hasattr(factory('sensor_msgs/msg/Image'), '__msgtype__')
    return factory('sensor_msgs/msg/Image')(
        header=cv.make_header(5, 'cam', factory), height=pixels.shape[0],
        width=pixels.shape[1], encoding=encoding, is_bigendian=int(big), step=rows.shape[1],
        data=data.copy() if rosbags else data.tobytes())


def _outcome(fn, *args):
    try:
        return fn(*args)
    except cv.MessageError:
        return 'error'


@pytest.mark.parametrize('side', ['rosbags', 'rclpy'])
def test_in_place_image_checks_agree_with_the_conversions(side, store):
    if side == 'rclpy':
        pytest.importorskip('sensor_msgs.msg', reason='ROS 2 message packages not installed')
    factory = cv.rosbags_factory(store) if side == 'rosbags' else cv.rclpy_factory()
    rng = np.random.default_rng(3)
    mm = rng.integers(0, 3000, (6, 5)).astype(np.uint16)
    metres = rng.uniform(0.2, 2.0, (6, 5)).astype(np.float32)
    odd = np.full((6, 5), np.nan, np.float32)
    odd[2, 3], odd[4, 1] = -1.0, np.inf  # neither counts as depth
    depths = [('16UC1', mm, {}), ('16UC1', mm, {'big': True, 'pad': 4}),
              ('16UC1', np.zeros_like(mm), {}), ('16UC1', mm, {'cut': 3}),
              ('mono16', mm * 0 + np.eye(6, 5, dtype=np.uint16), {'pad': 2}),
              ('32FC1', metres, {'big': True}), ('32FC1', odd, {}),
              ('32FC1', np.where(odd > 0, 0, 0.5).astype(np.float32), {'pad': 8}),
              ('8UC1', mm.astype(np.uint8), {})]
    answers = set()
    for encoding, pixels, kw in depths:
        msg = _image(factory, encoding, pixels, **kw)
        full = _outcome(cv.image_to_depth, msg)
        expected = 'error' if isinstance(full, str) else bool(np.any(full > 0))
        assert _outcome(cv.depth_image_has_data, msg) == expected, (encoding, kw)
        answers.add(expected)
    assert answers == {True, False, 'error'}
    rgb = rng.integers(0, 255, (6, 5, 3)).astype(np.uint8)
    for encoding, kw in [('rgb8', {}), ('bgr8', {'pad': 3}), ('rgb8', {'cut': 1}),
                         ('rgba8', {})]:
        msg = _image(factory, encoding, rgb, **kw)
        full = _outcome(cv.image_to_rgb, msg)
        expected = 'error' if isinstance(full, str) else full.shape[:2]
        assert _outcome(cv.check_color_image, msg) == expected, (encoding, kw)


def test_rclpy_images_hold_their_pixels_as_a_byte_array_that_round_trips():
    serialization = pytest.importorskip('rclpy.serialization')
    image_cls = pytest.importorskip('sensor_msgs.msg').Image
    labels = np.random.default_rng(4).integers(0, 700, (7, 9)).astype(np.uint16)
    msg = cv.labels_to_image(labels, 12, 'cam', cv.rclpy_factory())
    assert msg.data.typecode == 'B'  # not bytes: rclpy converts those element by element
    back = serialization.deserialize_message(serialization.serialize_message(msg), image_cls)
    np.testing.assert_array_equal(cv.image_to_labels(back, 'labels'), labels)
    rgb = np.random.default_rng(5).integers(0, 255, (4, 3, 3)).astype(np.uint8)
    pic = cv.rgb_to_image(rgb[:, ::-1], 12, 'cam', cv.rclpy_factory())  # not contiguous
    np.testing.assert_array_equal(cv.image_to_rgb(pic), rgb[:, ::-1])
    received = serialization.deserialize_message(serialization.serialize_message(pic), image_cls)
    converted = cv.image_to_rgb(received)  # a copy: the pixels do not alias the message
    assert not np.shares_memory(converted, np.frombuffer(received.data, np.uint8))
    np.testing.assert_array_equal(converted, rgb[:, ::-1])


@pytest.mark.parametrize('side', ['rosbags', 'rclpy'])
@pytest.mark.parametrize('shape', [(0, 5), (3, 0)])
def test_an_image_without_pixels_gets_a_message_with_its_size(side, shape, store):
    if side == 'rclpy':
        pytest.importorskip('sensor_msgs.msg', reason='ROS 2 message packages not installed')
    factory = cv.rosbags_factory(store) if side == 'rosbags' else cv.rclpy_factory()
    msg = cv.labels_to_image(np.zeros(shape, np.uint16), 1, 'cam', factory)
    assert (msg.height, msg.width, msg.step, len(msg.data)) == (*shape, 2 * shape[1], 0)
    rgb = cv.rgb_to_image(np.zeros((*shape, 3), np.uint8), 1, 'cam', factory)
    assert (rgb.height, rgb.width, rgb.step, len(rgb.data)) == (*shape, 3 * shape[1], 0)
