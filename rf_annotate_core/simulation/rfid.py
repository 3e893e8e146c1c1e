"""A UHF RFID reader model: which tag replies when, with what phase and RSSI.

Phase follows the backscatter model of design.md, with one-way distance d from the antenna
centre to the tag and carrier wavelength lambda = c / f:

    phase = (4 pi d / lambda + offset(tag, channel)) mod pi      (phase_period = pi)

plus Gaussian noise, a few percent of outliers (uniformly random phase) and short smooth
multipath bumps. The reader hops over the 50 FCC channels (902.75-927.25 MHz in 500 kHz
steps) in a fixed pseudo-random order, or stays on one channel. A tag replies in an
inventory slot with a probability set by its forward-link margin, which falls with
distance, with the angle off the antenna's boresight (+x of ``rfid_antenna``), with the
angle between the tag's face normal and the direction to the antenna, with slow fading and
during random dropouts. Phase is reported in whole degrees and RSSI in whole dBm, as the
ThingMagic M6e does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.simulation.scene import TagSpec
from rf_annotate_core.simulation.trajectory import Waves
from rf_annotate_core.types import FloatArray, IntArray, TagReads, wavelength

PosesAt = Callable[[NDArray[np.int64]], FloatArray]
"""Maps (N,) stamps (ns) to (N, 4, 4) antenna poses T_world_antenna."""


@dataclass(frozen=True)
class ReaderConfig:
    """Reader, antenna and channel parameters.

    Attributes:
        first_channel_khz: Lowest hopping channel (kHz).
        channel_step_khz: Channel spacing (kHz).
        n_channels: Number of hopping channels.
        fixed_channel_khz: Carrier when hopping is off (kHz).
        dwell_s: Range of the time on one channel (s).
        phase_noise_rad: Standard deviation of the phase noise (rad).
        outlier_share: Share of reads with a uniformly random phase.
        bump_rate_hz: Rate of transient multipath bumps per tag (1/s).
        bump_duration_s: Range of a bump's duration (s).
        bump_amplitude_rad: Range of a bump's peak phase bias (rad).
        read_rate_hz: Range of the per-tag slot rate (reads/s in good conditions).
        dropout_rate_hz: Rate of dropouts per tag (1/s).
        dropout_duration_s: Range of a dropout's duration (s).
        margin_at_1m_db: Forward-link margin of a facing tag on boresight at 1 m (dB).
        beam_exponent: Antenna power pattern cos(angle)^n (n = 3.5: about 70 deg beam).
        back_lobe_db: Antenna gain behind its plane (dB).
        tag_back_gain: Power gain of a tag seen from behind its face (linear, 0-1).
        transition_db: Width of the margin -> read probability sigmoid (dB).
        max_read_probability: Read probability with a large margin.
        fading_sigma_db: RMS slow fading per tag (dB).
        channel_gain_sigma_db: Frequency-selective gain per tag and channel (dB).
        rssi_at_1m_dbm: RSSI of a facing tag on boresight at 1 m (dBm).
        rssi_noise_db: RSSI noise (dB).
        antenna_port: Reader port of the antenna (1-based).
    """

    first_channel_khz: int = 902_750
    channel_step_khz: int = 500
    n_channels: int = 50
    fixed_channel_khz: int = 915_250
    dwell_s: tuple[float, float] = (0.2, 0.4)
    phase_noise_rad: float = 0.1
    outlier_share: float = 0.03
    bump_rate_hz: float = 0.25
    bump_duration_s: tuple[float, float] = (0.3, 1.0)
    bump_amplitude_rad: tuple[float, float] = (0.3, 1.0)
    read_rate_hz: tuple[float, float] = (40.0, 150.0)
    dropout_rate_hz: float = 0.12
    dropout_duration_s: tuple[float, float] = (0.5, 2.0)
    margin_at_1m_db: float = 10.0
    beam_exponent: float = 3.5
    back_lobe_db: float = -20.0
    tag_back_gain: float = 0.02
    transition_db: float = 1.5
    max_read_probability: float = 0.97
    fading_sigma_db: float = 2.0
    channel_gain_sigma_db: float = 1.5
    rssi_at_1m_dbm: float = -44.0
    rssi_noise_db: float = 1.0
    antenna_port: int = 1

    @property
    def channels_khz(self) -> IntArray:
        """(n_channels,) hopping channel carriers (kHz)."""
        return self.first_channel_khz + self.channel_step_khz * np.arange(self.n_channels)


def phase_model(distance_m: NDArray[np.floating] | float, frequency_khz: NDArray[np.integer] | int,
                offset_rad: NDArray[np.floating] | float) -> FloatArray:
    """Noise-free reported phase (rad, in [0, pi)): (4 pi d / lambda + offset) mod pi."""
    lam = wavelength(np.asarray(frequency_khz))
    return np.mod(4 * np.pi * np.asarray(distance_m) / lam + offset_rad, np.pi)


@dataclass(frozen=True)
class LinkGeometry:
    """Antenna-tag geometry at a set of stamps.

    Attributes:
        distance_m: (N,) antenna centre to tag (m).
        boresight_cos: (N,) cosine of the angle between boresight and the tag direction.
        facing_cos: (N,) cosine between the tag's normal and the direction to the antenna.
    """

    distance_m: FloatArray
    boresight_cos: FloatArray
    facing_cos: FloatArray


def link_geometry(tag_position: FloatArray, tag_normal: FloatArray,
                  t_world_antenna: FloatArray) -> LinkGeometry:
    """Geometry of a tag seen from (N, 4, 4) or (4, 4) antenna poses."""
    poses = np.asarray(t_world_antenna, dtype=np.float64).reshape(-1, 4, 4)
    to_tag = np.asarray(tag_position)[None] - poses[:, :3, 3]
    d = np.linalg.norm(to_tag, axis=1)
    unit = to_tag / np.maximum(d, 1e-9)[:, None]
    return LinkGeometry(d, np.einsum('nd,nd->n', unit, poses[:, :3, 0]),
                        -unit @ np.asarray(tag_normal, dtype=np.float64))


def _gains_db(geo: LinkGeometry, cfg: ReaderConfig) -> tuple[FloatArray, FloatArray]:
    """One-way antenna and tag gains (dB)."""
    beam = np.where(geo.boresight_cos > 0,
                    10 * cfg.beam_exponent * np.log10(np.clip(geo.boresight_cos, 1e-6, 1.0)),
                    cfg.back_lobe_db)
    beam = np.maximum(beam, cfg.back_lobe_db)
    tag = 10 * np.log10(cfg.tag_back_gain
                        + (1 - cfg.tag_back_gain) * ((1 + geo.facing_cos) / 2) ** 2)
    return beam, tag


def forward_margin_db(geo: LinkGeometry, cfg: ReaderConfig, extra_db: FloatArray | float = 0.0,
                      ) -> FloatArray:
    """Forward-link margin (dB): activation power above the tag's threshold."""
    beam, tag = _gains_db(geo, cfg)
    return cfg.margin_at_1m_db - 20 * np.log10(np.maximum(geo.distance_m, 0.05)) + beam + tag \
        + extra_db


def read_probability(tag_position: FloatArray, tag_normal: FloatArray,
                     t_world_antenna: FloatArray, *, config: ReaderConfig = ReaderConfig(),
                     extra_db: FloatArray | float = 0.0) -> FloatArray:
    """(N,) probability that the tag replies in one of its slots (no fading, no dropout).

    Args:
        tag_position: (3,) tag position (world, m).
        tag_normal: (3,) unit normal of the tag's face.
        t_world_antenna: (N, 4, 4) or (4, 4) antenna poses.
        config: Reader parameters.
        extra_db: Extra gain (negative: loss) on the forward link (dB).
    """
    margin = forward_margin_db(link_geometry(tag_position, tag_normal, t_world_antenna),
                               config, extra_db)
    return config.max_read_probability / (1 + np.exp(-margin / config.transition_db))


@dataclass(frozen=True)
class HopSchedule:
    """Channel dwells of the reader.

    Attributes:
        start_ns: (K,) start of each dwell (ns); dwell k lasts until start_ns[k + 1].
        frequency_khz: (K,) carrier of each dwell (kHz).
        channel: (K,) channel index of each dwell.
    """

    start_ns: NDArray[np.int64]
    frequency_khz: IntArray
    channel: IntArray

    def at(self, stamps_ns: NDArray[np.int64]) -> NDArray[np.intp]:
        """Dwell index of each stamp."""
        return np.clip(np.searchsorted(self.start_ns, stamps_ns, side='right') - 1, 0, None)


def hop_schedule(first_ns: int, last_ns: int, *, hopping: bool, config: ReaderConfig,
                 rng: np.random.Generator) -> HopSchedule:
    """Dwells covering [first_ns, last_ns]: a fixed pseudo-random channel order, or one channel."""
    if not hopping:
        index = int(np.argmin(np.abs(config.channels_khz - config.fixed_channel_khz)))
        return HopSchedule(np.array([first_ns], np.int64),
                           np.array([config.fixed_channel_khz], np.int64),
                           np.array([index], np.int64))
    order = rng.permutation(config.n_channels)
    n = int(np.ceil((last_ns - first_ns) * 1e-9 / config.dwell_s[0])) + 1
    dwell = rng.uniform(*config.dwell_s, n)
    starts = first_ns + np.round(np.concatenate([[0.0], np.cumsum(dwell[:-1])]) * 1e9)
    channel = order[(int(rng.integers(0, config.n_channels)) + np.arange(n)) % config.n_channels]
    return HopSchedule(starts.astype(np.int64), config.channels_khz[channel], channel)


def _bumps(t_s: FloatArray, span_s: float, cfg: ReaderConfig,
           rng: np.random.Generator) -> FloatArray:
    """Sum of raised-cosine multipath bumps (rad) at times ``t_s``."""
    n = int(rng.poisson(cfg.bump_rate_hz * span_s))
    centres = rng.uniform(0, span_s, n)
    widths = rng.uniform(*cfg.bump_duration_s, n)
    amps = rng.uniform(*cfg.bump_amplitude_rad, n) * rng.choice([-1.0, 1.0], n)
    out = np.zeros_like(t_s)
    for c, w, a in zip(centres, widths, amps):
        x = (t_s - c) / w
        out += np.where(np.abs(x) < 0.5, a * 0.5 * (1 + np.cos(2 * np.pi * x)), 0.0)
    return out


def _in_dropout(t_s: FloatArray, span_s: float, cfg: ReaderConfig,
                rng: np.random.Generator) -> NDArray[np.bool_]:
    n = int(rng.poisson(cfg.dropout_rate_hz * span_s))
    starts = rng.uniform(-1.0, span_s, n)
    ends = starts + rng.uniform(*cfg.dropout_duration_s, n)
    out = np.zeros(t_s.shape, dtype=bool)
    for s, e in zip(starts, ends):
        out |= (t_s >= s) & (t_s < e)
    return out


def _tag_reads(tag: TagSpec, first_ns: int, last_ns: int, poses_at: PosesAt,
               schedule: HopSchedule, cfg: ReaderConfig, rng: np.random.Generator) -> TagReads:
    span = (last_ns - first_ns) * 1e-9
    rate = rng.uniform(*cfg.read_rate_hz)
    offsets = rng.uniform(0, 2 * np.pi, cfg.n_channels)
    channel_gain = rng.normal(0, cfg.channel_gain_sigma_db, cfg.n_channels)
    fading = Waves.random(rng, 6, cfg.fading_sigma_db, (0.15, 1.5))
    n = int(rng.poisson(rate * span))
    t = np.sort(rng.uniform(0, span, n))
    stamps = first_ns + np.round(t * 1e6).astype(np.int64) * 1000
    dwell = schedule.at(stamps)
    channel, freq = schedule.channel[dwell], schedule.frequency_khz[dwell]
    geo = link_geometry(tag.position, tag.normal, poses_at(stamps))
    extra = fading(t) + channel_gain[channel] - tag.extra_loss_db
    margin = forward_margin_db(geo, cfg, extra)
    p = cfg.max_read_probability / (1 + np.exp(-margin / cfg.transition_db))
    p = np.where(_in_dropout(t, span, cfg, rng), 0.0, p)
    keep = rng.random(n) < p
    phase = (4 * np.pi * geo.distance_m / wavelength(freq) + offsets[channel]
             + rng.normal(0, cfg.phase_noise_rad, n) + _bumps(t, span, cfg, rng))
    outlier = rng.random(n) < cfg.outlier_share
    phase = np.where(outlier, rng.uniform(0, np.pi, n), phase)
    degrees = np.mod(np.round(np.degrees(np.mod(phase, np.pi))), 180.0)
    beam, gain = _gains_db(geo, cfg)
    rssi = (cfg.rssi_at_1m_dbm - 40 * np.log10(np.maximum(geo.distance_m, 0.05))
            + 2 * (beam + gain + extra) + rng.normal(0, cfg.rssi_noise_db, n))
    m = int(keep.sum())
    return TagReads(stamps[keep], np.full(m, tag.epc), np.full(m, cfg.antenna_port, np.int64),
                    np.clip(np.round(rssi[keep]), -100.0, -20.0), np.radians(degrees[keep]),
                    np.full(m, np.pi), freq[keep].astype(np.int64))


def simulate_reads(tags: Sequence[TagSpec], first_ns: int, last_ns: int, poses_at: PosesAt,
                   *, hopping: bool, rng: np.random.Generator,
                   config: ReaderConfig = ReaderConfig()) -> tuple[TagReads, HopSchedule]:
    """All reads of all tags in [first_ns, last_ns], sorted by stamp.

    Args:
        tags: The tags (static, world frame).
        first_ns: First stamp (ns).
        last_ns: Last stamp (ns).
        poses_at: Antenna poses at given stamps.
        hopping: Hop over the FCC channels (else stay on ``fixed_channel_khz``).
        rng: Random generator.
        config: Reader parameters.

    Returns:
        The reads (stamps in whole microseconds) and the channel schedule.
    """
    if last_ns <= first_ns:
        msg = f'Reads need last_ns > first_ns, got {first_ns}..{last_ns}'
        raise ConfigError(msg)
    schedule = hop_schedule(first_ns, last_ns, hopping=hopping, config=config, rng=rng)
    parts = [_tag_reads(tag, first_ns, last_ns, poses_at, schedule, config, rng) for tag in tags]
    return TagReads.concatenate(parts), schedule
