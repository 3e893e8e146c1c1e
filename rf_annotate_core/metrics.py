"""Evaluation metrics of the paper's Experiments section, as pure functions on arrays.

Frame level: mask overlap precision / recall / F and boundary overlap precision / recall / F
(boundary pixels matched within a tolerance, the DAVIS / Berkeley boundary measure), and
Recall@.75. Scene level: instance recall and matching precision.

Conventions for empty masks (the same for boundaries):

* both empty: nothing to score, the functions return None and callers skip the sample;
* prediction empty, ground truth not: precision 0, recall 0, F 0. (DAVIS counts the empty
  prediction's precision as 1; here a missing label is a plain failure so that averaging
  precision over objects does not reward labelling nothing);
* prediction not empty, ground truth empty: precision 0, recall 1 (nothing to recall), F 0.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Hashable, Iterable, Mapping
from typing import NamedTuple, TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from rf_annotate_core.errors import ConfigError

BOUNDARY_TOLERANCE_FRACTION = 0.008
"""Default boundary tolerance as a share of the image diagonal (DAVIS): 7 px at 640x480."""

RECALL_THRESHOLD = 0.75
"""The F threshold of the paper's Recall@.75."""

TrackT = TypeVar('TrackT', bound=Hashable)
ObjT = TypeVar('ObjT', bound=Hashable)


class PRF(NamedTuple):
    """Precision, recall and F-measure (harmonic mean), each in [0, 1]."""

    precision: float
    recall: float
    f: float


def _f(precision: float, recall: float) -> float:
    total = precision + recall
    return 0.0 if total <= 0 else 2.0 * precision * recall / total


def _check_pair(pred: NDArray[np.bool_], gt: NDArray[np.bool_]) -> tuple[NDArray[np.bool_], ...]:
    p = np.asarray(pred, dtype=bool)
    g = np.asarray(gt, dtype=bool)
    if p.shape != g.shape or p.ndim != 2:
        msg = f'masks must be (H, W) of equal shape, got {p.shape} and {g.shape}'
        raise ConfigError(msg)
    return p, g


def _prf_from_counts(hit_pred: int, n_pred: int, hit_gt: int, n_gt: int) -> PRF | None:
    if n_pred == 0 and n_gt == 0:
        return None
    if n_pred == 0:
        return PRF(0.0, 0.0, 0.0)
    if n_gt == 0:
        return PRF(0.0, 1.0, 0.0)
    precision, recall = hit_pred / n_pred, hit_gt / n_gt
    return PRF(precision, recall, _f(precision, recall))


def mask_prf(pred: NDArray[np.bool_], gt: NDArray[np.bool_]) -> PRF | None:
    """Pixel-wise mask overlap: precision |P & G| / |P|, recall |P & G| / |G|, F.

    Args:
        pred: (H, W) predicted mask.
        gt: (H, W) ground-truth mask.

    Returns:
        The scores, or None when both masks are empty (see the module's conventions).
    """
    p, g = _check_pair(pred, gt)
    inter = int(np.count_nonzero(p & g))
    return _prf_from_counts(inter, int(p.sum()), inter, int(g.sum()))


def default_boundary_tolerance(shape: tuple[int, ...]) -> int:
    """DAVIS's tolerance: ceil(0.008 * image diagonal) pixels, at least 1 (7 at 640x480)."""
    diagonal = math.hypot(shape[0], shape[1])
    return max(1, math.ceil(BOUNDARY_TOLERANCE_FRACTION * diagonal))


def boundary(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Inner boundary of a mask: its pixels with an 8-neighbour outside the mask.

    The image border does not count as a boundary (the object continues out of view).
    """
    m = np.asarray(mask, dtype=bool)
    inner = ndimage.binary_erosion(m, structure=np.ones((3, 3), dtype=bool), border_value=1)
    return np.asarray(m & ~inner, dtype=bool)


def _crop_to_content(a: NDArray[np.bool_], b: NDArray[np.bool_], margin: int,
                     ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Both masks cut to the bounding box of their union plus ``margin`` px (within the image).

    Boundaries and the distances between them do not change: every boundary pixel lies in
    the box, and the box edge is either the image border or a margin of background.
    """
    union = a | b
    rows = np.flatnonzero(union.any(axis=1))
    cols = np.flatnonzero(union.any(axis=0))
    if rows.size == 0:
        return a, b
    r0, r1 = max(rows[0] - margin, 0), min(rows[-1] + margin + 1, a.shape[0])
    c0, c1 = max(cols[0] - margin, 0), min(cols[-1] + margin + 1, a.shape[1])
    return a[r0:r1, c0:c1], b[r0:r1, c0:c1]


def _within(points: NDArray[np.bool_], targets: NDArray[np.bool_], tolerance: float) -> int:
    """How many ``points`` lie within ``tolerance`` px (Euclidean) of a ``targets`` pixel."""
    if not points.any() or not targets.any():
        return 0
    distance = ndimage.distance_transform_edt(~targets)
    return int(np.count_nonzero(distance[points] <= tolerance))


def boundary_prf(pred: NDArray[np.bool_], gt: NDArray[np.bool_],
                 tolerance_px: float | None = None) -> PRF | None:
    """Boundary overlap (DAVIS / Berkeley boundary measure).

    Precision: share of predicted boundary pixels within ``tolerance_px`` (Euclidean) of a
    ground-truth boundary pixel; recall: share of ground-truth boundary pixels within it of a
    predicted one. Boundaries as in :func:`boundary`.

    Args:
        pred: (H, W) predicted mask.
        gt: (H, W) ground-truth mask.
        tolerance_px: Match distance (px); default :func:`default_boundary_tolerance`.

    Returns:
        The scores, or None when both boundaries are empty.
    """
    p, g = _check_pair(pred, gt)
    tol = default_boundary_tolerance(p.shape) if tolerance_px is None else float(tolerance_px)
    if tol < 0:
        msg = f'tolerance_px must be >= 0, got {tolerance_px}'
        raise ConfigError(msg)
    p, g = _crop_to_content(p, g, margin=2)
    bp, bg = boundary(p), boundary(g)
    return _prf_from_counts(_within(bp, bg, tol), int(bp.sum()),
                            _within(bg, bp, tol), int(bg.sum()))


def recall_at(f_values: Iterable[float | None], threshold: float = RECALL_THRESHOLD) -> float:
    """Share of F values >= ``threshold`` (the paper's Recall@.75); None and NaN are skipped.

    Returns:
        The share in [0, 1], NaN when no value is left.
    """
    values = np.array([v for v in f_values if v is not None], dtype=np.float64)
    values = values[np.isfinite(values)]
    return float(np.mean(values >= threshold)) if values.size else float('nan')


def majority_owner(counts: Mapping[TrackT, Mapping[ObjT, int]], *, background: ObjT,
                   min_purity: float = 0.5) -> dict[TrackT, ObjT | None]:
    """The object each track mainly lies on.

    Args:
        counts: Track -> (object -> pixels of the track on that object), background included.
        background: The object key of the background.
        min_purity: Least share of the track's pixels the owner must hold.

    Returns:
        Track -> owning object, or None when the largest share is background or below
        ``min_purity``.
    """
    owners: dict[TrackT, ObjT | None] = {}
    for track, per_object in counts.items():
        total = sum(per_object.values())
        if total <= 0:
            owners[track] = None
            continue
        best = max(per_object, key=lambda o: per_object[o])
        pure = per_object[best] / total >= min_purity
        owners[track] = best if pure and best != background else None
    return owners


def registered_objects(track_owner: Mapping[TrackT, ObjT | None],
                       tagged_objects: Collection[ObjT]) -> set[ObjT]:
    """Tagged objects registered correctly and unambiguously: owned by exactly one track."""
    owned: dict[ObjT, int] = {}
    for obj in track_owner.values():
        if obj is not None:
            owned[obj] = owned.get(obj, 0) + 1
    return {obj for obj in tagged_objects if owned.get(obj, 0) == 1}


def instance_recall(track_owner: Mapping[TrackT, ObjT | None],
                    tagged_objects: Collection[ObjT]) -> float:
    """Share of tagged objects registered as exactly one track; NaN without tagged objects."""
    if not tagged_objects:
        return float('nan')
    return len(registered_objects(track_owner, tagged_objects)) / len(set(tagged_objects))


def correct_assignments(assignments: Mapping[str, TrackT], epc_object: Mapping[str, ObjT | None],
                        track_owner: Mapping[TrackT, ObjT | None]) -> int:
    """How many tag -> track assignments put the tag on the track of the tag's object.

    An EPC without an object (a distractor tag, or unknown) is never correct, nor is a track
    without an owner.
    """
    hits = 0
    for epc, track in assignments.items():
        obj = epc_object.get(epc)
        hits += obj is not None and track_owner.get(track) == obj
    return hits


def matching_precision(assignments: Mapping[str, TrackT], epc_object: Mapping[str, ObjT | None],
                       track_owner: Mapping[TrackT, ObjT | None]) -> float:
    """Correct assignments / assignments made (see :func:`correct_assignments`); NaN if none."""
    if not assignments:
        return float('nan')
    return correct_assignments(assignments, epc_object, track_owner) / len(assignments)
