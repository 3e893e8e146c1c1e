"""RO_ACCESS_REPORT decoding: TagReportData parameters into tag reads, strictly.

Each TagReportData is checked on its own: a parameter whose length runs past its container, an
EPC longer than its bytes, an RF phase angle outside 0..4095 or a TV parameter of an unknown
type makes that read *malformed*: it is counted and dropped, never published. When a
TagReportData's own length does not fit the message, the reads after it cannot be located
either: the rest of the message counts as one malformed read and is skipped. Reads that decode
but lack what a read needs (EPC, antenna, the Impinj RF phase angle, a channel the hop table
knows) are returned with ``phase`` NaN or ``frequency`` 0 (:func:`usable` is false) so that
the caller's drop-and-count rule (the same as the M6e path) applies; a read without a reader
timestamp takes the report's receipt time (:func:`rf_annotate_core.llrp.clock.stamps`).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

from rf_annotate_core.llrp import wire
from rf_annotate_core.llrp.errors import WireError
from rf_annotate_core.llrp.wire import Impinj, Par
from rf_annotate_core.types import TagReads

PHASE_STEPS = 4096
"""ImpinjRFPhaseAngle is 12 bits: 0..4095 for 0..2 pi."""
_U16 = struct.Struct('!H')
_S16 = struct.Struct('!h')
_U64 = struct.Struct('!Q')
_S8 = struct.Struct('!b')


class LlrpTagRead(NamedTuple):
    """One tag read as the LLRP source publishes it (a named tuple: cheap to make).

    Attributes:
        epc: EPC, upper-case hex.
        antenna: Antenna port, 1-based.
        rssi: Peak RSSI (dBm): Impinj's 0.01 dBm value when present, else LLRP's whole dBm.
        phase: RF phase angle (rad) in [0, phase_period), NaN when the report has none.
        phase_period: Period of the published phase (rad), a setting (pi by default).
        frequency: Carrier frequency (kHz) from the channel index, 0 when unknown.
        stamp_ns: Host-clock time of the read (ns), from the reader's timestamp.
        reader_us: The reader's own timestamp (us, UTC on the reader's clock).
        channel: Channel index (1-based) the reader reported, 0 when absent.
        seen_count: Tag seen count of the report (1 when absent).
    """

    epc: str
    antenna: int
    rssi: float
    phase: float
    phase_period: float
    frequency: int
    stamp_ns: int
    reader_us: int
    channel: int = 0
    seen_count: int = 1


class RawRead(NamedTuple):
    """The fields of one TagReportData before the clock and hop table are applied."""

    epc: str
    antenna: int
    rssi: float
    phase_steps: int
    channel: int
    reader_us: int
    seen_count: int


@dataclass(frozen=True)
class ChannelPlan:
    """Carrier frequency of each channel index, from the reader's capabilities.

    Attributes:
        frequencies_khz: Frequency (kHz) of channel index i+1 (LLRP channel indices are 1-based).
        hopping: Whether the reader hops (a FrequencyHopTable) or uses fixed frequencies.
        table_id: Hop table ID the ROSpec uses (1 for fixed-frequency readers).
    """

    frequencies_khz: tuple[int, ...]
    hopping: bool = True
    table_id: int = 1

    def frequency(self, channel: int) -> int:
        """Frequency (kHz) of a 1-based channel index, 0 when the plan lacks it."""
        if 1 <= channel <= len(self.frequencies_khz):
            return self.frequencies_khz[channel - 1]
        return 0


def decode_tag_report_data(buf: bytes, start: int, end: int) -> RawRead:
    """One TagReportData's value ``buf[start:end]``.

    Raises:
        WireError: The bytes do not add up (see module docs).
    """
    epc = ''
    antenna = 0
    rssi = math.nan
    impinj_rssi = math.nan
    phase = -1
    channel = 0
    first_us = last_us = 0
    seen = 1
    for t, vs, ve, vendor, subtype in wire.walk(buf, start, end):
        if t == Par.EPC_96:
            epc = buf[vs:ve].hex().upper()
        elif t == Par.ANTENNA_ID:
            antenna = _U16.unpack_from(buf, vs)[0]
        elif t == Par.LAST_SEEN_UTC:
            last_us = _U64.unpack_from(buf, vs)[0]
        elif t == Par.CHANNEL_INDEX:
            channel = _U16.unpack_from(buf, vs)[0]
        elif t == Par.PEAK_RSSI:
            rssi = float(_S8.unpack_from(buf, vs)[0])
        elif t == Par.FIRST_SEEN_UTC:
            first_us = _U64.unpack_from(buf, vs)[0]
        elif t == Par.TAG_SEEN_COUNT:
            seen = _U16.unpack_from(buf, vs)[0]
        elif t == Par.EPC_DATA:
            epc = _epc_data(buf, vs, ve)
        elif t == Par.CUSTOM and vendor == wire.VENDOR_IMPINJ:
            if subtype == Impinj.RF_PHASE_ANGLE:
                if ve - vs != 2:
                    raise WireError(f'ImpinjRFPhaseAngle has {ve - vs} bytes, not 2')
                phase = _U16.unpack_from(buf, vs)[0]
                if phase >= PHASE_STEPS:
                    raise WireError(f'ImpinjRFPhaseAngle {phase} is outside 0..{PHASE_STEPS - 1}')
            elif subtype == Impinj.PEAK_RSSI:
                if ve - vs != 2:
                    raise WireError(f'ImpinjPeakRSSI has {ve - vs} bytes, not 2')
                impinj_rssi = _S16.unpack_from(buf, vs)[0] / 100.0
    return RawRead(epc, antenna, impinj_rssi if math.isfinite(impinj_rssi) else rssi, phase,
                   channel, last_us or first_us, seen)


def _epc_data(buf: bytes, start: int, end: int) -> str:
    if end - start < 2:
        raise WireError('EPCData without its bit count')
    bits = _U16.unpack_from(buf, start)[0]
    raw = buf[start + 2:end]
    if (bits + 7) // 8 > len(raw):
        raise WireError(f'EPCData claims {bits} bits in {len(raw)} bytes')
    return raw[:(bits + 7) // 8].hex().upper()


def raw_reads(body: bytes) -> tuple[list[RawRead], int, tuple[str, ...]]:
    """The TagReportData of an RO_ACCESS_REPORT body: (reads, malformed count, first errors)."""
    out: list[RawRead] = []
    malformed = 0
    errors: list[str] = []
    pos, end = 0, len(body)
    top = wire.walk(body, 0, end)
    while pos < end:
        try:
            t, vs, pos, _, _ = next(top)
        except WireError as err:
            return out, malformed + 1, (*errors, f'rest of the report skipped: {err}')[:4]
        if t != Par.TAG_REPORT_DATA:
            continue
        try:
            out.append(decode_tag_report_data(body, vs, pos))
        except (WireError, struct.error) as err:
            malformed += 1
            if len(errors) < 4:
                errors.append(str(err))
    return out, malformed, tuple(errors)


def finish(raw: Sequence[RawRead], plan: ChannelPlan, stamps_ns: Sequence[int],
           phase_period: float) -> list[LlrpTagRead]:
    """Reads with their host stamps, frequencies and phases in radians.

    Args:
        raw: Decoded TagReportData.
        plan: Channel plan of the reader.
        stamps_ns: Host time of each read (ns), see :mod:`rf_annotate_core.llrp.clock`.
        phase_period: Period of the published phase (rad): pi folds Impinj's 180-degree ambiguity.
    """
    out = []
    step = 2.0 * math.pi / PHASE_STEPS
    for r, stamp in zip(raw, stamps_ns):
        known = r.phase_steps >= 0 and bool(r.epc) and r.antenna > 0  # else: not publishable
        phase = math.fmod(r.phase_steps * step, phase_period) if known else math.nan
        out.append(LlrpTagRead(r.epc, r.antenna, r.rssi, phase, phase_period,
                               plan.frequency(r.channel), int(stamp), r.reader_us, r.channel,
                               r.seen_count))
    return out


def usable(read: LlrpTagRead) -> bool:
    """Whether a read carries everything a published read needs: the readers' common rule
    (a finite phase and a known frequency), which :func:`finish` makes cover EPC and antenna."""
    return math.isfinite(read.phase) and read.frequency > 0


def plan_from_capabilities(capabilities: Mapping[str, object], table_id: int | None) -> ChannelPlan:
    """The channel plan in a GET_READER_CAPABILITIES_RESPONSE as sllurp decodes it.

    Args:
        capabilities: The decoded response (its ``RegulatoryCapabilities``).
        table_id: Hop table the ROSpec uses; None: the first one the reader lists.

    Raises:
        WireError: The capabilities hold no frequency information, or not that hop table.
    """
    try:
        band: dict = capabilities['RegulatoryCapabilities']['UHFBandCapabilities']  # type: ignore[index]
        info = band['FrequencyInformation']
    except (KeyError, TypeError):
        raise WireError("the reader's capabilities hold no FrequencyInformation") from None
    if info.get('Hopping'):
        tables = {int(t['HopTableId']): tuple(int(f) for f in t.get('Frequency', ()))
                  for t in info.get('FrequencyHopTable', [])}
        if not tables:
            raise WireError('the reader hops but lists no FrequencyHopTable')
        chosen = min(tables) if table_id is None else table_id
        if chosen not in tables:
            raise WireError(f"hop table {chosen} is not among the reader's tables "
                            f'{sorted(tables)}')
        return ChannelPlan(tables[chosen], True, chosen)
    fixed = info.get('FixedFrequencyTable') or {}
    freqs = tuple(int(f) for f in fixed.get('Frequency', ()))
    if not freqs:
        raise WireError('the reader lists neither hop tables nor fixed frequencies')
    return ChannelPlan(freqs, False, 1 if table_id is None else table_id)


def to_tag_reads(reads: Sequence[LlrpTagRead]) -> TagReads:
    """Column-wise :class:`~rf_annotate_core.types.TagReads` of reads, sorted by stamp."""
    return TagReads.of_reads(reads)
