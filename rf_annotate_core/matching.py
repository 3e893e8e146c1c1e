"""Similarity matching of registered instances to RFID tags (paper III-C).

The reward of instance x and tag y (paper eq. reward) is

    r(Delta s_x, Delta s_y) = sum_t w(t) (1 - min(1, |Delta s_x(t) - Delta s_y(t)| / F)),

summed over the instants where both profiles have a value (a missing tag value adds
nothing, which is why the paper uses a reward rather than a loss). The assignment M is the
maximum-weight bipartite matching of the reward matrix (Hungarian algorithm).

Choice of F. The paper sets F to "the maximum absolute difference between Delta s_x(t) and
Delta s_y(t) at any instant". Taken per pair, F would rescale every pair by its own worst
instant and make a perfect match and a poor one score alike, so F here is one scale for the
whole matrix: the largest |Delta s_x(t) - Delta s_y(t)| over every pair and instant with
data. Then r = W_xy - sum_t w(t) |Delta s_x(t) - Delta s_y(t)| / F, with W_xy the weight of
the instants with data: the ranking is a weighted L1 distance and F only sets the units. A
single multipath outlier inflates F and so compresses every normalised reward towards 1 (it
cannot reorder them); the ``robust`` matcher, which is not the paper's, takes F as a
quantile of the differences instead so that thresholds keep their meaning.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.plugins import import_plugins
from rf_annotate_core.profiles import (
    ProfileConfig,
    differential,
    informative_weights,
    instance_profiles,
    tag_differential_profiles,
)
from rf_annotate_core.settings import like_default
from rf_annotate_core.types import FloatArray, IntArray, TagReads

INELIGIBLE = -1.0
"""Reward given to pairs with too little overlap before the assignment (below any real one)."""

_TINY = 1e-12
CONFIDENCE_BLOCK = 5
"""Consecutive instants (frames) summed into one sample of the confidence's paired test."""

REASON_NO_TRACKS = 'no tracks'
REASON_NO_TAGS = 'no tags'
REASON_NO_READS = 'no tag reads'
REASON_NO_PROFILE = 'no usable phase runs'
REASON_NO_TRACK_PROFILE = 'no instance profile'
REASON_NO_OVERLAP = 'too little overlap with any candidate'
REASON_BELOW = 'reward below min_reward'
REASON_LOST = 'not assigned (a better assignment took every candidate)'
REASON_UNCERTAIN = 'assignment confidence below min_confidence'
REASON_READS_OUTSIDE = "read only outside the frames' time span"
REASON_STILL = ('the antenna did not move while the tag was read, so its reads carry no '
                'range change')


@dataclass(frozen=True)
class MatchConfig:
    """Parameters of similarity matching (paper III-C).

    Attributes:
        min_reward: Normalised reward (reward / weight of the instants with data, in [0, 1])
            below which an assigned pair is dropped and both stay unmatched. The paper
            thresholds nothing; 0 reproduces that.
        weighted: Use the paper's w(t); False sets w(t) = 1 (the paper's ablation).
        min_overlap: Least weighted number of instants where both profiles have data for a
            pair to be eligible at all.
        robust_quantile: Quantile of |Delta s_x - Delta s_y| taken as F by the ``robust``
            matcher (the paper's F is the maximum, quantile 1).
        min_confidence: Assignments whose confidence is below this are dropped after the
            assignment, and their tag and track stay unmatched: fewer labelled objects, fewer
            wrong labels. 0 keeps every assignment. The confidence of ``coherent`` follows the
            observed correctness (docs/matching.md), so 0.6 drops most coin flips.
        min_antenna_travel_m: Least extent of the antenna's path over a tag's reads (the
            diagonal of its bounding box, m): below it the reads tell no track from another,
            and the tag is left unmatched (:data:`REASON_STILL`) instead of taking a track
            by chance.
    """

    min_reward: float = 0.5
    weighted: bool = True
    min_overlap: float = 5.0
    robust_quantile: float = 0.95
    min_confidence: float = 0.0
    min_antenna_travel_m: float = 0.01

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_reward <= 1.0:
            msg = f'MatchConfig.min_reward must be in [0, 1], got {self.min_reward}'
            raise ConfigError(msg)
        if not self.min_overlap >= 0.0:
            msg = f'MatchConfig.min_overlap must be >= 0 instants, got {self.min_overlap}'
            raise ConfigError(msg)
        if not 0.0 < self.robust_quantile <= 1.0:
            msg = f'MatchConfig.robust_quantile must be in (0, 1], got {self.robust_quantile}'
            raise ConfigError(msg)
        if not 0.0 <= self.min_confidence <= 1.0:
            msg = f'MatchConfig.min_confidence must be in [0, 1], got {self.min_confidence}'
            raise ConfigError(msg)
        if not self.min_antenna_travel_m >= 0.0:
            msg = ('MatchConfig.min_antenna_travel_m must be >= 0 m, got '
                   f'{self.min_antenna_travel_m}')
            raise ConfigError(msg)


@dataclass(frozen=True)
class MatchInputs:
    """Everything a matcher may use, for K tracks, M tags and T frames.

    Attributes:
        delta_s_x: (K, T-1) differential instance profiles (m).
        delta_s_y: (M, T-1) differential tag profiles (m), NaN where no evidence.
        weights: (T-1,) the paper's w(t) computed from ``delta_s_x``.
        frame_stamps_ns: (T,) frame stamps (ns).
        track_centroids: (K, 3) world centroids of the tracks (m).
        track_points: K world point clouds, each (n_k, 3) (m).
        antenna_positions: (T, 3) antenna centre in the world frame per frame (m).
        reads: The raw tag reads.
        epcs: The M EPCs, in row order of ``delta_s_y``.
        track_ids: The K track ids, in row order of ``delta_s_x``.
        antenna_axes: (T, 3) unit boresight of the antenna in the world frame per frame, or
            None where unknown (a matcher then assumes the antenna aims at the tracks).
        memo: Work a matcher keeps between solves of one scene: every solve given the same
            dict must have the same reads, EPCs, frames and antenna (the tracks may differ),
            as :func:`~rf_annotate_core.pipeline.match_scene`'s solves before and after
            pieces are joined do. A fresh dict (the default) keeps nothing.
    """

    delta_s_x: FloatArray
    delta_s_y: FloatArray
    weights: FloatArray
    frame_stamps_ns: IntArray
    track_centroids: FloatArray
    track_points: tuple[FloatArray, ...]
    antenna_positions: FloatArray
    reads: TagReads
    epcs: tuple[str, ...]
    track_ids: tuple[int, ...]
    antenna_axes: FloatArray | None = None
    memo: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        k, m = len(self.track_ids), len(self.epcs)
        n = max(int(np.asarray(self.frame_stamps_ns).shape[0]) - 1, 0)
        shapes = {'delta_s_x': (np.shape(self.delta_s_x), (k, n)),
                  'delta_s_y': (np.shape(self.delta_s_y), (m, n)),
                  'weights': (np.shape(self.weights), (n,)),
                  'track_centroids': (np.shape(self.track_centroids), (k, 3)),
                  'antenna_positions': (np.shape(self.antenna_positions), (n + 1, 3))}
        if self.antenna_axes is not None:
            shapes['antenna_axes'] = (np.shape(self.antenna_axes), (n + 1, 3))
        for name, (got, want) in shapes.items():
            if tuple(got) != want:
                msg = f'MatchInputs.{name} has shape {tuple(got)}, expected {want}'
                raise ConfigError(msg)
        if len(self.track_points) != k:
            msg = f'MatchInputs.track_points has {len(self.track_points)} clouds for {k} tracks'
            raise ConfigError(msg)


@dataclass(frozen=True)
class Assignment:
    """One tag -> track assignment.

    Attributes:
        track_index: Row of the track in the inputs.
        tag_index: Row of the tag in the inputs.
        reward: The paper's reward r (weighted instants).
        normalised_reward: r / weight of the instants with data, in [0, 1].
        confidence: In [0, 1], see :func:`assignment_confidence`.
    """

    track_index: int
    tag_index: int
    reward: float
    normalised_reward: float
    confidence: float


@dataclass(frozen=True)
class Unmatched:
    """A track or tag left without a partner, and why.

    Attributes:
        index: Row of the track or tag in the inputs.
        reason: Why it stayed unmatched (one of the ``REASON_*`` texts).
    """

    index: int
    reason: str


@dataclass(frozen=True)
class MatchResult:
    """Outcome of a matcher; an expected failure is a reason, not an exception.

    Attributes:
        pairs: Kept assignments, by track index.
        unmatched_tracks: Tracks without a tag, by index, each with its reason.
        unmatched_tags: Tags without a track, by index, each with its reason.
        reward_matrix: (K, M) the paper's reward r.
        normalised_matrix: (K, M) r / weight of the instants with data (0 without data).
        weights: (T-1,) the w(t) used.
        delta_s_x: (K, T-1) the instance profiles matched (m), for reports.
        delta_s_y: (M, T-1) the tag profiles matched (m), for reports.
        matcher: Name of the matcher.
        reason: Why nothing could be matched at all ('' otherwise).
    """

    pairs: tuple[Assignment, ...]
    unmatched_tracks: tuple[Unmatched, ...]
    unmatched_tags: tuple[Unmatched, ...]
    reward_matrix: FloatArray
    normalised_matrix: FloatArray
    weights: FloatArray
    delta_s_x: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    delta_s_y: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    matcher: str = ''
    reason: str = ''

    def reason_of_tag(self, tag_index: int) -> str:
        """Why a tag is unmatched ('' when it is matched)."""
        return next((u.reason for u in self.unmatched_tags if u.index == tag_index), '')

    def reason_of_track(self, track_index: int) -> str:
        """Why a track is unmatched ('' when it is matched)."""
        return next((u.reason for u in self.unmatched_tracks if u.index == track_index), '')

    def tag_of_track(self, track_index: int) -> int | None:
        """Tag index assigned to a track, or None."""
        return next((p.tag_index for p in self.pairs if p.track_index == track_index), None)

    def track_of_tag(self, tag_index: int) -> int | None:
        """Track index assigned to a tag, or None."""
        return next((p.track_index for p in self.pairs if p.tag_index == tag_index), None)


def drop_uncertain(result: MatchResult, min_confidence: float) -> MatchResult:
    """``result`` without the assignments whose confidence is below ``min_confidence``; their
    tags and tracks become unmatched with reason :data:`REASON_UNCERTAIN`."""
    weak = [p for p in result.pairs if p.confidence < min_confidence]
    if not weak:
        return result
    tracks = [*result.unmatched_tracks, *(Unmatched(p.track_index, REASON_UNCERTAIN) for p in weak)]
    tags = [*result.unmatched_tags, *(Unmatched(p.tag_index, REASON_UNCERTAIN) for p in weak)]
    return replace(result, pairs=tuple(p for p in result.pairs if p.confidence >= min_confidence),
                   unmatched_tracks=tuple(sorted(tracks, key=lambda u: u.index)),
                   unmatched_tags=tuple(sorted(tags, key=lambda u: u.index)))


def uninformative_tags(inputs: MatchInputs, min_travel_m: float) -> dict[int, str]:
    """Tags whose reads cannot tell one track from another, with the reason.

    A tag read only outside the frames' time span has no antenna position to go with its
    reads (:data:`REASON_READS_OUTSIDE`); one read while the antenna's path spans less than
    ``min_travel_m`` (a still recording) has reads whose phase follows no range change
    (:data:`REASON_STILL`). Tags with no reads at all are left to the matchers.

    Returns:
        Tag index -> reason, for the uninformative tags only.
    """
    stamps = np.asarray(inputs.frame_stamps_ns, dtype=np.int64)
    reads = inputs.reads
    out: dict[int, str] = {}
    if stamps.size == 0 or len(reads) == 0:
        return out
    inside = (reads.stamp_ns >= stamps[0]) & (reads.stamp_ns <= stamps[-1])
    antenna = np.asarray(inputs.antenna_positions, dtype=np.float64)
    for j, epc in enumerate(inputs.epcs):
        mine = reads.epc == epc
        if not mine.any():
            continue
        at = reads.stamp_ns[mine & inside]
        if at.size == 0:
            out[j] = REASON_READS_OUTSIDE
        elif _travel(antenna, stamps, at) < min_travel_m:
            out[j] = REASON_STILL
    return out


def _travel(antenna: FloatArray, frame_stamps_ns: IntArray, at_ns: IntArray) -> float:
    """Diagonal of the bounding box of the antenna's positions at ``at_ns`` (m)."""
    t = (frame_stamps_ns - frame_stamps_ns[0]).astype(np.float64)
    q = (at_ns - frame_stamps_ns[0]).astype(np.float64)
    pos = np.stack([np.interp(q, t, antenna[:, d]) for d in range(3)], axis=1)
    return float(np.linalg.norm(pos.max(axis=0) - pos.min(axis=0)))


def set_aside(inputs: MatchInputs, tags: Iterable[int]) -> MatchInputs:
    """``inputs`` with the evidence of ``tags`` removed (no reads, no profile), so that every
    matcher leaves them unmatched and they take no track from another tag."""
    rows = sorted(set(tags))
    if not rows:
        return inputs
    delta_s_y = np.array(inputs.delta_s_y, dtype=np.float64, copy=True)
    delta_s_y[rows] = np.nan
    gone = np.isin(inputs.reads.epc, [inputs.epcs[j] for j in rows])
    return replace(inputs, delta_s_y=delta_s_y, reads=inputs.reads.select(~gone))


def explain_tags(result: MatchResult, reasons: Mapping[int, str]) -> MatchResult:
    """``result`` with the given reasons for those unmatched tags."""
    if not reasons:
        return result
    tags = tuple(Unmatched(u.index, reasons.get(u.index, u.reason))
                 for u in result.unmatched_tags)
    return replace(result, unmatched_tags=tags)


def match_informative(matcher: Matcher, inputs: MatchInputs, config: MatchConfig,
                      ) -> MatchResult:
    """Run ``matcher`` on the tags whose reads can tell tracks apart; the others are
    unmatched with the reason (:func:`uninformative_tags`)."""
    why = uninformative_tags(inputs, config.min_antenna_travel_m)
    return explain_tags(matcher.match(set_aside(inputs, why), config), why)


@dataclass(frozen=True)
class RewardMatrices:
    """Rewards of every track/tag pair.

    Attributes:
        reward: (K, M) the paper's reward r.
        normalised: (K, M) r / overlap, 0 where the overlap is 0.
        overlap: (K, M) weight of the instants where both profiles have data.
        scale: The F used (m); NaN when no pair has data.
        terms: (K, M, T-1) the reward's terms w(t) (1 - min(1, |.| / F)), 0 without data.
        valid: (K, M, T-1) where a term counts: both profiles have data and w(t) > 0.
    """

    reward: FloatArray
    normalised: FloatArray
    overlap: FloatArray
    scale: float
    terms: FloatArray
    valid: NDArray[np.bool_]


class Matcher(Protocol):
    """Assigns tags to tracks from :class:`MatchInputs`."""

    @property
    def name(self) -> str:
        """Registry name of the matcher."""
        ...

    def match(self, inputs: MatchInputs, config: MatchConfig) -> MatchResult:
        """Match the inputs' tags to their tracks."""
        ...


def _pair_differences(delta_s_x: ArrayLike, delta_s_y: ArrayLike) -> FloatArray:
    dx = np.asarray(delta_s_x, dtype=np.float64)
    dy = np.asarray(delta_s_y, dtype=np.float64)
    if dx.ndim != 2 or dy.ndim != 2 or dx.shape[1] != dy.shape[1]:
        msg = f'profiles must be (K, T-1) and (M, T-1), got {dx.shape} and {dy.shape}'
        raise ConfigError(msg)
    return np.abs(dx[:, None, :] - dy[None, :, :])


def reward_scale(delta_s_x: ArrayLike, delta_s_y: ArrayLike, *, quantile: float = 1.0) -> float:
    """The scale F (m): a quantile (the paper: the maximum) of |Delta s_x - Delta s_y|.

    Taken over every pair and instant where both profiles have data. NaN without data.
    """
    return _scale_of(_pair_differences(delta_s_x, delta_s_y), quantile)


def _scale_of(diff: FloatArray, quantile: float) -> float:
    finite = diff[np.isfinite(diff)]
    if finite.size == 0:
        return float('nan')
    return float(finite.max() if quantile >= 1.0 else np.quantile(finite, quantile))


def reward(delta_s_x: ArrayLike, delta_s_y: ArrayLike, w: ArrayLike, scale: float) -> float:
    """The paper's reward r for one pair (eq. reward), summed where both have data.

    Args:
        delta_s_x: (T-1,) instance differential profile (m).
        delta_s_y: (T-1,) tag differential profile (m), NaN where missing.
        w: (T-1,) weights w(t).
        scale: F (m); F = 0 counts every difference as 0 / 0 = 0.
    """
    dx = np.asarray(delta_s_x, dtype=np.float64)[None, :]
    dy = np.asarray(delta_s_y, dtype=np.float64)[None, :]
    return float(reward_matrices(dx, dy, w, scale=scale).reward[0, 0])


def reward_matrices(delta_s_x: ArrayLike, delta_s_y: ArrayLike, w: ArrayLike, *,
                    scale: float | None = None, quantile: float = 1.0) -> RewardMatrices:
    """Rewards of all K x M pairs (paper eq. reward) and their normalised form.

    Args:
        delta_s_x: (K, T-1) instance differential profiles (m).
        delta_s_y: (M, T-1) tag differential profiles (m), NaN where missing.
        w: (T-1,) weights w(t).
        scale: F (m); by default :func:`reward_scale` with ``quantile``.
        quantile: Quantile for F when ``scale`` is None (1 = the paper's maximum).
    """
    diff = _pair_differences(delta_s_x, delta_s_y)
    weights = np.asarray(w, dtype=np.float64)
    if weights.shape != (diff.shape[2],):
        msg = f'w must have shape ({diff.shape[2]},), got {weights.shape}'
        raise ConfigError(msg)
    f = _scale_of(diff, quantile) if scale is None else float(scale)
    finite = np.isfinite(diff)
    if f > 0:
        miss = np.minimum(1.0, np.where(finite, diff, 0.0) / f)
    else:
        miss = np.zeros_like(diff)
    terms = np.where(finite, weights * (1.0 - miss), 0.0)
    overlap = np.where(finite, weights, 0.0).sum(axis=2)
    total = terms.sum(axis=2)
    normalised = np.divide(total, overlap, out=np.zeros_like(total), where=overlap > 0)
    return RewardMatrices(total, normalised, overlap, float(f), terms,
                          finite & (weights > 0)[None, None, :])


def _eligible(rewards: RewardMatrices, config: MatchConfig) -> NDArray[np.bool_]:
    return np.asarray(rewards.overlap >= max(config.min_overlap, 1e-12), dtype=bool)


def _assign(score: FloatArray, eligible: NDArray[np.bool_]) -> list[tuple[int, int]]:
    rows, cols = linear_sum_assignment(score, maximize=True)
    return [(i, j) for i, j in zip(rows.tolist(), cols.tolist(), strict=True) if eligible[i, j]]


def assignment_confidence(rewards: RewardMatrices, eligible: NDArray[np.bool_],
                          chosen: Sequence[tuple[int, int]], pair: tuple[int, int]) -> float:
    """Confidence in [0, 1] of one pair of the chosen assignment.

    The rival is the best assignment that does not contain ``pair`` (the Hungarian solution
    with that pair forbidden): it gives the tag another track, the track another tag, or
    neither. Per informative instant t, the margin m(t) is the chosen assignment's reward
    terms minus the rival's (pairs both share cancel). The margin is summed over blocks of
    ``CONFIDENCE_BLOCK`` consecutive instants, since multipath and noise persist over a few
    frames, and with z = mean / (standard deviation / sqrt(blocks)) of the block sums,

        confidence = erf(z / sqrt(2)) for z > 0, else 0,

    the probability mass by which the chosen assignment beats its rival in a paired test:
    0 when the rival fits as well, near 1 when the chosen pair fits better consistently over
    the sequence. It grows with the margin for a fixed spread, and does not depend on F.

    Args:
        rewards: Reward matrices with per-instant terms.
        eligible: (K, M) pairs that may be assigned.
        chosen: The chosen assignment (eligible pairs only).
        pair: The (track_index, tag_index) to rate, one of ``chosen``.
    """
    score = np.where(eligible, rewards.reward, INELIGIBLE)
    score[pair] = 2.0 * INELIGIBLE
    rival = [p for p in _assign(score, eligible) if p != pair]
    ours, theirs = set(chosen) - set(rival), set(rival) - set(chosen)
    n = rewards.terms.shape[2]
    margin, used = np.zeros(n), np.zeros(n, dtype=bool)
    for sign, pairs in ((1.0, ours), (-1.0, theirs)):
        for p in pairs:
            margin += sign * rewards.terms[p]
            used |= rewards.valid[p]
    return _paired_confidence(margin[used])


def _paired_confidence(margin: FloatArray) -> float:
    blocks = np.add.reduceat(margin, np.arange(0, margin.size, CONFIDENCE_BLOCK)) \
        if margin.size else margin
    if blocks.size == 0:
        return 0.0
    mean = float(blocks.mean())
    spread = float(blocks.std(ddof=1)) if blocks.size > 1 else 0.0
    if spread <= _TINY:
        return 1.0 if mean > _TINY else 0.0
    z = mean / (spread / math.sqrt(blocks.size))
    return float(math.erf(z / math.sqrt(2.0))) if z > 0 else 0.0


def _empty_result(inputs: MatchInputs, weights: FloatArray, name: str) -> MatchResult:
    k, m = len(inputs.track_ids), len(inputs.epcs)
    reason = REASON_NO_TRACKS if k == 0 else REASON_NO_TAGS
    return MatchResult(
        pairs=(), unmatched_tracks=tuple(Unmatched(i, REASON_NO_TAGS) for i in range(k)),
        unmatched_tags=tuple(Unmatched(j, REASON_NO_TRACKS) for j in range(m)),
        reward_matrix=np.zeros((k, m)), normalised_matrix=np.zeros((k, m)), weights=weights,
        delta_s_x=inputs.delta_s_x, delta_s_y=inputs.delta_s_y, matcher=name, reason=reason)


def no_evidence_reason(inputs: MatchInputs, tag_index: int) -> str:
    """Why a tag that left a matcher no evidence is unmatched: it had reads that made no
    usable phase runs, or no reads at all."""
    has_reads = bool(np.any(inputs.reads.epc == inputs.epcs[tag_index])) if len(inputs.reads) \
        else False
    return REASON_NO_PROFILE if has_reads else REASON_NO_READS


def _tag_reason(inputs: MatchInputs, eligible: NDArray[np.bool_], j: int) -> str:
    if not np.isfinite(inputs.delta_s_y[j]).any():
        return no_evidence_reason(inputs, j)
    return REASON_NO_OVERLAP if not eligible[:, j].any() else REASON_LOST


def _track_reason(inputs: MatchInputs, eligible: NDArray[np.bool_], i: int) -> str:
    if not np.isfinite(inputs.delta_s_x[i]).any():
        return REASON_NO_TRACK_PROFILE
    return REASON_NO_OVERLAP if not eligible[i, :].any() else REASON_LOST


def solve_assignment(rewards: RewardMatrices, config: MatchConfig,
                     ) -> tuple[list[Assignment], dict[tuple[int, int], str]]:
    """Hungarian assignment maximising the reward, then the min_overlap/min_reward checks.

    Pairs with less than ``config.min_overlap`` weighted instants of data are never
    assigned; assigned pairs whose normalised reward is below ``config.min_reward`` are
    dropped.

    Returns:
        The kept assignments, and the reason for each pair the assignment chose but dropped.
    """
    eligible = _eligible(rewards, config)
    chosen = _assign(np.where(eligible, rewards.reward, INELIGIBLE), eligible)
    kept, dropped = [], {}
    for i, j in chosen:
        if rewards.normalised[i, j] < config.min_reward:
            dropped[(i, j)] = REASON_BELOW
            continue
        kept.append(Assignment(i, j, float(rewards.reward[i, j]),
                               float(rewards.normalised[i, j]),
                               assignment_confidence(rewards, eligible, chosen, (i, j))))
    return kept, dropped


@dataclass(frozen=True)
class RewardMatcher:
    """The paper's matcher: reward matrix, Hungarian assignment, threshold.

    Attributes:
        name: Registry name.
        weighted: None follows ``MatchConfig.weighted``; False forces w(t) = 1.
        robust: Take F as ``MatchConfig.robust_quantile`` of the differences (not the paper).
    """

    name: str
    weighted: bool | None = None
    robust: bool = False

    def weights(self, inputs: MatchInputs, config: MatchConfig) -> FloatArray:
        """The w(t) this matcher uses."""
        use = config.weighted if self.weighted is None else self.weighted
        w = np.asarray(inputs.weights, dtype=np.float64)
        return w.copy() if use else np.ones_like(w)

    def match(self, inputs: MatchInputs, config: MatchConfig) -> MatchResult:
        """Match tags to tracks (paper III-C)."""
        w = self.weights(inputs, config)
        if not inputs.track_ids or not inputs.epcs:
            return _empty_result(inputs, w, self.name)
        quantile = config.robust_quantile if self.robust else 1.0
        rewards = reward_matrices(inputs.delta_s_x, inputs.delta_s_y, w, quantile=quantile)
        kept, dropped = solve_assignment(rewards, config)
        eligible = _eligible(rewards, config)
        tracks = {p.track_index for p in kept}
        tags = {p.tag_index for p in kept}
        track_reasons = {i: _track_reason(inputs, eligible, i)
                         for i in range(len(inputs.track_ids)) if i not in tracks}
        tag_reasons = {j: _tag_reason(inputs, eligible, j)
                       for j in range(len(inputs.epcs)) if j not in tags}
        for (i, j), why in dropped.items():
            track_reasons[i] = why
            tag_reasons[j] = why
        return MatchResult(
            pairs=tuple(sorted(kept, key=lambda p: p.track_index)),
            unmatched_tracks=tuple(Unmatched(i, r) for i, r in sorted(track_reasons.items())),
            unmatched_tags=tuple(Unmatched(j, r) for j, r in sorted(tag_reasons.items())),
            reward_matrix=rewards.reward, normalised_matrix=rewards.normalised, weights=w,
            delta_s_x=inputs.delta_s_x, delta_s_y=inputs.delta_s_y, matcher=self.name)


MATCHERS: dict[str, Matcher] = {
    'paper': RewardMatcher('paper'),
    'paper-unweighted': RewardMatcher('paper-unweighted', weighted=False),
    'robust': RewardMatcher('robust', robust=True),
}
"""Matchers by name: ``paper`` (III-C as published), ``paper-unweighted`` (the ablation with
w(t) = 1) and ``robust`` (the paper's reward with F a quantile; not in the paper)."""


PLUGIN_MODULES: tuple[str, ...] = ('rf_annotate_core.coherence',)
"""Modules that add matchers with :func:`register_matcher` when imported; imported on
demand by :func:`get_matcher` (they import this module, so this one cannot import them)."""


def register_matcher(matcher: Matcher) -> Matcher:
    """Add a matcher to :data:`MATCHERS` under its name (replacing one of the same name)."""
    MATCHERS[matcher.name] = matcher
    return matcher



def get_matcher(name: str) -> Matcher:
    """The registered matcher called ``name``."""
    if name not in MATCHERS:
        import_plugins(PLUGIN_MODULES)
    try:
        return MATCHERS[name]
    except KeyError:
        msg = f'Unknown matcher {name!r}; choose one of: {", ".join(sorted(MATCHERS))}'
        raise ConfigError(msg) from None


def configured_matcher(name: str, options: Mapping[str, Any] | None = None) -> Matcher:
    """The registered matcher ``name`` with ``options`` set on its ``config`` dataclass.

    Each key names a field of the matcher's config (``temperature`` of ``coherent``); a
    dotted key reaches into a nested config (``facing.weight``). Numbers are taken for float
    fields whether written as integers or not.

    Raises:
        ConfigError: An unknown matcher or option, a value of the wrong kind or range, or
            options for a matcher that has no config.
    """
    matcher = get_matcher(name)
    if not options:
        return matcher
    config = getattr(matcher, 'config', None)
    if not (dataclasses.is_dataclass(matcher) and dataclasses.is_dataclass(config)
            and not isinstance(config, type)):
        msg = f'Matcher {name!r} takes no options (got {", ".join(sorted(options))})'
        raise ConfigError(msg)
    return replace(matcher, config=_with_options(config, options, f'matcher {name!r}'))


def _with_options(config: Any, options: Mapping[str, Any], where: str) -> Any:
    """``config`` (a dataclass instance) with the (dotted) ``options`` replaced."""
    names = sorted(f.name for f in dataclasses.fields(config))
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in options.items():
        head, dot, rest = str(key).partition('.')
        if head not in names:
            msg = f'{where}: unknown option {key!r}; the options are: {", ".join(names)}'
            raise ConfigError(msg)
        current = getattr(config, head)
        is_config = dataclasses.is_dataclass(current) and not isinstance(current, type)
        if bool(dot) != is_config:
            msg = (f'{where}: option {key!r} ' + (f'holds options: give {head}.NAME=VALUE'
                                                   if is_config else 'has no sub-options'))
            raise ConfigError(msg)
        if dot:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = _option_value(f'{where}: option {key!r}', value, current)
    for head, sub in nested.items():
        direct[head] = _with_options(getattr(config, head), sub, f'{where} {head}')
    try:
        return replace(config, **direct)
    except (TypeError, ValueError) as err:
        msg = f'{where}: {err}'
        raise ConfigError(msg) from None


def _option_value(what: str, value: Any, current: Any) -> Any:
    """``value`` as the kind of ``current`` (:func:`rf_annotate_core.settings.like_default`)."""
    try:
        return like_default(value, current)
    except TypeError:
        msg = f'{what} must be a {type(current).__name__} (default {current!r}), got {value!r}'
        raise ConfigError(msg) from None


class TrackLike(Protocol):
    """What :func:`build_match_inputs` reads from a registered track."""

    @property
    def track_id(self) -> int:
        """Track id (>= 1)."""
        ...

    @property
    def centroid(self) -> NDArray[np.floating]:
        """(3,) world centroid (m)."""
        ...

    @property
    def points(self) -> NDArray[np.floating]:
        """(n, 3) world cloud (m)."""
        ...


def build_match_inputs(*, antenna_positions: ArrayLike, frame_stamps_ns: ArrayLike,
                       reads: TagReads, tracks: Sequence[TrackLike] | None = None,
                       track_ids: Sequence[int] | None = None,
                       track_centroids: ArrayLike | None = None,
                       track_points: Sequence[ArrayLike] | None = None,
                       epcs: Sequence[str] | None = None,
                       frame_centroids: ArrayLike | None = None,
                       antenna_axes: ArrayLike | None = None,
                       config: ProfileConfig | None = None,
                       delta_s_y: FloatArray | None = None,
                       memo: dict[Any, Any] | None = None) -> MatchInputs:
    """Compute the profiles and w(t) and bundle them with the raw inputs.

    The tracks come either as ``tracks`` (objects with ``track_id``, ``centroid`` and
    ``points``) or as the three parallel ``track_ids``, ``track_centroids``, ``track_points``.

    Args:
        tracks: K registered tracks.
        track_ids: K track ids (instead of ``tracks``).
        track_centroids: (K, 3) static world centroids (m) (instead of ``tracks``).
        track_points: K world clouds (n_k, 3) (m) (instead of ``tracks``; default empty).
        antenna_positions: (T, 3) antenna centre in the world frame per frame (m).
        frame_stamps_ns: (T,) frame stamps (ns).
        reads: Tag reads of the sequence.
        epcs: Tags to match; all EPCs of ``reads`` by default (sorted).
        frame_centroids: Optional (K, T, 3) per-frame centroids (NaN where unseen) used for
            s_x instead of the static centroids.
        antenna_axes: Optional (T, 3) antenna boresight in the world frame per frame (any
            length; made unit).
        config: Profile parameters (sigma, unwrapping).
        delta_s_y: The tags' differential profiles of an earlier call with the same reads,
            tags, stamps and config (they do not depend on the tracks); None: computed here.
        memo: The matcher's memo of an earlier call with the same reads, tags, frames and
            antenna (see :class:`MatchInputs`); None: a fresh one.

    Raises:
        ConfigError: A boresight of zero length or not finite.
    """
    config = config or ProfileConfig()
    ids, centroids, clouds = _track_arrays(tracks, track_ids, track_centroids, track_points)
    antenna = np.asarray(antenna_positions, dtype=np.float64)
    source = centroids if frame_centroids is None else frame_centroids
    delta_s_x = differential(instance_profiles(source, antenna))
    tags = tuple(reads.epcs if epcs is None else epcs)
    if delta_s_y is None:
        delta_s_y = tag_differential_profiles(reads, list(tags), frame_stamps_ns, config)
    return MatchInputs(
        delta_s_x=delta_s_x, delta_s_y=delta_s_y,
        weights=informative_weights(delta_s_x, config.sigma),
        frame_stamps_ns=np.asarray(frame_stamps_ns, dtype=np.int64),
        track_centroids=centroids,
        track_points=clouds, antenna_positions=antenna, reads=reads, epcs=tags,
        track_ids=ids, antenna_axes=None if antenna_axes is None else _unit_rows(antenna_axes),
        memo={} if memo is None else memo)


def _unit_rows(axes: ArrayLike) -> FloatArray:
    """(T, 3) ``axes`` made unit; ConfigError for a zero or non-finite row."""
    a = np.asarray(axes, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        msg = f'antenna_axes must have shape (T, 3), got {a.shape}'
        raise ConfigError(msg)
    norm = np.linalg.norm(a, axis=1)
    bad = ~(np.isfinite(norm) & (norm > 1e-9))
    if bad.any():
        msg = (f'antenna_axes: {int(bad.sum())} boresight(s) of zero length or not finite, '
               f'first at frame {int(np.flatnonzero(bad)[0])}')
        raise ConfigError(msg)
    return a / norm[:, None]


def _track_arrays(tracks: Sequence[TrackLike] | None, track_ids: Sequence[int] | None,
                  track_centroids: ArrayLike | None, track_points: Sequence[ArrayLike] | None,
                  ) -> tuple[tuple[int, ...], FloatArray, tuple[FloatArray, ...]]:
    if tracks is not None:
        track_ids = [t.track_id for t in tracks]
        track_centroids = [np.asarray(t.centroid, dtype=np.float64) for t in tracks]
        track_points = [t.points for t in tracks]
    if track_ids is None or track_centroids is None:
        msg = 'build_match_inputs needs tracks=, or track_ids= and track_centroids='
        raise ConfigError(msg)
    ids = tuple(int(t) for t in track_ids)
    centroids = np.asarray(track_centroids, dtype=np.float64).reshape(-1, 3)
    clouds = tuple(np.asarray(p, dtype=np.float64).reshape(-1, 3)
                   for p in (track_points if track_points is not None else [()] * len(ids)))
    return ids, centroids, clouds
