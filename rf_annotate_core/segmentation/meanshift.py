"""Mean shift clustering of unit-length pixel embeddings with a cosine (von Mises-Fisher) kernel.

This is the clustering UCN (Xiang et al., "Learning RGB-D Feature Embeddings for Unseen Object
Instance Segmentation", CoRL 2020) applies to its per-pixel embeddings, in NumPy:

1. seeds: ``num_seeds`` pixels chosen by farthest-point selection in the cosine distance
   d(a, b) = 0.5 * (1 - a . b), the first one at random;
2. hill climbing: each seed z moves ``max_iters`` times to the normalised kernel-weighted mean
   z <- normalise(sum_i exp(kappa * z . x_i) x_i) (the von Mises-Fisher kernel, kappa = 20);
3. merging: seeds closer than ``epsilon`` (0.04 = 2 alpha of UCN's training loss, alpha = 0.02)
   in d are linked, and each connected group of seeds is one cluster;
4. assignment: every pixel takes the cluster of its nearest climbed seed; the cluster with
   the most pixels is the background (label 0), the others are 1..K by decreasing size.

Four choices keep a 640x480 frame within a few tens of milliseconds on one core without
changing what UCN computes in practice. The density and the seeds come from a regular grid of at
most ``max_points`` pixels (UCN climbs on every pixel of the network output; a grid of a few
thousand points keeps every object wider than a few grid cells, and the same modes). Seeds that
come within ``merge_tolerance`` of each other while climbing move on as one (they would follow
the same path), so most of the 100 seeds stop costing anything after two or three iterations.
Pixels are assigned in blocks that stay in the cache: one matrix product against the distinct
climbed seeds, then one integer maximum that yields the arg-max (see :class:`_Nearest`); a
pixel's nearest seed is found without normalising its embedding, since the arg-max of z . x does
not depend on the length of x. Only every ``assign_row_step``-th row is assigned at every pixel;
a pixel of a row in between takes the cluster of the pixels above and below it when they agree
(as they do everywhere but next to a horizontal boundary or at an isolated noise pixel) and is
assigned itself otherwise. Step 3 takes the connected components of the epsilon-graph of the
seeds, where UCN labels the epsilon-ball of one seed after the other; the two differ only for
chains of seeds that are pairwise farther than epsilon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from rf_annotate_core.errors import ConfigError

_NOT_FINITE = 'embeddings hold NaN or infinite values; check the model output'
_MAX_TAGGED = 256  # most representatives whose rank fits in the low bits of a score


@dataclass(frozen=True)
class MeanShiftConfig:
    """Parameters of the cosine mean shift (defaults: UCN's test settings).

    Attributes:
        kappa: Concentration of the von Mises-Fisher kernel exp(kappa * cos).
        num_seeds: Seeds chosen by farthest-point selection.
        max_iters: Hill-climbing iterations of every seed.
        epsilon: Seeds closer than this in 0.5 * (1 - cos) belong to one cluster.
        max_points: Most pixels (on a regular grid) the density and the seeds are taken from.
        merge_tolerance: Seeds that come closer than this in 0.5 * (1 - cos) while climbing
            move on, and are assigned pixels, as one (a speed-up; 0 keeps every seed).
        assign_row_step: Pixels are assigned to their nearest climbed seed on every
            ``assign_row_step``-th row; a pixel of a row in between takes the cluster of the
            pixels above and below it when they agree, and is assigned itself otherwise
            (1 assigns every pixel).
        seed: Seed of the random choice of the first seed.
    """

    kappa: float = 20.0
    num_seeds: int = 100
    max_iters: int = 10
    epsilon: float = 0.04
    max_points: int = 2048
    merge_tolerance: float = 1e-3
    assign_row_step: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ('kappa', 'num_seeds', 'max_points', 'assign_row_step'):
            if not getattr(self, name) > 0:
                msg = f'MeanShiftConfig.{name} must be > 0, got {getattr(self, name)!r}'
                raise ConfigError(msg)
        if self.max_iters < 0:
            msg = f'MeanShiftConfig.max_iters must be >= 0, got {self.max_iters!r}'
            raise ConfigError(msg)
        if not 0.0 <= self.merge_tolerance <= self.epsilon <= 1.0:
            msg = ('MeanShiftConfig needs 0 <= merge_tolerance <= epsilon <= 1, got '
                   f'merge_tolerance={self.merge_tolerance!r}, epsilon={self.epsilon!r}')
            raise ConfigError(msg)


def cluster_embeddings(embeddings: NDArray[np.floating], *,
                       config: MeanShiftConfig | None = None) -> NDArray[np.int32]:
    """Cluster a (C, H, W) embedding image into instance labels with cosine mean shift.

    Args:
        embeddings: (C, H, W) per-pixel embeddings, C >= 1, ideally of unit length (the pixels
            the seeds and the density come from are normalised here; a pixel of length 0 joins
            the background).
        config: Mean shift parameters (default: UCN's).

    Returns:
        (H, W) int32 labels: 0 for the largest cluster (the background), 1..K for the others
        in order of decreasing size.

    Raises:
        ValueError: ``embeddings`` is not (C, H, W) or holds NaN or infinite values on a pixel
            that is scored (every pixel of an assigned row, and the pixels of a row in between
            whose neighbours above and below disagree).
    """
    cfg = config if config is not None else MeanShiftConfig()
    e = np.asarray(embeddings)
    if e.ndim != 3 or min(e.shape) < 1:
        msg = f'embeddings must be (C, H, W) with C, H, W >= 1, got shape {e.shape}'
        raise ValueError(msg)
    if e.dtype not in (np.float32, np.float64):
        e = e.astype(np.float32)
    sample = _unit_rows(_grid_sample(e, cfg.max_points))
    rng = np.random.default_rng(cfg.seed)
    seeds = _farthest_point_seeds(sample, cfg.num_seeds, int(rng.integers(sample.shape[0])))
    climbed = _climb(sample, seeds, cfg.kappa, cfg.max_iters, cfg.merge_tolerance)
    seed_cluster = _link(climbed, cfg.epsilon)
    keep, _ = _distinct(climbed, cfg.merge_tolerance)
    reps = climbed[keep].astype(np.float32)
    nearest = _assign(e.astype(np.float32, copy=False), reps, seed_cluster[keep],
                      cfg.assign_row_step)
    return _background_first(nearest, seed_cluster[keep], int(seed_cluster.max()) + 1)


def _grid_sample(e: NDArray[np.floating], max_points: int) -> NDArray[np.floating]:
    """(P, C) embeddings of a regular pixel grid with P <= ``max_points``."""
    c, h, w = e.shape
    step = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    while ((h + step - 1) // step) * ((w + step - 1) // step) > max_points:
        step += 1
    off_v, off_u = (h - 1) % step // 2, (w - 1) % step // 2
    grid = e[:, off_v::step, off_u::step]
    return np.ascontiguousarray(grid.reshape(c, -1).T)


def _unit_rows(x: NDArray[np.floating]) -> NDArray[np.floating]:
    if not np.all(np.isfinite(x)):
        raise ValueError(_NOT_FINITE)
    norm = np.sqrt(np.einsum('ij,ij->i', x, x))
    return x / np.maximum(norm, np.finfo(x.dtype).tiny)[:, None]


def _farthest_point_seeds(x: NDArray[np.floating], n: int, first: int) -> NDArray[np.floating]:
    """(n, C) rows of ``x`` (P, C): ``first``, then each time the row farthest from all chosen."""
    chosen = np.empty(n, dtype=np.intp)
    chosen[0] = first
    nearest = 0.5 * (1.0 - x @ x[first])
    for i in range(1, n):
        k = int(np.argmax(nearest))
        chosen[i] = k
        np.minimum(nearest, 0.5 * (1.0 - x @ x[k]), out=nearest)
    return x[chosen]


def _climb(x: NDArray[np.floating], z: NDArray[np.floating], kappa: float, iters: int,
           tolerance: float) -> NDArray[np.floating]:
    """Move the seeds ``z`` (S, C) ``iters`` times to their kernel-weighted mean of ``x`` (P, C).

    Seeds that come within ``tolerance`` of an earlier seed follow it from then on (they would
    climb the same way), so only the distinct ones are moved.
    """
    owner = np.arange(z.shape[0])
    moving = z
    for _ in range(iters):
        weights = moving @ x.T
        weights -= 1.0
        weights *= kappa
        np.exp(weights, out=weights)
        moving = _unit_rows(weights @ x)
        keep, follow = _distinct(moving, tolerance)
        owner = follow[owner]
        moving = moving[keep]
    return moving[owner]


def _link(z: NDArray[np.floating], epsilon: float) -> NDArray[np.intp]:
    """(S,) cluster of each seed: connected components of the graph d(z_a, z_b) <= epsilon."""
    close = 0.5 * (1.0 - z @ z.T) <= epsilon
    _, labels = connected_components(csr_matrix(close), directed=False)
    return labels.astype(np.intp)


def _distinct(z: NDArray[np.floating], tolerance: float,
              ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Rows of ``z`` (S, C) kept (none within ``tolerance`` of an earlier kept row) and, for
    every row, the position in the kept rows of the first kept row within ``tolerance``."""
    close = 0.5 * (1.0 - z @ z.T) <= tolerance
    follow = np.full(z.shape[0], -1, dtype=np.intp)
    keep: list[int] = []
    for i in range(z.shape[0]):
        if follow[i] < 0:
            follow[close[i] & (follow < 0)] = len(keep)
            follow[i] = len(keep)
            keep.append(i)
    return np.asarray(keep, dtype=np.intp), follow


class _Nearest:
    """Index of the nearest representative (largest dot product) of embedding columns.

    The arg-max over the K scores of a pixel is one integer maximum. A float32 score read as an
    int32 keeps its order among scores >= 0, and every negative score reads as a negative
    integer; the lowest ceil(log2 K) bits are replaced by the representative's rank (the first
    one highest), so the largest integer names the winner whenever the best score is >= 0.
    The few pixels whose best score is negative (an embedding pointing away from every
    representative) or not finite are scored again with a plain arg-max. Scores that differ by
    less than 2**ceil(log2 K) units in the last place (a few 1e-7 of a unit embedding) count
    as a tie, which goes to the first representative. K is padded to a multiple of 4 with
    copies of the first representative, which BLAS multiplies faster. Above 256
    representatives a plain arg-max is taken.
    """

    def __init__(self, reps: NDArray[np.float32]) -> None:
        self.k = reps.shape[0]
        pad = -self.k % 4
        self.reps = np.concatenate([reps, np.repeat(reps[:1], pad, axis=0)]) if pad else reps
        rank = np.concatenate([np.arange(self.k - 1, -1, -1), np.full(pad, self.k - 1)])
        self.rank = rank.astype(np.int32)[:, None]
        self.low = np.int32((1 << max(1, (self.k - 1).bit_length())) - 1)
        # The smallest tagged integer of +inf: anything at or above it is inf or NaN.
        self.not_finite = np.int32(np.float32(np.inf).view(np.int32) & ~self.low)

    def __call__(self, block: NDArray[np.float32], out: NDArray[np.int32]) -> None:
        """Write into ``out`` (..., N) the nearest representative of each column of ``block``
        (..., C, N).

        Raises:
            ValueError: A column holds NaN or infinite values.
        """
        scores = np.matmul(self.reps, block)
        if self.k > _MAX_TAGGED:
            self._exact(scores, out)
            return
        t = scores.view(np.int32)
        np.bitwise_and(t, ~self.low, out=t)
        np.bitwise_or(t, self.rank, out=t)
        np.max(t, axis=-2, out=out)
        odd = (out < 0) | (out >= self.not_finite)
        np.bitwise_and(out, self.low, out=out)
        np.subtract(np.int32(self.k - 1), out, out=out)
        if odd.any():  # score only those columns again (``scores`` now holds tagged bits)
            fixed = np.empty(int(odd.sum()), dtype=np.int32)
            self._exact(self.reps @ np.moveaxis(block, -2, -1)[odd].T, fixed)
            out[odd] = fixed

    def _exact(self, scores: NDArray[np.float32], out: NDArray[np.int32]) -> None:
        """Plain arg-max over axis -2 of ``scores`` into ``out``."""
        if not np.all(np.isfinite(scores)):
            raise ValueError(_NOT_FINITE)
        np.argmax(scores[..., :self.k, :], axis=-2, out=out)


def _assign(e: NDArray[np.float32], reps: NDArray[np.float32], rep_cluster: NDArray[np.intp],
            row_step: int, chunk: int = 16384) -> NDArray[np.int32]:
    """(H, W) position in ``reps`` (K, C) of the nearest representative of every pixel of the
    (C, H, W) embedding image ``e``.

    With ``row_step`` > 1 only every ``row_step``-th row and the last row are scored at every
    pixel. A pixel of a row in between takes the representative of the scored pixel above it
    when the scored pixels above and below it belong to one cluster, and is scored itself
    otherwise, so the rows in between cost a comparison except near horizontal boundaries.
    """
    c, h, w = e.shape
    nearest = _Nearest(reps)
    out = np.empty((h, w), dtype=np.int32)
    if row_step <= 1:
        flat, labels = e.reshape(c, h * w), out.reshape(h * w)
        for start in range(0, h * w, chunk):
            nearest(flat[:, start:start + chunk], labels[start:start + chunk])
        return out
    scored = np.arange(0, h, row_step)
    group = max(1, chunk // w)
    by_row, out_rows = e[:, ::row_step, :].transpose(1, 0, 2), out[::row_step]
    for start in range(0, scored.size, group):
        nearest(by_row[start:start + group], out_rows[start:start + group])
    if scored[-1] != h - 1:
        nearest(e[:, h - 1, :], out[h - 1])
        scored = np.append(scored, h - 1)
    _fill_between(e, out, nearest, rep_cluster, scored)
    return out


def _fill_between(e: NDArray[np.float32], out: NDArray[np.int32], nearest: _Nearest,
                  rep_cluster: NDArray[np.intp], scored: NDArray[np.intp]) -> None:
    """Fill the rows of ``out`` not in ``scored`` (sorted, with the first and last row)."""
    c, h, w = e.shape
    between = np.setdiff1d(np.arange(h), scored)
    if between.size == 0:
        return
    after = np.searchsorted(scored, between)
    above, below = out[scored[after - 1]], out[scored[after]]
    out[between] = above
    flat = np.flatnonzero(above != below)
    flat = flat[rep_cluster[above.reshape(-1)[flat]] != rep_cluster[below.reshape(-1)[flat]]]
    if flat.size:
        flat = between[flat // w] * w + flat % w
        picked = np.empty(flat.size, dtype=np.int32)
        nearest(e.reshape(c, h * w)[:, flat], picked)
        out.reshape(h * w)[flat] = picked


def _background_first(nearest: NDArray[np.int32], rep_cluster: NDArray[np.intp],
                      n: int) -> NDArray[np.int32]:
    """Labels from each pixel's representative: the largest of the ``n`` clusters is 0, the
    rest 1..K by decreasing size."""
    per_rep = np.bincount(nearest.reshape(-1), minlength=rep_cluster.size)
    size = np.bincount(rep_cluster, weights=per_rep, minlength=n)
    order = np.argsort(-size, kind='stable')
    lut = np.zeros(n, dtype=np.int32)
    lut[order] = np.arange(n, dtype=np.int32)
    return np.take(lut[rep_cluster], nearest)
