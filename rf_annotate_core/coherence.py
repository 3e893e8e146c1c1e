"""Phase-coherence matching: a likelihood of each tag's phase against each track's geometry.

The paper's matcher compares differentiated, unwrapped profiles; unwrapping fails across
channel hops and dropouts, and differencing amplifies noise. Geometry instead gives the
distance d_p(t) from the antenna to any point p of a track to millimetres, so the phase a
tag at p would report is known up to one unknown offset per channel (design.md):

    theta(t) = (4 pi d_p(t) / lambda(f) + offset(f)) mod P.

Read i of a tag is mapped onto the circle, a_i = 2 pi theta_i / P, and its residual against
a hypothesised position p is r_i(p) = a_i - k_i d_p(t_i) - o_s, with k_i = 8 pi^2 / (lambda P)
(rad/m) and o_s the offset of the read's stretch s (one channel, no gap longer than
``max_gap_s``, at most ``segment_s`` long so that slow drifts stay bounded). The model of a
read is a mixture of a von Mises density of concentration kappa (phase noise) and a uniform
share ``outlier_share`` (random-phase reads, multipath), so that

    LL(p) = sum_i log((1 - eps) vM(r_i(p); kappa) + eps / (2 pi)),

with each o_s profiled out by a robust circular mean. The sum (not a mean) lets stretches
with more reads and more motion count more: a stretch through which the rig hardly moved
gives every hypothesis the same value. kappa is estimated per tag from the residual spread
at its best position.

Multipath bumps bias the phase smoothly for up to a second, on every channel alike, and a
tag on a face the camera never saw sits a few cm from its track's cloud. Within a 0.2-0.4 s
dwell of a hopping reader either looks like motion, so a read-level outlier model cannot see
it: all reads of the dwell agree with each other, just not with the hypothesis. The stretch
is the unit of that failure. Each stretch is cut into windows of at most ``cap_window_s``
(a hopping dwell is one window; a 4 s fixed-channel stretch, eight), and each window's LL,
its stretch's offset profiled, is capped softly,

    LL_w(p) -> log(exp(LL_w(p)) + exp(LL_w^lin - stretch_cap)),

where LL_w^lin is the LL of the window's reads under the best linear phase trend with an
offset of its own (its rate bounded by the antenna's speed), a yardstick of what a place can
explain in a short window. A hypothesis that falls more than ``stretch_cap`` below it in a
window pays about ``stretch_cap`` there, however bad the fit: one bent dwell, or one second
of a long fixed-channel stretch bent by a multipath bump, cannot decide alone, while many
windows that agree still add up. A tag where the geometry says is not touched: within a
window the geometry explains the reads about as well as the trend (better where the motion
curves).

Per tag, the free maximum-likelihood position p* is found by Gauss-Newton from the best
candidates on every track, with its Fisher information I. A track's value LL_k is the best
LL over positions within ``surface_tolerance_m`` of its cloud (the tag lies on the object's
surface): points of the cloud are ranked by the quadratic drop (q - p*)^T I (q - p*) / 2 and
the best few evaluated exactly. The score of a pair is the log-likelihood ratio
LLR_kj = LL_k - LL(p*) <= 0, a model comparison against "the tag is somewhere else", plus
the facing term of :mod:`rf_annotate_core.facing` (<= 0): a tag whose RSSI says its face
points into the track at its best place there costs up to that log-likelihood. A tag that a
fixed channel pins to within ``hidden_face_sigma_m`` inside a track's vertical prism but a
few cm off its cloud is on a face the camera never saw: that pair scores as if p* were on
the cloud. The assignment maximises the sum of LLRs with the Hungarian algorithm over the
tracks plus one "on no track" option per tag at ``-distractor_llr`` (less for a tag with
fewer than ``distractor_reads`` reads, in proportion, and less for a tag whose reads leave
its free position loose, by the log of the volume they leave open: ``spread_weight``): a
distractor tag, whose reads fit a place no track reaches far better than any track, or fit
several tracks by chance, stays unmatched instead of stealing a track. The confidence of a
pair is the posterior probability of the chosen assignment against its best rival without
that pair (another track, another tag, or none), from their log-likelihood difference
divided by ``temperature`` (the likelihood counts every read as independent; multipath is
correlated over a few hundred reads, which the temperature allows for).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.optimize import linear_sum_assignment
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.special import i0e

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.facing import FacingConfig, FacingEvidence, facing_evidence, facing_penalty
from rf_annotate_core.matching import (
    REASON_BELOW,
    REASON_LOST,
    REASON_NO_OVERLAP,
    Assignment,
    MatchConfig,
    MatchInputs,
    MatchResult,
    Unmatched,
    no_evidence_reason,
    register_matcher,
)
from rf_annotate_core.registration import voxel_downsample
from rf_annotate_core.types import FloatArray, IntArray, wavelength

REASON_NO_TRACK = 'fits a place on no track (distractor tag)'
_NONE_SCORE_MARGIN = 1e-6
_KAPPA_RANGE = (2.0, 400.0)
_KAPPA_START = 25.0
_COARSE_KEPT = 4
_ROBUST_PASSES = 2
# reads x points per block of the likelihood: its dozen (reads, points) float32 temporaries
# then stay in a core's cache (4x faster than 400k at 20 tags; every point's LL is computed
# on its own, so the block size does not change a bit of it)
_BLOCK_READ_POINTS = 40_000


@dataclass(frozen=True)
class CoherenceConfig:
    """Parameters of the phase-coherence matcher.

    Attributes:
        candidate_voxel_m: Spacing of the coarse candidate tag positions on a track's cloud (m).
        max_candidates: Most coarse candidates per track (a fixed-seed subset beyond).
        segment_s: Longest stretch of reads that shares one phase offset (s). Long enough that
            a fixed-channel stretch spans several cm of motion (the absolute distance change
            is what separates two places on one line of sight), short enough that slow drifts
            and multipath changes stay bounded.
        max_gap_s: Largest gap between two reads of one stretch (s).
        min_reads: Fewest reads for a stretch to count.
        outlier_share: Prior share of reads with a random phase in the read model.
        surface_tolerance_m: How far from its track's cloud a tag may lie (m): cloud noise,
            sampling and registration error.
        refine_iterations: Gauss-Newton iterations of the free tag position.
        max_step_m: Largest Gauss-Newton step (m).
        top_points: Cloud points per track evaluated exactly near the free position.
        free_grid_m: Spacing of the grid of starting points of the free position search (m).
        free_margin_m: How far beyond the tracks' bounding box that grid reaches (m).
        free_starts: Best grid points refined by Gauss-Newton.
        normal_neighbours: Cloud points per local plane fit of the surface normals.
        back_floor: Least relative read rate of a tag seen from behind its face: a read taken
            while a hypothesised position faces away from the antenna costs
            log(max(gain(c) / gain(0), back_floor)), gain(c) = ((1 + c) / 2)^2 the tag's
            power gain at facing cosine c. 1 (the default) disables the term: the simulated
            reader still reads tags at facing cosines down to -0.6 with a high rate, so
            the cue only helps a reader whose rate falls off sharply behind a tag.
        distractor_llr: Log-likelihood ratio of the free position over the best track above
            which a tag is on no track (stays unmatched).
        distractor_reads: Reads from which a tag's "on no track" score is the full
            ``-distractor_llr``; a tag with n fewer reads scores it at -distractor_llr * n /
            distractor_reads. A wrong place costs LL about in proportion to the reads, so a
            tag read a few dozen times cannot show a track is wrong for it, and should not
            hold a track against a tag read hundreds of times that fits it a little worse;
            0 gives every tag the full score.
        spread_weight: Weight of the free position's spread in the "on no track" score: a
            tag whose reads leave its free position p* loose (the product of its three
            standard deviations, from the Fisher information and ``temperature``, above
            ``spread_sigma_m`` cubed) scores "on no track" higher by ``spread_weight`` times
            the log of the ratio. It is the Occam factor of the hypothesis "the tag is
            somewhere else", which grows with the volume the reads leave open: a tag read at
            long range or through the table fits several tracks by chance, and should not
            take one from a tag that the reads pin to it (on 63 textured scenes a distractor
            took a track from its tag five times, three of them loose by 100-1000x); 0 turns
            it off.
        spread_sigma_m: See ``spread_weight`` (m, the geometric mean of the three standard
            deviations).
        min_informative_reads: Fewest reads in counted stretches for a tag to be matched.
        max_loss_per_read: A tag may take a track only where its log-likelihood ratio there is
            at least ``-max_loss_per_read`` times its counted reads, or ``-loss_slack``: a fit
            that much worse a read than the tag's free position says the tag is elsewhere,
            however few its reads (a distractor 35 cm from a track lost 47 units over 221
            reads there, above the -60 of "on no track"); 0 turns it off.
        loss_slack: A loss up to this (log-likelihood units) is never too much a read: a tag
            read a few dozen times loses a few units on its own track by chance.
        hidden_face_sigma_m: A tag whose free position p* is known to within this (the
            largest standard deviation, from the Fisher information and ``temperature``, m),
            lies inside a track's vertical prism (the convex hull of the cloud's footprint on
            the plane normal to ``up_world``, from its lowest to its highest point, grown by
            ``hidden_face_margin_m``) and at least ``hidden_face_gap_m`` from its cloud, sits
            on a face of that object the camera never saw: the pair scores as if p* were on
            the cloud (phase LLR 0, plus the facing term at p*). Of several such tracks (a
            tag on the face where two objects touch lies in both prisms) the one whose
            facing term at p* is best: a tag faces out of its own object, into the other
            one; then the best LLR. Only a fixed channel pins a position that well; without
            the rule a long fixed-channel recording charges such a tag, a few cm off the
            cloud, more than the "on no track" score, or gives it to a neighbour. 0 turns the
            rule off.
        hidden_face_margin_m: How far outside that prism p* may lie (m).
        hidden_face_gap_m: How far from the track's cloud p* must lie for the rule (m): a
            tag on a face the camera saw is scored on the cloud, as any other.
        up_world: The world's up axis, which the prisms stand along (REP 103: z up); set it
            for a world frame with another up, as ``ClassicalConfig.up_world``.
        temperature: Divides log-likelihood differences in the confidence (>= 1: reads are
            not independent).
        full_tracks: With more tracks than this, each tag first ranks the tracks by the
            likelihood at ``rank_candidates`` of their coarse candidates and fits only the best
            ``full_tracks`` of them fully (the others keep the ranking's likelihood, far below:
            they cannot win), so the cost per tag stops growing with the scene; 0 fits all.
        rank_candidates: Coarse candidates per track of that ranking (the centroid and others
            spread over the cloud).
        stretch_cap: How far a hypothesis's LL in one stretch may fall below the stretch's
            best linear phase trend before it costs no more (LL units, soft): a dwell bent by
            multipath, or fitted to a tag a few cm off its track's cloud, cannot decide alone;
            0 turns the cap off.
        reference_slopes: Phase rates tried for that best linear trend, spread evenly over
            +-(the antenna's top speed) x k_i.
        cap_window_s: Longest window of a stretch whose LL is capped on its own (s): a
            stretch is cut into equal windows no longer than this. A hopping dwell is one
            window; a long fixed-channel stretch keeps one offset (its absolute change of
            distance still counts) but a multipath bump bends only a window or two of it.
        facing: The RSSI facing term (:mod:`rf_annotate_core.facing`): a pair whose tag,
            by its RSSI, faces into the track costs up to its log-likelihood; weight 0 turns
            it off.
    """

    candidate_voxel_m: float = 0.02
    max_candidates: int = 100
    segment_s: float = 4.0
    max_gap_s: float = 1.0
    min_reads: int = 4
    outlier_share: float = 0.05
    surface_tolerance_m: float = 0.004
    refine_iterations: int = 8
    max_step_m: float = 0.02
    top_points: int = 24
    free_grid_m: float = 0.15
    free_margin_m: float = 0.35
    free_starts: int = 3
    normal_neighbours: int = 12
    back_floor: float = 1.0
    distractor_llr: float = 60.0
    distractor_reads: float = 150.0
    spread_weight: float = 1.0
    spread_sigma_m: float = 0.005
    min_informative_reads: float = 20.0
    max_loss_per_read: float = 0.08
    loss_slack: float = 10.0
    hidden_face_sigma_m: float = 0.04
    hidden_face_margin_m: float = 0.01
    hidden_face_gap_m: float = 0.015
    up_world: tuple[float, float, float] = (0.0, 0.0, 1.0)
    temperature: float = 4.0
    full_tracks: int = 6
    rank_candidates: int = 8
    stretch_cap: float = 6.0
    reference_slopes: int = 121
    cap_window_s: float = 0.5
    facing: FacingConfig = field(default_factory=FacingConfig)

    def __post_init__(self) -> None:
        if self.candidate_voxel_m <= 0 or self.max_candidates < 1 or self.segment_s <= 0:
            msg = (f'CoherenceConfig needs candidate_voxel_m > 0, max_candidates >= 1 and '
                   f'segment_s > 0, got {self.candidate_voxel_m}, {self.max_candidates}, '
                   f'{self.segment_s}')
            raise ConfigError(msg)
        if not 0.0 < self.outlier_share < 1.0:
            msg = f'CoherenceConfig.outlier_share must be in (0, 1), got {self.outlier_share}'
            raise ConfigError(msg)
        if self.surface_tolerance_m < 0 or self.distractor_llr <= 0 or self.temperature <= 0:
            msg = (f'CoherenceConfig needs surface_tolerance_m >= 0, distractor_llr > 0 and '
                   f'temperature > 0, got {self.surface_tolerance_m}, {self.distractor_llr}, '
                   f'{self.temperature}')
            raise ConfigError(msg)
        if min(self.distractor_reads, self.max_loss_per_read, self.loss_slack,
               self.spread_weight) < 0 or self.spread_sigma_m <= 0:
            msg = (f'CoherenceConfig needs distractor_reads, max_loss_per_read, loss_slack and '
                   f'spread_weight >= 0 and spread_sigma_m > 0, got {self.distractor_reads}, '
                   f'{self.max_loss_per_read}, {self.loss_slack}, {self.spread_weight} and '
                   f'{self.spread_sigma_m}')
            raise ConfigError(msg)
        if min(self.hidden_face_sigma_m, self.hidden_face_margin_m, self.hidden_face_gap_m) < 0:
            msg = (f'CoherenceConfig needs hidden_face_sigma_m, hidden_face_margin_m and '
                   f'hidden_face_gap_m >= 0, got {self.hidden_face_sigma_m}, '
                   f'{self.hidden_face_margin_m} and {self.hidden_face_gap_m}')
            raise ConfigError(msg)
        if self.stretch_cap < 0 or self.reference_slopes < 2 or self.cap_window_s <= 0:
            msg = (f'CoherenceConfig needs stretch_cap >= 0, reference_slopes >= 2 and '
                   f'cap_window_s > 0, got {self.stretch_cap}, {self.reference_slopes} and '
                   f'{self.cap_window_s}')
            raise ConfigError(msg)
        up = np.asarray(self.up_world, dtype=np.float64)
        if up.shape != (3,) or not np.all(np.isfinite(up)) or not np.linalg.norm(up) > 0:
            msg = ('CoherenceConfig.up_world must be 3 finite numbers, not all 0, got '
                   f'{self.up_world!r}')
            raise ConfigError(msg)
        if self.full_tracks < 0 or self.rank_candidates < 1:
            msg = (f'CoherenceConfig needs full_tracks >= 0 and rank_candidates >= 1, got '
                   f'{self.full_tracks} and {self.rank_candidates}')
            raise ConfigError(msg)


@dataclass(frozen=True)
class TagEvidence:
    """One tag's reads prepared for scoring (only reads inside the frames' time span).

    Attributes:
        antenna: (N, 3) antenna centre at each read (m), interpolated from the frames.
        angle: (N,) measured phase mapped onto the circle, 2 pi theta / P (rad).
        turns: (N,) predicted-angle factor 2 pi (4 pi / lambda) / P per metre (rad/m).
        segment: (N,) stretch index of each read, 0..S-1 (non-decreasing).
        n_segments: Number of stretches S.
        time_s: (N,) time of each read from the middle of its window (s).
        max_rate: (W,) top phase rate in each window, k x the antenna's top speed (rad/s).
        window: (N,) capped window of each read, 0..W-1 (non-decreasing, each inside one
            stretch); empty: one window per stretch.
        n_windows: Number of windows W (0: one per stretch).
        facing: The RSSI of all the tag's reads in the frames' span (stretches too short
            for the phase included), in bins, for the facing term (None: no usable RSSI).
    """

    antenna: FloatArray
    angle: FloatArray
    turns: FloatArray
    segment: IntArray
    n_segments: int
    time_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    max_rate: FloatArray = field(default_factory=lambda: np.zeros(0))
    facing: FacingEvidence | None = None
    window: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    n_windows: int = 0
    _references: dict[tuple[float, float, int], FloatArray] = field(
        default_factory=dict, compare=False, repr=False)
    memo: dict[tuple[Any, ...], Any] = field(default_factory=dict, compare=False, repr=False)
    """Likelihoods and refinements already computed for this tag (see :func:`fit_tag`)."""

    @property
    def n_reads(self) -> int:
        """Reads in counted stretches."""
        return int(self.segment.size)

    @property
    def windows(self) -> tuple[IntArray, int]:
        """Window index of each read and the number of windows (stretches without windows)."""
        if self.n_windows > 0:
            return self.window, self.n_windows
        return self.segment, self.n_segments

    @cached_property
    def segment_runs(self) -> tuple[IntArray, IntArray]:
        """First read and read count of each stretch (computed once)."""
        return _run_bounds(self.segment)

    @cached_property
    def window_runs(self) -> tuple[IntArray, IntArray]:
        """First read and read count of each window (computed once)."""
        return _run_bounds(self.windows[0])

    def stretch_reference(self, kappa: float, eps: float, slopes: int) -> FloatArray:
        """(W,) LL of each window under its best linear phase trend (memoised per model)."""
        key = (float(kappa), float(eps), int(slopes))
        if key not in self._references:
            self._references[key] = _linear_reference(self, kappa, eps, slopes)
        return self._references[key]


@dataclass(frozen=True)
class TagFit:
    """One tag's fit against the tracks.

    Attributes:
        position: (3,) free maximum-likelihood tag position (m).
        log_likelihood: LL at ``position``.
        kappa: Von Mises concentration of the read model (1/rad^2).
        information: (3, 3) Fisher information of the position (1/m^2, in LL units).
        track_log_likelihood: (K,) best LL within the tolerance of each track's cloud.
        track_position: (K, 3) where each track's best LL is reached (m).
        n_reads: Reads in counted stretches.
    """

    position: FloatArray
    log_likelihood: float
    kappa: float
    information: FloatArray
    track_log_likelihood: FloatArray
    track_position: FloatArray
    n_reads: int

    @property
    def llr(self) -> FloatArray:
        """(K,) log-likelihood ratio of each track against the free position (<= 0)."""
        return np.minimum(self.track_log_likelihood - self.log_likelihood, 0.0)


@dataclass(frozen=True)
class CoherenceScores:
    """Scores of all K x M pairs.

    Attributes:
        llr: (K, M) log-likelihood ratio of track k against tag j's free position (<= 0),
            the facing term included.
        coherence: (K, M) robust mean cos of the residual at the track's best position.
        n_reads: (M,) reads in counted stretches per tag.
        fits: The M tag fits (None for a tag without usable reads).
        facing: (K, M) the facing term of each pair (<= 0), part of ``llr``.
    """

    llr: FloatArray
    coherence: FloatArray
    n_reads: FloatArray
    fits: tuple[TagFit | None, ...] = field(default_factory=tuple)
    facing: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))


# --- evidence --------------------------------------------------------------------------------

def candidate_points(points: NDArray[np.floating], centroid: NDArray[np.floating],
                     config: CoherenceConfig) -> FloatArray:
    """Coarse candidate tag positions: the centroid and a voxel-downsampled cloud (m)."""
    cloud = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cands = voxel_downsample(cloud, config.candidate_voxel_m) if len(cloud) else cloud
    if len(cands) > config.max_candidates - 1:
        rng = np.random.default_rng(0)
        cands = cands[np.sort(rng.choice(len(cands), config.max_candidates - 1, replace=False))]
    return np.vstack([np.asarray(centroid, dtype=np.float64).reshape(1, 3), cands])


@dataclass(frozen=True)
class TrackSurface:
    """A track's cloud with outward unit normals, for orientation-aware hypotheses.

    The normals are fitted where they are asked for (:meth:`normals_at`), each cloud point's
    once: a tag needs them only near its place on the tracks it fits fully.

    Attributes:
        points: (n, 3) cloud (m).
        tree: Nearest-neighbour index of ``points`` (None for an empty cloud).
        centroid: (3,) the point the normals face away from (m).
        neighbours: Cloud points of each local plane fit.
    """

    points: FloatArray
    tree: cKDTree | None
    centroid: FloatArray = field(default_factory=lambda: np.zeros(3))
    neighbours: int = 12
    _normals: FloatArray = field(default_factory=lambda: np.zeros((0, 3)), repr=False,
                                 compare=False)
    _known: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool), repr=False,
                                      compare=False)

    def __post_init__(self) -> None:
        if len(self._known) != len(self.points):
            object.__setattr__(self, '_normals', np.zeros((len(self.points), 3)))
            object.__setattr__(self, '_known', np.zeros(len(self.points), dtype=bool))

    def normals_at(self, points: FloatArray) -> FloatArray | None:
        """(P, 3) normal of the nearest cloud point of each of ``points`` (None: no cloud)."""
        if self.tree is None:
            return None
        _, idx = self.tree.query(np.asarray(points, np.float64).reshape(-1, 3))
        idx = np.asarray(idx, dtype=np.int64)
        need = np.unique(idx[~self._known[idx]])
        if need.size:
            self._normals[need] = _outward_normals(self.points, self.tree, need,
                                                   self.centroid, self.neighbours)
            self._known[need] = True
        return np.asarray(self._normals[idx], dtype=np.float64)


def _outward_normals(cloud: FloatArray, tree: cKDTree, which: IntArray, centroid: FloatArray,
                     neighbours: int) -> FloatArray:
    """(len(which), 3) unit normals of the local plane fits at cloud points ``which``,
    oriented away from ``centroid``."""
    _, idx = tree.query(cloud[which], k=min(neighbours, len(cloud)))
    nb = cloud[np.asarray(idx, dtype=np.int64).reshape(len(which), -1)]
    centred = nb - nb.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum('nki,nkj->nij', centred, centred))
    normals = vecs[:, :, 0]
    outward = np.einsum('ni,ni->n', normals, cloud[which] - centroid.reshape(1, 3))
    return np.asarray(np.where(outward[:, None] < 0, -normals, normals), dtype=np.float64)


def track_surface(points: NDArray[np.floating], centroid: NDArray[np.floating],
                  config: CoherenceConfig) -> TrackSurface:
    """A cloud's surface whose normals (local plane fits, oriented outwards from
    ``centroid``) are fitted where asked for."""
    cloud = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(centroid, dtype=np.float64).reshape(3)
    if len(cloud) < 3:
        return TrackSurface(cloud, None, c, config.normal_neighbours)
    return TrackSurface(cloud, cKDTree(cloud), c, config.normal_neighbours)


def orientation_log_likelihood(ev: TagEvidence, points: FloatArray, normals: FloatArray,
                               config: CoherenceConfig) -> FloatArray:
    """(P,) log-likelihood term of the reads' timing for tags at points with given normals.

    A tag replies far less often when the antenna is behind its face; each read taken at a
    facing cosine c < 0 costs log(max(gain(c) / gain(0), back_floor)) (0 for c >= 0).
    """
    if config.back_floor >= 1.0 or ev.n_reads == 0 or len(points) == 0:
        return np.zeros(len(points))
    to_ant = ev.antenna[:, None, :] - points[None, :, :]
    c = np.einsum('npi,pi->np', to_ant, normals) / np.maximum(np.linalg.norm(to_ant, axis=2),
                                                             1e-9)
    rel = ((1.0 + np.minimum(c, 0.0)) ** 2)
    return np.asarray(np.log(np.maximum(rel, config.back_floor)).sum(axis=0), dtype=np.float64)


def _segments(stamps_ns: IntArray, freq: IntArray, config: CoherenceConfig) -> IntArray:
    """Stretch index per read: same channel, no gap > max_gap_s, at most segment_s long."""
    stamps, channel = stamps_ns.tolist(), freq.tolist()  # plain ints: a fast loop
    seg = [0] * len(stamps)
    current, start = 0, 0
    for i in range(1, len(stamps)):
        dt = (stamps[i] - stamps[i - 1]) * 1e-9
        if (channel[i] != channel[i - 1] or dt > config.max_gap_s
                or (stamps[i] - stamps[start]) * 1e-9 > config.segment_s):
            current += 1
            start = i
        seg[i] = current
    return np.array(seg, dtype=np.int64)


def _at_reads(inputs: MatchInputs, per_frame: NDArray[np.floating], stamps_ns: IntArray, *,
              cubic: bool) -> FloatArray:
    """(N, 3) of (T, 3) per-frame vectors at read stamps: a cubic spline through the frames
    (``cubic``, with 4 or more strictly increasing stamps), else linear between them."""
    frames = np.asarray(inputs.frame_stamps_ns, dtype=np.int64)
    ts = (frames - frames[0]).astype(np.float64) * 1e-9
    t = (stamps_ns - frames[0]).astype(np.float64) * 1e-9
    values = np.asarray(per_frame, dtype=np.float64)
    if cubic and ts.size >= 4 and bool(np.all(np.diff(ts) > 0)):
        return np.asarray(CubicSpline(ts, values, axis=0)(t), dtype=np.float64)
    return np.stack([np.interp(t, ts, values[:, a]) for a in range(3)], axis=1)


def _antenna_at(inputs: MatchInputs, stamps_ns: IntArray) -> FloatArray:
    """(N, 3) antenna centre at read stamps: cubic spline through the frames (m)."""
    return _at_reads(inputs, inputs.antenna_positions, stamps_ns, cubic=True)


def _boresight_at(inputs: MatchInputs, stamps_ns: IntArray) -> FloatArray | None:
    """(N, 3) unit antenna boresight at read stamps, linear between frames (None: unknown)."""
    if inputs.antenna_axes is None:
        return None
    out = _at_reads(inputs, inputs.antenna_axes, stamps_ns, cubic=False)
    return np.asarray(out / np.maximum(np.linalg.norm(out, axis=1), 1e-12)[:, None],
                      dtype=np.float64)


def prepare_tag(inputs: MatchInputs, tag_index: int, config: CoherenceConfig) -> TagEvidence:
    """Select one tag's reads, place the antenna at each, and cut them into stretches."""
    reads = inputs.reads
    stamps = np.asarray(inputs.frame_stamps_ns, dtype=np.int64)
    if len(reads) == 0 or stamps.size < 2:
        return TagEvidence(np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                           np.zeros(0, np.int64), 0)
    mask = ((reads.epc == inputs.epcs[tag_index])
            & (reads.stamp_ns >= stamps[0]) & (reads.stamp_ns <= stamps[-1]))
    sel = reads.select(mask)
    period = sel.phase_period
    angle = 2.0 * np.pi * np.mod(sel.phase, period) / period
    turns = 2.0 * np.pi * (4.0 * np.pi / wavelength(sel.frequency_khz)) / period
    seg = _segments(sel.stamp_ns, sel.frequency_khz, config)
    counts = np.bincount(seg) if seg.size else np.zeros(0, np.int64)
    kept = np.flatnonzero(counts >= config.min_reads)
    index = np.full(counts.size, -1, dtype=np.int64)
    index[kept] = np.arange(kept.size)
    keep = index[seg] >= 0 if seg.size else np.zeros(0, bool)
    ant_all = _antenna_at(inputs, sel.stamp_ns)
    t_all = (sel.stamp_ns - stamps[0]).astype(np.float64) * 1e-9
    ant, t = ant_all[keep], t_all[keep]
    segment, n_seg = index[seg[keep]], int(kept.size)
    window, n_win = _windows(segment, n_seg, t, config.cap_window_s)
    n_per = np.maximum(np.bincount(window, minlength=n_win), 1)
    middle = np.bincount(window, t, n_win) / n_per
    k_top = np.zeros(n_win)
    np.maximum.at(k_top, window, turns[keep])
    facing = (facing_evidence(ant_all, sel.rssi, seg, t_all, config.facing,
                              _boresight_at(inputs, sel.stamp_ns))
              if config.facing.weight > 0 else None)
    return TagEvidence(ant, np.asarray(angle[keep], np.float64),
                       np.asarray(turns[keep], np.float64), segment, n_seg,
                       t - middle[window], k_top * _top_speed(inputs), facing, window, n_win)


def _windows(segment: IntArray, n_seg: int, time_s: FloatArray,
             width_s: float) -> tuple[IntArray, int]:
    """Cut each stretch into equal windows no longer than ``width_s``.

    Args:
        segment: (N,) stretch of each read (non-decreasing).
        n_seg: Number of stretches.
        time_s: (N,) time of each read (s, increasing within a stretch).
        width_s: Longest window (s).

    Returns:
        (N,) window of each read (non-decreasing, empty windows left out) and their number.
    """
    if segment.size == 0:
        return np.zeros(0, np.int64), 0
    first = np.full(n_seg, np.inf)
    last = np.full(n_seg, -np.inf)
    np.minimum.at(first, segment, time_s)
    np.maximum.at(last, segment, time_s)
    span = np.maximum(last - first, 0.0)
    parts = np.maximum(1, np.ceil(span / width_s - 1e-9)).astype(np.int64)
    frac = (time_s - first[segment]) / np.maximum(span, 1e-12)[segment]
    local = np.minimum((frac * parts[segment]).astype(np.int64), parts[segment] - 1)
    base = np.r_[0, np.cumsum(parts)[:-1]]
    _, window = np.unique(base[segment] + local, return_inverse=True)
    window = np.asarray(window, dtype=np.int64).reshape(-1)
    return window, int(window.max()) + 1


def _top_speed(inputs: MatchInputs) -> float:
    """Fastest the antenna moved between two frames, plus a tenth (m/s)."""
    ant = np.asarray(inputs.antenna_positions, dtype=np.float64).reshape(-1, 3)
    dt = np.diff(np.asarray(inputs.frame_stamps_ns, dtype=np.int64)).astype(np.float64) * 1e-9
    if dt.size == 0 or not bool(np.all(dt > 0)):
        return 0.0
    return 1.1 * float((np.linalg.norm(np.diff(ant, axis=0), axis=1) / dt).max())


# --- read model ------------------------------------------------------------------------------

def _run_starts(groups: IntArray) -> IntArray:
    """First read of each run of equal values of a non-decreasing index."""
    return np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])


def _run_bounds(groups: IntArray) -> tuple[IntArray, IntArray]:
    """First read and length of each run of equal values of a non-decreasing index."""
    starts = _run_starts(groups)
    return starts, np.diff(np.r_[starts, len(groups)])


def _stretch_mean(values: NDArray[np.complex128], starts: IntArray,
                  weights: FloatArray) -> NDArray[np.complex128]:
    """Unit mean direction per stretch of (N, P) phasors weighted by (N, P) weights.

    Stretches are contiguous runs of reads beginning at ``starts``.
    """
    sums = np.add.reduceat(values * weights, starts, axis=0)
    mag = np.abs(sums)
    return np.divide(sums, mag, out=np.ones_like(sums), where=mag > 1e-12)


def _read_terms(cos_r: FloatArray, kappa: float, eps: float) -> tuple[FloatArray, FloatArray]:
    """Per read log-likelihood of the vM + uniform mixture, and the inlier posterior."""
    vm = (1.0 - eps) * np.exp(kappa * (cos_r - 1.0)) / (2.0 * np.pi * i0e(kappa))
    total = vm + eps / (2.0 * np.pi)
    return np.log(total), vm / total


def _residuals(ev: TagEvidence, points: FloatArray, kappa: float, eps: float,
               ) -> tuple[NDArray[np.complex128], FloatArray]:
    """Offset-free residual phasors (N, P) and inlier posteriors (N, P) at points (P, 3)."""
    dist = np.linalg.norm(ev.antenna[:, None, :] - points[None, :, :], axis=2)
    z = np.exp(1j * (ev.angle[:, None] - ev.turns[:, None] * dist))
    w = np.ones(z.shape)
    for _ in range(_ROBUST_PASSES):
        mu = _stretch_mean(z, ev.segment_runs[0], w)
        res = z * np.conj(mu[ev.segment])
        _, w = _read_terms(np.real(res), kappa, eps)
    return res, w


def log_likelihood(ev: TagEvidence, points: FloatArray, kappa: float,
                   config: CoherenceConfig) -> FloatArray:
    """(P,) LL of the tag's reads for a tag at each of ``points`` (P, 3), offsets profiled and
    each stretch capped softly at ``stretch_cap`` below its linear reference."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if ev.n_reads == 0 or len(pts) == 0:
        return np.zeros(len(pts))
    level = cap_level(ev, kappa, config)
    out = np.empty(len(pts))
    chunk = max(1, _BLOCK_READ_POINTS // max(ev.n_reads, 1))
    for a in range(0, len(pts), chunk):
        out[a:a + chunk] = _log_likelihood_block(ev, pts[a:a + chunk], kappa,
                                                 config.outlier_share, level)
    return out


def cap_level(ev: TagEvidence, kappa: float, config: CoherenceConfig) -> FloatArray | None:
    """(W,) LL below which a window counts as corrupted (None: the cap is off)."""
    if config.stretch_cap <= 0 or ev.n_segments == 0:
        return None
    ref = ev.stretch_reference(kappa, config.outlier_share, config.reference_slopes)
    return ref - config.stretch_cap


def _log_likelihood_block(ev: TagEvidence, points: FloatArray, kappa: float, eps: float,
                          level: FloatArray | None) -> FloatArray:
    """(P,) LL at points (P, 3): :func:`_residuals` in real arithmetic (the hot path).

    Every point's LL is computed on its own, element by element (no matrix product, no
    reduction across points), so that it does not depend on the other points of the block:
    a point's LL is the same to the last bit whether it is evaluated alone or among
    thousands, which lets :func:`fit_tag` batch and reuse evaluations freely. Each window's LL
    is capped softly at ``level``.
    """
    phase = ev.angle[:, None] - ev.turns[:, None] * _distances(ev.antenna, points)
    per_window = _window_log_likelihood(ev, phase, kappa, eps)
    if level is not None:
        per_window = np.logaddexp(per_window, level[:, None])
    # summed per point along a contiguous row: the same order for any number of points
    return np.asarray(np.ascontiguousarray(per_window.T).sum(axis=1), dtype=np.float64)


def _distances(antenna: FloatArray, points: FloatArray) -> FloatArray:
    """(N, P) distances between antenna positions (N, 3) and points (P, 3), element by
    element (the same bits for a point whatever else is in ``points``)."""
    d = antenna[:, 0, None] - points[None, :, 0]
    d2 = d * d
    for axis in (1, 2):
        np.subtract(antenna[:, axis, None], points[None, :, axis], out=d)
        d *= d
        d2 += d
    return np.sqrt(d2, out=d2)


def _window_log_likelihood(ev: TagEvidence, phase: FloatArray, kappa: float, eps: float,
                           *, own_offsets: bool = False) -> FloatArray:
    """(W, P) LL per window of residual angles ``phase`` (N, P), offsets profiled.

    The offset is one per stretch, or one per window with ``own_offsets``. Only the real part
    of the residual enters the likelihood, so the phasors are kept as cosine and sine arrays.
    """
    # single precision from here: phases of ~100 rad keep ~1e-5 rad, far below the read noise
    phase32 = phase.astype(np.float32)
    c, s = np.cos(phase32), np.sin(phase32)
    starts, counts = ev.window_runs if own_offsets else ev.segment_runs
    cos_r, buf = c, phase32  # the phases are not needed again: their array is a buffer
    for k in range(_ROBUST_PASSES):
        if k == 0:
            sc, ss = np.add.reduceat(c, starts, axis=0), np.add.reduceat(s, starts, axis=0)
        else:  # weighted by the inlier posteriors of the pass before (in cos_r's array)
            sc = np.add.reduceat(np.multiply(c, cos_r, out=buf), starts, axis=0)
            ss = np.add.reduceat(np.multiply(s, cos_r, out=buf), starts, axis=0)
        mag = np.hypot(sc, ss)
        ok = mag > 1e-6
        safe = np.where(ok, mag, np.float32(1.0))
        cos_r = np.repeat(np.where(ok, sc / safe, np.float32(1.0)), counts, axis=0)
        ms = np.repeat(np.where(ok, ss / safe, np.float32(0.0)), counts, axis=0)
        cos_r *= c  # c * mc + s * ms, each product and the sum rounded as written out
        ms *= s
        cos_r += ms
        if k + 1 < _ROBUST_PASSES:
            _inlier_share_inplace(cos_r, kappa, eps, ms)
    terms = _read_log_terms_inplace(cos_r, kappa, eps)
    return np.add.reduceat(terms.astype(np.float64), ev.window_runs[0], axis=0)


def _linear_reference(ev: TagEvidence, kappa: float, eps: float, slopes: int) -> FloatArray:
    """(W,) best LL of each window under a linear phase trend within its rate bound, with an
    offset of its own."""
    window, n_win = ev.windows
    if n_win == 0:
        return np.zeros(0)
    frac = np.linspace(-1.0, 1.0, slopes)
    best = np.full(n_win, -np.inf)
    chunk = max(1, _BLOCK_READ_POINTS // max(ev.n_reads, 1))
    ramp = (ev.max_rate[window] * ev.time_s)[:, None]
    for a in range(0, slopes, chunk):
        phase = ev.angle[:, None] - ramp * frac[None, a:a + chunk]
        ll = _window_log_likelihood(ev, phase, kappa, eps, own_offsets=True)
        best = np.maximum(best, ll.max(axis=1))
    return best


def _vm_terms_inplace(x: NDArray[np.float32], kappa: float, eps: float) -> np.float32:
    """The von Mises term of each read (single precision) over ``x`` (cos r); returns the
    uniform term."""
    x -= np.float32(1.0)
    x *= np.float32(kappa)
    np.exp(x, out=x)
    x *= np.float32((1.0 - eps) / (2.0 * np.pi * i0e(kappa)))
    return np.float32(eps / (2.0 * np.pi))


def _inlier_share_inplace(x: NDArray[np.float32], kappa: float, eps: float,
                          buf: NDArray[np.float32]) -> None:
    """Inlier posterior of each read (single precision), as :func:`_read_terms`, over ``x``
    (cos r); ``buf``: scratch of its shape."""
    uniform = _vm_terms_inplace(x, kappa, eps)
    np.add(x, uniform, out=buf)
    np.divide(x, buf, out=x)


def _read_log_terms_inplace(x: NDArray[np.float32], kappa: float, eps: float,
                            ) -> NDArray[np.float32]:
    """Per read log-likelihood (single precision), as :func:`_read_terms`, over ``x`` (cos r);
    returns it."""
    x += _vm_terms_inplace(x, kappa, eps)
    return np.log(x, out=x)


def coherence_at(ev: TagEvidence, point: FloatArray, kappa: float,
                 config: CoherenceConfig) -> float:
    """Robust mean cos of the offset-free residual at one position (1 = perfectly coherent)."""
    return float(coherences_at(ev, np.asarray(point, np.float64).reshape(1, 3), kappa,
                               config)[0])


def coherences_at(ev: TagEvidence, points: FloatArray, kappa: float,
                  config: CoherenceConfig) -> FloatArray:
    """:func:`coherence_at` at each of ``points`` (P, 3) at once (each as on its own)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if ev.n_reads == 0:
        return np.zeros(len(pts))
    res, w = _residuals(ev, pts, kappa, config.outlier_share)
    out = np.empty(len(pts))
    for n in range(len(pts)):  # each sum over one contiguous column, as for a lone point
        wn = np.ascontiguousarray(w[:, n])
        out[n] = (wn * np.ascontiguousarray(np.real(res[:, n]))).sum() / max(wn.sum(), 1e-12)
    return out


def estimate_kappa(ev: TagEvidence, point: FloatArray, config: CoherenceConfig) -> float:
    """Von Mises concentration from the robust spread of the residuals at ``point``."""
    if ev.n_reads < 3:
        return _KAPPA_RANGE[0]
    res, _ = _residuals(ev, np.asarray(point, np.float64).reshape(1, 3), _KAPPA_START,
                        config.outlier_share)
    r = np.abs(np.angle(res[:, 0]))
    sigma = 1.4826 * float(np.median(r))
    return float(np.clip(1.0 / max(sigma, 1e-6) ** 2, *_KAPPA_RANGE))


def refine_position(ev: TagEvidence, start: FloatArray, kappa: float,
                    config: CoherenceConfig) -> tuple[FloatArray, FloatArray]:
    """Gauss-Newton ascent of LL from ``start`` (3,) with offsets profiled per stretch.

    Returns:
        The position (3,) (m) and its Fisher information (3, 3) (1/m^2).
    """
    p, info = refine_positions(ev, np.asarray(start, np.float64).reshape(1, 3), kappa, config)
    return p[0], info[0]


def refine_positions(ev: TagEvidence, starts: FloatArray, kappa: float,
                     config: CoherenceConfig) -> tuple[FloatArray, FloatArray]:
    """:func:`refine_position` from each of ``starts`` (S, 3) at once.

    The starts are refined side by side, each as it would be on its own (the same arithmetic
    per start: the residuals and their sums per stretch and window are computed column by
    column, the 3x3 systems one start at a time), so that a tag's fitted tracks and free
    starts cost one pass over its reads per iteration instead of one each.

    Returns:
        (S, 3) positions (m) and (S, 3, 3) Fisher informations (1/m^2).
    """
    p = np.array(starts, dtype=np.float64).reshape(-1, 3)
    info = np.zeros((len(p), 3, 3))
    active = np.arange(len(p))
    for it in range(config.refine_iterations + 1):
        if not active.size:
            break
        q = p[active]
        diff = q[None, :, :] - ev.antenna[:, None, :]                       # (N, S, 3)
        dist = np.linalg.norm(diff, axis=2)
        g = ev.turns[:, None, None] * diff / np.maximum(dist, 1e-6)[:, :, None]
        res, w = _residuals(ev, q, kappa, config.outlier_share)
        r, w = np.angle(res), w * _window_inlier(ev, res, kappa, config)
        wsum = np.maximum(_bin_sums(ev.segment, w, ev.n_segments), 1e-12)   # (n_seg, S)
        gbar = _bin_sums(ev.segment, w[:, :, None] * g, ev.n_segments) / wsum[:, :, None]
        gc = g - gbar[ev.segment]
        keep = []
        for col, i in enumerate(active.tolist()):
            gi, wi = np.ascontiguousarray(gc[:, col]), np.ascontiguousarray(w[:, col])
            info[i] = kappa * (gi * wi[:, None]).T @ gi
            if it == config.refine_iterations:
                continue
            grad = kappa * (wi * np.sin(r[:, col])) @ gi
            step = np.linalg.solve(info[i] + 1e-6 * np.trace(info[i]) * np.eye(3)
                                   + 1e-9 * np.eye(3), grad)
            size = float(np.linalg.norm(step))
            if size > config.max_step_m:
                step *= config.max_step_m / size
            p[i] = p[i] + step
            if size >= 1e-5:
                keep.append(i)
        active = np.asarray(keep, dtype=np.int64)
    return p, info


def _bin_sums(index: IntArray, values: FloatArray, n: int) -> FloatArray:
    """(n, ...) sums of ``values`` (N, ...) over the reads of each index value, column by
    column as ``np.bincount(index, column, n)`` sums them (in read order, from zero)."""
    if values.ndim == 1:
        return np.asarray(np.bincount(index, values, n), dtype=np.float64)
    cols = int(np.prod(values.shape[1:]))
    flat = (index[:, None] * cols + np.arange(cols)[None, :]).ravel()
    sums = np.bincount(flat, values.reshape(-1), n * cols)
    return np.asarray(sums, dtype=np.float64).reshape(n, *values.shape[1:])


def _window_inlier(ev: TagEvidence, res: NDArray[np.complex128], kappa: float,
                    config: CoherenceConfig) -> FloatArray:
    """Posterior that each read's window is not corrupted, given residuals (N,) or (N, S)."""
    level = cap_level(ev, kappa, config)
    if level is None:
        return np.ones(res.shape)
    terms, _ = _read_terms(np.real(res), kappa, config.outlier_share)
    window, n_win = ev.windows
    own = _bin_sums(window, terms, n_win)
    if level.ndim < own.ndim:
        level = level.reshape(-1, *([1] * (own.ndim - 1)))
    post = 0.5 * (1.0 + np.tanh(0.5 * (own - level)))
    return np.asarray(post[window], dtype=np.float64)


def _near_points(cloud: FloatArray, centre: FloatArray, info: FloatArray,
                 config: CoherenceConfig) -> FloatArray:
    """Cloud points moved up to the tolerance towards ``centre``, least quadratic drop first."""
    delta = centre[None, :] - cloud
    gap = np.linalg.norm(delta, axis=1)
    move = np.minimum(gap, config.surface_tolerance_m) / np.maximum(gap, 1e-12)
    moved = cloud + delta * move[:, None]
    off = moved - centre[None, :]
    drop = np.einsum('ni,ij,nj->n', off, info, off)
    order = np.argsort(drop)[: config.top_points]
    return moved[order]


def _spread(cands: FloatArray, n: int) -> FloatArray:
    """``n`` candidates spread over the list (the first, the centroid, included)."""
    if len(cands) <= n:
        return cands
    return cands[np.unique(np.linspace(0, len(cands) - 1, n).round().astype(np.int64))]


def _tracks_to_fit(ev: TagEvidence, candidates: list[FloatArray],
                   config: CoherenceConfig) -> list[int]:
    """Indices of the tracks a tag is fitted to fully (all of them up to ``full_tracks``)."""
    k = len(candidates)
    if config.full_tracks == 0 or k <= config.full_tracks:
        return list(range(k))
    few = [_spread(c, config.rank_candidates) for c in candidates]
    best = np.array([ll.max() for ll in set_log_likelihoods(ev, few, _KAPPA_START, config)])
    return sorted(np.argsort(-best, kind='stable')[: config.full_tracks].tolist())


def search_grid(clouds: list[FloatArray], centroids: FloatArray,
                config: CoherenceConfig) -> FloatArray:
    """(G, 3) starting points of the free search: a grid over the tracks' box plus a margin."""
    pts = np.vstack([np.asarray(centroids, np.float64).reshape(-1, 3), *clouds])
    if len(pts) == 0:
        return np.zeros((0, 3))
    lo = pts.min(axis=0) - config.free_margin_m
    hi = pts.max(axis=0) + config.free_margin_m
    axes = [np.arange(a, b + 1e-9, config.free_grid_m) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, 3)


def fit_tag(ev: TagEvidence, surfaces: list[TrackSurface], candidates: list[FloatArray],
            config: CoherenceConfig, grid: FloatArray | None = None) -> TagFit | None:
    """Free position, concentration and each track's best LL for one tag (None: no reads).

    Every likelihood and refinement is kept on ``ev`` (see :func:`set_log_likelihoods`), so
    fitting the same tag again to tracks of which only some changed (the solve after pieces
    are joined) computes only what involves the changed ones, with the same result.

    Args:
        ev: The tag's reads.
        surfaces: K track clouds with normals, see :func:`track_surface`.
        candidates: K coarse candidate sets (c_k, 3) (m), see :func:`candidate_points`.
        config: Parameters.
        grid: (G, 3) starting points of the free search (m), see :func:`search_grid`.
    """
    k = len(surfaces)
    if ev.n_reads == 0 or k == 0:
        return None
    fitted = _tracks_to_fit(ev, candidates, config)
    ll0 = dict(zip(fitted, set_log_likelihoods(ev, [candidates[i] for i in fitted],
                                               _KAPPA_START, config)))
    top_i = max(fitted, key=lambda i: float(ll0[i].max()))  # the first of equals, as argmax
    kappa = estimate_kappa(ev, candidates[top_i][int(np.argmax(ll0[top_i]))], config)
    starts = [candidates[i][int(np.argmax(ll0[i]))] for i in fitted]
    if grid is not None and len(grid):
        ll_grid = set_log_likelihoods(ev, [grid], kappa, config)[0]
        starts += [grid[g] for g in np.argsort(-ll_grid)[: config.free_starts]]
    ends, infos = _refined(ev, np.array(starts), kappa, config)
    ll_ends = set_log_likelihoods(ev, [end[None, :] for end in ends], kappa, config)
    free = [(float(ll[0]), end, info) for ll, end, info in zip(ll_ends, ends, infos)]
    optima = dict(zip(fitted, free))
    best_ll, best_p, best_info = max(free, key=lambda o: o[0])
    track_ll = np.full(k, -np.inf)
    track_pos = np.zeros((k, 3))
    # ranked out: its few ranking candidates at the tag's kappa
    others = [i for i in range(k) if i not in optima]
    few = [_spread(candidates[i], config.rank_candidates) for i in others]
    for i, pts, ll in zip(others, few, set_log_likelihoods(ev, few, kappa, config)):
        b = int(np.argmax(ll))
        track_ll[i], track_pos[i] = ll[b], pts[b]
    near = [_near_set(ev, surfaces[i], candidates[i], ll0[i], (optima[i], (best_p, best_info)),
                      config) for i in fitted]
    for i, pts, ll in zip(fitted, near, set_log_likelihoods(ev, near, kappa, config)):
        normals = surfaces[i].normals_at(pts)
        if normals is not None:
            ll = ll + orientation_log_likelihood(ev, pts, normals, config)
        b = int(np.argmax(ll))
        track_ll[i], track_pos[i] = ll[b], pts[b]
    top = int(np.argmax(track_ll))
    if track_ll[top] > best_ll:
        best_ll, best_p = float(track_ll[top]), track_pos[top]
    return TagFit(best_p, best_ll, kappa, best_info, track_ll, track_pos, ev.n_reads)


def _near_set(ev: TagEvidence, surface: TrackSurface, cands: FloatArray, ll0: FloatArray,
              optima: tuple[tuple[Any, ...], ...], config: CoherenceConfig) -> FloatArray:
    """Where a fitted track's best LL is sought: its best coarse candidates (the centroid
    left out when it has a cloud) and the cloud points nearest each of ``optima``
    ((..., position, information) each)."""
    mine = np.arange(1, len(cands)) if surface.tree is not None else np.arange(len(cands))
    points = [cands[mine[np.argsort(-ll0[mine])[:_COARSE_KEPT]]]]
    if surface.tree is not None:
        points += [_near_points(surface.points, o[-2], o[-1], config) for o in optima]
    return np.vstack(points)


def set_log_likelihoods(ev: TagEvidence, sets: Sequence[FloatArray], kappa: float,
                        config: CoherenceConfig) -> list[FloatArray]:
    """:func:`log_likelihood` of each point set (P_s, 3), each computed once per tag, set and
    read model and kept on ``ev``; the sets not yet known are evaluated in one call.

    A point's LL does not depend on the other points it is evaluated with
    (:func:`_log_likelihood_block`), so a kept value is the value a new call would give.
    """
    model = (float(kappa), config.outlier_share, config.stretch_cap, config.reference_slopes)
    keys = [('ll', *model, len(pts), pts.tobytes()) for pts in sets]
    memo = ev.memo
    missing = [n for n, key in enumerate(keys) if key not in memo]
    if missing:
        ll = log_likelihood(ev, np.vstack([sets[n] for n in missing]), kappa, config)
        ends = np.cumsum([len(sets[n]) for n in missing]).tolist()
        for n, lo, hi in zip(missing, [0, *ends[:-1]], ends):
            memo[keys[n]] = ll[lo:hi]
    return [memo[key] for key in keys]


def _refined(ev: TagEvidence, starts: FloatArray, kappa: float, config: CoherenceConfig,
             ) -> tuple[FloatArray, FloatArray]:
    """:func:`refine_positions` with each start refined once per tag and model (kept on
    ``ev``; the starts are refined independently, so a kept result is what a new call
    would give)."""
    model = (float(kappa), config.outlier_share, config.stretch_cap, config.reference_slopes,
             config.refine_iterations, config.max_step_m)
    keys = [('refine', *model, start.tobytes()) for start in starts]
    memo = ev.memo
    missing = [n for n, key in enumerate(keys) if key not in memo]
    if missing:
        ends, infos = refine_positions(ev, starts[missing], kappa, config)
        for n, end, info in zip(missing, ends, infos):
            memo[keys[n]] = (end, info)
    kept = [memo[key] for key in keys]
    return (np.array([e for e, _ in kept]).reshape(-1, 3),
            np.array([i for _, i in kept]).reshape(-1, 3, 3))


# --- assignment ------------------------------------------------------------------------------

def assign_with_none(llr: FloatArray, allowed: NDArray[np.bool_],
                     none_score: float | NDArray[np.floating],
                     ) -> tuple[list[tuple[int, int]], float]:
    """Best one-to-one assignment of tags to tracks or to "no track", and its total score.

    Args:
        llr: (K, M) pair scores (higher is better).
        allowed: (K, M) pairs that may be assigned.
        none_score: Score of leaving a tag unmatched: one for all tags, or (M,) one per tag.

    Returns:
        The (track, tag) pairs chosen and the total score (pairs plus unmatched tags).
    """
    k, m = llr.shape
    if m == 0:
        return [], 0.0
    none = np.broadcast_to(np.asarray(none_score, dtype=np.float64), (m,))
    forbidden = float(none.min()) - 1e6
    big = np.full((k + m, m), forbidden)
    big[:k] = np.where(allowed, llr, forbidden)
    big[k + np.arange(m), np.arange(m)] = none
    rows, cols = linear_sum_assignment(big, maximize=True)
    pairs = [(int(r), int(c)) for r, c in zip(rows, cols) if r < k and allowed[r, c]]
    unmatched = np.ones(m, dtype=bool)
    unmatched[[c for _, c in pairs]] = False
    total = sum(float(llr[r, c]) for r, c in pairs) + float(none[unmatched].sum())
    return pairs, total


def none_scores(n_reads: NDArray[np.floating], config: CoherenceConfig,
                spread: NDArray[np.floating] | None = None) -> FloatArray:
    """(M,) score of leaving each tag on no track (<= 0): ``-distractor_llr``, less by
    ``spread_weight`` times a loose tag's excess ``spread`` (the tag's :func:`free_spread`;
    None: not counted), and that in proportion for a tag with fewer than
    ``distractor_reads`` reads."""
    n = np.asarray(n_reads, dtype=np.float64)
    full = np.full(n.shape, config.distractor_llr)
    if spread is not None and config.spread_weight > 0:
        excess = np.asarray(spread, np.float64) - 3.0 * math.log(config.spread_sigma_m)
        full -= config.spread_weight * np.where(np.isfinite(excess), np.maximum(excess, 0.0),
                                                0.0)
    share = (np.minimum(1.0, n / config.distractor_reads) if config.distractor_reads > 0
             else np.ones(n.shape))
    return -share * np.maximum(full, 0.0)


def free_spread(fits: Sequence[TagFit | None], temperature: float) -> FloatArray:
    """(M,) log of the product of the three standard deviations (m) of each tag's free
    position, from its Fisher information and ``temperature`` (NaN: no fit, or a direction
    the reads do not constrain at all)."""
    out = np.full(len(fits), np.nan)
    for j, fit in enumerate(fits):
        var = None if fit is None else position_variances(fit, temperature)
        if var is not None:
            out[j] = 0.5 * float(np.log(var).sum())
    return out


def position_variances(fit: TagFit, temperature: float) -> FloatArray | None:
    """(3,) variances (m^2) of a tag's free position along the axes of its Fisher
    information, ``temperature`` / eigenvalue (None: a direction the reads do not
    constrain at all)."""
    ev = np.linalg.eigvalsh(np.asarray(fit.information, np.float64))
    return None if ev[0] <= 0 else temperature / ev


def _up_frame(up: NDArray[np.floating]) -> FloatArray:
    """(3, 3) rows: two horizontal unit axes and the unit ``up`` (a right-handed frame)."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    side = np.cross(u, [1.0, 0.0, 0.0])
    if np.linalg.norm(side) < 0.5:
        side = np.cross(u, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    return np.stack([side, np.cross(u, side), u])


def inside_prism(cloud: NDArray[np.floating], point: NDArray[np.floating],
                 margin: float, up: NDArray[np.floating] | None = None) -> bool:
    """Whether ``point`` lies inside the vertical prism of ``cloud``: the convex hull of its
    footprint on the horizontal plane, from its lowest to its highest point, grown by
    ``margin`` (m). ``up``: the world's up axis (None: z, REP 103)."""
    pts = np.asarray(cloud, np.float64).reshape(-1, 3)
    q = np.asarray(point, np.float64).reshape(3)
    if up is not None and not np.allclose(np.asarray(up) / np.linalg.norm(up), [0, 0, 1]):
        frame = _up_frame(np.asarray(up, np.float64))
        pts, q = pts @ frame.T, frame @ q
    if len(pts) < 3 or not pts[:, 2].min() - margin <= q[2] <= pts[:, 2].max() + margin:
        return False
    try:
        hull = ConvexHull(pts[:, :2])
    except QhullError:  # a footprint without area (collinear points)
        return False
    return bool(np.all(hull.equations[:, :2] @ q[:2] + hull.equations[:, 2] <= margin))


def hidden_face_tracks(fit: TagFit, surfaces: list[TrackSurface], llr: FloatArray,
                       config: CoherenceConfig) -> list[int]:
    """The tracks on a face of which, never seen by the camera, the tag may sit (see
    ``CoherenceConfig.hidden_face_sigma_m``): none where its position is too loose.

    Args:
        fit: The tag's fit.
        surfaces: The K tracks' clouds.
        llr: (K,) the tag's scores (tracks it cannot be on are -inf).
        config: Parameters.
    """
    if config.hidden_face_sigma_m <= 0:
        return []
    var = position_variances(fit, config.temperature)
    if var is None or math.sqrt(float(var.max())) > config.hidden_face_sigma_m:
        return []
    return [i for i, surf in enumerate(surfaces)
            if surf.tree is not None and np.isfinite(llr[i])
            and float(surf.tree.query(fit.position)[0]) >= config.hidden_face_gap_m
            and inside_prism(surf.points, fit.position, config.hidden_face_margin_m,
                             np.asarray(config.up_world, np.float64))]


def hidden_face_pick(hits: Sequence[int], faces: Sequence[float],
                     llr: FloatArray) -> tuple[int, float]:
    """Of the tracks whose hidden face may hold a tag (``hits``), the one it sits on, and
    the facing term there: the best facing term at the tag's place (``faces``, one per
    hit; a tag faces out of its own object, so on the face two objects share it faces into
    the other), then the best LLR (``llr``, (K,))."""
    best = max(range(len(hits)), key=lambda n: (faces[n], float(llr[hits[n]])))
    return hits[best], faces[best]


def pair_confidence(llr: FloatArray, allowed: NDArray[np.bool_],
                    none_score: float | NDArray[np.floating],
                    total: float, pair: tuple[int, int], temperature: float) -> float:
    """Posterior of the chosen assignment against its best rival without ``pair``.

    The rival is the best assignment that does not contain ``pair`` (the tag goes to another
    track or to none, the track to another tag or none); with Delta their difference in total
    log-likelihood ratio, confidence = 1 / (1 + exp(-Delta / temperature)).
    """
    banned = allowed.copy()
    banned[pair] = False
    _, rival = assign_with_none(llr, banned, none_score)
    delta = (total - rival) / temperature
    return float(1.0 / (1.0 + math.exp(-min(max(delta, -700.0), 700.0))))


def _pair_terms(ev: TagEvidence, fit: TagFit, centroids: FloatArray, look: FloatArray,
                config: CoherenceConfig) -> tuple[FloatArray, FloatArray]:
    """(K,) facing terms and (K,) coherences of a tag at its place on each track, each
    computed once per tag, place and track (kept on ``ev``: a later solve with a track
    unchanged reuses its pair's)."""
    bore = ev.facing is not None and ev.facing.boresight is not None  # then look is not used
    model = ('pair', config.facing, config.outlier_share, float(fit.kappa),
             None if bore else look.tobytes())
    keys = [(*model, p.tobytes(), c.tobytes())
            for p, c in zip(fit.track_position, centroids)]
    missing = [i for i, key in enumerate(keys) if key not in ev.memo]
    if missing:
        coh = coherences_at(ev, fit.track_position[missing], fit.kappa, config)
        for i, value in zip(missing, coh.tolist()):
            ev.memo[keys[i]] = (facing_penalty(ev.facing, fit.track_position[i], centroids[i],
                                               look, config.facing), value)
    kept = [ev.memo[key] for key in keys]
    return np.array([f for f, _ in kept]), np.array([c for _, c in kept])


def _tag_evidence(inputs: MatchInputs, tag_index: int, config: CoherenceConfig) -> TagEvidence:
    """:func:`prepare_tag`, kept in ``inputs.memo`` (with what it has computed since) under
    the tag's reads, the frames and the antenna, so a later solve of the scene reuses it."""
    reads = inputs.reads.select(inputs.reads.epc == inputs.epcs[tag_index])
    axes = inputs.antenna_axes
    key = ('coherent.tag', config, inputs.epcs[tag_index],
           *(np.ascontiguousarray(getattr(reads, f)).tobytes()
             for f in ('stamp_ns', 'antenna', 'rssi', 'phase', 'phase_period', 'frequency_khz')),
           np.asarray(inputs.frame_stamps_ns, np.int64).tobytes(),
           np.asarray(inputs.antenna_positions, np.float64).tobytes(),
           None if axes is None else np.asarray(axes, np.float64).tobytes())
    if key not in inputs.memo:
        inputs.memo[key] = prepare_tag(inputs, tag_index, config)
    return inputs.memo[key]  # type: ignore[no-any-return]


def _track_geometry(memo: dict[Any, Any], cloud: FloatArray, centroid: FloatArray,
                    config: CoherenceConfig) -> tuple[TrackSurface, FloatArray]:
    """:func:`track_surface` and :func:`candidate_points` of a track, kept in ``memo`` under
    its cloud and centroid (a track the joining of pieces left alone is not redone)."""
    c = np.asarray(centroid, np.float64).reshape(3)
    key = ('coherent.track', config.normal_neighbours, config.candidate_voxel_m,
           config.max_candidates, cloud.shape, cloud.tobytes(), c.tobytes())
    if key not in memo:
        memo[key] = (track_surface(cloud, c, config), candidate_points(cloud, c, config))
    return memo[key]  # type: ignore[no-any-return]


@dataclass(frozen=True)
class CoherentMatcher:
    """Matcher ``coherent``: phase likelihood against track geometry (see module docs)."""

    name: str = 'coherent'
    config: CoherenceConfig = CoherenceConfig()

    def scores(self, inputs: MatchInputs) -> CoherenceScores:
        """LLR and coherence of every pair and the tags' fits."""
        k, m = len(inputs.track_ids), len(inputs.epcs)
        llr = np.full((k, m), -np.inf)
        coh = np.zeros((k, m))
        n_reads = np.zeros(m)
        fits: list[TagFit | None] = []
        clouds = [np.asarray(c, np.float64).reshape(-1, 3) for c in inputs.track_points]
        kept = [_track_geometry(inputs.memo, clouds[i], inputs.track_centroids[i], self.config)
                for i in range(k)]
        surfaces, cands = [g[0] for g in kept], [g[1] for g in kept]
        grid = search_grid(clouds, inputs.track_centroids, self.config)
        centroids = np.asarray(inputs.track_centroids, np.float64).reshape(-1, 3)
        look = centroids.mean(axis=0) if k else np.zeros(3)
        facing = np.zeros((k, m))
        for j in range(m):
            ev = _tag_evidence(inputs, j, self.config)
            n_reads[j] = ev.n_reads
            fit = fit_tag(ev, surfaces, cands, self.config, grid) if k else None
            fits.append(fit)
            if fit is None:
                continue
            facing[:, j], coh[:, j] = _pair_terms(ev, fit, centroids, look, self.config)
            llr[:, j] = fit.llr + facing[:, j]
            hits = hidden_face_tracks(fit, surfaces, llr[:, j], self.config)
            if hits:
                hidden, on_face = hidden_face_pick(
                    hits, [facing_penalty(ev.facing, fit.position, centroids[i], look,
                                          self.config.facing) for i in hits], llr[:, j])
                if on_face > llr[hidden, j]:
                    llr[hidden, j], facing[hidden, j] = on_face, on_face
                    coh[hidden, j] = coherence_at(ev, fit.position, fit.kappa, self.config)
        return CoherenceScores(llr, coh, n_reads, tuple(fits), facing)

    def score_matrix(self, inputs: MatchInputs) -> tuple[FloatArray, FloatArray]:
        """(K, M) log-likelihood ratios and (M,) reads per tag."""
        s = self.scores(inputs)
        return s.llr, s.n_reads

    def match(self, inputs: MatchInputs, config: MatchConfig) -> MatchResult:
        """Match tags to tracks by likelihood (Hungarian with an "on no track" option)."""
        cfg = self.config
        s = self.scores(inputs)
        k, m = s.llr.shape
        usable = s.n_reads >= cfg.min_informative_reads
        scored = np.isfinite(s.llr) & usable[None, :]
        bound = np.maximum(cfg.max_loss_per_read * s.n_reads, cfg.loss_slack)
        allowed = scored & (s.llr >= -bound[None, :]) if cfg.max_loss_per_read > 0 else scored
        llr = np.where(allowed, s.llr, 0.0)
        spread = free_spread(s.fits, cfg.temperature) if len(s.fits) == m else None
        none = none_scores(s.n_reads, cfg, spread)
        chosen, total = assign_with_none(llr, allowed, none) if k and m else ([], 0.0)
        pairs = [Assignment(i, j, float(llr[i, j]), float(s.coherence[i, j]),
                            pair_confidence(llr, allowed, none, total, (i, j), cfg.temperature))
                 for i, j in chosen]
        matched_tracks = {p.track_index for p in pairs}
        matched_tags = {p.tag_index for p in pairs}
        track_reason = {i: (REASON_LOST if scored[i].any() else REASON_NO_OVERLAP)
                        for i in range(k) if i not in matched_tracks}
        tag_reason = {}
        for j in range(m):
            if j in matched_tags:
                continue
            if not scored[:, j].any():
                tag_reason[j] = (no_evidence_reason(inputs, j) if s.n_reads[j] == 0
                                 else REASON_NO_OVERLAP)
            elif not allowed[:, j].any() or llr[allowed[:, j], j].max() < none[j]:
                tag_reason[j] = REASON_NO_TRACK  # every track it reaches fits it too badly
            else:
                tag_reason[j] = REASON_LOST
        return MatchResult(
            pairs=tuple(sorted(pairs, key=lambda p: p.track_index)),
            unmatched_tracks=tuple(Unmatched(i, r) for i, r in sorted(track_reason.items())),
            unmatched_tags=tuple(Unmatched(j, r) for j, r in sorted(tag_reason.items())),
            reward_matrix=np.where(allowed, s.llr, none[None, :]), normalised_matrix=s.coherence,
            weights=inputs.weights, delta_s_x=inputs.delta_s_x, delta_s_y=inputs.delta_s_y,
            matcher=self.name)


__all__ = [
    'REASON_BELOW', 'REASON_NO_TRACK', 'CoherenceConfig', 'CoherenceScores', 'CoherentMatcher',
    'TagEvidence', 'TagFit', 'TrackSurface', 'assign_with_none', 'candidate_points',
    'cap_level', 'coherence_at', 'coherences_at', 'estimate_kappa', 'fit_tag', 'free_spread',
    'hidden_face_pick', 'hidden_face_tracks', 'inside_prism', 'log_likelihood', 'none_scores',
    'orientation_log_likelihood', 'pair_confidence', 'position_variances', 'prepare_tag',
    'refine_position', 'refine_positions', 'search_grid', 'track_surface',
]

register_matcher(CoherentMatcher())
