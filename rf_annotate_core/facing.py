"""Which way a tag faces, from its RSSI, and whether a track can hold a tag facing that way.

Phase tells how the antenna-tag distance changes; with channel hopping it hardly tells the
range along the line of sight, so two tags on the contact faces of touching objects (a
centimetre apart, facing opposite ways) fit either object equally well. Their RSSI does not:
a tag's backscatter falls off steeply as the antenna moves behind its face, so the RSSI of
one rises while the other's falls as the rig sweeps past. The model of a read's RSSI (dB) is

    rssi = c - 40 log10 d + 2 G_beam(b) + 2 G_tag(n . u) + noise,

with d the antenna-tag distance, u the unit vector from the tag to the antenna, b the
cosine between the antenna's boresight and the direction to the tag, n the tag's face normal,
G_beam(b) = 10 beam_exponent log10 b (one way, at least -20 dB) and
G_tag(x) = 10 log10(back_gain + (1 - back_gain) ((1 + x) / 2)^2). The unknown constant c
holds the tag's own sensitivity and the reader's calibration. Reads are averaged in bins
(one channel, at most ``bin_s``), since slow fading and the per-channel gain make
neighbouring reads agree with each other; a bin's residual is scored with a Huber loss of
scale ``sigma_db`` after the weighted mean is removed.

The antenna's boresight comes from the antenna's pose where the inputs carry it
(``MatchInputs.antenna_axes``); otherwise it is taken to point at the middle of the tracks
(the rig looks at the scene).

A tag on track k sits on the object's outer surface, so its normal points away from the
object's centre: n . (p - c_k) >= 0 at its place p. The facing term of a pair is the best
RSSI log-likelihood over the normals that track k allows at p minus the best over all
normals, times ``weight`` (<= 0): it costs nothing where the RSSI agrees with the track, and
rejects a tag whose face, by its RSSI, points into the object.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.types import FloatArray

_BEAM_FLOOR_DB = -20.0
_MIN_DISTANCE_M = 0.05


@dataclass(frozen=True)
class FacingConfig:
    """Parameters of the RSSI facing term of the ``coherent`` matcher.

    Attributes:
        weight: Factor of the facing log-likelihood in a pair's score; 0 turns the term off.
            Below 1 because slow fading correlates neighbouring bins.
        sigma_db: Scale of a bin's RSSI residual (dB): fading, per-channel gain and noise.
        bin_s: Longest bin of reads averaged together (s); a bin never spans two stretches.
        bin_half_reads: Reads at which a bin counts half (a bin of n reads counts
            n / (n + bin_half_reads)).
        directions: Normals tried, spread evenly over the sphere.
        back_gain: Power gain of a tag seen from behind its face (linear, 0-1).
        beam_exponent: Antenna power pattern cos(angle)^n, one way.
        min_spread_db: Least spread of the bins' mean RSSI for the RSSI to say anything; a
            reader that reports a constant RSSI leaves the term off.
    """

    weight: float = 0.5
    sigma_db: float = 2.5
    bin_s: float = 0.25
    bin_half_reads: float = 3.0
    directions: int = 300
    back_gain: float = 0.02
    beam_exponent: float = 3.5
    min_spread_db: float = 1.0

    def __post_init__(self) -> None:
        if self.weight < 0 or self.sigma_db <= 0 or self.bin_s <= 0 or self.bin_half_reads < 0:
            msg = (f'FacingConfig needs weight >= 0, sigma_db > 0, bin_s > 0 and '
                   f'bin_half_reads >= 0, got {self.weight}, {self.sigma_db}, {self.bin_s}, '
                   f'{self.bin_half_reads}')
            raise ConfigError(msg)
        if self.directions < 8 or not 0.0 < self.back_gain <= 1.0 or self.beam_exponent < 0:
            msg = (f'FacingConfig needs directions >= 8, back_gain in (0, 1] and '
                   f'beam_exponent >= 0, got {self.directions}, {self.back_gain}, '
                   f'{self.beam_exponent}')
            raise ConfigError(msg)


@dataclass(frozen=True)
class FacingEvidence:
    """One tag's RSSI, averaged per bin.

    Attributes:
        antenna: (B, 3) mean antenna position of each bin (m).
        rssi: (B,) mean RSSI of each bin (dBm).
        weight: (B,) how much each bin counts, n / (n + bin_half_reads).
        boresight: (B, 3) unit mean boresight of the antenna in each bin, or None (the
            antenna then aims at the ``look`` point given to the likelihood).
    """

    antenna: FloatArray
    rssi: FloatArray
    weight: FloatArray
    boresight: FloatArray | None = None

    @property
    def n_bins(self) -> int:
        """Number of bins B."""
        return int(self.rssi.shape[0])


def facing_evidence(antenna: NDArray[np.floating], rssi: NDArray[np.floating],
                    stretch: NDArray[np.integer], time_s: NDArray[np.floating],
                    config: FacingConfig,
                    boresight: NDArray[np.floating] | None = None) -> FacingEvidence | None:
    """Bin one tag's reads (None: too few reads, or an RSSI that does not vary).

    Args:
        antenna: (N, 3) antenna position at each read (m).
        rssi: (N,) RSSI of each read (dBm); non-finite values are left out.
        stretch: (N,) stretch (one channel, no long gap) of each read.
        time_s: (N,) time of each read (s).
        config: Parameters.
        boresight: (N, 3) unit boresight of the antenna at each read, if known.
    """
    ok = np.isfinite(rssi)
    if int(ok.sum()) < 2:
        return None
    key = np.stack([np.asarray(stretch)[ok],
                    np.floor(np.asarray(time_s)[ok] / config.bin_s).astype(np.int64)], axis=1)
    _, b = np.unique(key, axis=0, return_inverse=True)
    b = np.asarray(b, dtype=np.int64).reshape(-1)
    count = np.bincount(b).astype(np.float64)
    mean_rssi = np.bincount(b, np.asarray(rssi, np.float64)[ok]) / count
    if float(np.ptp(mean_rssi)) < config.min_spread_db:
        return None
    mean_ant = _bin_sums(b, np.asarray(antenna, np.float64)[ok]) / count[:, None]
    bore: FloatArray | None = None
    if boresight is not None:
        summed = _bin_sums(b, np.asarray(boresight, np.float64)[ok])
        bore = np.asarray(summed / np.maximum(np.linalg.norm(summed, axis=1), 1e-12)[:, None],
                          dtype=np.float64)
    return FacingEvidence(mean_ant, mean_rssi, count / (count + config.bin_half_reads), bore)


def _bin_sums(bins: NDArray[np.int64], vectors: FloatArray) -> FloatArray:
    """(B, 3) sums of the (N, 3) ``vectors`` per bin."""
    return np.stack([np.bincount(bins, vectors[:, a]) for a in range(3)], axis=1)


@lru_cache(maxsize=8)
def sphere_directions(n: int) -> FloatArray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice); read-only."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * i
    out = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                    np.cos(polar)], axis=1)
    out.setflags(write=False)
    return out


def _huber(r: FloatArray) -> FloatArray:
    """Huber loss of residuals in units of their scale, quadratic up to 2."""
    a = np.abs(r)
    return np.where(a < 2.0, 0.5 * r * r, 2.0 * a - 2.0)


def normal_log_likelihood(ev: FacingEvidence, point: NDArray[np.floating],
                          look: NDArray[np.floating], normals: NDArray[np.floating],
                          config: FacingConfig) -> FloatArray:
    """(D,) RSSI log-likelihood of a tag at ``point`` with each of the (D, 3) unit normals.

    Args:
        ev: The tag's binned RSSI.
        point: (3,) the tag's place (m).
        look: (3,) the point the antenna's boresight aims at (m), where ``ev`` does not
            carry the boresight.
        normals: (D, 3) unit normals tried.
        config: Parameters.
    """
    to_ant = ev.antenna - np.asarray(point, np.float64).reshape(1, 3)
    d = np.maximum(np.linalg.norm(to_ant, axis=1), _MIN_DISTANCE_M)
    u = to_ant / d[:, None]
    if ev.boresight is not None:
        bore = ev.boresight
    else:
        bore = np.asarray(look, np.float64).reshape(1, 3) - ev.antenna
        bore = bore / np.maximum(np.linalg.norm(bore, axis=1), 1e-9)[:, None]
    b = np.clip(np.einsum('bi,bi->b', -u, bore), 1e-6, 1.0)
    beam = np.maximum(10.0 * config.beam_exponent * np.log10(b), _BEAM_FLOOR_DB)
    facing = u @ np.asarray(normals, np.float64).T
    tag = 10.0 * np.log10(config.back_gain + (1.0 - config.back_gain) * ((1.0 + facing) / 2) ** 2)
    residual = (ev.rssi + 40.0 * np.log10(d) - 2.0 * beam)[:, None] - 2.0 * tag
    w = ev.weight[:, None]
    residual = residual - (residual * w).sum(axis=0) / w.sum()
    return np.asarray(-(w * _huber(residual / config.sigma_db)).sum(axis=0), dtype=np.float64)


def facing_penalty(ev: FacingEvidence | None, point: NDArray[np.floating],
                   centroid: NDArray[np.floating], look: NDArray[np.floating],
                   config: FacingConfig) -> float:
    """Facing term (<= 0) of a tag at ``point`` on the track whose centroid is ``centroid``.

    The best log-likelihood over normals pointing out of the track at ``point``
    (n . (point - centroid) >= 0) minus the best over all normals, times ``config.weight``;
    0 without evidence, with the term off, or at the centroid itself.
    """
    if ev is None or config.weight == 0.0 or ev.n_bins < 2:
        return 0.0
    out = np.asarray(point, np.float64) - np.asarray(centroid, np.float64)
    norm = float(np.linalg.norm(out))
    if norm < 1e-6:
        return 0.0
    normals = sphere_directions(config.directions)
    ll = normal_log_likelihood(ev, point, look, normals, config)
    allowed = normals @ (out / norm) >= 0.0
    return float(config.weight * (ll[allowed].max() - ll.max()))


__all__ = ['FacingConfig', 'FacingEvidence', 'facing_evidence', 'facing_penalty',
           'normal_log_likelihood', 'sphere_directions']
