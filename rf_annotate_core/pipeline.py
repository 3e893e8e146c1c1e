"""The streaming scene annotator shared by ``rf-annotate annotate`` and the ROS nodes.

Frames go in one at a time (segment -> back-project -> register, paper III-A) and tag reads
whenever they arrive; :meth:`SceneAnnotator.solve` builds the spatial profiles (III-B), solves
the matching (III-C) and maps every frame's instances to the final tracks (III-D). Only
compressed per-frame label images and downsampled instance clouds are kept, never frames.
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import image_positions, invert
from rf_annotate_core.matching import (
    MatchConfig,
    Matcher,
    MatchResult,
    build_match_inputs,
    configured_matcher,
    drop_uncertain,
    match_informative,
)
from rf_annotate_core.profiles import ProfileConfig, tag_differential_profiles
from rf_annotate_core.registration import (
    FrameInstance,
    InstanceRegistrar,
    PreparedInstances,
    RegistrationConfig,
    Track,
    cap_points,
    join_pieces,
    piece_counts,
    prepare_instances,
)
from rf_annotate_core.reprojection import (
    Reprojector,
    fill_enclosed,
    paint_epc_labels,
    split_mixed,
)
from rf_annotate_core.segmentation import DEFAULT_SEGMENTER, Segmenter, make_segmenter
from rf_annotate_core.types import FloatArray, RGBDFrame, TagReads


@dataclass(frozen=True)
class PipelineConfig:
    """Every tuning knob of the pipeline, one frozen config per stage.

    Attributes:
        segmenter: Name in the segmenter registry (``classical``, ``surface``, ``onnx``).
        segmenter_options: Keyword options for the segmenter (e.g. ``model`` for onnx).
        matcher: Name in the matcher registry (``coherent``, ``paper``, ``paper-unweighted``,
            ``robust``).
        matcher_options: Fields of the configured matcher's own config, by name (dotted for
            nested ones), e.g. ``{"temperature": 2.0, "facing.weight": 0}`` for
            ``coherent`` (a JSON object as a ROS parameter, ``--matcher-option KEY=VALUE`` on
            the command line); see :func:`rf_annotate_core.matching.configured_matcher`. They
            apply to ``matcher`` only, not to another matcher asked for by name.
        registration: Instance registration (paper III-A).
        profiles: Spatial profiles and w(t) (paper III-B).
        match: Similarity matching (paper III-C).
        reproject_max_distance_m: Largest Chamfer distance from a frame instance to the track
            it is labelled with (paper III-D) (m).
        reproject_follow_registration: A frame instance that the registration matched to a
            final track, alone in its frame, keeps that track where it lies within
            ``reproject_max_distance_m`` of it, though another lies nearer (a track that
            took a segment of two touching objects in some frames explains either object
            as well as the object's own track); False gives each instance the nearest track
            (:class:`~rf_annotate_core.reprojection.Reprojector`).
        reproject_samples: Points of each frame instance kept for the reprojection (a seeded
            sample; 0 keeps all), so memory grows by a few kB per frame, not by the clouds.
        split_within_m: A frame instance whose points lie partly off its track (at least
            ``split_off_own_m`` from it) and within this of another track (m) is split
            between them (:func:`~rf_annotate_core.reprojection.split_mixed`): one segment
            over two touching objects in a frame where the tracks keep them apart; 0 turns it
            off.
        split_off_own_m: See ``split_within_m`` (m).
        split_min_share: Least share of an instance's points for another track to take a part
            of it.
        split_min_points: Least number of its points for the same.
        fill_enclosed: Unlabelled pixels that the frame's segments together enclose (no path
            to the image's edge but through a segment: a bowl's floor, too low over the
            table to be segmented, whose outline is its inside, its rim and a neighbour in
            front; a seam between two objects) take the nearest segment's track in the
            labelled masks (:func:`~rf_annotate_core.reprojection.fill_enclosed`); the
            instances' clouds, and so registration and matching, stay as segmented.
        antenna_boresight: The antenna's boresight in its own frame (the tag reads'
            ``header.frame_id``): +x by REP 103. The matcher's RSSI beam model turns it with
            each frame's antenna pose. (0, 0, 0) says it is unknown: the beam is then taken
            to aim at the middle of the tracks.
    """

    segmenter: str = DEFAULT_SEGMENTER
    segmenter_options: Mapping[str, Any] = field(default_factory=dict)
    matcher: str = 'coherent'
    matcher_options: Mapping[str, Any] = field(default_factory=dict)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    profiles: ProfileConfig = field(default_factory=ProfileConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    reproject_max_distance_m: float = 0.03
    reproject_follow_registration: bool = True
    reproject_samples: int = 256
    split_within_m: float = 0.01
    split_off_own_m: float = 0.02
    split_min_share: float = 0.15
    split_min_points: int = 12
    fill_enclosed: bool = True
    antenna_boresight: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.reproject_samples < 0 or not self.reproject_max_distance_m > 0:
            msg = ('PipelineConfig: reproject_samples must be >= 0 and reproject_max_distance_m '
                   f'> 0, got {self.reproject_samples} and {self.reproject_max_distance_m}')
            raise ConfigError(msg)
        if min(self.split_within_m, self.split_off_own_m, self.split_min_share,
               self.split_min_points) < 0 or self.split_min_share > 1:
            msg = ('PipelineConfig: split_within_m, split_off_own_m, split_min_points must be '
                   f'>= 0 and split_min_share in [0, 1], got {self.split_within_m}, '
                   f'{self.split_off_own_m}, {self.split_min_points}, {self.split_min_share}')
            raise ConfigError(msg)
        bore = np.asarray(self.antenna_boresight, dtype=np.float64)
        if bore.shape != (3,) or not np.all(np.isfinite(bore)):
            msg = ('PipelineConfig.antenna_boresight must be 3 finite numbers, got '
                   f'{self.antenna_boresight!r}')
            raise ConfigError(msg)
        if self.matcher_options:
            configured_matcher(self.matcher, self.matcher_options)  # fail early, by name


_UNCAPPED = 1 << 40


def reference_config(config: PipelineConfig | None = None) -> PipelineConfig:
    """The straightforward path of ``config``: the speed benchmark's reference.

    Segmentation at full resolution (``classical``; ``surface`` is defined on its own
    240 rows and stays as configured), every pixel back-projected, no point caps or
    sub-samples (voxel-downsampled clouds only) and exhaustive nearest-neighbour search; the
    labels it gives are the ones the fast path approximates.
    """
    config = config or PipelineConfig()
    options = dict(config.segmenter_options)
    if config.segmenter == 'classical':
        options['max_rows'] = 0
    registration = dataclasses.replace(
        config.registration, pixel_stride=1, max_sample_rows=0, brute_force=True,
        max_points_per_instance=_UNCAPPED, max_track_points=_UNCAPPED,
        chamfer_samples=_UNCAPPED)
    return dataclasses.replace(config, segmenter_options=options, registration=registration,
                               reproject_samples=0)


@dataclass(frozen=True)
class FrameRecord:
    """What the annotator keeps of one frame.

    Attributes:
        index: Frame index in the sequence.
        stamp_ns: Colour stamp (ns).
        shape: (H, W) of the image.
        labels_z: zlib-compressed (H, W) segmentation labels (:func:`compress_labels`).
        instances: Downsampled world clouds of the frame's instances.
        t_world_camera: (4, 4) camera pose.
        t_world_antenna: (4, 4) antenna pose.
    """

    index: int
    stamp_ns: int
    shape: tuple[int, int]
    labels_z: bytes
    instances: tuple[FrameInstance, ...]
    t_world_camera: FloatArray
    t_world_antenna: FloatArray

    @classmethod
    def of_labels(cls, labels: NDArray[np.integer], *, index: int, stamp_ns: int,
                  instances: tuple[FrameInstance, ...], t_world_camera: FloatArray,
                  t_world_antenna: FloatArray) -> FrameRecord:
        """A record keeping the (H, W) segmentation ``labels`` compressed."""
        labels_z, shape = compress_labels(labels)
        return cls(index=index, stamp_ns=stamp_ns, shape=shape, labels_z=labels_z,
                   instances=instances, t_world_camera=t_world_camera,
                   t_world_antenna=t_world_antenna)

    def labels(self) -> NDArray[np.uint16]:
        """The (H, W) segmentation label image."""
        return decompress_labels(self.labels_z, self.shape)


def compress_labels(labels: NDArray[np.integer]) -> tuple[bytes, tuple[int, int]]:
    """An (H, W) segmentation as a :class:`FrameRecord` keeps it: one byte a pixel when
    every label is below 256 (half the bytes to compress, the same labels), else two;
    zlib level 1."""
    lab = np.asarray(labels)
    small = lab.size == 0 or int(lab.max()) < 256
    seg = np.ascontiguousarray(lab, dtype=np.uint8 if small else np.uint16)
    return zlib.compress(seg.tobytes(), 1), (int(seg.shape[0]), int(seg.shape[1]))


def decompress_labels(labels_z: bytes, shape: tuple[int, int]) -> NDArray[np.uint16]:
    """The (H, W) uint16 labels of :func:`compress_labels` (its size says one or two bytes
    a pixel)."""
    raw = zlib.decompress(labels_z)
    pixels = shape[0] * shape[1]
    if len(raw) == pixels:
        return np.frombuffer(raw, dtype=np.uint8).astype(np.uint16).reshape(shape)
    if len(raw) != 2 * pixels:
        msg = f'compressed labels hold {len(raw)} bytes, not one or two a pixel of {shape}'
        raise ConfigError(msg)
    return np.frombuffer(raw, dtype=np.uint16).reshape(shape)


@dataclass(frozen=True)
class PreparedFrame:
    """The frame-local work of one frame (:meth:`SceneAnnotator.prepare`), small to pass
    between processes.

    Attributes:
        labels_z: Its segmentation, compressed as :class:`FrameRecord` keeps it.
        shape: (H, W) of the segmentation.
        registration: Its instances and joints.
        seconds: Time spent segmenting and back-projecting (s).
    """

    labels_z: bytes
    shape: tuple[int, int]
    registration: PreparedInstances
    seconds: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SceneResult:
    """The scene's answer: tracks, the matching, and how labels map to tags.

    Attributes:
        tracks: Final tracks X (after pruning), ids >= 1.
        epcs: Every tag seen, sorted; a tag's ``label`` is its position here + 1.
        match: The matcher's result (indices into ``tracks`` and ``epcs``).
        epc_of_track: Track id -> EPC for the matched tracks.
        confidence_of_track: Track id -> assignment confidence in [0, 1].
        frame_tracks: Per frame record, instance label -> track id (0 = none).
        matcher: Name of the matcher used.
        matcher_options: The options it ran with (``PipelineConfig.matcher_options`` for the
            configured matcher, none for another asked for by name).
    """

    tracks: tuple[Track, ...]
    epcs: tuple[str, ...]
    match: MatchResult
    epc_of_track: dict[int, str]
    confidence_of_track: dict[int, float]
    frame_tracks: tuple[dict[int, int], ...]
    matcher: str
    matcher_options: Mapping[str, Any] = field(default_factory=dict)

    def label_of_epc(self, epc: str) -> int:
        """Stable 16-bit label of a tag: its 1-based position in the sorted EPC list."""
        return self.epcs.index(epc) + 1

    @property
    def label_of_track(self) -> dict[int, int]:
        """Track id -> label for the matched tracks."""
        return {tid: self.label_of_epc(epc) for tid, epc in self.epc_of_track.items()}


def match_scene(config: PipelineConfig, tracks: Sequence[Track], reads: TagReads,
                frame_stamps_ns: NDArray[np.int64], antenna_positions: FloatArray, *,
                matcher: str | Matcher | None = None,
                timings: dict[str, float] | None = None,
                antenna_axes: FloatArray | None = None,
                joined: Mapping[tuple[int, int], int] | None = None) -> SceneResult:
    """Spatial profiles (III-B) and the matching (III-C) of one scene, without the per-frame
    reprojection (``frame_tracks`` is empty).

    A plain function of plain data, so that it can run in another process (the ROS matcher's
    live solves).

    Args:
        config: The pipeline's settings (profiles, match, and the matcher's name).
        tracks: The final tracks.
        reads: Every tag read of the scene.
        frame_stamps_ns: (F,) colour stamps of the frames.
        antenna_positions: (F, 3) antenna position at each frame (m).
        matcher: A matcher, or its name, instead of ``config.matcher``.
        timings: Seconds to add the time of the profiles and of the matching to.
        antenna_axes: (F, 3) antenna boresight in the world at each frame, if known (see
            :meth:`SceneAnnotator.antenna_axes`).
        joined: Track id pair -> frames where their segments were joined, or where both
            were seen when one lies within the other
            (:func:`~rf_annotate_core.registration.piece_counts`); with
            ``registration.join_pieces``, pieces are merged after this matching (never two
            tagged tracks) and the merged tracks matched again.
    """
    given: Matcher | None = None
    if isinstance(matcher, str) or matcher is None:
        name = matcher or config.matcher
    else:  # taken as is: the annotator's own matcher is already configured
        name, given = matcher.name, matcher
    options = dict(config.matcher_options) if name == config.matcher else {}
    chosen = given if given is not None else configured_matcher(name, options)
    tracks = tuple(tracks)
    epcs = tuple(reads.epcs)

    # the tags' profiles do not change with the tracks, nor does the matcher's per-tag work
    # (see MatchInputs.memo): both are shared by the solves before and after joining
    t0 = time.perf_counter()
    tag_profiles = tag_differential_profiles(reads, list(epcs), frame_stamps_ns, config.profiles)
    if timings is not None:
        timings['profiles'] = timings.get('profiles', 0.0) + time.perf_counter() - t0
    memo: dict[Any, Any] = {}

    def solve(candidates: tuple[Track, ...]) -> tuple[MatchResult, MatchResult]:
        """The matching of ``candidates``, before and after dropping uncertain pairs."""
        t0 = time.perf_counter()
        inputs = build_match_inputs(tracks=list(candidates), reads=reads, epcs=list(epcs),
                                    frame_stamps_ns=frame_stamps_ns,
                                    antenna_positions=antenna_positions,
                                    config=config.profiles, antenna_axes=antenna_axes,
                                    delta_s_y=tag_profiles, memo=memo)
        t1 = time.perf_counter()
        found = match_informative(chosen, inputs, config.match)
        if timings is not None:
            timings['profiles'] = timings.get('profiles', 0.0) + t1 - t0
            timings['matching'] = timings.get('matching', 0.0) + time.perf_counter() - t1
        return found, drop_uncertain(found, config.match.min_confidence)

    every, match = solve(tracks)
    if joined and config.registration.join_pieces:
        # a track that took a tag, however uncertain, holds a tagged object: never joined
        tagged = {tracks[a.track_index].track_id for a in every.pairs}
        merged = tuple(join_pieces(tracks, joined, config.registration, tagged))
        if len(merged) < len(tracks):
            tracks, (_every, match) = merged, solve(merged)
    epc_of_track = {tracks[a.track_index].track_id: epcs[a.tag_index] for a in match.pairs}
    conf = {tracks[a.track_index].track_id: float(a.confidence) for a in match.pairs}
    return SceneResult(tracks, epcs, match, epc_of_track, conf, (), name, options)


def reprojector(config: PipelineConfig, tracks: Sequence[Track]) -> Reprojector:
    """The reprojection (paper III-D) onto ``tracks`` with ``config``'s settings."""
    return Reprojector(list(tracks), max_distance_m=config.reproject_max_distance_m,
                       index=config.registration.index,
                       follow_registration=config.reproject_follow_registration)


def split_frame(config: PipelineConfig, reprojector: Reprojector, seg: NDArray[np.integer],
                instances: Sequence[FrameInstance], tracks: Mapping[int, int],
                ) -> tuple[NDArray[np.uint16], dict[int, int]]:
    """One frame's segmentation and label -> track map with the instances that straddle two
    tracks split between them (``config.split_*``; unchanged with ``split_within_m`` = 0)
    and, with ``config.fill_enclosed``, the unlabelled pixels the segments enclose given to
    the nearest segment."""
    out, tracks = np.asarray(seg, dtype=np.uint16), dict(tracks)
    if config.split_within_m > 0:
        out, tracks = split_mixed(out, list(instances), tracks, reprojector,
                                  within_m=config.split_within_m,
                                  off_own_m=config.split_off_own_m,
                                  min_share=config.split_min_share,
                                  min_points=config.split_min_points)
    if config.fill_enclosed:
        out = fill_enclosed(out)
    return out, tracks


class SceneAnnotator:
    """Streaming RF-Annotate pipeline for one scene (see module docs)."""

    def __init__(self, config: PipelineConfig | None = None,
                 segmenter: Segmenter | None = None) -> None:
        self.config = config or PipelineConfig()
        self._segmenter = segmenter
        self._matcher = configured_matcher(self.config.matcher, self.config.matcher_options)
        self.registrar = InstanceRegistrar(self.config.registration)
        self.records: list[FrameRecord] = []
        self._reads: list[TagReads] = []
        self._reprojection: tuple[SceneResult, Reprojector] | None = None
        self.timings: defaultdict[str, float] = defaultdict(float)
        """Seconds spent per stage (segmentation, registration, profiles, matching,
        reprojection)."""

    @property
    def segmenter(self) -> Segmenter:
        """The segmenter (built from the config on first use)."""
        if self._segmenter is None:
            self._segmenter = make_segmenter(self.config.segmenter,
                                             **dict(self.config.segmenter_options))
        return self._segmenter

    def add_record(self, record: FrameRecord) -> None:
        """Add a frame that was segmented and registered elsewhere (the ROS registrar node)."""
        if record.index != len(self.records):
            msg = f'Frame record {record.index} added as frame {len(self.records)}'
            raise ConfigError(msg)
        self.records.append(record)

    def add_frame(self, frame: RGBDFrame, labels: NDArray[np.integer] | None = None,
                  ) -> FrameRecord:
        """Segment (unless ``labels`` are given) and register one frame."""
        return self.add_prepared(frame, self.prepare(frame, labels, joints_now=False))

    def prepare(self, frame: RGBDFrame, labels: NDArray[np.integer] | None = None, *,
                joints_now: bool = True) -> PreparedFrame:
        """What the frame alone decides: its segmentation (unless ``labels`` are given), its
        instances and joints. Any process may do this ahead of :meth:`add_prepared`, in any
        order; the result does not depend on the frames before.
        """
        t0 = time.perf_counter()
        seg = self.segmenter.segment(frame) if labels is None else np.asarray(labels)
        t1 = time.perf_counter()
        prepared = prepare_instances(frame, seg, self.config.registration, joints_now=joints_now)
        labels_z, shape = compress_labels(seg)
        return PreparedFrame(labels_z=labels_z, shape=shape, registration=prepared,
                             seconds=(t1 - t0, time.perf_counter() - t1))

    def add_prepared(self, frame: RGBDFrame, prepared: PreparedFrame) -> FrameRecord:
        """Register a frame whose :meth:`prepare` is done (frames in order)."""
        t0 = time.perf_counter()
        matched = self.registrar.add_frame(frame, None, prepared.registration)
        self.timings['segmentation'] += prepared.seconds[0]
        self.timings['registration'] += prepared.seconds[1] + time.perf_counter() - t0
        record = FrameRecord(
            index=len(self.records), stamp_ns=frame.stamp_ns, shape=prepared.shape,
            labels_z=prepared.labels_z,
            instances=self.thinned(frame.index, [inst for inst, _cid in matched], frame),
            t_world_camera=frame.t_world_camera, t_world_antenna=frame.t_world_antenna)
        self.records.append(record)
        return record

    def thinned(self, index: int, instances: list[FrameInstance],
                frame: RGBDFrame | None = None) -> tuple[FrameInstance, ...]:
        """The instances of frame ``index`` as a frame record keeps them: at most
        ``reproject_samples`` points each (a sample seeded by the frame index), and with
        ``frame`` where each point lies in its image (``pixels_uv``)."""
        n = self.config.reproject_samples
        if n and any(i.points_world.shape[0] > n for i in instances):
            rng = np.random.default_rng([self.config.registration.seed, max(index, 0)])
            instances = [dataclasses.replace(i, points_world=cap_points(i.points_world, n, rng))
                         for i in instances]
        if frame is None:
            return tuple(instances)
        t_camera_world = invert(frame.t_world_camera)
        return tuple(dataclasses.replace(i, pixels_uv=image_positions(
            i.points_world, t_camera_world, frame.intrinsics)) for i in instances)

    def add_reads(self, reads: TagReads) -> None:
        """Add tag reads (any batch size, any order)."""
        if len(reads):
            self._reads.append(reads)

    @property
    def reads(self) -> TagReads:
        """All tag reads so far, sorted by stamp."""
        if len(self._reads) > 1:
            self._reads = [TagReads.concatenate(self._reads)]
        return self._reads[0] if self._reads else TagReads.empty()

    def frame_geometry(self) -> tuple[NDArray[np.int64], FloatArray]:
        """(F,) colour stamps (ns) and (F, 3) antenna positions (m) of the frames so far."""
        stamps = np.array([r.stamp_ns for r in self.records], dtype=np.int64)
        antenna = np.array([r.t_world_antenna[:3, 3] for r in self.records]).reshape(-1, 3)
        return stamps, antenna

    def antenna_axes(self) -> FloatArray | None:
        """(F, 3) antenna boresight in the world frame at each frame so far, from the
        antenna poses and ``config.antenna_boresight`` (None where that is (0, 0, 0))."""
        bore = np.asarray(self.config.antenna_boresight, dtype=np.float64)
        if not np.linalg.norm(bore) > 0:
            return None
        rot = np.array([r.t_world_antenna[:3, :3] for r in self.records]).reshape(-1, 3, 3)
        return np.asarray(rot @ (bore / np.linalg.norm(bore)), dtype=np.float64)

    def solve(self, matcher: str | None = None,
              tracks: Sequence[Track] | None = None, *, reproject: bool = True,
              joined: Mapping[tuple[int, int], int] | None = None) -> SceneResult:
        """Tracks, matching and per-frame track maps from everything added so far.

        Args:
            matcher: Matcher name to use instead of the configured one (e.g. to compare
                matchers on one registration).
            tracks: Tracks to use instead of this annotator's registrar's (the ROS matcher
                node receives them from the registrar node).
            reproject: Map every frame's instances to the tracks (``frame_tracks``); without,
                ``frame_tracks`` is empty (a live solve labels each frame as it comes).
            joined: With ``tracks``: which of them were joined in how many frames (the ROS
                registrar sends it beside them); with this annotator's own registrar it comes
                from there.
        """
        t0 = time.perf_counter()
        if tracks is None:
            tracks = self.registrar.tracks()
            if self.config.registration.join_pieces:
                joined = piece_counts(tracks, self.registrar.joints(), self.config.registration)
        tracks = tuple(tracks)
        self.timings['registration'] += time.perf_counter() - t0  # the final merges
        stamps, antenna = self.frame_geometry()
        result = match_scene(self.config, tracks, self.reads, stamps, antenna,
                             matcher=self._matcher if matcher is None else matcher,
                             timings=self.timings, antenna_axes=self.antenna_axes(),
                             joined=joined)
        if not reproject:
            return result
        t1 = time.perf_counter()
        reprojector = self.reprojector(result.tracks)
        frame_tracks = tuple(reprojector.assign(list(r.instances)) for r in self.records)
        self.timings['reprojection'] += time.perf_counter() - t1
        return dataclasses.replace(result, frame_tracks=frame_tracks)

    def reprojector(self, tracks: Sequence[Track]) -> Reprojector:
        """The reprojection (paper III-D) onto ``tracks`` with this pipeline's settings."""
        return reprojector(self.config, tracks)

    def reprojection_of(self, result: SceneResult) -> Reprojector:
        """The reprojection onto ``result``'s tracks, built once for the latest result."""
        if self._reprojection is None or self._reprojection[0] is not result:
            self._reprojection = (result, self.reprojector(result.tracks))
        return self._reprojection[1]

    def labelled_mask(self, record: FrameRecord, result: SceneResult,
                      seg: NDArray[np.uint16] | None = None) -> NDArray[np.uint16]:
        """(H, W) EPC labels of one frame (0 = unlabelled); ``seg``: its labels, if decoded."""
        seg, tracks = split_frame(self.config, self.reprojection_of(result),
                                  record.labels() if seg is None else seg, record.instances,
                                  result.frame_tracks[record.index])
        return paint_epc_labels(seg, tracks, result.label_of_track)
