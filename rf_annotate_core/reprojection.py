"""Label reprojection (paper III-D): give every frame's instances the label of their track.

For frame I_t, each instance of P_t is compared with each registered instance of G (the final
tracks) by Chamfer distance and takes the best match's label; painting the frame's segmentation
with those labels gives the labelled image. The distance is one-sided, instance -> track, as a
trimmed mean (see :mod:`rf_annotate_core.registration`): a frame sees only the near side of an
object whose track holds every side.

Extension: an instance that the registration itself matched to a final track, alone in its
frame (its centroid is that track's centroid in the frame), keeps that track where it lies
within the distance, whatever other track lies nearer. A track that took a segment of two
touching objects in a few frames holds both objects' surfaces, and explains a segment of
either as well as the object's own track does; the registration, which followed each
track frame by frame, knows which one the segment belonged to.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.registration import (
    FrameInstance,
    SpatialIndex,
    Track,
    box_gaps,
    nearest_distances,
    trimmed_chamfer,
)
from rf_annotate_core.segmentation.cues import bounding_box, filled_holes
from rf_annotate_core.types import FloatArray

_UINT16_MAX = 65535
_SAME_CENTROID_M = 1e-6
"""Centroids closer than this (m, in every axis) are one instance's."""
_COVERED_SHARE = 0.8
"""An instance that no track explains alone is split among the tracks that hold at least
this share of its points together."""


class Reprojector:
    """Labels frame instances with their track (paper III-D); track indexes are built once.

    Args:
        tracks: Final tracks (the instances of G).
        max_distance_m: An instance farther than this from every track gets 0 (m).
        trim: Share of the largest nearest-neighbour distances ignored, in [0, 1).
        index: Builds the nearest-neighbour index of a track cloud (KD-tree by default).
        follow_registration: An instance that the registration matched to one of the tracks
            (alone in its frame: :meth:`registered_track`) keeps it where it lies within
            ``max_distance_m`` (module docs); False compares every track alone.
    """

    def __init__(self, tracks: list[Track], *, max_distance_m: float = 0.02, trim: float = 0.1,
                 index: Callable[[FloatArray], SpatialIndex] = cKDTree,
                 follow_registration: bool = True) -> None:
        if not max_distance_m > 0 or not 0.0 <= trim < 1.0:
            msg = (f'Reprojection needs max_distance_m > 0 and trim in [0, 1), got '
                   f'{max_distance_m!r} and {trim!r}')
            raise ConfigError(msg)
        self.max_distance_m = max_distance_m
        self.trim = trim
        self._tracks = [t for t in tracks if t.points.size]
        self._lo = np.array([t.points.min(axis=0) for t in self._tracks]).reshape(-1, 3)
        self._hi = np.array([t.points.max(axis=0) for t in self._tracks]).reshape(-1, 3)
        self._trees = [index(t.points) for t in self._tracks]
        # frame index -> (track position, the track's centroid in that frame)
        self._seen_in: dict[int, list[tuple[int, FloatArray]]] = {}
        if follow_registration:
            for i, t in enumerate(self._tracks):
                for f, c in zip(t.frame_indices.tolist(), t.frame_centroids):
                    self._seen_in.setdefault(int(f), []).append((i, c))

    def registered_track(self, inst: FrameInstance) -> int | None:
        """Position among the tracks of the one whose centroid in the instance's frame is the
        instance's own (to 1 um): the track the registration matched it to, alone in its
        frame (the centroid of several instances matched together is none of theirs); None
        where there is no such track, or more than one."""
        hits = [i for i, c in self._seen_in.get(int(inst.frame_index), ())
                if float(np.abs(c - inst.centroid).max()) <= _SAME_CENTROID_M]
        return hits[0] if len(hits) == 1 else None

    def assign(self, instances: list[FrameInstance]) -> dict[int, int]:
        """Frame label -> track id of one frame's instances, 0 where no track is close
        enough; several instances may map to one track (an object split by an occluder)."""
        out: dict[int, int] = {}
        for inst in instances:
            best, best_id = self.max_distance_m, 0
            mine = self.registered_track(inst) if inst.points_world.size else None
            if mine is not None and trimmed_chamfer(
                    inst.points_world, self._trees[mine], self.trim,
                    2 * self.max_distance_m) < self.max_distance_m:
                out[inst.label] = self._tracks[mine].track_id
                continue
            if inst.points_world.size:
                lo, hi = inst.points_world.min(axis=0), inst.points_world.max(axis=0)
                gaps = box_gaps(lo, hi, self._lo, self._hi).tolist()
                for track, tree, gap in zip(self._tracks, self._trees, gaps):
                    if gap >= best:
                        continue
                    d = trimmed_chamfer(inst.points_world, tree, self.trim,
                                        2 * self.max_distance_m)
                    if d < best:
                        best, best_id = d, track.track_id
            out[inst.label] = best_id
        return out

    def sample_tracks(self, inst: FrameInstance, track_id: int, *, within_m: float,
                      off_own_m: float) -> NDArray[np.int64]:
        """(n,) the track of each of the instance's points: for a point at least
        ``off_own_m`` from track ``track_id`` (the instance's own), the nearest other track
        within ``within_m`` of it; else ``track_id``."""
        pts = inst.points_world
        out = np.full(pts.shape[0], track_id, dtype=np.int64)
        if not pts.size:
            return out
        own = [i for i, t in enumerate(self._tracks) if t.track_id == track_id]
        if own:
            away = nearest_distances(pts, self._trees[own[0]], off_own_m) >= off_own_m
        else:
            away = np.ones(pts.shape[0], dtype=bool)
        if not away.any():
            return out
        far = pts[away]
        best = np.full(far.shape[0], within_m)
        got = np.full(far.shape[0], track_id, dtype=np.int64)
        gaps = box_gaps(far.min(axis=0), far.max(axis=0), self._lo, self._hi)
        for track, tree, gap in zip(self._tracks, self._trees, gaps.tolist()):
            if gap >= within_m or track.track_id == track_id:
                continue
            d = nearest_distances(far, tree, within_m)
            closer = d < best
            best[closer], got[closer] = d[closer], track.track_id
        out[away] = got
        return out


def assign_instances_to_tracks(instances: list[FrameInstance], tracks: list[Track], *,
                               max_distance_m: float = 0.02, trim: float = 0.1,
                               index: Callable[[FloatArray], SpatialIndex] = cKDTree,
                               ) -> dict[int, int]:
    """Track of each frame instance by trimmed one-sided Chamfer distance.

    Args:
        instances: Instances of one frame (their ``points_world``).
        tracks: Final tracks (the instances of G).
        max_distance_m: An instance farther than this from every track gets 0 (m).
        trim: Share of the largest nearest-neighbour distances ignored, in [0, 1).
        index: Builds the nearest-neighbour index of a track cloud (KD-tree by default).

    Returns:
        Frame label -> track id, 0 where no track is close enough. Several instances may map
        to one track (an object split by an occluder). For many frames, build one
        :class:`Reprojector` instead.
    """
    return Reprojector(tracks, max_distance_m=max_distance_m, trim=trim,
                       index=index).assign(instances)


def split_mixed(seg_labels: NDArray[np.integer], instances: list[FrameInstance],
                track_of_label: Mapping[int, int], reprojector: Reprojector, *,
                within_m: float, off_own_m: float, min_share: float, min_points: int,
                ) -> tuple[NDArray[np.uint16], dict[int, int]]:
    """Split the frame instances that straddle two tracks (one segment over two touching
    objects in this frame, while the tracks keep them apart) along the tracks.

    An instance is split where at least ``min_share`` of its points, and ``min_points``, lie
    at least ``off_own_m`` from its own track and within ``within_m`` of another; each of its
    pixels then takes the track of the nearest of its points in the image (their
    ``pixels_uv``; an instance without them is left whole), the pixels of each other track a
    new label. An instance on no track (0 in ``track_of_label``: none within the
    reprojection distance of all of it, as where a segment joined three objects) is split so
    where two or more tracks, each holding ``min_share`` and ``min_points`` of its points,
    together hold ``_COVERED_SHARE`` (80 %) of them; its other pixels stay unlabelled.

    Returns:
        The segmentation labels and the label -> track map, both unchanged where nothing
        straddles.
    """
    out, tracks = None, dict(track_of_label)
    next_label = int(seg_labels.max(initial=0)) + 1
    for inst in instances:
        own = track_of_label.get(inst.label, 0)
        if inst.pixels_uv is None or inst.points_world.shape[0] < min_points:
            continue
        per = reprojector.sample_tracks(inst, own, within_m=within_m, off_own_m=off_own_m)
        others, counts = np.unique(per[per != own], return_counts=True)
        keep = (counts >= min_points) & (counts >= min_share * per.size)
        if own == 0 and (np.count_nonzero(keep) < 2
                         or np.count_nonzero(per) < _COVERED_SHARE * per.size):
            continue  # no track near it alone: split only where several cover it together
        if not keep.any() or next_label + len(others) > _UINT16_MAX:
            continue
        if out is None:
            out = np.array(seg_labels, dtype=np.uint16)
        rows, cols = np.nonzero(out == inst.label)
        seen = np.isfinite(inst.pixels_uv).all(axis=1)
        if rows.size == 0 or not seen.any():
            continue
        nearest = cKDTree(inst.pixels_uv[seen]).query(np.stack([cols, rows], axis=1))[1]
        got = per[seen][nearest]
        for other in others[keep].tolist():
            hit = got == other
            if hit.any():
                out[rows[hit], cols[hit]] = next_label
                tracks[next_label] = other
                next_label += 1
    return (np.asarray(seg_labels, dtype=np.uint16) if out is None else out), tracks


def fill_enclosed(seg_labels: NDArray[np.uint16]) -> NDArray[np.uint16]:
    """``seg_labels`` with each unlabelled pixel that the segments together enclose (no
    4-connected path of unlabelled pixels to the image's edge) given the label of the
    nearest labelled pixel (chessboard distance); the input itself where nothing is enclosed.

    Only the segments' bounding box is looked at: with a pixel of margin, every unlabelled
    pixel outside it reaches the edge.
    """
    box = bounding_box(seg_labels > 0, pad=1)
    if box is None:
        return seg_labels
    sub = seg_labels[box]
    empty = sub == 0
    holes = filled_holes(~empty)
    holes &= empty
    inner = bounding_box(holes, pad=1)
    if inner is None:
        return seg_labels
    _, (iy, ix) = ndimage.distance_transform_cdt(empty[inner], metric='chessboard',
                                                 return_indices=True)
    at = holes[inner]
    out = seg_labels.copy()
    out[box][inner][at] = sub[inner][iy[at], ix[at]]
    return out


def paint_epc_labels(seg_labels: NDArray[np.integer], track_of_label: Mapping[int, int],
                     label_of_track: Mapping[int, int]) -> NDArray[np.uint16]:
    """(H, W) EPC labels of a frame (0 = unlabelled): each segment painted with the label of
    its track (``track_of_label``: segmentation id -> track id; ``label_of_track``: track id
    -> EPC label, tracks without a tag absent)."""
    return paint_labels(seg_labels, {inst: label_of_track.get(tid, 0)
                                     for inst, tid in track_of_label.items()})


def paint_labels(seg_labels: NDArray[np.integer], label_to_value: Mapping[int, int],
                 ) -> NDArray[np.uint16]:
    """Replace segmentation ids by output values with one lookup table.

    Args:
        seg_labels: (H, W) non-negative segmentation ids (0 background).
        label_to_value: Segmentation id -> output value in 0..65535; ids not in it become 0.

    Returns:
        (H, W) uint16 image of output values (0 = unlabelled).
    """
    seg = np.asarray(seg_labels)
    if seg.size and seg.dtype.kind != 'u' and int(seg.min()) < 0:
        msg = f'paint_labels: segmentation ids must be >= 0, got {int(seg.min())}'
        raise ConfigError(msg)
    bad = {k: v for k, v in label_to_value.items() if not 0 <= int(v) <= _UINT16_MAX or k < 0}
    if bad:
        msg = f'paint_labels: ids must be >= 0 and values in 0..65535, got {bad}'
        raise ConfigError(msg)
    top = max([int(seg.max()) if seg.size else 0, *label_to_value.keys(), 0])
    lut = np.zeros(top + 1, dtype=np.uint16)
    for k, v in label_to_value.items():
        lut[int(k)] = int(v)
    return np.take(lut, seg)  # a plain gather: about half the time of lut[seg]
