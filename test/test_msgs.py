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
