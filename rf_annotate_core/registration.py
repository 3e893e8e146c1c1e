"""Instance registration (paper III-A): per-frame instances -> globally consistent object tracks.

Each segmented frame I_t is back-projected with the intrinsics K into a point cloud P_t and moved
into the world with the camera pose C_t; every labelled region of P_t is a frame instance. The
registrar keeps the instance candidates X-hat: each is an aggregate, voxel-downsampled world
cloud. A frame instance is matched to a candidate when their Chamfer distance is under a
threshold, and then its points are added to the candidate; an instance that matches nothing
starts a new candidate. Candidates seen in too small a fraction of the frames where they should
have been visible are pruned (spurious segments caused by depth noise), candidates describing
the same object are merged, and what remains is the final instance list X (the tracks). The
union of the track clouds is the registered scene G.

Partial views. A frame shows only the side of an object facing the camera while a candidate
accumulates every side seen so far, so the plain symmetric Chamfer distance between them is
dominated by the unseen sides. The registrar therefore measures both directions separately,
each as a trimmed mean of nearest-neighbour distances (the largest ``chamfer_trim`` share is
ignored, so segmentation bleeding and newly revealed surface do not dominate):

* forward, instance -> candidate: every instance point should lie on the candidate's surface;
* reverse, candidate -> instance, over only the candidate points that should be visible in this
  frame (inside the image, in front of the camera, within the depth cut-off and not behind the
  observed depth, which also removes the candidate's far side).

An instance and a candidate *match* when both are under ``chamfer_threshold_m`` (one-to-one per
frame, by the Hungarian method on the larger of the two). An instance that matches no candidate
but whose forward distance is small is a *part* of a candidate (an object split by an occluder,
or a partial segment) and is added to the closest such candidate. Anything else starts a new
candidate.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.spatial import ConvexHull, QhullError, cKDTree

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import apply, backproject, invert, project
from rf_annotate_core.joints import frame_joints
from rf_annotate_core.types import CameraIntrinsics, FloatArray, RGBDFrame

_INF = float('inf')


class BruteForceIndex:
    """Exact nearest neighbours by exhaustive search, with the part of cKDTree's interface
    the registrar uses (``n``, ``data``, ``mins``, ``maxes``, ``query``)."""

    _CHUNK = 256

    def __init__(self, points: NDArray[np.floating]) -> None:
        self.data = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.n = int(self.data.shape[0])
        self.mins = self.data.min(axis=0) if self.n else np.zeros(3)
        self.maxes = self.data.max(axis=0) if self.n else np.zeros(3)
        self._sq = np.einsum('ij,ij->i', self.data, self.data)

    def query(self, x: NDArray[np.floating], k: int = 1, *, distance_upper_bound: float = _INF,
              ) -> tuple[FloatArray, NDArray[np.int64]]:
        """Distance to and index of the nearest point of each query point (k = 1 only);
        inf and ``n`` beyond ``distance_upper_bound``, as cKDTree."""
        if k != 1:
            msg = f'BruteForceIndex.query supports k = 1 only, got {k}'
            raise ConfigError(msg)
        q = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        dist = np.full(q.shape[0], _INF)
        idx = np.full(q.shape[0], self.n, dtype=np.int64)
        if self.n == 0:
            return dist, idx
        for a in range(0, q.shape[0], self._CHUNK):
            block = q[a:a + self._CHUNK]
            d2 = (np.einsum('ij,ij->i', block, block)[:, None] + self._sq[None, :]
                  - 2.0 * block @ self.data.T)
            best = np.argmin(d2, axis=1)
            # recompute the winners exactly (the expansion above loses digits)
            exact = np.linalg.norm(block - self.data[best], axis=1)
            near = exact <= distance_upper_bound
            dist[a:a + block.shape[0]] = np.where(near, exact, _INF)
            idx[a:a + block.shape[0]] = np.where(near, best, self.n)
        return dist, idx


SpatialIndex: TypeAlias = 'cKDTree | BruteForceIndex'


@dataclass(frozen=True)
class RegistrationConfig:
    """Parameters of instance registration (paper III-A); lengths in m.

    Attributes:
        depth_cutoff_m: Depth beyond this is not back-projected into P_t (the paper: 1.5 m).
        voxel_size_m: Voxel edge of the downsampling of instance and candidate clouds.
        max_points_per_instance: Cap on the points of one frame instance after downsampling.
        max_track_points: Cap on the points of one candidate cloud in X-hat.
        min_instance_pixels: Labelled regions with fewer pixels are not instances.
        pixel_stride: Only every ``pixel_stride``-th pixel along rows and columns is
            back-projected (the voxel grid is coarser than the pixels anyway) ...
        max_sample_rows: ... and at most this many rows: the stride grows with the image
            (4 at 480 rows), so the cost per frame does not depend on the camera resolution;
            0 = ``pixel_stride`` only.
        chamfer_threshold_m: A frame instance matches a candidate of X-hat when its Chamfer
            distances to it (both directions, see the module docs) are below this.
        chamfer_trim: Share of the largest nearest-neighbour distances left out of each
            trimmed-mean Chamfer distance, in [0, 1).
        chamfer_samples: Query points drawn from a cloud to estimate a Chamfer distance.
        inlier_distance_m: A point this close to a cloud lies on it.
        min_inlier_fraction: A match also needs this share of the instance's points on the
            candidate (the rest may be newly revealed surface) ...
        max_conflict_fraction: ... at most this share on another candidate but not on this
            one (an instance joining two known objects is no match for either) ...
        min_reverse_inlier_fraction: ... and this share of the candidate's visible points on
            the instance.
        min_part_inlier_fraction: An instance that matches no candidate is added to one as a
            part of it when this share of its points lies on it (and few on others): of the
            candidates holding most of its points, the one whose visible points it covers most
            (one that also holds a neighbour covers less); also the share that makes a final
            candidate lie on another one.
        min_visible_fraction: Candidates of X-hat seen in less than this share of the frames in
            which they should have been visible are pruned from X.
        min_seen_frames: Candidates seen in fewer frames are pruned from X.
        visible_point_fraction: A candidate should have been visible in a frame when at least
            this share of its points project into the image, in front of the camera, within
            the depth cut-off and not behind the observed depth.
        occlusion_margin_m: A candidate point more than this behind the observed depth at its
            pixel is hidden (by another object or by its own near side).
        merge_threshold_m: Two final candidates whose Chamfer distance (or, for a candidate
            lying on another one's surface, one-sided distance) is below this are one object.
        handover_overlap: Two final candidates that share at least this share of the smaller
            one's points ...
        handover_max_together: ... and were seen in the same frame in at most this share of
            the frames of the less seen one are one object whose candidate was started again.
        enclosed_fraction: A final candidate with at least this share of its points inside a
            larger one's convex hull (give or take enclosed_tolerance_m) ...
        enclosed_tolerance_m: ... (m) ...
        enclosed_max_seen: ... and seen in at most this share of the other's frames is a
            fragment of it (solid objects do not overlap): a piece of a face that only showed
            beside an occluder, or a side only seen from a few places.
        beside_together: A final candidate lying on a larger one's surface that was seen as an
            instance of its own beside it in at least this share of its frames ...
        beside_seen: ... and in at least this share as many frames as the larger one is
            another object, not a fragment: a neighbour that the larger one took in where the
            two were segmented as one; neither is merged or dropped. 0 turns this off.
        restart_share: A larger candidate with parts on its surface that were seen more often
            than it is dropped as several objects segmented as one, unless the most seen part
            covers at least this share of its points: then it is that object seen again after
            it was lost, and the parts are merged into it.
        join_pieces: After the first matching, merge tracks whose segments meet on one smooth
            convex surface (:mod:`rf_annotate_core.joints`) in at least ``join_min_share`` of
            the frames where both were seen, and in at least ``join_min_together`` frames:
            pieces of one object that the segmenter cut apart (along printed artwork) in
            every view; never two that both carry a tag (two boxes standing flush look like
            one printed face), then match again (:func:`join_pieces`).
        join_min_share: With ``join_pieces``: the share of the frames where two final
            candidates were both seen in which their segments must be joined to merge them.
        join_min_together: With ``join_pieces``: the frames two final candidates must have
            been seen together in to be merged.
        drop_after_frames: A candidate seen in fewer than ``min_seen_frames`` frames and missed
            in this many frames where it should have been visible is forgotten while streaming
            (it could no longer reach ``min_visible_fraction``); 0 keeps every candidate.
        exclusive_clouds: A candidate takes into its cloud only the points of a matched
            instance that lie on no other established candidate, or on it as well: where the
            segmenter joined two objects in a frame (a box and the box on it), the part of the
            other object does not become this candidate's surface, which would pull its
            profile towards the other's and let more of the other's segments match it later.
            Checked only where the instance's sample had points on another established
            candidate (its conflict, below ``max_conflict_fraction``, was not 0).
        one_instance_while_young: A candidate seen in fewer than ``min_seen_frames`` frames
            takes at most one instance a frame: another that lies on it (a part match) starts a
            candidate of its own. A candidate started from a segment that joined two touching
            objects would otherwise take both objects' segments as its parts once they are
            parted, and the second object would never get a track.
        absorb_min_inlier: A matched instance's points join its candidate's cloud only when at
            least this share of them already lies on it; else the frame counts for the
            candidate and its cloud stays as it was. A full match may have as few as
            ``min_inlier_fraction`` of its points on the candidate: the rest is newly revealed
            surface, which the camera's motion shows a few per cent a frame, or a neighbour
            that the segmenter joined to the object in this frame, which would become this
            candidate's surface and draw the neighbour's segments to it in later frames. 0
            takes every match in.
        excuse_merged_views: A frame in which a candidate was visible but not matched, while
            half or more of its visible points lie on one instance that another candidate
            took, does not count against it (``min_visible_fraction``): the segmenter joined
            it to a neighbour there. Without, an object that is one segment with its
            neighbour in most views (seen from afar) loses its candidate to pruning.
        drop_joined_pairs: A final candidate on whose surface lie two others that were
            seen as instances of their own in the same frames (``min_seen_frames`` of them or
            more), and that together hold ``restart_share`` of its points, is those two
            objects segmented as one where they touched: it is dropped, and the two stay.
        nested_share: With ``join_pieces``: two final candidates also count as joined in
            every frame where both were seen when this share of one's points lies over the
            other's footprint on the ground (x-y of the world, up being +z) ...
        nested_height_m: ... and their lowest and highest points are within this of each
            other's (m): the inside and the outside of one bowl or mug, which registration
            kept apart where the inside's floor is not labelled (:func:`nested_pieces`); 0
            share turns this off.
        shared_footprint: With ``join_pieces``: two final candidates also count as joined in
            every frame where both were seen when each lies this much over the other's
            footprint ...
        shared_surface_m: ... and nine tenths of the smaller one's points lie within this
            of the larger one's (m): two pieces of one surface (a can's label cut along a
            seam in the frames where both pieces were segments of their own), not a
            neighbour whose surface a larger track took in, which reaches past it; 0
            share turns this off.
        wall_fit: With ``join_pieces``: two final candidates also count as joined in every
            frame where both were seen when their lowest and highest points are within
            ``nested_height_m`` of each other's, they come within ``wall_gap_m`` of each
            other, and together they lie on one circle on the ground: nine tenths of their
            points within this share of its radius of it (arcs of one bowl's wall around
            what stands in it); 0 turns this off.
        wall_gap_m: See ``wall_fit`` (m).
        seed: Seed of the point sub-sampling.
        brute_force: Nearest neighbours by exhaustive search instead of KD-trees (the
            reference path of the speed benchmark; same answers, much slower).
    """

    depth_cutoff_m: float = 1.5
    voxel_size_m: float = 0.005
    max_points_per_instance: int = 1500
    max_track_points: int = 6000
    min_instance_pixels: int = 40
    pixel_stride: int = 2
    max_sample_rows: int = 120
    chamfer_threshold_m: float = 0.02
    chamfer_trim: float = 0.1
    chamfer_samples: int = 250
    inlier_distance_m: float = 0.01
    min_inlier_fraction: float = 0.5
    max_conflict_fraction: float = 0.15
    min_reverse_inlier_fraction: float = 0.6
    min_part_inlier_fraction: float = 0.85
    min_visible_fraction: float = 0.5
    min_seen_frames: int = 3
    visible_point_fraction: float = 0.25
    occlusion_margin_m: float = 0.03
    merge_threshold_m: float = 0.015
    handover_overlap: float = 0.15
    handover_max_together: float = 0.25
    enclosed_fraction: float = 0.5
    enclosed_tolerance_m: float = 0.015
    enclosed_max_seen: float = 0.5
    beside_together: float = 0.5
    beside_seen: float = 0.5
    restart_share: float = 0.5
    join_pieces: bool = True
    join_min_share: float = 0.3
    join_min_together: int = 3
    drop_after_frames: int = 30
    exclusive_clouds: bool = False
    one_instance_while_young: bool = True
    absorb_min_inlier: float = 0.75
    excuse_merged_views: bool = True
    drop_joined_pairs: bool = True
    nested_share: float = 0.8
    nested_height_m: float = 0.015
    shared_footprint: float = 0.75
    shared_surface_m: float = 0.005
    wall_fit: float = 0.25
    wall_gap_m: float = 0.03
    seed: int = 0
    brute_force: bool = False

    def stride_for(self, rows: int) -> int:
        """Back-projection stride for images of ``rows`` rows."""
        if self.max_sample_rows == 0:
            return self.pixel_stride
        return max(self.pixel_stride, -(-int(rows) // self.max_sample_rows))

    def index(self, points: FloatArray) -> SpatialIndex:
        """Nearest-neighbour index of a cloud (KD-tree, or exhaustive with ``brute_force``).

        The tree splits at sliding midpoints instead of medians and keeps no node boxes:
        built in about half the time (candidates' trees are rebuilt every frame they are
        seen), queried as fast; only distances are read from it, which do not depend on the
        tree's layout."""
        if self.brute_force:
            return BruteForceIndex(points)
        return cKDTree(points, balanced_tree=False, compact_nodes=False)

    def __post_init__(self) -> None:
        positive = ('depth_cutoff_m', 'voxel_size_m', 'max_points_per_instance',
                    'max_track_points', 'pixel_stride', 'chamfer_threshold_m', 'chamfer_samples',
                    'inlier_distance_m', 'merge_threshold_m', 'enclosed_tolerance_m')
        for name in positive:
            if not getattr(self, name) > 0:
                msg = f'RegistrationConfig.{name} must be > 0, got {getattr(self, name)!r}'
                raise ConfigError(msg)
        fractions = ('chamfer_trim', 'min_visible_fraction', 'visible_point_fraction',
                     'min_inlier_fraction', 'max_conflict_fraction',
                     'min_reverse_inlier_fraction', 'handover_overlap', 'handover_max_together',
                     'min_part_inlier_fraction', 'enclosed_fraction', 'enclosed_max_seen',
                     'beside_together', 'beside_seen', 'restart_share', 'absorb_min_inlier',
                     'nested_share', 'shared_footprint', 'wall_fit')
        for name in fractions:
            value = getattr(self, name)
            if not (0.0 <= value < 1.0 if name == 'chamfer_trim' else 0.0 <= value <= 1.0):
                span = '[0, 1)' if name == 'chamfer_trim' else '[0, 1]'
                msg = f'RegistrationConfig.{name} must be a fraction in {span}, got {value!r}'
                raise ConfigError(msg)
        if min(self.nested_height_m, self.shared_surface_m, self.wall_gap_m) < 0:
            msg = ('RegistrationConfig.nested_height_m, shared_surface_m and wall_gap_m must be '
                   f'>= 0, got {self.nested_height_m}, {self.shared_surface_m} and '
                   f'{self.wall_gap_m}')
            raise ConfigError(msg)
        if self.max_sample_rows < 0:
            msg = f'RegistrationConfig.max_sample_rows must be >= 0, got {self.max_sample_rows}'
            raise ConfigError(msg)
        if self.min_seen_frames < 1 or self.drop_after_frames < 0 or self.min_instance_pixels < 1:
            msg = ('RegistrationConfig: min_seen_frames and min_instance_pixels must be >= 1 '
                   f'and drop_after_frames >= 0, got {self.min_seen_frames}, '
                   f'{self.min_instance_pixels}, {self.drop_after_frames}')
            raise ConfigError(msg)


@dataclass(frozen=True)
class FrameInstance:
    """One labelled region of one frame, back-projected into the world (part of P_t).

    Attributes:
        frame_index: Index of the frame.
        label: Id of the region in the frame's segmentation image.
        points_world: (n, 3) voxel-downsampled world points (m).
        centroid: (3,) mean of ``points_world`` (m).
        pixel_count: Pixels carrying ``label`` in the segmentation image.
        pixels_uv: (n, 2) where each of ``points_world`` lies in the image (u, v, px; float32),
            None where not known (the reprojection then labels the region whole).
    """

    frame_index: int
    label: int
    points_world: FloatArray
    centroid: FloatArray
    pixel_count: int
    pixels_uv: NDArray[np.float32] | None = None


@dataclass(frozen=True)
class Track:
    """A registered object instance (an element of X).

    Attributes:
        track_id: Stable id (>= 1): the id its candidate got when it was started.
        points: (n, 3) aggregate voxel-downsampled world cloud (m).
        centroid: (3,) mean of ``points`` (m).
        frame_indices: (k,) sorted indices of the frames where it was seen.
        frame_centroids: (k, 3) centroid of its matched instance(s) in each of those frames.
        seen_count: Frames where it was seen (k).
        expected_count: Frames where it should have been visible (>= seen_count).
        members: Ids of the candidates merged into it (empty: just ``track_id``).
    """

    track_id: int
    points: FloatArray
    centroid: FloatArray
    frame_indices: NDArray[np.int64]
    frame_centroids: FloatArray
    seen_count: int
    expected_count: int
    members: tuple[int, ...] = ()

    @property
    def member_ids(self) -> tuple[int, ...]:
        """The candidates it holds (at least its own id)."""
        return self.members or (self.track_id,)

    @property
    def visible_fraction(self) -> float:
        """seen_count / expected_count."""
        return self.seen_count / max(self.expected_count, 1)


def chamfer_distance(a: NDArray[np.floating], b: NDArray[np.floating], *,
                     one_sided: bool = False) -> float:
    """Chamfer distance between two point clouds (m).

    Args:
        a: (n, 3) points.
        b: (m, 3) points.
        one_sided: Only the mean distance from each point of ``a`` to its nearest point of ``b``.

    Returns:
        The mean nearest-neighbour distance a -> b, averaged with b -> a unless ``one_sided``
        (so a cloud and its copy shifted by a small distance along its surface normal are that
        distance apart); inf when a cloud is empty.
    """
    pa = _as_points(a, 'a')
    pb = _as_points(b, 'b')
    if pa.shape[0] == 0 or pb.shape[0] == 0:
        return _INF
    forward = float(np.mean(cKDTree(pb).query(pa)[0]))
    if one_sided:
        return forward
    return 0.5 * (forward + float(np.mean(cKDTree(pa).query(pb)[0])))


def nearest_distances(points: FloatArray, tree: SpatialIndex, upper_bound: float = _INF,
                      ) -> FloatArray:
    """(n,) distance of each point to the nearest point of the cloud indexed by ``tree`` (m).

    Distances beyond ``upper_bound`` are not resolved and come back as ``upper_bound`` (which
    makes far clouds cheap).
    """
    if points.shape[0] == 0:
        return np.zeros(0)
    if tree.n == 0:
        return np.full(points.shape[0], upper_bound)
    dist = tree.query(points, distance_upper_bound=upper_bound)[0]
    return np.minimum(np.asarray(dist, dtype=np.float64), upper_bound)


def trimmed_chamfer(points: FloatArray, tree: SpatialIndex, trim: float,
                    upper_bound: float = _INF) -> float:
    """Trimmed one-sided Chamfer distance from ``points`` to the cloud indexed by ``tree`` (m).

    Args:
        points: (n, 3) query points.
        tree: KD-tree of the target cloud.
        trim: Share of the largest nearest-neighbour distances left out, in [0, 1).
        upper_bound: Distances are only resolved up to this (larger ones count as this).

    Returns:
        Mean of the smallest ``(1 - trim)`` share of the distances; inf with no points.
    """
    if points.shape[0] == 0 or tree.n == 0:
        return _INF
    return _trimmed_mean(nearest_distances(points, tree, upper_bound), trim)


def _trimmed_mean(dist: FloatArray, trim: float) -> float:
    if dist.size == 0:
        return _INF
    keep = max(1, int(np.ceil((1.0 - trim) * dist.size)))
    if keep < dist.size:
        dist = np.partition(dist, keep - 1)[:keep]
    return float(np.mean(dist))


def voxel_downsample(points: NDArray[np.floating], voxel_size: float) -> FloatArray:
    """Mean point of each occupied voxel.

    Args:
        points: (n, 3) points (m).
        voxel_size: Voxel edge (m).

    Returns:
        (m, 3) points, one per occupied voxel, ordered by voxel key.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return p
    cells = np.floor(p / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    size = int(np.prod(span))
    if size <= _DENSE_CELLS_PER_POINT * p.shape[0]:
        # few cells: count in a dense grid (no sort); occupied cells come out in key order
        counts = np.bincount(keys, minlength=size)
        occupied = np.flatnonzero(counts)
        sums = np.stack([np.bincount(keys, weights=p[:, k], minlength=size)[occupied]
                         for k in range(3)], axis=1)
        return sums / counts[occupied, None]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.stack([np.bincount(inverse, weights=p[:, k], minlength=counts.size)
                     for k in range(3)], axis=1)
    return sums / counts[:, None]


_DENSE_CELLS_PER_POINT = 4
"""The voxels are counted in a dense grid of the cloud's box when it has at most this many
cells a point, else by sorting their keys: both sum each voxel's points in their order (the
same means, bit for bit); past about four cells a point the grid's passes cost more than the
sort (0.56 against 0.24 ms at 6000 points and 5.5 cells a point)."""
_PRUNE = True
"""Skip the distances to candidates that cannot match an instance (a test turns it off to
show that the answers do not change)."""


@dataclass(frozen=True)
class PreparedInstances:
    """What registration needs of one frame that the frame alone decides.

    Attributes:
        instances: Its instances (:func:`backproject_instances`).
        joints: Returns the label pairs whose segments are joined on one smooth convex
            surface (:func:`~rf_annotate_core.joints.frame_joints`), when pieces are joined.
    """

    instances: tuple[FrameInstance, ...]
    joints: Callable[[], Iterable[tuple[int, int]]]


def prepare_instances(frame: RGBDFrame, labels: NDArray[np.integer], config: RegistrationConfig,
                      *, joints_now: bool = True) -> PreparedInstances:
    """The frame-local half of registration, which any process may do ahead of the rest.

    Args:
        frame: The RGB-D frame with its pose.
        labels: Its segmentation.
        config: Registration parameters.
        joints_now: Work out the joints here (a worker) rather than when they are needed.
    """
    instances = tuple(backproject_instances(frame, labels, config))
    if not config.join_pieces or len(instances) < 2:
        return PreparedInstances(instances, tuple)
    if not joints_now:
        return PreparedInstances(instances, functools.partial(
            frame_joints, frame.depth, frame.intrinsics, labels))
    pairs = tuple(frame_joints(frame.depth, frame.intrinsics, labels))
    return PreparedInstances(instances, functools.partial(tuple, pairs))


def backproject_instances(frame: RGBDFrame, labels: NDArray[np.integer],
                          config: RegistrationConfig) -> list[FrameInstance]:
    """Frame instances of a segmented frame, in world coordinates (the instances of P_t).

    Args:
        frame: The RGB-D frame (depth in m, pose ``t_world_camera``).
        labels: (H, W) segmentation, 0 background, >0 instance ids.
        config: Registration parameters (depth cut-off, voxel size, caps, minimum pixels).

    Returns:
        One instance per label with at least ``config.min_instance_pixels`` pixels and some
        valid depth, sorted by label.
    """
    lab = np.asarray(labels)
    depth = np.asarray(frame.depth)
    if lab.shape != depth.shape:
        msg = f'Frame {frame.index}: labels {lab.shape} and depth {depth.shape} differ in size'
        raise ConfigError(msg)
    flat = lab.ravel()
    # segmenters give labels >= 0: clip (a copy of the whole image) only when needed
    pixel_counts = np.bincount(flat if flat.size == 0 or (lab.dtype.kind in 'ui' and int(
        flat.min()) >= 0) else np.clip(flat, 0, None).astype(np.int64))
    step = config.stride_for(lab.shape[0])
    sub = lab[::step, ::step]
    dsub = np.asarray(depth[::step, ::step], dtype=np.float64)
    usable = ((sub > 0) & np.isfinite(dsub) & (dsub > 0) & (dsub <= config.depth_cutoff_m))
    k = frame.intrinsics  # the same camera, sampled at every step-th pixel from (0, 0)
    grid = CameraIntrinsics(k.fx / step, k.fy / step, k.cx / step, k.cy / step,
                            dsub.shape[1], dsub.shape[0])
    pts = apply(frame.t_world_camera, backproject(dsub, grid, mask=usable))
    ids = sub[usable].astype(np.int64)
    order = np.argsort(ids, kind='stable')
    ids, pts = ids[order], pts[order]
    bounds = np.flatnonzero(np.diff(ids)) + 1
    rng = np.random.default_rng([config.seed, max(frame.index, 0)])
    out = []
    for chunk_ids, chunk in zip(np.split(ids, bounds), np.split(pts, bounds)):
        if chunk.shape[0] == 0:
            continue
        label = int(chunk_ids[0])
        if pixel_counts[label] < config.min_instance_pixels:
            continue
        cloud = cap_points(voxel_downsample(chunk, config.voxel_size_m),
                     config.max_points_per_instance, rng)
        out.append(FrameInstance(frame.index, label, cloud, cloud.mean(axis=0),
                                 int(pixel_counts[label])))
    return out


@dataclass
class _Candidate:
    track_id: int
    points: FloatArray
    tree: SpatialIndex
    frames: list[int] = field(default_factory=list)
    centroids: list[FloatArray] = field(default_factory=list)
    expected: int = 0

    @property
    def seen(self) -> int:
        return len(self.frames)

    @property
    def lo(self) -> FloatArray:
        return np.asarray(self.tree.mins)

    @property
    def hi(self) -> FloatArray:
        return np.asarray(self.tree.maxes)


@dataclass
class _View:
    """What one candidate looks like from the current frame."""

    visible_points: FloatArray
    visible_fraction: float


class InstanceRegistrar:
    """Streaming instance registration: feed segmented frames in order, then read the tracks.

    Memory is O(candidates): only the candidate clouds and per-frame centroids are kept, never
    the frames themselves.
    """

    def __init__(self, config: RegistrationConfig | None = None) -> None:
        self.config = config if config is not None else RegistrationConfig()
        self._candidates: list[_Candidate] = []
        self._next_id = 1
        self._rng = np.random.default_rng(self.config.seed)
        self._pending: _Pending | None = None
        self._pending_joints: tuple[int, Callable[[], Iterable[tuple[int, int]]]] | None = None
        self._joints: dict[tuple[int, int], set[int]] = {}

    @property
    def candidate_count(self) -> int:
        """Instance candidates (X-hat) held now."""
        return len(self._candidates)

    def add_frame(self, frame: RGBDFrame, labels: NDArray[np.integer] | None,
                  prepared: PreparedInstances | None = None) -> list[tuple[FrameInstance, int]]:
        """Register the instances of one segmented frame.

        Args:
            frame: The RGB-D frame with its camera pose.
            labels: (H, W) segmentation of ``frame`` (0 background); None with ``prepared``.
            prepared: Its instances and joints, worked out beforehand (see
                :func:`prepare_instances`); None: worked out here from ``labels``.

        Returns:
            Each frame instance with the candidate id it was matched to or started.
        """
        matched = self.match_frame(frame, labels, prepared)
        self.commit()
        return matched

    def match_frame(self, frame: RGBDFrame, labels: NDArray[np.integer] | None,
                    prepared: PreparedInstances | None = None,
                    ) -> list[tuple[FrameInstance, int]]:
        """The first half of :meth:`add_frame`: which candidate each instance belongs to.

        The candidates take the frame in (clouds, counts, pruning) at :meth:`commit`, which
        the next frame, :meth:`tracks` and :meth:`add_frame` call when it is due; a caller in
        a hurry (the ROS registrar) can pass the answer on before it.
        """
        self.commit()
        if prepared is None:
            if labels is None:
                raise ValueError('match_frame needs labels or prepared instances')
            prepared = prepare_instances(frame, labels, self.config, joints_now=False)
        instances = list(prepared.instances)
        views = [self._view(c, frame) for c in self._candidates]
        assigned, shared, partial = self._match(instances, views)
        for k, inst in enumerate(instances):
            if assigned[k] < 0:
                assigned[k] = self._start(inst)
        self._pending = (instances, assigned, views, shared, partial)
        self._pending_joints = (frame.index, prepared.joints) if self.config.join_pieces \
            else None
        return list(zip(instances, assigned))

    def commit(self) -> None:
        """Fold the frame of the last :meth:`match_frame` into the candidates (if not yet)."""
        pending, self._pending = self._pending, None
        if pending is not None:
            self._note_joints(pending[0], pending[1])
            self._update(*pending)

    def _note_joints(self, instances: list[FrameInstance], assigned: list[int]) -> None:
        """Record which candidates' segments are joined in the frame being committed."""
        pending, self._pending_joints = self._pending_joints, None
        if pending is None or len(instances) < 2:
            return
        index, joints = pending
        candidate = {inst.label: cid for inst, cid in zip(instances, assigned)}
        for la, lb in joints():
            ca, cb = candidate.get(la), candidate.get(lb)
            if ca is not None and cb is not None and ca != cb:
                self._joints.setdefault((min(ca, cb), max(ca, cb)), set()).add(index)

    def joints(self) -> Joints:
        """The frames where each pair of candidates' segments was joined, so far."""
        self.commit()
        return {k: frozenset(v) for k, v in self._joints.items()}

    def tracks(self) -> list[Track]:
        """The final instance list X: candidates pruned and merged, sorted by ``track_id``.

        Does not change the registrar: more frames may be added and the tracks read again.
        """
        return final_tracks(self.established(), self.config)

    def established(self) -> list[Track]:
        """Copies of the candidates that survive pruning now, before the merges of
        :meth:`tracks` (``final_tracks`` of them is :meth:`tracks`, and can run elsewhere)."""
        self.commit()
        return [_snapshot(c) for c in self._candidates if self._established(c)]

    def _view(self, cand: _Candidate, frame: RGBDFrame) -> _View:
        cfg = self.config
        cam = apply(invert(frame.t_world_camera), cand.points)
        uv, front = project(cam, frame.intrinsics)
        h, w = frame.depth.shape
        u = np.floor(uv[:, 0] + 0.5).astype(np.int64)
        v = np.floor(uv[:, 1] + 0.5).astype(np.int64)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h) & (cam[:, 2] <= cfg.depth_cutoff_m)
        observed = np.zeros(cam.shape[0])
        observed[inside] = frame.depth[v[inside], u[inside]]
        seen_depth = inside & np.isfinite(observed) & (observed > 0)
        unhidden = seen_depth & (observed >= cam[:, 2] - cfg.occlusion_margin_m)
        fraction = float(np.mean(unhidden)) if unhidden.size else 0.0
        return _View(cand.points[unhidden], fraction)

    def _match(self, instances: list[FrameInstance], views: list[_View],
               ) -> tuple[list[int], set[int], set[int]]:
        """Candidate id per instance (-1: none), full matches first, then part matches;
        with ``exclusive_clouds``, the candidates matched by an instance with points on
        another established one; and the matched instances too little of which lies on their
        candidate for their points to join its cloud (``absorb_min_inlier``)."""
        cfg = self.config
        n, m = len(instances), len(self._candidates)
        assigned = [-1] * n
        if n == 0 or m == 0:
            return assigned, set(), set()
        boxes = self._boxes()
        scores = [self._scores(inst, views, boxes) for inst in instances]
        forward = np.array([sc[0] for sc in scores])
        reverse = np.array([sc[1] for sc in scores])
        inlier = np.array([sc[2] for sc in scores])
        conflict = np.array([sc[3] for sc in scores])
        thr = cfg.chamfer_threshold_m
        clean = (conflict <= cfg.max_conflict_fraction) & (forward < thr)
        full_ok = (clean & (inlier >= cfg.min_inlier_fraction) & (reverse[..., 0] < thr)
                   & (reverse[..., 1] >= cfg.min_reverse_inlier_fraction))
        cost = np.where(full_ok, forward + reverse[..., 0], 1e6)
        for i, j in zip(*linear_sum_assignment(cost)):
            if full_ok[i, j]:
                assigned[i] = self._candidates[j].track_id
        self._assign_parts(instances, assigned, clean & (inlier >= cfg.min_part_inlier_fraction),
                           inlier, reverse[..., 1])
        column = {c.track_id: j for j, c in enumerate(self._candidates)}
        partial = {i for i, tid in enumerate(assigned)
                   if tid >= 0 and inlier[i, column[tid]] < cfg.absorb_min_inlier}
        if not cfg.exclusive_clouds:
            return assigned, set(), partial
        shared = {tid for i, tid in enumerate(assigned)
                  if tid >= 0 and conflict[i, column[tid]] > 0}
        return assigned, shared, partial

    def _assign_parts(self, instances: list[FrameInstance], assigned: list[int],
                      part_ok: NDArray[np.bool_], inlier: FloatArray, cover: FloatArray) -> None:
        """Give each instance left without a full match the candidate that holds most of its
        points, where one holds enough (``part_ok``; of several holding as much, the one whose
        visible points it covers most: ``cover``); with ``one_instance_while_young``, a
        candidate seen in fewer than ``min_seen_frames`` frames takes one instance a frame
        (its full match, else the largest), and the others start candidates of their own."""
        cfg = self.config
        young = cfg.one_instance_while_young
        taken = {tid for tid in assigned if tid >= 0}
        parts = [(i, _part_choice(part_ok[i], inlier[i], cover[i]))
                 for i in range(len(instances)) if assigned[i] < 0 and np.any(part_ok[i])]
        if young:
            parts.sort(key=lambda p: -instances[p[0]].points_world.shape[0])
        for i, j in parts:
            cand = self._candidates[j]
            if young and cand.seen < cfg.min_seen_frames and cand.track_id in taken:
                continue
            assigned[i] = cand.track_id
            taken.add(cand.track_id)

    def _scores(self, inst: FrameInstance, views: list[_View], boxes: _Boxes | None = None,
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Closeness of one instance to every candidate (``boxes``: theirs in this frame,
        shared by the frame's instances; None: made here).

        Returns:
            forward: (m,) trimmed Chamfer distance instance -> candidate, over the instance
                points that do not lie on another candidate only; inf for a candidate that
                cannot match (too far, or too few of the points within reach of its box).
            reverse: (m, 2) trimmed Chamfer distance and inlier share of the candidate's
                visible points -> instance.
            inlier: (m,) share of instance points on the candidate.
            conflict: (m,) share of instance points on another established candidate (one
                that would survive pruning now) but not on this one.
        """
        cfg = self.config
        m = len(self._candidates)
        bound, r = 4 * cfg.chamfer_threshold_m, cfg.inlier_distance_m
        # a candidate holding less than this share of the points can match in no way
        useful = min(cfg.min_inlier_fraction, cfg.min_part_inlier_fraction)
        pts = cap_points(inst.points_world, cfg.chamfer_samples, self._rng)
        lo, hi = inst.points_world.min(axis=0), inst.points_world.max(axis=0)
        boxes = boxes or self._boxes()
        established = boxes.established
        dist = np.full((m, pts.shape[0]), bound)
        near = np.zeros(m, dtype=bool)
        blockers = []
        close = np.flatnonzero(boxes.gaps(lo, hi) <= bound)
        # only points in a candidate's box grown by r can lie on it (inlier <= share)
        reaches = boxes.reach(pts, close, r)
        counts = np.count_nonzero(reaches, axis=1).tolist()
        for j, reach, count in zip(close.tolist(), reaches, counts):
            if not _PRUNE or count >= useful * pts.shape[0]:
                near[j] = True
                dist[j] = nearest_distances(pts, self._candidates[j].tree, bound)
            elif established[j] and count:
                blockers.append((j, reach))
        if blockers and near.any():
            # a candidate that cannot match still counts against the near ones, at the points
            # some near candidate does not already hold (the others change no score)
            open_ = np.any(dist[near] >= r, axis=0)
            for j, reach in blockers:
                ask = reach & open_
                if ask.any():
                    dist[j, ask] = nearest_distances(pts[ask], self._candidates[j].tree, r)
        on = dist < r
        on_known = on & established[:, None]
        on_other = on_known.sum(axis=0)[None, :] - on_known > 0
        inlier = on.mean(axis=1)
        conflict = np.mean(~on & on_other, axis=1)
        forward = np.full(m, _INF)
        for k in np.flatnonzero(near).tolist():
            own = ~on_other[k] | on[k]
            if np.any(own):
                forward[k] = _trimmed_mean(dist[k][own], cfg.chamfer_trim)
        # the reverse direction only decides full matches: skip it where the forward one fails
        reverse = np.tile([_INF, 0.0], (m, 1))
        need = ((forward < cfg.chamfer_threshold_m) & (inlier >= cfg.min_inlier_fraction)
                & (conflict <= cfg.max_conflict_fraction))
        tree: SpatialIndex | None = None
        for j in np.flatnonzero(need).tolist():
            visible = cap_points(views[j].visible_points, cfg.chamfer_samples, self._rng)
            if visible.shape[0] >= 10:
                tree = cfg.index(inst.points_world) if tree is None else tree
                d = nearest_distances(visible, tree, bound)
                reverse[j] = (_trimmed_mean(d, cfg.chamfer_trim),
                              float(np.mean(d < cfg.inlier_distance_m)))
        return forward, reverse, inlier, conflict

    def _boxes(self) -> _Boxes:
        established = np.array([self._established(c) for c in self._candidates], dtype=bool)
        return _Boxes.of(self._candidates, established)

    def _established(self, cand: _Candidate) -> bool:
        cfg = self.config
        return (cand.seen >= cfg.min_seen_frames
                and cand.seen >= cfg.min_visible_fraction * max(cand.expected, 1))

    def _start(self, inst: FrameInstance) -> int:
        cand = _Candidate(self._next_id, inst.points_world, self.config.index(inst.points_world))
        self._next_id += 1
        self._candidates.append(cand)
        return cand.track_id

    def _update(self, instances: list[FrameInstance], assigned: list[int],
                views: list[_View], shared: set[int], partial: set[int]) -> None:
        cfg = self.config
        frame_index = instances[0].frame_index if instances else None
        matched: dict[int, list[FrameInstance]] = {}
        taken: dict[int, list[FrameInstance]] = {}  # those whose points join the cloud
        for k, (inst, tid) in enumerate(zip(instances, assigned)):
            matched.setdefault(tid, []).append(inst)
            if k not in partial:
                taken.setdefault(tid, []).append(inst)
        # the other candidates as they were before this frame (the loop below updates them)
        before = (self._boxes(), [c.tree for c in self._candidates]) \
            if cfg.exclusive_clouds and shared else None
        survivors = []
        others = _FrameCover(instances, assigned, cfg) if cfg.excuse_merged_views else None
        for j, cand in enumerate(self._candidates):
            parts = matched.get(cand.track_id)
            visible = j < len(views) and views[j].visible_fraction >= cfg.visible_point_fraction
            if parts:
                cand.expected += 1
                self._absorb(cand, parts, taken.get(cand.track_id, []), frame_index,
                             (*before, j) if before and cand.track_id in shared else None)
            elif visible and not (others is not None
                                  and others.covers(views[j].visible_points, cand.track_id)):
                cand.expected += 1
            missed = cand.expected - cand.seen
            if (cfg.drop_after_frames and cand.seen < cfg.min_seen_frames
                    and missed >= cfg.drop_after_frames):
                continue
            survivors.append(cand)
        self._candidates = survivors

    def _absorb(self, cand: _Candidate, parts: list[FrameInstance],
                taken: list[FrameInstance], frame_index: int | None,
                before: tuple[_Boxes, list[SpatialIndex], int] | None = None) -> None:
        """Fold the frame's matched instances (``parts``) into the candidate: the frame and
        their centroid, and the points of those of them that lie on it enough (``taken``, see
        ``absorb_min_inlier``) into its cloud (``before``: every candidate's box and tree
        before this frame and this one's place among them, where the points on other
        established candidates stay out of its cloud, see ``exclusive_clouds``)."""
        cfg = self.config
        if cand.seen > 0 and taken:
            new = np.concatenate([p.points_world for p in taken])
            if before is not None:
                new = self._own_points(new, *before)
            merged = voxel_downsample(np.concatenate([cand.points, new]), cfg.voxel_size_m)
            cand.points = cap_points(merged, cfg.max_track_points, self._rng)
            cand.tree = cfg.index(cand.points)
        weights = np.array([p.points_world.shape[0] for p in parts], dtype=np.float64)
        centroid = np.average(np.stack([p.centroid for p in parts]), axis=0, weights=weights)
        cand.frames.append(int(frame_index) if frame_index is not None else cand.seen)
        cand.centroids.append(centroid)

    def _own_points(self, points: FloatArray, boxes: _Boxes, trees: list[SpatialIndex],
                    mine: int) -> FloatArray:
        """``points`` less those within ``inlier_distance_m`` of another established
        candidate and not of candidate ``mine`` (all of them, should none be left);
        ``boxes`` and ``trees``: the candidates' before this frame."""
        r = self.config.inlier_distance_m
        keep = np.ones(points.shape[0], dtype=bool)
        lo, hi = points.min(axis=0), points.max(axis=0)
        own = trees[mine]
        others = np.flatnonzero(boxes.established & (boxes.gaps(lo, hi) <= r))
        others = others[others != mine]
        for j, reach in zip(others.tolist(), boxes.reach(points, others, r)):
            near = np.flatnonzero(reach)
            if near.size == 0:
                continue
            on_other = near[nearest_distances(points[near], trees[j], r) < r]
            if on_other.size:
                keep[on_other[nearest_distances(points[on_other], own, r) >= r]] = False
        return points[keep] if keep.any() else points


class _FrameCover:
    """Where one frame's instances lie, to tell a candidate that the frame missed from one
    that it saw inside another candidate's segment (``excuse_merged_views``)."""

    def __init__(self, instances: list[FrameInstance], assigned: list[int],
                 cfg: RegistrationConfig) -> None:
        self._instances, self._cfg = instances, cfg
        self._assigned = np.asarray(assigned, dtype=np.int64)
        self._tree: SpatialIndex | None = None
        self._owner: NDArray[np.int64] | None = None

    def covers(self, points: FloatArray, track_id: int) -> bool:
        """Whether at least half of ``points`` (a candidate's visible ones) lie on one
        instance that another candidate took in this frame (a candidate made of two objects,
        seen apart, lies on two instances, and is missed)."""
        if points.shape[0] < 10 or not self._instances:
            return False
        if self._tree is None:
            self._tree = self._cfg.index(np.concatenate([i.points_world for i in self._instances]))
            self._owner = np.repeat(np.arange(len(self._instances)),
                                    [i.points_world.shape[0] for i in self._instances])
        assert self._owner is not None
        sample = points[::-(-points.shape[0] // self._cfg.chamfer_samples)]
        r = self._cfg.inlier_distance_m
        dist, idx = self._tree.query(sample, distance_upper_bound=r)
        hit = idx[np.isfinite(dist) & (dist < r)]
        if hit.size == 0:
            return False
        counts = np.bincount(self._owner[hit], minlength=len(self._instances))
        others = (self._assigned != track_id) & (self._assigned >= 0)
        return bool(np.max(np.where(others, counts, 0)) >= 0.5 * sample.shape[0])


_Pending: TypeAlias = tuple[list[FrameInstance], list[int], list['_View'], set[int], set[int]]
"""A matched frame waiting for :meth:`InstanceRegistrar.commit`: its instances, their
candidates, the candidates' views, the candidates matched by shared instances and the
instances whose points stay out of their candidate's cloud (see ``absorb_min_inlier``)."""

Joints: TypeAlias = dict[tuple[int, int], frozenset[int]]
"""Candidate id pair (a < b) -> the frames where their segments were joined
(:func:`rf_annotate_core.joints.frame_joints`)."""


def _part_choice(ok: NDArray[np.bool_], inlier: FloatArray, cover: FloatArray) -> int:
    """The candidate an instance joins as a part (``ok``: those it may join): of those
    holding the largest share of its points (often all of them), the one whose visible
    points it covers most (``cover``: a candidate that also holds a neighbour covers less)."""
    held = np.where(ok, inlier, -1.0)
    return int(np.argmax(np.where(held == held.max(), cover, -1.0)))


def final_tracks(established: list[Track], config: RegistrationConfig) -> list[Track]:
    """The final instance list X from the established candidates: pieces, copies and
    restarts of one object merged, sorted by ``track_id``."""
    kept = _merge_duplicates(list(established), config)
    kept = _resolve_parts(kept, config)
    kept = _merge_handovers(kept, config)
    kept = _merge_enclosed(kept, config)
    return sorted(kept, key=lambda t: t.track_id)


def _joined_frames(a: Track, b: Track, joints: Joints) -> int:
    frames: set[int] = set()
    for x in a.member_ids:
        for y in b.member_ids:
            frames |= joints.get((min(x, y), max(x, y)), frozenset())
    return len(frames)


def joined_counts(tracks: Sequence[Track], joints: Joints) -> dict[tuple[int, int], int]:
    """Track id pair (a < b) -> the frames where their segments were joined (their candidates'
    ``joints``, through ``Track.members``); pairs never joined are left out."""
    out: dict[tuple[int, int], int] = {}
    for i, a in enumerate(tracks):
        for b in tracks[i + 1:]:
            n = _joined_frames(a, b, joints)
            if n:
                out[(min(a.track_id, b.track_id), max(a.track_id, b.track_id))] = n
    return out


def nested_pieces(tracks: Sequence[Track], config: RegistrationConfig,
                  ) -> dict[tuple[int, int], int]:
    """Track id pair (a < b) -> the frames where both were seen, for the pairs that are
    pieces of one object by where they lie (solid objects do not overlap):

    - one stands within the other's footprint at the other's height: at least
      ``nested_share`` of one's points lie over the convex hull of the other's on the ground
      (world x-y, give or take ``enclosed_tolerance_m``), and their lowest and highest points
      (5th and 95th percentiles of z) are within ``nested_height_m`` of each other's: the
      inside and the outside of one bowl or mug that registration kept apart (the inside's
      floor unlabelled, the two never met in a frame); a can standing in a bowl rises above
      its rim, and a box on a box stands on its top;
    - or each lies ``shared_footprint`` or more over the other's footprint and nine tenths of
      the smaller one's points lie within ``shared_surface_m`` of the larger one's: two
      pieces of one surface, seen as two segments in most frames where both were seen (so
      registration's own merging leaves them apart as neighbours); a box on a box lies
      above it, not on it, and a track that took in a neighbour's surface reaches past the
      neighbour's footprint;
    - or, at one height and touching, together they lie on one circle on the ground (within
      ``wall_fit`` of its radius): arcs of one bowl's wall cut apart around what stands in
      it; two cans or boxes side by side lie on no one circle.

    Empty with all three off."""
    if config.nested_share <= 0 and config.shared_footprint <= 0 and config.wall_fit <= 0:
        return {}
    shapes = [_ground_shape(t.points) for t in tracks]
    out: dict[tuple[int, int], int] = {}
    for i, a in enumerate(tracks):
        for j in range(i + 1, len(tracks)):
            b, sa, sb = tracks[j], shapes[i], shapes[j]
            if sa is None or sb is None:
                continue
            if (_nested(a, b, sa, sb, config) or _one_surface(a, b, sa, sb, config)
                    or _one_wall(a, b, sa, sb, config)):
                together = np.intersect1d(a.frame_indices, b.frame_indices).size
                if together:
                    out[(min(a.track_id, b.track_id), max(a.track_id, b.track_id))] = together
    return out


_Shape = tuple[float, float, FloatArray]


def _one_height(sa: _Shape, sb: _Shape, config: RegistrationConfig) -> bool:
    """Lowest and highest points of two clouds within ``nested_height_m`` of each other's."""
    return (abs(sa[0] - sb[0]) <= config.nested_height_m
            and abs(sa[1] - sb[1]) <= config.nested_height_m)


def _nested(a: Track, b: Track, sa: _Shape, sb: _Shape, config: RegistrationConfig) -> bool:
    """One of the two within the other's footprint at its height (:func:`nested_pieces`)."""
    if config.nested_share <= 0 or not _one_height(sa, sb, config):
        return False
    tol = config.enclosed_tolerance_m
    if max(_box_share(a.points, b.points, tol),
           _box_share(b.points, a.points, tol)) < config.nested_share:
        return False
    return max(_inside_share(a.points[:, :2], sb[2], tol),
               _inside_share(b.points[:, :2], sa[2], tol)) >= config.nested_share


def _box_share(points: FloatArray, other: FloatArray, tolerance: float) -> float:
    """Share of ``points`` over the ground box (x-y) of ``other``'s, give or take
    ``tolerance``: at least their share over its hull."""
    lo, hi = other[:, :2].min(axis=0) - tolerance, other[:, :2].max(axis=0) + tolerance
    xy = points[:, :2]
    return float(np.mean(np.all((xy >= lo) & (xy <= hi), axis=1)))


def _one_surface(a: Track, b: Track, sa: _Shape, sb: _Shape,
                 config: RegistrationConfig) -> bool:
    """The two over each other's footprint, the smaller on the larger (:func:`nested_pieces`)."""
    if config.shared_footprint <= 0:
        return False
    tol = config.enclosed_tolerance_m
    if min(_box_share(a.points, b.points, tol),
           _box_share(b.points, a.points, tol)) < config.shared_footprint:
        return False  # the hulls lie within the boxes: no need to test them
    if min(_inside_share(a.points[:, :2], sb[2], tol),
           _inside_share(b.points[:, :2], sa[2], tol)) < config.shared_footprint:
        return False
    small, large = (a, b) if a.points.shape[0] <= b.points.shape[0] else (b, a)
    bound = 2 * config.shared_surface_m
    dist = nearest_distances(small.points, config.index(large.points), bound)
    return float(np.percentile(dist, 90.0)) <= config.shared_surface_m


def _one_wall(a: Track, b: Track, sa: _Shape, sb: _Shape, config: RegistrationConfig) -> bool:
    """The two at one height, touching, on one circle on the ground (:func:`nested_pieces`)."""
    if config.wall_fit <= 0 or not _one_height(sa, sb, config):
        return False
    gap = config.wall_gap_m
    if box_gap(a.points.min(axis=0), a.points.max(axis=0), b.points.min(axis=0),
               b.points.max(axis=0)) > gap:  # no tree where the boxes lie too far apart
        return False
    if float(nearest_distances(a.points, config.index(b.points), 2 * gap).min()) > gap:
        return False
    return _circle_spread(np.concatenate([a.points[:, :2], b.points[:, :2]])) <= config.wall_fit


def _circle_spread(xy: FloatArray) -> float:
    """90th percentile of the points' distances to the least-squares circle through them, as
    a share of its radius (inf where no circle fits)."""
    design = np.column_stack([xy, np.ones(xy.shape[0])])
    coef = np.linalg.lstsq(design, -(xy * xy).sum(axis=1), rcond=None)[0]
    centre = -0.5 * coef[:2]
    r2 = float(centre @ centre - coef[2])
    if not r2 > 0:
        return math.inf
    radius = math.sqrt(r2)
    off = np.abs(np.linalg.norm(xy - centre, axis=1) - radius)
    return float(np.percentile(off, 90.0)) / radius


def _ground_shape(points: FloatArray) -> tuple[float, float, FloatArray] | None:
    """Lowest and highest height (5th and 95th percentiles of z) of a cloud and the
    half-planes of its convex hull on the ground; None for a cloud with no hull."""
    hull = _hull_planes(points[:, :2]) if points.shape[0] >= 10 else None
    if hull is None:
        return None
    lo, hi = np.percentile(points[:, 2], [5.0, 95.0])
    return float(lo), float(hi), hull


def piece_counts(tracks: Sequence[Track], joints: Joints, config: RegistrationConfig,
                 ) -> dict[tuple[int, int], int]:
    """What :func:`join_pieces` is given: :func:`joined_counts`, and the pairs of
    :func:`nested_pieces` as joined in every frame where both were seen."""
    out = joined_counts(tracks, joints)
    for pair, together in nested_pieces(tracks, config).items():
        out[pair] = max(out.get(pair, 0), together)
    return out


def tracks_and_joints(established: list[Track], config: RegistrationConfig,
                      joints: Joints) -> tuple[list[Track], dict[tuple[int, int], int]]:
    """:func:`final_tracks` and, with ``config.join_pieces``, their :func:`piece_counts`
    (what the ROS registrar publishes; a plain function, so that it runs in a worker)."""
    tracks = final_tracks(established, config)
    return tracks, piece_counts(tracks, joints, config) if config.join_pieces else {}


def join_pieces(tracks: Sequence[Track], joined: Mapping[tuple[int, int], int],
                cfg: RegistrationConfig, tagged: Collection[int] = ()) -> list[Track]:
    """Merge the tracks whose segments were joined in at least ``join_min_share`` of the
    frames where both were seen (and in ``join_min_together`` frames or more), never two
    groups that both hold a track of ``tagged``: a tag on each says they are two objects
    (two boxes standing flush look like one printed face). A group becomes one track under the
    id of its tagged track, else of its most seen one; sorted by ``track_id``."""
    parent = list(range(len(tracks)))
    has_tag = [t.track_id in tagged for t in tracks]

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    pairs = []
    for i, a in enumerate(tracks):
        for j in range(i + 1, len(tracks)):
            b = tracks[j]
            n = joined.get((min(a.track_id, b.track_id), max(a.track_id, b.track_id)), 0)
            together = np.intersect1d(a.frame_indices, b.frame_indices).size
            if together >= max(1, cfg.join_min_together) and n >= cfg.join_min_share * together:
                pairs.append((n / together, i, j))
    for _share, i, j in sorted(pairs, reverse=True):  # the surest joints first
        ri, rj = root(i), root(j)
        if ri != rj and not (has_tag[ri] and has_tag[rj]):
            parent[rj] = ri
            has_tag[ri] = has_tag[ri] or has_tag[rj]
    groups: dict[int, list[Track]] = {}
    for i, t in enumerate(tracks):
        groups.setdefault(root(i), []).append(t)
    out = []
    for group in groups.values():
        group.sort(key=lambda t: (t.track_id not in tagged, -t.seen_count))
        merged = group[0]
        for other in group[1:]:
            merged = _combine(merged, other, cfg)
        out.append(merged)
    return sorted(out, key=lambda t: t.track_id)


def _as_points(a: NDArray[np.floating], name: str) -> FloatArray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        msg = f'chamfer_distance: {name} must be an (n, 3) array of points, got shape {p.shape}'
        raise ConfigError(msg)
    return p


def cap_points(points: FloatArray, n: int, rng: np.random.Generator) -> FloatArray:
    """At most ``n`` of ``points`` (N, 3): a random subset without repeats, in their order."""
    if points.shape[0] <= n:
        return points
    return points[np.sort(rng.choice(points.shape[0], size=n, replace=False))]


def box_gap(lo_a: FloatArray, hi_a: FloatArray, lo_b: FloatArray, hi_b: FloatArray) -> float:
    """Distance between two axis-aligned boxes (0 when they overlap)."""
    gap = np.maximum(0.0, np.maximum(lo_a - hi_b, lo_b - hi_a))
    return float(np.linalg.norm(gap))


@dataclass(frozen=True)
class _Boxes:
    """The candidates' boxes and establishment in one frame, for every instance's scores."""

    lo: FloatArray
    hi: FloatArray
    established: NDArray[np.bool_]

    @classmethod
    def of(cls, candidates: Sequence[_Candidate], established: NDArray[np.bool_]) -> _Boxes:
        return cls(np.array([c.lo for c in candidates]).reshape(-1, 3),
                   np.array([c.hi for c in candidates]).reshape(-1, 3), established)

    def gaps(self, lo: FloatArray, hi: FloatArray) -> FloatArray:
        """(m,) :func:`box_gap` from the box (lo, hi) to every candidate's box."""
        return box_gaps(lo, hi, self.lo, self.hi)

    def reach(self, points: FloatArray, which: NDArray[np.intp], r: float,
              ) -> NDArray[np.bool_]:
        """(len(which), n) whether each point lies in the box of candidate ``which[i]``
        grown by ``r`` (only such points can lie within ``r`` of it)."""
        return np.all((points[None] >= (self.lo[which] - r)[:, None])
                      & (points[None] <= (self.hi[which] + r)[:, None]), axis=2)


def box_gaps(lo: FloatArray, hi: FloatArray, los: FloatArray, his: FloatArray) -> FloatArray:
    """(m,) :func:`box_gap` from the box (lo, hi) to each of m boxes (los[i], his[i])."""
    gap = np.maximum(0.0, np.maximum(lo[None, :] - his, los - hi[None, :]))
    return np.sqrt(np.einsum('ij,ij->i', gap, gap))


def _snapshot(c: _Candidate) -> Track:
    return Track(c.track_id, c.points.copy(), c.points.mean(axis=0),
                 np.asarray(c.frames, dtype=np.int64),
                 np.asarray(c.centroids, dtype=np.float64).reshape(-1, 3),
                 c.seen, max(c.expected, c.seen), (c.track_id,))


def _combine(keep: Track, other: Track, cfg: RegistrationConfig) -> Track:
    """One track from two descriptions of the same object (``keep`` gives the id)."""
    points = voxel_downsample(np.concatenate([keep.points, other.points]), cfg.voxel_size_m)
    points = cap_points(points, cfg.max_track_points, np.random.default_rng(cfg.seed))
    frames = np.concatenate([keep.frame_indices, other.frame_indices])
    cents = np.concatenate([keep.frame_centroids, other.frame_centroids])
    uniq, inverse = np.unique(frames, return_inverse=True)
    inverse = inverse.ravel()
    counts = np.bincount(inverse).astype(np.float64)
    mean_cents = np.stack([np.bincount(inverse, weights=cents[:, k]) for k in range(3)],
                          axis=1) / counts[:, None]
    seen = int(uniq.size)
    expected = max(keep.expected_count, other.expected_count, seen)
    return Track(keep.track_id, points, points.mean(axis=0), uniq.astype(np.int64),
                 mean_cents, seen, expected,
                 tuple(sorted({*keep.member_ids, *other.member_ids})))


def _merge_duplicates(tracks: list[Track], cfg: RegistrationConfig) -> list[Track]:
    """Merge pairs that lie on each other's surface both ways (one object tracked twice)."""
    out = list(tracks)
    merged = True
    while merged:
        merged = False
        trees = [cfg.index(t.points) for t in out]
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                if (_on_surface(out[i], out[j], trees[j], cfg)
                        and _on_surface(out[j], out[i], trees[i], cfg)):
                    first, second = sorted((out[i], out[j]), key=lambda t: -t.seen_count)
                    out[i] = _combine(first, second, cfg)
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def _merge_handovers(tracks: list[Track], cfg: RegistrationConfig) -> list[Track]:
    """Merge pairs that share surface but were (almost) never seen in the same frame.

    That is one object whose candidate was lost (it left the view or turned a new side to the
    camera) and started again; two objects side by side share little surface and are seen
    together in most frames.
    """
    out = sorted(tracks, key=lambda t: -t.seen_count)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                if _handover(out[i], out[j], cfg):
                    out[i] = _combine(out[i], out[j], cfg)
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def _handover(a: Track, b: Track, cfg: RegistrationConfig) -> bool:
    together = np.intersect1d(a.frame_indices, b.frame_indices).size
    if together > cfg.handover_max_together * min(a.seen_count, b.seen_count):
        return False
    small, big = sorted((a, b), key=lambda t: t.points.shape[0])
    if box_gap(small.points.min(0), small.points.max(0), big.points.min(0),
                big.points.max(0)) > 4 * cfg.inlier_distance_m:
        return False
    return _share_on(small, big, cfg) >= cfg.handover_overlap


def _merge_enclosed(tracks: list[Track], cfg: RegistrationConfig) -> list[Track]:
    """Merge seldom-seen tracks lying mostly inside a larger track's convex hull into it.

    Two solid objects do not overlap, so a track inside another's hull is a part of that
    object whose surface the larger track never took in: most often a piece of a face seen
    only beside a nearer object that hides the rest of the face, in a few frames.
    """
    out = sorted(tracks, key=lambda t: -t.points.shape[0])
    k = 0
    while k < len(out):
        big = out[k]
        seldom = [t for t in out[k + 1:] if t.seen_count <= cfg.enclosed_max_seen * big.seen_count]
        planes = _hull_planes(big.points) if seldom else None  # the hull only when needed
        fragments = [] if planes is None else [
            t for t in seldom
            if _inside_share(t.points, planes, cfg.enclosed_tolerance_m) >= cfg.enclosed_fraction]
        out = _fold_into(out, k, fragments, cfg)
        k += 1
    return out


def _fold_into(tracks: list[Track], k: int, parts: list[Track],
               cfg: RegistrationConfig) -> list[Track]:
    """``tracks`` with ``parts`` combined into ``tracks[k]`` (in its place) and removed."""
    if not parts:
        return tracks
    big = tracks[k]
    for part in parts:
        big = _combine(big, part, cfg)
    return [big if t is tracks[k] else t for t in tracks if not any(t is p for p in parts)]


def _hull_planes(points: FloatArray) -> FloatArray | None:
    """(f, d + 1) facet planes (unit normal pointing out, offset) of the convex hull of
    (n, d) ``points`` (a solid in 3-D, a footprint in 2-D); None when it has no volume."""
    if points.shape[0] <= points.shape[1]:
        return None
    try:
        return np.asarray(ConvexHull(points).equations, dtype=np.float64)
    except QhullError:
        return None


def _inside_share(points: FloatArray, planes: FloatArray, tolerance: float) -> float:
    """Share of (n, d) ``points`` at most ``tolerance`` (m) outside the hull given by its
    (f, d + 1) planes (:func:`_hull_planes`)."""
    outside = np.max(points @ planes[:, :-1].T + planes[:, -1], axis=1)
    return float(np.mean(outside <= tolerance))


def _resolve_parts(tracks: list[Track], cfg: RegistrationConfig) -> list[Track]:
    """Settle tracks lying on the surface of a larger one, by how often each was seen.

    A track whose points all lie on a larger track's surface is either a fragment of that
    object (the larger one was seen at least as often: merge the fragment into it) or the
    larger one is several objects segmented as one (a part was seen on its own more often:
    drop the larger one), unless that part covers most of the larger one (``restart_share``):
    then it is the same object, seen again after its first track was lost, and they merge.
    A track seen as an instance of its own beside the larger one in most of its frames is a
    neighbour whose surface the larger one took in (``beside_together``, ``beside_seen``):
    it is no part of it.
    """
    out = sorted(tracks, key=lambda t: -t.points.shape[0])
    k = 0
    while k < len(out):
        big = out[k]
        tree = cfg.index(big.points)
        parts = [t for t in out[k + 1:]
                 if not _seen_beside(t, big, cfg) and _on_surface(t, big, tree, cfg)]
        if not parts:
            k += 1
            continue
        if cfg.drop_joined_pairs and _covered_by_pair(big, parts, cfg):
            del out[k]
            continue
        most_seen = max(parts, key=lambda p: p.seen_count)
        if (big.seen_count >= most_seen.seen_count
                or _share_on(big, most_seen, cfg) >= cfg.restart_share):
            out = _fold_into(out, k, parts, cfg)
            k += 1
        else:
            del out[k]
    return out


def _covered_by_pair(big: Track, parts: list[Track], cfg: RegistrationConfig) -> bool:
    """Whether two of the tracks lying on ``big``'s surface were seen as instances of their
    own in the same frames (``min_seen_frames`` of them or more) and together cover at least
    ``restart_share`` of its points: ``big`` is those two objects segmented as one where
    they touched."""
    r = cfg.inlier_distance_m
    on: dict[int, NDArray[np.bool_]] = {}  # big's points on each part, worked out once

    def on_part(k: int) -> NDArray[np.bool_]:
        if k not in on:
            on[k] = nearest_distances(big.points, cfg.index(parts[k].points), r) < r
        return on[k]

    for a in range(len(parts)):
        for b in range(a + 1, len(parts)):
            together = np.intersect1d(parts[a].frame_indices, parts[b].frame_indices).size
            if (together >= cfg.min_seen_frames
                    and float(np.mean(on_part(a) | on_part(b))) >= cfg.restart_share):
                return True
    return False


def _share_on(track: Track, other: Track, cfg: RegistrationConfig) -> float:
    """Share of ``track``'s points that lie on ``other``'s cloud (within the inlier distance)."""
    dist = nearest_distances(track.points, cfg.index(other.points), 4 * cfg.inlier_distance_m)
    return float(np.mean(dist < cfg.inlier_distance_m))


def _seen_beside(part: Track, big: Track, cfg: RegistrationConfig) -> bool:
    """Whether ``part`` was seen as an instance of its own beside ``big`` often enough to be
    another object (in ``beside_together`` of its frames and ``beside_seen`` of big's)."""
    if cfg.beside_together <= 0.0:
        return False
    together = np.intersect1d(part.frame_indices, big.frame_indices).size
    return (together >= cfg.beside_together * part.seen_count
            and part.seen_count >= cfg.beside_seen * big.seen_count)


def _on_surface(part: Track, big: Track, tree: SpatialIndex, cfg: RegistrationConfig) -> bool:
    """Whether ``part``'s points lie on ``big``'s cloud (merge threshold, part inlier share)."""
    bound = 4 * cfg.merge_threshold_m
    if box_gap(part.points.min(0), part.points.max(0), big.points.min(0),
                big.points.max(0)) > bound:
        return False
    dist = nearest_distances(part.points, tree, bound)
    return (_trimmed_mean(dist, cfg.chamfer_trim) < cfg.merge_threshold_m
            and float(np.mean(dist < cfg.inlier_distance_m)) >= cfg.min_part_inlier_fraction)
