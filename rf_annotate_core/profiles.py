"""Spatial profiles of instances and tags, and the informative-instant weights w(t).

Paper section III-B (Spatial Profile Generation). An instance x has the spatial profile
s_x(t): the distance (m) from the antenna centre to the instance centroid at frame t. A tag y
has s_y(t), known only through its phase: for one-way distance d and carrier wavelength
lambda = c / f,

    phase = (4 pi d / lambda + offset(f)) mod phase_period,

so d = lambda * phase / (4 pi) up to an unknown offset and modulo
lambda * phase_period / (4 pi) (lambda / 4, about 8 cm, for a pi period). The offset changes
with the channel, so phase is unwrapped only inside a *run*: consecutive reads of one tag on
one antenna port and one channel, no further apart than ``max_gap_s``. Each run then gives
differences of s_y, and the differential profiles Delta s_x, Delta s_y (one value per frame
interval [t_{k-1}, t_k]) are what the matcher compares.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.types import FloatArray, IntArray, TagReads, wavelength

NS_PER_S = 1e9
_MIN_FIT_READS = 3
_MIN_FIT_SPREAD = 0.2
_OUTLIER_REACH = 3


@dataclass(frozen=True)
class ProfileConfig:
    """Parameters of spatial-profile generation (paper III-B).

    Attributes:
        sigma: The paper's threshold sigma on the normalised variance in w(t) (eq. w).
        max_gap_s: Largest gap (s) between consecutive same-channel reads of a tag that the
            phase may be unwrapped across; a longer gap starts a new run. Unwrapping is only
            right while the distance changes by less than lambda * phase_period / (8 pi)
            (about 4 cm for a pi period) between two reads.
        min_reads_per_run: Runs with fewer reads are dropped (a run needs 2 reads to give a
            difference).
        min_coverage: Share of a frame interval that phase runs must cover for the interval
            to get a tag value; covered changes are scaled up to the whole interval (see
            :func:`tag_differential_profiles`). 1.0 keeps only intervals covered end to end.
        smoothing_s: Width (s) of the window of a run's reads around each query time that a
            local straight line is fitted to (it averages phase noise down while leaving
            linear motion exact); 0 interpolates linearly between neighbouring reads.
        outlier_m: A read whose unwrapped distance is further than this (m) from the median
            of its 3 neighbours on either side in its run is dropped (corrupted replies);
            0 keeps every read.
    """

    sigma: float = 0.1
    max_gap_s: float = 0.25
    min_reads_per_run: int = 2
    min_coverage: float = 0.5
    smoothing_s: float = 0.1
    outlier_m: float = 0.015

    def __post_init__(self) -> None:
        if not 0.0 <= self.sigma < 1.0:
            msg = f'ProfileConfig.sigma must be in [0, 1), got {self.sigma}; the paper uses 0.1'
            raise ConfigError(msg)
        if not self.max_gap_s > 0.0:
            msg = f'ProfileConfig.max_gap_s must be positive (s), got {self.max_gap_s}'
            raise ConfigError(msg)
        if self.min_reads_per_run < 2:
            msg = f'ProfileConfig.min_reads_per_run must be >= 2, got {self.min_reads_per_run}'
            raise ConfigError(msg)
        if not 0.0 < self.min_coverage <= 1.0:
            msg = f'ProfileConfig.min_coverage must be in (0, 1], got {self.min_coverage}'
            raise ConfigError(msg)
        if not self.smoothing_s >= 0.0:
            msg = f'ProfileConfig.smoothing_s must be >= 0 (s), got {self.smoothing_s}'
            raise ConfigError(msg)
        if not self.outlier_m >= 0.0:
            msg = f'ProfileConfig.outlier_m must be >= 0 (m), got {self.outlier_m}'
            raise ConfigError(msg)


@dataclass(frozen=True)
class PhaseRun:
    """Reads of one tag on one port and channel, unwrapped into a relative distance.

    Attributes:
        epc: EPC of the tag.
        antenna: Reader port (1-based).
        frequency_khz: Carrier frequency of the channel (kHz).
        stamp_ns: (n,) read stamps (ns), increasing.
        distance: (n,) unwrapped one-way distance (m) up to the run's unknown offset.
    """

    epc: str
    antenna: int
    frequency_khz: int
    stamp_ns: IntArray
    distance: FloatArray


def instance_profiles(centroids: ArrayLike, antenna_positions: ArrayLike) -> FloatArray:
    """Spatial profiles s_x(t) of the instances (paper III-B).

    Args:
        centroids: (K, 3) static world centroids, or (K, T, 3) per-frame world centroids
            with NaN where the instance is unseen (m).
        antenna_positions: (T, 3) antenna centre in the world frame at each frame (m).

    Returns:
        (K, T) distances antenna -> centroid (m); NaN where the centroid is NaN.
    """
    c = np.asarray(centroids, dtype=np.float64)
    a = np.asarray(antenna_positions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        msg = f'antenna_positions must have shape (T, 3), got {a.shape}'
        raise ConfigError(msg)
    if c.ndim == 2 and c.shape[1] == 3:
        c = c[:, None, :]
    elif not (c.ndim == 3 and c.shape[1:] == a.shape):
        msg = f'centroids must have shape (K, 3) or (K, {a.shape[0]}, 3), got {c.shape}'
        raise ConfigError(msg)
    return np.asarray(np.linalg.norm(c - a[None, :, :], axis=-1), dtype=np.float64)


def differential(s: ArrayLike) -> FloatArray:
    """Differential profiles Delta s(t) = s(t) - s(t - 1) (paper III-B, Dealing with Offset).

    Args:
        s: (K, T) profiles (m).

    Returns:
        (K, T-1) consecutive differences (m); NaN where either end is NaN.
    """
    p = np.asarray(s, dtype=np.float64)
    if p.ndim != 2:
        msg = f'profiles must have shape (K, T), got {p.shape}'
        raise ConfigError(msg)
    if p.shape[1] < 2:
        return np.zeros((p.shape[0], 0))
    return np.asarray(np.diff(p, axis=1), dtype=np.float64)


def phase_to_distance(phase: ArrayLike, frequency_khz: ArrayLike) -> FloatArray:
    """One-way distance d = lambda * phase / (4 pi) (m), lambda from each read's frequency.

    The result is modulo :func:`distance_period` and carries the channel's unknown offset.

    Args:
        phase: (N,) phase (rad).
        frequency_khz: (N,) carrier frequency of each read (kHz).
    """
    lam = wavelength(np.asarray(frequency_khz))
    return np.asarray(lam * np.asarray(phase, dtype=np.float64) / (4.0 * np.pi))


def distance_period(phase_period: ArrayLike, frequency_khz: ArrayLike) -> FloatArray:
    """Range ambiguity lambda * phase_period / (4 pi) (m): lambda / 4 for a pi period."""
    return phase_to_distance(phase_period, frequency_khz)


def _run_bounds(reads: TagReads, order: IntArray, max_gap_ns: float) -> list[tuple[int, int]]:
    """Start/stop positions in ``order`` of each run (same epc, port, channel, period)."""
    keys = (reads.epc[order], reads.antenna[order], reads.frequency_khz[order],
            reads.phase_period[order])
    same = np.ones(max(order.size - 1, 0), dtype=bool)
    for key in keys:
        same &= key[1:] == key[:-1]
    same &= np.diff(reads.stamp_ns[order]) <= max_gap_ns
    cuts = np.flatnonzero(~same) + 1
    edges = np.concatenate([[0], cuts, [order.size]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges.tolist())]


def _neighbour_median(values: FloatArray, reach: int) -> FloatArray:
    """Median of the up to ``2 * reach`` neighbours of each value (itself excluded)."""
    padded = np.concatenate([np.full(reach, np.nan), values, np.full(reach, np.nan)])
    n = values.size
    shifts = [k for k in range(-reach, reach + 1) if k != 0]
    stack = np.sort(np.stack([padded[reach + k:reach + k + n] for k in shifts]), axis=0)
    # np.nanmedian's arithmetic without its masked-array path: NaN sorts last, the median is
    # the mean of the two middle valid values (one value twice for an odd count)
    valid = np.count_nonzero(~np.isnan(stack), axis=0)
    high = valid // 2
    low = np.where(valid % 2 == 1, high, high - 1)
    cols = np.arange(n)
    with np.errstate(invalid='ignore'):
        mid = (stack[np.maximum(low, 0), cols] + stack[high.clip(max=len(shifts) - 1), cols]) / 2.0
    return np.where(valid > 0, mid, np.nan)


def robust_unwrap(wrapped: ArrayLike, period: float, *, reach: int = 3) -> FloatArray:
    """Unwrap a sequence towards the median of the last ``reach`` unwrapped values.

    ``np.unwrap`` takes the branch nearest the previous value, so one wrong value can shift
    everything after it by a whole period. Here each value takes the branch nearest the
    median of up to ``reach`` values before it, which one wrong value cannot move.

    Args:
        wrapped: (n,) values modulo ``period`` (any unit).
        period: The period (same unit).
        reach: How many previous values the reference is the median of.

    Returns:
        (n,) unwrapped values.
    """
    w = np.asarray(wrapped, dtype=np.float64)
    values = w.tolist()
    out = values[:1]
    for i in range(1, len(values)):
        ref = _median(out[max(0, i - reach):i])
        out.append(values[i] + period * round((ref - values[i]) / period))
    return np.array(out, dtype=np.float64).reshape(w.shape)


def _median(values: list[float]) -> float:
    """``np.median`` of a few floats in plain Python (the same arithmetic, 50x faster)."""
    s = sorted(values)
    half = len(s) // 2
    return s[half] if len(s) % 2 else (s[half - 1] + s[half]) / 2.0


def _unwrapped_distance(reads: TagReads, idx: IntArray, outlier_m: float,
                        ) -> tuple[IntArray, FloatArray]:
    """Robustly unwrapped distances (m) of one run (positions ``idx``), outliers dropped.

    A read further than ``outlier_m`` from the median of its up to 3 neighbours on either
    side is dropped; with at least 4 reads every read has 3 neighbours, so one wrong read
    cannot drag the median. Shorter runs are kept whole.
    """
    freq = reads.frequency_khz[idx]
    wrapped = phase_to_distance(reads.phase[idx], freq)
    period = float(distance_period(reads.phase_period[idx[0]], freq[0]))
    d = robust_unwrap(wrapped, period, reach=_OUTLIER_REACH)
    if outlier_m <= 0.0 or idx.size < _OUTLIER_REACH + 1:
        return idx, d
    keep = np.abs(d - _neighbour_median(d, _OUTLIER_REACH)) <= outlier_m
    return idx[keep], d[keep]


def phase_runs(reads: TagReads, config: ProfileConfig = ProfileConfig()) -> list[PhaseRun]:
    """Split reads into same-channel runs and unwrap each into a relative distance.

    A run is a maximal sequence of consecutive reads (in time) of one EPC on one antenna port,
    one frequency and one phase period, with gaps <= ``config.max_gap_s``. Inside a run each
    read's phase is converted to distance with its own wavelength and unwrapped modulo the
    phase period (pi or 2 pi) by :func:`robust_unwrap`, and reads that do not fit their
    neighbours are dropped (``config.outlier_m``). Nothing is unwrapped or differenced
    across a run boundary.

    Args:
        reads: Tag reads of a sequence (any order).
        config: Profile parameters.

    Returns:
        Runs with at least ``config.min_reads_per_run`` reads, ordered by EPC, port, channel
        and time.
    """
    if len(reads) == 0:
        return []
    order = np.lexsort((reads.stamp_ns, reads.phase_period, reads.frequency_khz,
                        reads.antenna, reads.epc))
    runs = []
    for start, stop in _run_bounds(reads, order, config.max_gap_s * NS_PER_S):
        if stop - start < config.min_reads_per_run:
            continue
        idx, distance = _unwrapped_distance(reads, order[start:stop], config.outlier_m)
        if idx.size < config.min_reads_per_run:
            continue
        runs.append(PhaseRun(
            epc=str(reads.epc[idx[0]]), antenna=int(reads.antenna[idx[0]]),
            frequency_khz=int(reads.frequency_khz[idx[0]]),
            stamp_ns=np.asarray(reads.stamp_ns[idx], dtype=np.int64), distance=distance))
    return runs


def _frame_seconds(frame_stamps_ns: ArrayLike) -> tuple[int, FloatArray]:
    stamps = np.asarray(frame_stamps_ns, dtype=np.int64)
    if stamps.ndim != 1 or np.any(np.diff(stamps) <= 0):
        msg = 'frame_stamps_ns must be a 1-D array of strictly increasing stamps (ns)'
        raise ConfigError(msg)
    t0 = int(stamps[0]) if stamps.size else 0
    return t0, (stamps - t0).astype(np.float64) / NS_PER_S


def run_distance_at(run: PhaseRun, query_s: FloatArray, t0_ns: int,
                    smoothing_s: float = 0.0) -> FloatArray:
    """A run's relative distance (m) at query times inside the run.

    Args:
        run: The phase run.
        query_s: (Q,) query times (s after ``t0_ns``), within the run's first and last read.
        t0_ns: Time origin of ``query_s`` (ns).
        smoothing_s: Width (s) of the window of reads fitted by a straight line around each
            query (least squares). Where the window holds fewer than 3 reads, or reads
            bunched in time (standard deviation under 0.2 of the width; evenly spread reads
            give 0.29), a line would extrapolate noise, so the distance is interpolated
            linearly between neighbouring reads instead, as it is for 0.

    Returns:
        (Q,) distance (m) up to the run's unknown offset.
    """
    tau = (run.stamp_ns - t0_ns).astype(np.float64) / NS_PER_S
    value = np.interp(query_s, tau, run.distance)
    if smoothing_s <= 0.0 or query_s.size == 0:
        return value
    offset = tau[None, :] - query_s[:, None]
    inside = np.abs(offset) <= 0.5 * smoothing_s
    count = inside.sum(axis=1)
    safe = np.maximum(count, 1)
    mean_t = np.where(inside, offset, 0.0).sum(axis=1) / safe
    mean_u = np.where(inside, run.distance[None, :], 0.0).sum(axis=1) / safe
    dt = np.where(inside, offset - mean_t[:, None], 0.0)
    du = np.where(inside, run.distance[None, :] - mean_u[:, None], 0.0)
    sxx = (dt * dt).sum(axis=1)
    fit = count >= _MIN_FIT_READS
    fit &= sxx >= count * (_MIN_FIT_SPREAD * smoothing_s) ** 2
    slope = np.divide((dt * du).sum(axis=1), sxx, out=np.zeros_like(sxx), where=fit)
    return np.where(fit, mean_u - slope * mean_t, value)


def _run_change(run: PhaseRun, t0: int, start: FloatArray, stop: FloatArray,
                smoothing_s: float) -> tuple[FloatArray, FloatArray]:
    """Distance change (m) and covered time (s) of one run inside each interval."""
    first = float(run.stamp_ns[0] - t0) / NS_PER_S
    last = float(run.stamp_ns[-1] - t0) / NS_PER_S
    change = np.zeros(start.shape)
    lo = np.clip(start, first, last)
    hi = np.clip(stop, first, last)
    hit = np.flatnonzero(hi > lo)
    if hit.size:
        ends = run_distance_at(run, np.concatenate([lo[hit], hi[hit]]), t0, smoothing_s)
        change[hit] = ends[hit.size:] - ends[:hit.size]
    return change, hi - lo


def tag_differential_profiles(reads: TagReads, epcs: list[str], frame_stamps_ns: ArrayLike,
                              config: ProfileConfig = ProfileConfig()) -> FloatArray:
    """Differential spatial profiles Delta s_y of the tags (paper III-B).

    For each frame interval [t_{k-1}, t_k] and each tag, every phase run (see
    :func:`phase_runs`) that overlaps the interval contributes the change of its unwrapped
    distance over the overlap (each end estimated by :func:`run_distance_at`) and the
    overlap's length. The
    interval's value is (sum of changes) * (interval length / sum of overlaps): the mean
    radial velocity over the covered part, times the interval. It is NaN unless the runs
    cover at least ``config.min_coverage`` of the interval.

    Why scale partial coverage rather than drop it: the reader hops channels every few
    hundred ms, so a channel change falls inside a good share of the 67 ms frame intervals
    and requiring end-to-end coverage would discard them. Within one frame interval the
    hand-held rig's radial velocity is nearly constant, so the covered change scaled to the
    interval is a faithful estimate; ``min_coverage`` bounds the extrapolation (x2 at 0.5).

    Args:
        reads: Tag reads of the sequence.
        epcs: The M tags to profile, in row order; EPCs without reads give NaN rows.
        frame_stamps_ns: (T,) strictly increasing frame stamps (ns).
        config: Profile parameters.

    Returns:
        (M, T-1) Delta s_y (m); NaN where there is no evidence.
    """
    t0, t = _frame_seconds(frame_stamps_ns)
    n = max(t.size - 1, 0)
    start, stop = t[:-1], t[1:]
    row = {e: i for i, e in enumerate(epcs)}
    change = np.zeros((len(epcs), n))
    covered = np.zeros((len(epcs), n))
    wanted = np.isin(reads.epc, np.asarray(epcs, dtype=str)) if len(reads) else None
    selected = reads.select(wanted) if wanted is not None else reads
    for run in phase_runs(selected, config):
        d, c = _run_change(run, t0, start, stop, config.smoothing_s)
        change[row[run.epc]] += d
        covered[row[run.epc]] += c
    length = stop - start
    out = np.full((len(epcs), n), np.nan)
    ok = covered >= config.min_coverage * length[None, :] - 1e-12
    ok &= covered > 0
    scale = np.divide(length[None, :], covered, out=np.zeros_like(covered), where=covered > 0)
    out[ok] = (change * scale)[ok]
    return out


def informative_weights(delta_s_x: ArrayLike, sigma: float = 0.1) -> NDArray[np.float64]:
    """Weights w(t) of the informative instants (paper III-B, eq. w).

    w(t) = 1[Var_x(Delta s_x(t)) / max_t Var_x(Delta s_x(t)) > sigma], with 0/0 = 1: when no
    instant has any spread (a single instance, or no motion) every instant weighs 1. The
    variance over instances ignores NaN (unseen instances); an instant with no finite value
    has variance 0.

    Args:
        delta_s_x: (K, T-1) differential instance profiles (m).
        sigma: The paper's threshold (0.1).

    Returns:
        (T-1,) float64 array of 0.0 / 1.0.
    """
    d = np.asarray(delta_s_x, dtype=np.float64)
    if d.ndim != 2:
        msg = f'delta_s_x must have shape (K, T-1), got {d.shape}'
        raise ConfigError(msg)
    finite = np.isfinite(d)
    count = finite.sum(axis=0)
    values = np.where(finite, d, 0.0)
    mean = np.divide(values.sum(axis=0), count, out=np.zeros(d.shape[1]), where=count > 0)
    sq = np.where(finite, (d - mean[None, :]) ** 2, 0.0).sum(axis=0)
    var = np.divide(sq, count, out=np.zeros(d.shape[1]), where=count > 0)
    peak = float(var.max()) if var.size else 0.0
    if peak <= 0.0:
        return np.ones(d.shape[1])
    return (var / peak > sigma).astype(np.float64)
