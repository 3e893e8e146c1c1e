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

Three choices keep a 640x480 frame within a few tens of milliseconds on one core without
changing what UCN computes in practice. The density and the seeds come from a regular grid of at
most ``max_points`` pixels (UCN climbs on every pixel of the network output; a grid of a few
thousand points keeps every object wider than a few grid cells, and the same modes). Seeds that
come within ``merge_tolerance`` of each other while climbing move on as one (they would follow
the same path), so most of the 100 seeds stop costing anything after two or three iterations,
and every pixel is finally assigned with one matrix product against the distinct climbed seeds,
in cache-sized chunks; a pixel's nearest seed is found without normalising the pixel's
embedding, since the arg-max of z . x does not depend on the length of x. Step 3 takes the
connected components of the epsilon-graph of the seeds, where UCN labels the epsilon-ball of
one seed after the other; the two differ only for chains of seeds that are pairwise farther
than epsilon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from rf_annotate_core.errors import ConfigError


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
        seed: Seed of the random choice of the first seed.
    """

    kappa: float = 20.0
    num_seeds: int = 100
    max_iters: int = 10
    epsilon: float = 0.04
    max_points: int = 2048
    merge_tolerance: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ('kappa', 'num_seeds', 'max_points'):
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
        ValueError: ``embeddings`` is not (C, H, W) or holds NaN or infinite values.
    """
    cfg = config if config is not None else MeanShiftConfig()
    e = np.asarray(embeddings)
    if e.ndim != 3 or min(e.shape) < 1:
        msg = f'embeddings must be (C, H, W) with C, H, W >= 1, got shape {e.shape}'
        raise ValueError(msg)
    if e.dtype not in (np.float32, np.float64):
        e = e.astype(np.float32)
    c, h, w = e.shape
    sample = _unit_rows(_grid_sample(e, cfg.max_points))
    rng = np.random.default_rng(cfg.seed)
    seeds = _farthest_point_seeds(sample, cfg.num_seeds, int(rng.integers(sample.shape[0])))
    climbed = _climb(sample, seeds, cfg.kappa, cfg.max_iters, cfg.merge_tolerance)
    seed_cluster = _link(climbed, cfg.epsilon)
    keep, _ = _distinct(climbed, cfg.merge_tolerance)
    reps = climbed[keep].astype(np.float32)
    pixels = e.reshape(c, h * w).astype(np.float32, copy=False)
    cluster = _assign(pixels, reps, seed_cluster[keep])
    return _background_first(cluster, int(seed_cluster.max()) + 1).reshape(h, w)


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
        msg = 'embeddings hold NaN or infinite values; check the model output'
        raise ValueError(msg)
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


def _assign(pixels: NDArray[np.float32], reps: NDArray[np.float32],
            rep_cluster: NDArray[np.intp], chunk: int = 16384) -> NDArray[np.intp]:
    """(N,) cluster of the nearest representative of every pixel column of ``pixels`` (C, N).

    The scores of ``chunk`` pixels at a time stay in the cache while their arg-max is taken
    (ties go to the first representative).

    Raises:
        ValueError: A pixel's embedding holds NaN or infinite values.
    """
    k, n = reps.shape[0], pixels.shape[1]
    out = np.empty(n, dtype=np.intp)
    scores = np.empty((k, min(chunk, n)), dtype=np.float32)
    best = np.empty(scores.shape[1], dtype=np.float32)
    hit = np.empty(scores.shape[1], dtype=bool)
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        w = stop - start
        s, b, h, o = scores[:, :w], best[:w], hit[:w], out[start:stop]
        np.matmul(reps, pixels[:, start:stop], out=s)
        np.max(s, axis=0, out=b)
        if not np.all(np.isfinite(b)):
            msg = 'embeddings hold NaN or infinite values; check the model output'
            raise ValueError(msg)
        o.fill(rep_cluster[0])
        for row in range(k - 1, 0, -1):
            np.equal(s[row], b, out=h)
            np.copyto(o, rep_cluster[row], where=h)
    return out


def _background_first(cluster: NDArray[np.intp], n: int) -> NDArray[np.int32]:
    """Labels with the largest cluster as 0 and the rest 1..K by decreasing size."""
    size = np.bincount(cluster, minlength=n)
    order = np.argsort(-size, kind='stable')
    lut = np.zeros(n, dtype=np.int32)
    lut[order] = np.arange(n, dtype=np.int32)
    return lut[cluster]
