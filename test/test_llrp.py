"""LLRP reader source: byte layout, report decoding, clock alignment, the client against the
emulator over real TCP (faults included), fuzzing of the decoder, and the reader command."""

from __future__ import annotations

import json
import math
import os
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rf_annotate_core.llrp import (
    ConnectError,
    EmulatedTag,
    ExtensionError,
    LlrpConfigError,
    LlrpEmulator,
    LlrpError,
    LlrpReader,
    LlrpSettings,
    ReaderBusyError,
    SetupError,
    SilenceError,
    WireError,
    reports,
    stream,
    wire,
)
from rf_annotate_core.llrp import clock as clk
from rf_annotate_core.llrp import emulator as emu
from rf_annotate_core.llrp.client import split_address
from rf_annotate_core.llrp.wire import Msg, Par

REPO = Path(__file__).resolve().parents[1]
EPC = 'E28011606000020A1B2C3D01'
TWO_PI = 2 * math.pi


def _spec(**kw: object) -> emu._Spec:
    spec = emu._Spec(selector=0x1F80, phase=True, impinj_rssi=True)
    for k, v in kw.items():
        setattr(spec, k, v)
    return spec


def _read(**kw: object) -> emu.SentRead:
    base = {'epc': EPC, 'antenna': 2, 'rssi_cdbm': -5123, 'phase_steps': 1234, 'channel': 7,
                'frequency_khz': 905_750, 'reader_us': 1_700_000_000_123_456, 'host_ns': 0}
    base.update(kw)
    return emu.SentRead(**base)  # type: ignore[arg-type]


def _report(*reads: emu.SentRead, spec: emu._Spec | None = None, kind: str = '') -> bytes:
    spec = spec or _spec()
    return b''.join(emu._tag_report_data(r, spec, kind if i == 0 else '')
                    for i, r in enumerate(reads))


# --- byte layout ------------------------------------------------------------------------------

def test_a_tag_report_data_has_the_documented_bytes():
    """Known answer: the layout written out by hand from LLRP 1.0.1 and Impinj's Octane LLRP."""
    got = emu._tag_report_data(_read(), _spec(), '')
    expected = bytes.fromhex(
        '00f0'  # TagReportData
        '004a'  # 74 bytes
        '8d' + EPC.lower() +  # EPC-96
        '810002'  # AntennaID 2
        '86cd'  # PeakRSSI -51 dBm
        '870007'  # ChannelIndex 7
        '82' + '00060a2418202240'  # FirstSeenTimestampUTC
        '84' + '00060a2418202240'  # LastSeenTimestampUTC
        '880001'  # TagSeenCount 1
        '03ff000e' '0000651a' '00000038' '04d2'  # ImpinjRFPhaseAngle 1234
        '03ff000e' '0000651a' '00000039' 'ebfd')  # ImpinjPeakRSSI -51.23 dBm
    assert got == expected


def test_the_decoder_reads_every_field_back():
    raw, malformed, errors = reports.raw_reads(_report(_read(), _read(antenna=1, channel=50)))
    assert (malformed, errors) == (0, ())
    assert raw[0] == reports.RawRead(EPC, 2, -51.23, 1234, 7, 1_700_000_000_123_456, 1)
    assert (raw[1].antenna, raw[1].channel) == (1, 50)


def test_sllurp_decodes_the_emulators_report_and_capabilities_the_same_way():
    """An independent decoder (sllurp's) reads what the emulator writes as this one does."""
    from sllurp.llrp import LLRPMessage

    r = _read()
    msg = LLRPMessage(msgbytes=wire.message(Msg.RO_ACCESS_REPORT, 5, _report(r)))
    (tag,) = msg.msgdict['RO_ACCESS_REPORT']['TagReportData']
    assert tag['EPC-96'].decode().upper() == r.epc
    assert (tag['AntennaID'], tag['ChannelIndex'], tag['PeakRSSI']) == (2, 7, -51)
    assert tag['LastSeenTimestampUTC'] == r.reader_us
    assert (tag['ImpinjRFPhaseAngle'], tag['ImpinjPeakRSSI']) == (1234, -5123)

    with LlrpEmulator(antennas=2) as em:
        caps = LLRPMessage(msgbytes=wire.message(
            Msg.GET_READER_CAPABILITIES_RESPONSE, 1, wire.status(), em._capabilities()))
    body = caps.msgdict['GET_READER_CAPABILITIES_RESPONSE']
    assert body['GeneralDeviceCapabilities']['MaxNumberOfAntennaSupported'] == 2
    plan = reports.plan_from_capabilities(body, None)
    assert plan.frequencies_khz == emu.FCC_HOP_TABLE_KHZ
    assert plan.hopping
    band = body['RegulatoryCapabilities']['UHFBandCapabilities']
    assert len(band['TransmitPowerLevelTableEntry']) == len(emu.POWER_TABLE_CDBM)


def test_framer_cuts_a_stream_at_any_boundary_and_refuses_impossible_lengths():
    stream_bytes = b''.join(wire.message(Msg.KEEPALIVE, i) for i in range(5)) + \
        wire.custom_message(wire.VENDOR_IMPINJ, 22, 9, wire.status())
    for cut in range(1, len(stream_bytes)):
        f = wire.Framer()
        got = f.feed(stream_bytes[:cut]) + f.feed(stream_bytes[cut:])
        assert [m.msg_id for m in got] == [0, 1, 2, 3, 4, 9]
        assert got[-1].subtype == 22
        assert wire.read_status(got[-1].body) == (0, '')
    with pytest.raises(wire.FramingError, match='claims 3 bytes'):
        wire.Framer().feed(struct.pack('!HII', 0x400 | 62, 3, 1))


def test_parameter_walking_is_strict():
    good = wire.tlv(Par.LLRP_STATUS, b'\x00\x00\x00\x00')
    assert [p.type for p in wire.params(good + wire.tv(Par.ANTENNA_ID, b'\x00\x01'))] == [287, 1]
    with pytest.raises(WireError, match='claims 8 bytes'):
        list(wire.params(good[:-1]))
    with pytest.raises(WireError, match='cut short'):
        list(wire.params(b'\x84\x00\x01'))  # a LastSeenTimestampUTC of 2 bytes
    with pytest.raises(WireError, match='unknown TV parameter type 100'):
        list(wire.params(b'\xe4\x00'))


@pytest.mark.parametrize('rssi_cdbm', [-5500, -5123])  # -5500 ends in byte 0x84, a TV type
def test_a_cut_report_ends_inside_the_last_seen_stamp(rssi_cdbm):
    whole = _report(_read(rssi_cdbm=rssi_cdbm))
    cut = emu._cut_point(_read(rssi_cdbm=rssi_cdbm), _spec())
    assert whole[cut - 5] == 0x80 | Par.LAST_SEEN_UTC
    assert reports.raw_reads(whole[:cut])[1] == 1


@pytest.mark.parametrize(('kind', 'reason'), [('cut', 'rest of the report skipped'),
                                          ('short_rssi', 'ImpinjPeakRSSI has 1 bytes'),
                                          ('bad_phase', 'outside 0..4095')])
def test_a_malformed_read_is_counted_and_the_others_kept(kind, reason):
    body = _report(_read(), _read(antenna=3), kind=kind)
    if kind == 'cut':
        body = body[:emu._cut_point(_read(), _spec())]
    raw, malformed, errors = reports.raw_reads(body)
    assert malformed == 1
    assert reason in errors[0]
    assert [r.antenna for r in raw] == ([] if kind == 'cut' else [3])


def test_reads_without_phase_or_a_known_channel_are_marked_unusable():
    plan = reports.ChannelPlan((902_750, 903_250))
    raw, _, _ = reports.raw_reads(_report(_read(channel=2), _read(channel=9),
                                          spec=_spec()) + _report(_read(), spec=_spec(phase=False)))
    reads = reports.finish(raw, plan, [1, 2, 3], math.pi)
    assert [reports.usable(r) for r in reads] == [True, False, False]
    assert reads[0].frequency == 903_250
    assert reads[1].frequency == 0
    assert math.isnan(reads[2].phase)


def test_reads_without_epc_or_antenna_are_marked_unusable():
    spec = _spec(selector=0x1F80 & ~(1 << 12))  # no AntennaID
    no_antenna = reports.raw_reads(_report(_read(), spec=spec))[0]
    after_epc = _report(_read())[4 + 13:]  # the TagReportData's parameters after its EPC-96
    no_epc = reports.raw_reads(wire.tlv(Par.TAG_REPORT_DATA, after_epc))[0]
    assert (no_antenna[0].antenna, no_epc[0].epc) == (0, '')
    assert no_antenna[0].phase_steps == no_epc[0].phase_steps == 1234
    plan = reports.ChannelPlan(emu.FCC_HOP_TABLE_KHZ)
    reads = reports.finish([*no_antenna, *no_epc], plan, [1, 2], math.pi)
    assert [reports.usable(r) for r in reads] == [False, False]


def test_phase_is_radians_folded_to_the_period():
    raw, _, _ = reports.raw_reads(_report(_read(phase_steps=3072)))
    plan = reports.ChannelPlan(emu.FCC_HOP_TABLE_KHZ)
    assert reports.finish(raw, plan, [0], TWO_PI)[0].phase == pytest.approx(1.5 * math.pi)
    assert reports.finish(raw, plan, [0], math.pi)[0].phase == pytest.approx(0.5 * math.pi)


# --- fuzzing: no exception but the driver's own -------------------------------------------

@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_any_bytes_decode_to_reads_or_counted_drops(data):
    raw, malformed, errors = reports.raw_reads(data)
    assert malformed >= 0
    assert len(errors) <= 4
    assert all(0 <= r.phase_steps < 4096 or r.phase_steps == -1 for r in raw)


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.tuples(st.integers(0, 199), st.integers(0, 255)),
                                           max_size=6), st.integers(0, 200))
def test_fuzz_mutated_reports_never_raise(seed, flips, cut):
    rng = random.Random(seed)
    reads = [_read(antenna=rng.randint(1, 4), phase_steps=rng.randrange(4096),
                   channel=rng.randint(1, 50)) for _ in range(3)]
    body = bytearray(_report(*reads))
    for at, value in flips:
        body[at % len(body)] = value
    raw, malformed, _ = reports.raw_reads(bytes(body[:len(body) - cut % len(body)]))
    assert len(raw) + malformed <= 3 + len(flips) + 1


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_the_framer_raises_only_its_own_error(data):
    f = wire.Framer()
    try:
        for m in f.feed(data):
            assert wire.HEADER_BYTES + len(m.body) <= len(data)
    except wire.FramingError:
        pass


# --- clock ------------------------------------------------------------------------------------

def test_clock_alignment_recovers_offset_and_follows_drift():
    """Known answer with a fixed seed: offset 3.2 s, drift 80 ppm, delays 0.2-20 ms."""
    rng = random.Random(4)
    aligner = clk.ClockAligner(window_s=5.0)
    offset_ns, drift = 3_200_000_000, 80e-6
    errors = []
    for i in range(3000):  # 60 s of reports every 20 ms
        host_read = 1_000_000_000_000 + i * 20_000_000
        reader_us = (host_read + offset_ns + int((host_read - 1e12) * drift)) // 1000
        delay = int(rng.uniform(0.2e6, 20e6))
        aligner.add(clk.ClockSample(host_read + delay, reader_us))
        if i > 250:
            errors.append(aligner.to_host_ns(reader_us) - host_read)
    # late by the smallest delay in the window (>= 0.2 ms) plus drift x window (80 ppm x 5 s)
    assert min(errors) >= 0
    assert max(errors) < 0.2e6 + 0.5e6 + 80e-6 * 5e9


def test_clock_modes():
    a = clk.ClockAligner()
    assert clk.stamps(a, 'host', 5_000, [1, 2]) == [5_000, 5_000]
    assert clk.stamps(a, 'reader', 5_000, [1, 0]) == [1_000, 5_000]
    assert clk.stamps(a, 'aligned', 10_000, [3, 7]) == [6_000, 10_000]
    with pytest.raises(ValueError):
        clk.ClockAligner().to_host_ns(1)


# --- the client against the emulator over TCP -----------------------------------------------

def _settings(em: LlrpEmulator, **kw: object) -> LlrpSettings:
    base: dict = {'keepalive_ms': 300, 'setup_timeout_s': 5.0}
    base.update(kw)
    return LlrpSettings('127.0.0.1', em.port, **base)


def _check_against_sent(got, em: LlrpEmulator, period: float = math.pi, max_late_ms=5.0):
    sent = {(s.epc, s.reader_us): s for s in em.sent}
    assert len(got) == len({(g.epc, g.reader_us) for g in got}), 'a read arrived twice'
    late = []
    for g in got:
        s = sent[(g.epc, g.reader_us)]
        assert (g.antenna, g.frequency, g.channel) == (s.antenna, s.frequency_khz, s.channel)
        assert g.rssi == pytest.approx(s.rssi_cdbm / 100, abs=1e-9)
        assert g.phase == pytest.approx((s.phase_steps * TWO_PI / 4096) % period, abs=1e-9)
        late.append((g.stamp_ns - s.host_ns) / 1e6)
    assert min(late) > -0.05, min(late)
    assert max(late) < max_late_ms, max(late)
    return late


def test_every_read_arrives_with_its_fields_and_stamp():
    with LlrpEmulator(clock_offset_s=-42.5, clock_drift_ppm=100.0) as em, \
            LlrpReader(_settings(em, antennas=(1, 3))) as reader:
        info = reader.connect()
        got = list(reader.reads(2.0))
        got += reader.stop()
    assert info.antennas == 4
    assert info.plan.frequencies_khz == emu.FCC_HOP_TABLE_KHZ
    assert info.power_dbm[-1] == 30.0
    assert len(got) > 200
    assert {g.antenna for g in got} == {1, 3}
    assert {g.epc for g in got} == {t.epc for t in emu.demo_tags()}
    assert len({g.frequency for g in got}) >= 5, 'the reader hops'
    _check_against_sent(got, em)
    assert {(s.epc, s.reader_us) for s in em.sent} == {(g.epc, g.reader_us) for g in got}
    assert reader.stats.clock_offset_ns == pytest.approx(42.5e9, abs=2e6)  # host - reader


def test_pi_flips_fold_away_with_period_pi_and_stay_with_two_pi():
    tags = [EmulatedTag(EPC, 1.0, 0.0, 5.0)]  # still: one true phase per channel
    for period in (math.pi, TWO_PI):
        with LlrpEmulator(tags, pi_flips=0.5, seed=3) as em, \
                LlrpReader(_settings(em, phase_period=period, channels=(4, 9))) as reader:
            reader.connect()
            got = list(reader.reads(0.8))
        per_channel: dict[int, set[float]] = {}
        for g in got:
            per_channel.setdefault(g.channel, set()).add(round(g.phase, 6))
        assert set(per_channel) == {4, 9}
        assert {len(v) for v in per_channel.values()} == ({1} if period == math.pi else {2})


def test_fixed_frequency_reader_reads_on_the_channel_asked_for():
    with LlrpEmulator(hopping=False) as em, LlrpReader(_settings(em, channels=(3,))) as reader:
        info = reader.connect()
        got = list(reader.reads(0.3))
    assert not info.plan.hopping
    assert {g.frequency for g in got} == {emu.ETSI_CHANNELS_KHZ[2]}


def test_faults_are_survived_with_nothing_lost_but_what_was_never_sent():
    errors: list[str] = []
    got: list = []
    with LlrpEmulator(clock_offset_s=7.0) as em:
        stop = threading.Event()
        worker = threading.Thread(target=stream, args=(_settings(em), stop, got.extend),
                                  kwargs={'on_error': lambda e, w: errors.append(type(e).__name__),
                                          'backoff_s': 0.1, 'backoff_max_s': 0.4})
        worker.start()
        try:
            _wait(lambda: len(got) > 40)
            em.disconnect()
            _wait(lambda: em.inventorying and len(got) > len(em.sent) - 5 > 100)
            for kind in ('cut', 'short_rssi', 'bad_phase'):
                em.malform(kind)
            _wait(lambda: len(em.malformed_sent) == 3)
            em.reboot(0.6)
            _wait(lambda: em.connections == 3 and len(got) > len(em.sent) - 5 > 250)
            em.stall(3.0)  # keep-alives stop: silent for 3 s > 2 s allowed
            _wait(lambda: em.connections == 4 and len(got) > 400, timeout=15.0)
            sent_before_stop = len(em.sent)
            _wait(lambda: len(got) >= sent_before_stop)
        finally:
            stop.set()
            worker.join(10.0)
    assert not worker.is_alive()
    assert 'ConnectError' in errors
    assert 'SilenceError' in errors
    assert em.connections == 4
    assert {(s.epc, s.reader_us) for s in em.sent[:sent_before_stop]} <= {
        (g.epc, g.reader_us) for g in got}, 'a read the reader sent was lost'
    assert len(got) == len({(g.epc, g.reader_us) for g in got}), 'a read arrived twice'
    bad = {(s.epc, s.reader_us) for s in em.malformed_sent}
    published_bad = bad & {(g.epc, g.reader_us) for g in got}
    assert not published_bad, f'malformed reads published: {published_bad}, {em.malformed_sent}'
    _check_against_sent(got, em, max_late_ms=20.0)


def _wait(cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError('condition not met in time')
        time.sleep(0.02)


@pytest.mark.parametrize(('em_kw', 'kw', 'error', 'text'), [
    ({'busy': True}, {}, ReaderBusyError, 'another client is connected'),
    ({'impinj': False}, {}, ExtensionError, 'does not support the Impinj extensions'),
    ({}, {'antennas': (5,)}, LlrpConfigError, 'has antennas 1,2,3,4; asked for 5'),
    ({}, {'mode_identifier': 77}, LlrpConfigError, 'no mode 77; its modes are [0, 1, 2, 1002]'),
    ({'hopping': False}, {'channels': (9,)}, LlrpConfigError, 'channels [9] exceed its 4'),
    ({}, {'hop_table_id': 3}, LlrpConfigError, "hop table 3 is not among the reader's tables"),
])
def test_refusals_are_clear_errors(em_kw, kw, error, text):
    with LlrpEmulator(**em_kw) as em, LlrpReader(_settings(em, **kw)) as reader, \
            pytest.raises(error) as info:
        reader.connect()
    assert text in str(info.value)
    assert f'127.0.0.1:{em.port}' in str(info.value)


def test_nothing_listening_and_a_silent_peer_are_clear_errors():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectError, match='refused: nothing listens'):
        LlrpReader(LlrpSettings('127.0.0.1', port)).connect()
    with socket.socket() as server:
        server.bind(('127.0.0.1', 0))
        server.listen(1)
        settings_ = LlrpSettings('127.0.0.1', server.getsockname()[1], setup_timeout_s=0.5)
        with pytest.raises(SetupError, match=r'sent nothing in 0\.5 s: not an LLRP reader'):
            LlrpReader(settings_).connect()


def test_stopping_gives_up_a_set_up_in_progress():
    with socket.socket() as server:  # accepts, never answers: the set-up would wait 30 s
        server.bind(('127.0.0.1', 0))
        server.listen(1)
        stop = threading.Event()
        errors: list[str] = []
        worker = threading.Thread(target=stream, args=(
            LlrpSettings('127.0.0.1', server.getsockname()[1], setup_timeout_s=30.0), stop,
            lambda _batch: None), kwargs={'on_error': lambda e, _w: errors.append(str(e))})
        worker.start()
        time.sleep(0.3)
        t0 = time.monotonic()
        stop.set()
        worker.join(5.0)
        assert not worker.is_alive()
        assert time.monotonic() - t0 < 1.0
        assert errors == [], 'stopping is not an error'


def test_a_stalled_reader_raises_silence():
    with LlrpEmulator() as em, LlrpReader(_settings(em, silence_s=0.5)) as reader:
        reader.connect()
        assert reader.poll(0.5)
        em.stall(5.0)
        with pytest.raises(SilenceError, match='sent nothing for'):
            list(reader.reads(3.0))
    assert reader.stats.silences == 1


@pytest.mark.parametrize(('slowdown', 'lost'), [(2.0, False), (5.0, True)])
def test_slow_keepalives_without_reads_count_as_a_lost_link_only_past_three_periods(
        slowdown, lost):
    with LlrpEmulator([], keepalive_slowdown=slowdown) as em, \
            LlrpReader(_settings(em, keepalive_ms=200, silence_s=0.6)) as reader:
        reader.connect()
        try:
            assert list(reader.reads(2.5)) == []
        except SilenceError:
            assert lost
        else:
            assert not lost
            assert em.keepalives_sent >= 5, 'the link lived on keep-alives alone'


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([Msg.READER_EVENT_NOTIFICATION, Msg.ERROR_MESSAGE, Msg.CUSTOM,
                        Msg.ADD_ROSPEC_RESPONSE, Msg.KEEPALIVE]), st.integers(0, 255),
       st.binary(max_size=80))
def test_fuzz_set_up_messages_give_an_error_or_none(msg_type, subtype, body):
    from rf_annotate_core.llrp.client import _refusal

    m = wire.Message(msg_type, 1, body, subtype=subtype)
    try:
        result = _refusal(m, LlrpSettings('r'))
    except WireError:
        return  # lengths that do not add up: the connection is restarted
    assert result is None or isinstance(result, LlrpError)


def test_settings_are_checked():
    with pytest.raises(LlrpConfigError, match=r'session 5 is not 0\.\.3; phase_period 1'):
        LlrpSettings('r', session=5, phase_period=1.0)
    assert split_address('10.0.0.5') == ('10.0.0.5', 5084)
    assert split_address('reader:5085') == ('reader', 5085)
    assert split_address('[fe80::1]:5090') == ('fe80::1', 5090)
    with pytest.raises(LlrpError, match="port 'x' is not a number"):
        split_address('r:x')


def test_reader_command_prints_emulated_reads_as_json():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'reader', '--llrp',
                           '--emulate', '--duration', '1', '--json', '--antenna', '1', '2'],
                          capture_output=True, text=True, timeout=60, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    reads = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(reads) > 50
    assert {r['antenna'] for r in reads} == {1, 2}
    assert all(0 <= r['phase'] < r['phase_period'] and r['frequency'] > 902_000 for r in reads)
    assert '0 malformed' in proc.stderr
    assert 'hop table' in proc.stderr
