"""M6e serial protocol: CRC vectors, command frames, the captured tag frame, the stream parser."""

from __future__ import annotations

import itertools
import math
import struct
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.m6e import protocol as proto
from rf_annotate_core.m6e.errors import FrameError, M6eError
from rf_annotate_core.m6e.protocol import FrameParser, Meta, Opcode, Reply, TagRecord

CAPTURED_EPC = bytes(10) + b'\x15\x45'
CAPTURED = bytes.fromhex(
    'FF 28 22 00 00 10 00 1B 01 FF 01 01 C4 11 0E 16 40 00 00 01 27 00 00 05 00 00 0F '
    '00 80 30 00') + CAPTURED_EPC + bytes.fromhex('E9 4A 56 1D')


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# --- CRC -----------------------------------------------------------------------------------

def test_crc_of_ascii_digits_is_the_documented_a69d() -> None:
    assert proto.crc16_reference(b'123456789') == 0xA69D
    assert proto.crc16(b'123456789') == 0xA69D


@pytest.mark.parametrize('frame', [
    'FF 00 03 1D 0C', 'FF 00 04 1D 0B', 'FF 00 2A 1D 25', 'FF 01 97 01 4B BC',
    'FF 02 93 00 05 51 7D', 'FF 02 92 0B B8 4A E1', 'FF 03 2F 00 00 02 5E 86',
    'FF 03 9A 01 1B 01 B4 5C',
    'FF 10 2F 00 00 01 22 00 00 05 07 22 10 00 1B 00 FA 0F FF B4 0B',
])
def test_crc_of_each_documented_frame_matches_its_last_two_bytes(frame: str) -> None:
    raw = h(frame)
    assert proto.crc16_reference(raw[1:-2]) == struct.unpack('>H', raw[-2:])[0]
    assert proto.crc16(raw[1:-2]) == struct.unpack('>H', raw[-2:])[0]


@given(st.binary(max_size=300))
def test_fast_crc_equals_the_nibble_reference_for_any_bytes(data: bytes) -> None:
    assert proto.crc16(data) == proto.crc16_reference(data)


def test_crc_is_not_ccitt_false() -> None:
    import binascii
    assert proto.crc16(b'123456789') != binascii.crc_hqx(b'123456789', 0xFFFF)


# --- commands ------------------------------------------------------------------------------

@pytest.mark.parametrize(('frame', 'expected'), [
    (proto.get_version(), 'FF 00 03 1D 0C'),
    (proto.boot_firmware(), 'FF 00 04 1D 0B'),
    (proto.clear_tag_buffer(), 'FF 00 2A 1D 25'),
    (proto.set_region('NA'), 'FF 01 97 01 4B BC'),
    (proto.set_protocol_gen2(), 'FF 02 93 00 05 51 7D'),
    (proto.set_read_power(30.0), 'FF 02 92 0B B8 4A E1'),
    (proto.stop_continuous(), 'FF 03 2F 00 00 02 5E 86'),
    (proto.set_reply_crc(True), 'FF 03 9A 01 1B 01 B4 5C'),
    (proto.start_continuous(250, 0x0FFF),
     'FF 10 2F 00 00 01 22 00 00 05 07 22 10 00 1B 00 FA 0F FF B4 0B'),
])
def test_command_frames_equal_the_documented_bytes(frame: bytes, expected: str) -> None:
    assert frame == h(expected)


@pytest.mark.parametrize(('frame', 'opcode', 'data'), [
    (proto.get_current_program(), 0x0C, ''),
    (proto.set_antennas((1,)), 0x91, '02 01 01'),
    (proto.set_antennas((1, 2)), 0x91, '02 01 01 02 02'),
    (proto.set_antennas([(1, 2)]), 0x91, '02 01 02'),
    (proto.set_read_filter(False), 0x9A, '01 0C 00'),
    (proto.set_gen2_session(1), 0x9B, '05 00 01'),
    (proto.set_gen2_target('A'), 0x9B, '05 01 01 00'),
    (proto.set_gen2_target('B'), 0x9B, '05 01 01 01'),
    (proto.set_gen2_target('AB'), 0x9B, '05 01 00 00'),
    (proto.set_gen2_q(None), 0x9B, '05 12 00'),
    (proto.set_gen2_q(4), 0x9B, '05 12 01 04'),
    (proto.set_read_power(-1.5), 0x92, 'FF 6A'),
    (proto.start_continuous(1000, 0x003E), 0x2F,
     '00 00 01 22 00 00 05 07 22 10 00 1B 03 E8 00 3E'),
])
def test_command_frames_have_the_documented_layout(frame: bytes, opcode: int,
                                                   data: str) -> None:
    body = h(data)
    assert frame[0] == 0xFF
    assert frame[1] == len(body)
    assert frame[2] == opcode
    assert frame[3:-2] == body
    assert struct.unpack('>H', frame[-2:])[0] == proto.crc16_reference(frame[1:-2])


@pytest.mark.parametrize(('region', 'code'), [
    ('NA', 0x01), ('na2', 0x0D), ('NA3', 0x0E), ('EU3', 0x08), ('OPEN', 0xFF)])
def test_region_names_map_to_their_codes(region: str, code: int) -> None:
    assert proto.set_region(region)[3] == code


@pytest.mark.parametrize(('call', 'match'), [
    (lambda: proto.set_region('MARS'), 'Unknown region'),
    (lambda: proto.set_antennas(()), 'antenna list is empty'),
    (lambda: proto.set_antennas((16,)), 'out of range 1..15'),
    (lambda: proto.set_gen2_session(4), 'session 4'),
    (lambda: proto.set_gen2_target('C'), 'target'),
    (lambda: proto.set_gen2_q(16), 'Q 16'),
    (lambda: proto.start_continuous(0, 0x3E), 'On-time 0'),
    (lambda: proto.start_continuous(250, 0x2000), 'unknown fields'),
    (lambda: proto.set_read_power(400.0), 'does not fit'),
])
def test_invalid_settings_raise_config_errors_naming_the_value(call: Callable[[], object],
                                                              match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        call()


def test_command_data_longer_than_f8_is_refused() -> None:
    with pytest.raises(FrameError, match='exceeds 248'):
        proto.encode_command(0x22, bytes(0xF9))


# --- the captured frame --------------------------------------------------------------------

def test_captured_frame_is_47_bytes_and_its_crc_verifies() -> None:
    assert len(CAPTURED) == 47
    assert CAPTURED[1] + proto.REPLY_OVERHEAD == 47
    assert proto.crc16(CAPTURED[1:-2]) == 0x561D


def test_captured_frame_decodes_field_by_field() -> None:
    (reply,) = FrameParser(crc=True).feed(CAPTURED)
    assert (reply.opcode, reply.status, reply.crc) == (0x22, 0, True)
    header = proto.decode_stream_header(reply.data)
    assert header == proto.StreamHeader(option=0x10, search_flags=0x001B, metadata=0x01FF,
                                        kind=0x01, offset=6, multiselect=False)
    record, end = proto.decode_tag_record(reply.data, header.offset, header.metadata)
    assert end == len(reply.data)
    assert record.read_count == 1
    assert record.rssi_dbm == -60
    assert (record.tx_port, record.rx_port) == (1, 1)
    assert record.frequency_khz == 923200
    assert record.timestamp_ms == 295
    assert record.phase_raw == 0
    assert record.protocol_id == 5
    assert record.data == b''
    assert record.gpio == 0x0F
    assert record.pc == b'\x30\x00'
    assert record.xpc == b''
    assert record.epc_hex == '000000000000000000001545'
    assert record.tag_crc == 0xE94A
    assert record.tag_crc_ok
    assert record.gen2_q is None
    assert record.brand_id is None


def test_captured_record_reencodes_to_the_captured_bytes() -> None:
    (reply,) = FrameParser(crc=True).feed(CAPTURED)
    record, _ = proto.decode_tag_record(reply.data, 6, 0x01FF)
    assert proto.encode_stream_tag(record, 0x01FF) == CAPTURED


def test_multiselect_variant_shifts_the_record_by_one_byte() -> None:
    (plain,) = FrameParser().feed(CAPTURED)
    record, _ = proto.decode_tag_record(plain.data, 6, 0x01FF)
    frame = proto.encode_stream_tag(record, 0x01FF, multiselect=True)
    (reply,) = FrameParser().feed(frame)
    assert reply.data[0] == 0x88
    header = proto.decode_stream_header(reply.data)
    assert header.multiselect
    assert header.offset == 7
    assert header.metadata == 0x01FF
    shifted, end = proto.decode_tag_record(reply.data, header.offset, header.metadata)
    assert shifted == record
    assert end == len(reply.data)


def test_record_with_xpc_words_decodes_the_epc_after_them() -> None:
    epc = h('E2 00 00 17 22 11 01 23 45 67 89 AB')
    pc = h('32 00')
    xpc = h('80 00 12 34')
    record = TagRecord(epc=epc, pc=pc, xpc=xpc, rssi_dbm=-40)
    raw = proto.encode_tag_record(record, Meta.RSSI)
    decoded, end = proto.decode_tag_record(raw, 0, Meta.RSSI)
    assert (decoded.epc, decoded.xpc, decoded.pc) == (epc, xpc, pc)
    assert decoded.tag_crc_ok
    assert end == len(raw)


def test_truncated_record_raises_frame_error() -> None:
    (reply,) = FrameParser().feed(CAPTURED)
    with pytest.raises(FrameError, match='malformed'):
        proto.decode_tag_record(reply.data[:-3], 6, 0x01FF)


records = st.builds(
    TagRecord,
    epc=st.integers(0, 15).flatmap(lambda w: st.binary(min_size=2 * w, max_size=2 * w)),
    read_count=st.integers(0, 255), rssi_dbm=st.integers(-128, 127),
    tx_port=st.integers(1, 15), rx_port=st.integers(1, 15),
    frequency_khz=st.integers(0, 2**24 - 1), timestamp_ms=st.integers(0, 2**32 - 1),
    phase_raw=st.integers(0, 0xFFFF), protocol_id=st.just(5),
    data=st.binary(max_size=16), gpio=st.integers(0, 255), gen2_q=st.integers(0, 255),
    gen2_link_frequency=st.integers(0, 255), gen2_target=st.integers(0, 255),
    brand_id=st.integers(0, 0xFFFF), pc=st.just(b''), xpc=st.just(b''), tag_crc=st.none())


@given(records, st.integers(0, Meta.ALL))
def test_any_record_survives_encoding_and_decoding(record: TagRecord, metadata: int) -> None:
    raw = proto.encode_tag_record(record, metadata)
    decoded, end = proto.decode_tag_record(raw, 0, metadata)
    assert end == len(raw)
    assert decoded.epc == record.epc
    assert decoded.tag_crc_ok
    for bit, name in [(Meta.RSSI, 'rssi_dbm'), (Meta.FREQUENCY, 'frequency_khz'),
                      (Meta.TIMESTAMP, 'timestamp_ms'), (Meta.PHASE, 'phase_raw'),
                      (Meta.ANTENNA, 'rx_port'), (Meta.DATA, 'data'),
                      (Meta.BRAND_ID, 'brand_id'), (Meta.GEN2_Q, 'gen2_q')]:
        expected = getattr(record, name) if metadata & bit else None
        assert getattr(decoded, name) == expected, name


# --- phase ---------------------------------------------------------------------------------

@pytest.mark.parametrize(('raw', 'degrees'), [
    (0, 0), (90, 90), (179, 179), (180, 0), (270, 90), (65535, 179), (65534, 178),
    (65356, 0), (65446, 90)])
def test_phase_is_normalised_into_0_to_180_degrees(raw: int, degrees: int) -> None:
    assert proto.phase_degrees(raw) == degrees
    assert proto.phase_radians(raw) == pytest.approx(math.radians(degrees), abs=1e-12)


@given(st.integers(0, 0xFFFF))
def test_phase_in_radians_is_always_within_one_period(raw: int) -> None:
    assert 0.0 <= proto.phase_radians(raw) < math.pi


# --- the stream parser ---------------------------------------------------------------------

def replies_of(*frames: bytes) -> list[Reply]:
    return [r for f in frames for r in FrameParser().feed(f)]


def test_version_reply_decodes_model_and_firmware() -> None:
    data = h('12 01 06 00 18 00 00 01 20 14 04 08 01 23 00 15 00 00 00 10')
    (reply,) = FrameParser().feed(proto.encode_reply(Opcode.GET_VERSION, 0, data))
    version = proto.decode_version(reply.data)
    assert (version.model, version.firmware, version.protocols) == ('M6e', '01.23.00.15', 0x10)
    assert version.encode() == data


def test_current_program_tells_bootloader_from_application() -> None:
    assert proto.in_bootloader(b'\x01')
    assert not proto.in_bootloader(b'\x02')
    with pytest.raises(FrameError, match='no data'):
        proto.in_bootloader(b'')


def test_parser_recovers_frames_after_garbage_and_counts_one_resync_per_run() -> None:
    a = proto.encode_reply(0x03, 0, b'\x01\x02')
    b = proto.encode_reply(0x97)
    parser = FrameParser(crc=True)
    out = parser.feed(b'\x00\x12\x34' + a + b'\xff\xff\x55' + b)
    assert [r.opcode for r in out] == [0x03, 0x97]
    assert out[0].data == b'\x01\x02'
    assert parser.resyncs == 2
    assert parser.skipped_bytes == 6
    assert parser.bad_crc == 0


def test_parser_rejects_a_bad_crc_counts_it_and_keeps_the_next_frame() -> None:
    good = proto.encode_reply(0x92)
    bad = bytearray(proto.encode_reply(0x97, 0, b'\x01'))
    bad[-1] ^= 0x01
    parser = FrameParser(crc=True)
    out = parser.feed(bytes(bad) + good)
    assert [r.opcode for r in out] == [0x92]
    assert parser.bad_crc == 1


def test_parser_assembles_a_frame_fed_one_byte_at_a_time() -> None:
    parser = FrameParser(crc=True)
    out = [r for byte in CAPTURED for r in parser.feed(bytes((byte,)))]
    assert len(out) == 1
    assert out[0].data == CAPTURED[5:-2]
    assert parser.pending == 0


def test_strict_no_crc_mode_accepts_replies_without_crc() -> None:
    frames = [proto.encode_reply(op, 0, b'\x07', crc=False) for op in (0x03, 0x0C, 0x97)]
    out = FrameParser(crc=False).feed(b''.join(frames))
    assert [(r.opcode, r.data, r.crc) for r in out] == [(op, b'\x07', False)
                                                         for op in (0x03, 0x0C, 0x97)]


def test_strict_crc_mode_does_not_accept_replies_without_crc() -> None:
    frames = b''.join(proto.encode_reply(op, 0, b'\x07', crc=False) for op in (0x03, 0x0C))
    parser = FrameParser(crc=True)
    assert parser.feed(frames) == []
    assert parser.flush() == []


def test_auto_mode_detects_replies_without_crc_by_the_next_frame_or_an_idle_line() -> None:
    parser = FrameParser()
    first = parser.feed(proto.encode_reply(0x03, 0, b'\x01', crc=False)
                        + proto.encode_reply(0x0C, 0, b'\x02', crc=False))
    assert [(r.opcode, r.crc) for r in first] == [(0x03, False)]
    assert [(r.opcode, r.crc) for r in parser.flush()] == [(0x0C, False)]
    mixed = parser.feed(proto.encode_reply(0x97) + proto.encode_reply(0x93, 0, b'', crc=False)
                        + proto.encode_reply(0x92))
    assert [(r.opcode, r.crc) for r in mixed] == [(0x97, True), (0x93, False), (0x92, True)]


def test_a_fake_header_claiming_a_long_frame_does_not_hold_back_a_real_reply() -> None:
    parser = FrameParser(crc=True)
    out = parser.feed(b'\xff\x80\x01' + proto.encode_reply(0x03, 0, b'\x09'))
    assert [(r.opcode, r.data) for r in out] == [(0x03, b'\x09')]


def test_a_length_above_f8_is_not_a_frame_start() -> None:
    parser = FrameParser(crc=True)
    frame = proto.encode_reply(0x2A)
    assert [r.opcode for r in parser.feed(b'\xff\xf9' + frame)] == [0x2A]


@settings(max_examples=200)
@given(st.binary(max_size=600), st.sampled_from([True, False, None]))
def test_arbitrary_bytes_never_make_the_parser_raise(data: bytes, crc: bool | None) -> None:
    parser = FrameParser(crc=crc)
    replies = parser.feed(data) + parser.flush()
    for reply in replies:
        assert len(reply.data) <= proto.MAX_DATA_LEN


@settings(max_examples=200)
@given(st.binary(max_size=120), st.integers(0, Meta.ALL))
def test_decoding_arbitrary_data_raises_only_driver_errors(data: bytes, metadata: int) -> None:
    try:
        header = proto.decode_stream_header(data)
        proto.decode_tag_record(data, header.offset, metadata)
    except M6eError:
        pass


frames_st = st.lists(st.tuples(st.integers(0, 255), st.integers(0, 0xFFFF),
                               st.binary(max_size=40)), max_size=8)
noise_without_ff = st.binary(max_size=30).map(lambda b: b.replace(b'\xff', b'\xfe'))


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges)]


@settings(max_examples=150)
@given(frames_st, st.lists(noise_without_ff, min_size=9, max_size=9),
       st.lists(st.integers(0, 10_000), max_size=6), st.sampled_from([True, None]))
def test_frames_in_noise_without_ff_are_all_recovered_in_order(
        frames: list[tuple[int, int, bytes]], noise: list[bytes], cuts: list[int],
        crc: bool | None) -> None:
    stream = noise[0] + b''.join(proto.encode_reply(op, status, data) + noise[i + 1]
                                 for i, (op, status, data) in enumerate(frames))
    parser = FrameParser(crc=crc)
    out = [r for chunk in _chunks(stream, cuts) for r in parser.feed(chunk)] + parser.flush()
    assert [(r.opcode, r.status, r.data) for r in out] == frames


def _is_subsequence(needles: list, haystack: list) -> bool:
    it = iter(haystack)
    return all(any(n == x for x in it) for n in needles)


@settings(max_examples=150)
@given(frames_st, st.lists(st.binary(max_size=30), min_size=9, max_size=9),
       st.lists(st.integers(0, 10_000), max_size=6))
def test_frames_in_any_noise_are_recovered_as_a_subsequence(
        frames: list[tuple[int, int, bytes]], noise: list[bytes], cuts: list[int]) -> None:
    stream = noise[0] + b''.join(proto.encode_reply(op, status, data) + noise[i + 1]
                                 for i, (op, status, data) in enumerate(frames))
    parser = FrameParser(crc=True)
    out = [r for chunk in _chunks(stream, cuts) for r in parser.feed(chunk)] + parser.flush()
    assert _is_subsequence(frames, [(r.opcode, r.status, r.data) for r in out])


def test_command_parser_reads_host_frames_after_a_wake_preamble() -> None:
    parser = proto.CommandParser()
    out = parser.feed(b'\xff' * 8 + proto.get_version() + proto.set_region('EU3'))
    assert out == [proto.Command(0x03, b''), proto.Command(0x97, b'\x08')]
