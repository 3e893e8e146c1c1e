"""Offline annotation of one recording: bag in, output directory (design.md contract) out."""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import pickle
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core import output as out_mod
from rf_annotate_core.bagio import Recording, SyncConfig, TopicConfig
from rf_annotate_core.errors import BagError
from rf_annotate_core.output import LabelMap, OutputDirectory
from rf_annotate_core.parallel import FramePool, check_threads
from rf_annotate_core.pipeline import (
    PipelineConfig,
    SceneAnnotator,
    SceneResult,
    decompress_labels,
    reprojector,
    split_frame,
)
from rf_annotate_core.registration import FrameInstance, Track
from rf_annotate_core.reprojection import Reprojector, paint_epc_labels, paint_labels
from rf_annotate_core.salvage import Salvage
from rf_annotate_core.types import RGBDFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AnnotateOptions:
    """How one recording is read and written.

    Attributes:
        topics: Input topic names.
        sync: Stamp pairing tolerances.
        label_map: EPC (prefix) -> class name; None names categories by EPC.
        overlays: Write pictures for people into ``overlays/``.
        overlay_stride: Write an overlay for every n-th frame.
        report: Write ``report.png`` (profiles, w(t), reward matrix).
        progress: Show a progress bar on stderr.
        strict: Refuse a recording that was not closed (no ``metadata.yaml``, an MCAP file
            cut short) instead of reading it up to its last complete chunk.
        threads: Cores for one recording: with 2 or more (and a recording of at least
            :data:`MIN_PARALLEL_FRAMES` frames), the frame-local work (segmentation,
            back-projection, joints, thumbnails) and the report run in ``threads`` worker
            processes ahead of the rest (``rf_annotate_core.parallel``); the outputs are the
            same.
    """

    topics: TopicConfig = field(default_factory=TopicConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    label_map: LabelMap | None = None
    overlays: bool = True
    overlay_stride: int = 5
    report: bool = True
    progress: bool = True
    strict: bool = False
    threads: int = 1


MIN_PARALLEL_FRAMES = 40
"""Shorter recordings are annotated in one process whatever ``threads`` says: starting the
workers (about a second) would cost more than they save."""

CLOSE_CALL = 0.6
"""Confidence below which the summary calls an assignment a close call."""

SETTLING_S = 30.0
"""Recording length (s) from which hopping reads usually pin a tag's range (docs/matching.md)."""


@dataclass(frozen=True)
class TagSummary:
    """One tag's outcome."""

    epc: str
    category: str
    track_id: int | None
    confidence: float
    reads: int
    reason: str = ''


@dataclass(frozen=True)
class AnnotateSummary:
    """What ``annotate_bag`` did, for the command's closing lines and for tests."""

    bag: Path
    out: Path
    frames: int
    recording_s: float
    seconds: float
    tracks: int
    tags: tuple[TagSummary, ...]
    unmatched_tracks: tuple[int, ...]
    skipped: dict[str, int]
    timings: dict[str, float]
    channels: int = 0
    salvage: str = ''

    @property
    def assignments(self) -> tuple[TagSummary, ...]:
        """The tags that were matched to a track."""
        return tuple(t for t in self.tags if t.track_id is not None)

    def lines(self) -> list[str]:
        """Human-readable summary."""
        rt = self.seconds / self.recording_s if self.recording_s > 0 else float('nan')
        out = [f'{self.bag}: {self.frames} frames, {self.tracks} tracks, '
               f'{len(self.assignments)}/{len(self.tags)} tags matched '
               f'in {self.seconds:.1f} s ({rt:.2f} x recording time) -> {self.out}']
        for t in self.tags:
            if t.track_id is None:
                out.append(f'  {t.epc}  unmatched ({t.reason or "no track"}), {t.reads} reads')
            else:
                out.append(f'  {t.epc}  -> track {t.track_id:3d}  confidence {t.confidence:.2f}'
                           f'  [{t.category}]')
        close = [t for t in self.assignments if t.confidence < CLOSE_CALL]
        if close:
            out.append(f'  {len(close)} of {len(self.assignments)} assignments are close calls '
                       f'(confidence < {CLOSE_CALL}): the reads fit another assignment almost '
                       f'as well; --min-confidence {CLOSE_CALL} leaves them unlabelled (see '
                       f'docs/matching.md)')
            if self.channels > 1 and self.recording_s < SETTLING_S:
                out.append(f'  the reader hopped over {self.channels} channels: in a '
                           f"{self.recording_s:.0f} s recording the phase pins a tag's bearing "
                           f'but hardly its range along the line of sight; a recording of '
                           f'{SETTLING_S:.0f} s or more, sweeping the antenna up and down as well '
                           f'as sideways, settles most of them')
        if self.unmatched_tracks:
            out.append(f'  unmatched tracks: {", ".join(map(str, self.unmatched_tracks))}')
        if self.salvage:
            out.append(f'  {self.salvage}; the labels cover what was read (--strict refuses '
                       'such a recording)')
        if self.skipped:
            skipped = sorted(self.skipped.items())
            out.append('  skipped: ' + ', '.join(f'{k} x{v}' for k, v in skipped))
        return out


def _overlay_names(label_map: LabelMap, result: SceneResult) -> dict[int, str]:
    """Label -> the name an overlay shows; a close call (confidence below CLOSE_CALL) is
    marked with its confidence, e.g. ``..3F1A2B ?0.55``, so that a reviewer sees which labels
    the reads hardly support."""
    names = label_map.short_names(result.epcs)
    for track_id, epc in result.epc_of_track.items():
        conf = result.confidence_of_track.get(track_id, 1.0)
        if conf < CLOSE_CALL:
            names[result.label_of_epc(epc)] += f' ?{conf:.2f}'
    return names


def annotate_bag(bag: str | Path, out: str | Path, config: PipelineConfig | None = None,
                 options: AnnotateOptions | None = None) -> AnnotateSummary:
    """Annotate one recording and write the output directory (whole or not at all)."""
    config = config or PipelineConfig()
    options = options or AnnotateOptions()
    bag, out = Path(bag), Path(out)
    out_mod.check_output_dir(out)
    check_threads(options.threads)
    t_start = time.perf_counter()
    with contextlib.ExitStack() as stack:
        rec = stack.enter_context(Recording(bag, options.topics, options.sync,
                                            strict=options.strict))
        t0 = time.perf_counter()
        annotator = SceneAnnotator(config)
        n_color = sum(c.msgcount for c in rec._connections(options.topics.color,
                                                           ('sensor_msgs/msg/Image',)))
        pool = None
        if options.threads > 1 and n_color >= MIN_PARALLEL_FRAMES:
            pool = stack.enter_context(FramePool(config, options.threads))
        waits: dict[str, float] = {}
        thumbs: dict[int, bytes] = {}
        stride = max(1, options.overlay_stride)

        def wants_thumb(frame: RGBDFrame) -> bool:
            return options.overlays and frame.index % stride == 0

        frames = _progress(rec.frames(), n_color, options.progress, bag.name)
        work_s = thumbs_s = 0.0
        if pool is None:
            for frame in frames:
                t1 = time.perf_counter()
                annotator.add_frame(frame)
                t2 = time.perf_counter()
                if wants_thumb(frame):
                    thumbs[frame.index] = out_mod.jpeg_bytes(frame.color)
                thumbs_s += time.perf_counter() - t2
                work_s += time.perf_counter() - t1
        else:
            for done in pool.map(frames, wants_thumb):
                t1 = time.perf_counter()
                annotator.add_prepared(done.frame, done.work)
                work_s += time.perf_counter() - t1
                if done.thumb is not None:
                    thumbs[done.frame.index] = done.thumb
        decode_s = time.perf_counter() - t0 - work_s
        if pool is not None:  # what the parent waited for is not decoding
            decode_s -= pool.waited_s
            waits['waiting for workers'] = pool.waited_s
        reads = rec.static_scene().reads
        annotator.add_reads(reads)  # read in the same pass as the frames
        if not annotator.records:
            msg = f'{bag}: no usable frames'
            raise BagError(msg)
        # with workers, each frame's reprojection is done in a worker with its outputs
        result = annotator.solve(reproject=pool is None)
        t_write = time.perf_counter()
        tags = write_output(out, bag, annotator, result, options, thumbs, salvage=rec.salvage,
                            pool=pool)
        timings = {'bag decode': decode_s, **annotator.timings,
                   'output writing': time.perf_counter() - t_write + thumbs_s, **waits}
        matched_ids = set(result.epc_of_track)
        return AnnotateSummary(
            bag=bag, out=out, frames=len(annotator.records), recording_s=_span_s(annotator),
            seconds=time.perf_counter() - t_start, tracks=len(result.tracks), tags=tags,
            unmatched_tracks=tuple(t.track_id for t in result.tracks
                                   if t.track_id not in matched_ids),
            skipped=dict(rec.stats.skipped), timings=timings,
            channels=int(np.unique(reads.frequency_khz).size),
            salvage=rec.salvage.describe() if rec.salvage else '')


def _span_s(annotator: SceneAnnotator) -> float:
    recs = annotator.records
    if len(recs) < 2:
        return 0.0
    n = len(recs)
    return (recs[-1].stamp_ns - recs[0].stamp_ns) * 1e-9 * n / (n - 1)


def _progress(items: Any, total: int, enabled: bool, name: str) -> Any:
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, total=total, desc=f'annotate {name}', unit='frame', leave=False)


SHEET_PICTURES = 12
"""Overlays on the contact sheet ``overlays/summary.jpg``, evenly spaced over the scene."""


def write_output(out: Path, bag: Path, annotator: SceneAnnotator, result: SceneResult,
                 options: AnnotateOptions, thumbs: dict[int, bytes] | None = None, *,
                 salvage: Salvage | None = None,
                 pool: FramePool | None = None) -> tuple[TagSummary, ...]:
    """Write the output directory of one solved scene (whole or not at all).

    Args:
        out: Output directory (must not exist).
        bag: The recording (recorded in assignments.json).
        annotator: The annotator holding the frame records.
        result: Its solved scene.
        options: Label map, overlays, report.
        thumbs: JPEG colour frames by frame index, for the overlays.
        salvage: What was read of a recording that was not closed (None: a closed one).
        pool: Worker processes: the report is drawn there and the frames' outputs are
            written there. Where ``result`` has no ``frame_tracks`` (solved without
            reprojection), each frame is reprojected there too (with ``pool``) or here.
    """
    thumbs = thumbs or {}
    read_epcs = annotator.reads.epc
    label_map = options.label_map or LabelMap({})
    category_names = sorted({label_map.category_of(e) for e in result.epcs})
    category_id = {name: i + 1 for i, name in enumerate(category_names)}
    reads_per_epc = dict(zip(*np.unique(read_epcs, return_counts=True)))
    scene = SceneLabels.of(result, label_map, category_id)
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    sheet: list[NDArray[np.uint8]] = []
    overlaid = sorted(thumbs)
    on_sheet = set(overlaid[::max(1, len(overlaid) // SHEET_PICTURES)][:SHEET_PICTURES])
    with contextlib.ExitStack() as stack, OutputDirectory(out) as od:
        report = None
        if options.report and pool is not None:
            report = pool.submit(draw_report, od.path('report.png'),
                                 **_report_inputs(annotator, result))
        tracks_file = None
        if annotator.records and (not result.frame_tracks
                                  or annotator.config.split_within_m > 0):
            tracks_file = stack.enter_context(_tracks_file(annotator.config, result.tracks))
        jobs = (FrameJob(rec.index, rec.stamp_ns, rec.shape, rec.labels_z,
                         result.frame_tracks[rec.index] if result.frame_tracks else None,
                         thumbs.pop(rec.index, None), rec.index in on_sheet, od.path(),
                         rec.instances if tracks_file is not None else (), tracks_file)
                for rec in annotator.records)
        done = (map(write_frame, jobs, itertools.repeat(scene)) if pool is None
                else pool.ordered(write_frame, jobs, scene))
        for image, anns, pic in done:
            for ann in anns:  # numbered from 1 in each frame: from 1 over the scene here
                ann['id'] += len(annotations)
            images.append(image)
            annotations.extend(anns)
            if pic is not None:
                sheet.append(pic)
        if sheet:
            from PIL import Image

            Image.fromarray(out_mod.contact_sheet(sheet)).save(
                od.path(out_mod.OVERLAYS, 'summary.jpg'), quality=90)
        od.write_json('annotations.json', {
            'info': {'description': f'RF-Annotate labels of {bag.name}', 'version': '1.0'},
            'images': images,
            'categories': [{'id': i, 'name': n, 'supercategory': 'object'}
                           for n, i in category_id.items()],
            'annotations': annotations})
        tags = _tag_summaries(result, label_map, reads_per_epc)
        od.write_json('assignments.json', _assignments_json(bag, annotator, result, tags,
                                                            salvage))
        if report is not None:
            report.result()
        elif options.report:
            draw_report(od.path('report.png'), **_report_inputs(annotator, result))
    return tags


@dataclass(frozen=True)
class SceneLabels:
    """What each frame's outputs need of the solved scene (small enough to send to a worker
    with every frame).

    Attributes:
        epcs: The scene's EPCs; label ``k`` is ``epcs[k - 1]``.
        label_of_track: Track id -> EPC label of the tracks that carry one.
        track_of_epc: EPC -> its track id.
        category_of_epc: EPC -> its COCO category id.
        score_of_track: Track id -> its assignment confidence, rounded as written.
        names: EPC label -> the name written on the overlays.
    """

    epcs: tuple[str, ...]
    label_of_track: dict[int, int]
    track_of_epc: dict[str, int]
    category_of_epc: dict[str, int]
    score_of_track: dict[int, float]
    names: dict[int, str]

    @classmethod
    def of(cls, result: SceneResult, label_map: LabelMap,
           category_id: dict[str, int]) -> SceneLabels:
        """The labels of ``result`` under ``label_map``'s categories (ids ``category_id``)."""
        return cls(tuple(result.epcs), dict(result.label_of_track),
                   {epc: tid for tid, epc in result.epc_of_track.items()},
                   {e: category_id[label_map.category_of(e)] for e in result.epcs},
                   {t: round(c, 4) for t, c in result.confidence_of_track.items()},
                   _overlay_names(label_map, result))


@dataclass(frozen=True)
class FrameJob:
    """One frame's outputs to write: its record's labels and track map (None: reproject its
    ``instances`` onto the tracks of ``tracks_file``), its overlay's JPEG (None: no
    overlay), whether the overlay goes on the contact sheet, the output folder."""

    index: int
    stamp_ns: int
    shape: tuple[int, int]
    labels_z: bytes
    frame_tracks: dict[int, int] | None
    thumb: bytes | None
    on_sheet: bool
    out: Path
    instances: tuple[FrameInstance, ...] = ()
    tracks_file: Path | None = None


@contextlib.contextmanager
def _tracks_file(config: PipelineConfig, tracks: Sequence[Track]) -> Iterator[Path]:
    """A temporary file holding the pipeline's settings and the final tracks, from which each
    worker builds the reprojection once (removed afterwards)."""
    fd, name = tempfile.mkstemp(prefix='rf-annotate-tracks-', suffix='.pickle')
    try:
        with os.fdopen(fd, 'wb') as f:
            pickle.dump((config, tuple(tracks)), f, protocol=pickle.HIGHEST_PROTOCOL)
        yield Path(name)
    finally:
        global _REPROJECTOR
        if _REPROJECTOR is not None and _REPROJECTOR[0] == Path(name):
            _REPROJECTOR = None  # reprojected here (no workers): let its trees go
        Path(name).unlink(missing_ok=True)


_REPROJECTOR: tuple[Path, PipelineConfig, Reprojector] | None = None
"""The settings and reprojection of this process's last tracks file (built once)."""


def _reprojection(tracks_file: Path) -> tuple[PipelineConfig, Reprojector]:
    """The settings and the reprojection of a tracks file (built once a process)."""
    global _REPROJECTOR
    if _REPROJECTOR is None or _REPROJECTOR[0] != tracks_file:
        with tracks_file.open('rb') as f:
            config, tracks = pickle.load(f)
        _REPROJECTOR = (tracks_file, config, reprojector(config, tracks))
    return _REPROJECTOR[1], _REPROJECTOR[2]


def _frame_labels(job: FrameJob) -> tuple[NDArray[np.uint16], dict[int, int]]:
    """The job's segmentation and instance label -> track id map: reprojected here when it
    has no map, and with the instances that straddle two tracks split where it has a tracks
    file (:func:`~rf_annotate_core.pipeline.split_frame`)."""
    seg = decompress_labels(job.labels_z, job.shape)
    if job.tracks_file is None:
        if job.frame_tracks is None:
            raise ValueError(f'frame {job.index}: neither a track map nor a tracks file')
        return seg, job.frame_tracks
    config, reproject = _reprojection(job.tracks_file)
    tracks = (job.frame_tracks if job.frame_tracks is not None
              else reproject.assign(list(job.instances)))
    return split_frame(config, reproject, seg, job.instances, tracks)


def write_frame(job: FrameJob, scene: SceneLabels,
                ) -> tuple[dict[str, Any], list[dict[str, Any]], NDArray[np.uint8] | None]:
    """Write one frame's label PNGs and overlay; its COCO image, its annotations (ids from 1)
    and its contact-sheet thumbnail (None: not on the sheet). Runs in a worker with
    ``--threads``; the same function in the parent otherwise, so the files are the same."""
    seg, frame_tracks = _frame_labels(job)
    labels = paint_epc_labels(seg, frame_tracks, scene.label_of_track)
    name = f'{job.index:06d}.png'
    out_mod.write_png16(job.out / out_mod.MASKS / name, labels)
    out_mod.write_png16(job.out / out_mod.TRACK_MASKS / name, paint_labels(seg, frame_tracks))
    h, w = job.shape
    image = {'id': job.index + 1, 'file_name': f'{out_mod.MASKS}/{name}', 'width': w,
             'height': h, 'stamp_ns': int(job.stamp_ns)}
    anns = _annotations(job.index + 1, labels, scene)
    pic = None
    if job.thumb is not None:
        from PIL import Image

        pic = out_mod.overlay_image(out_mod.from_jpeg(job.thumb), labels, scene.names,
                                    len(scene.epcs))
        Image.fromarray(pic).save(job.out / out_mod.OVERLAYS / f'{job.index:06d}.jpg',
                                  quality=90)
    return image, anns, out_mod.thumbnail(pic) if pic is not None and job.on_sheet else None


def _annotations(image_id: int, labels: NDArray[np.uint16], scene: SceneLabels,
                 ) -> list[dict[str, Any]]:
    anns: list[dict[str, Any]] = []
    labels_t = np.ascontiguousarray(labels.T)  # masks come out column-major, as RLE wants
    for value, area, bbox in out_mod.label_boxes(labels):
        epc = scene.epcs[value - 1]
        mask = (labels_t == value).T
        tid = scene.track_of_epc[epc]
        anns.append({'id': len(anns) + 1, 'image_id': image_id,
                     'category_id': scene.category_of_epc[epc],
                     'segmentation': out_mod.encode_rle(mask), 'area': area,
                     'bbox': bbox, 'iscrowd': 0, 'epc': epc,
                     'track_id': int(tid), 'score': scene.score_of_track[tid],
                     'label': int(value)})
    return anns


def _tag_summaries(result: SceneResult, label_map: LabelMap,
                   reads_per_epc: dict[Any, Any]) -> tuple[TagSummary, ...]:
    track_of_epc = {epc: tid for tid, epc in result.epc_of_track.items()}
    reasons = _unmatched_reasons(result)
    return tuple(
        TagSummary(epc=e, category=label_map.category_of(e), track_id=track_of_epc.get(e),
                   confidence=result.confidence_of_track.get(track_of_epc.get(e, -1), 0.0),
                   reads=int(reads_per_epc.get(e, 0)),
                   reason='' if e in track_of_epc else reasons.get(e, 'no track'))
        for e in result.epcs)


def _unmatched_reasons(result: SceneResult) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in getattr(result.match, 'unmatched_tags', ()):
        index, reason = _index_reason(item)
        if 0 <= index < len(result.epcs):
            out[result.epcs[index]] = reason
    return out


def _index_reason(item: Any) -> tuple[int, str]:
    if isinstance(item, tuple | list):
        return int(item[0]), str(item[1]) if len(item) > 1 else ''
    if hasattr(item, 'index'):
        return int(item.index), str(getattr(item, 'reason', ''))
    return int(item), ''


def _assignments_json(bag: Path, annotator: SceneAnnotator, result: SceneResult,
                      tags: tuple[TagSummary, ...], salvage: Salvage | None) -> dict[str, Any]:
    pairs = {(a.track_index, a.tag_index): a for a in result.match.pairs}
    reward_of = {result.epcs[j]: a for (_i, j), a in pairs.items()}
    return {
        'bag': str(bag.resolve()),
        'recording': salvage.as_json() if salvage else {'complete': True},
        'matcher': result.matcher,
        'matcher_options': dict(result.matcher_options),
        'segmenter': annotator.config.segmenter,
        'frames': len(annotator.records),
        'tags': [{'epc': t.epc, 'label': result.label_of_epc(t.epc) if t.track_id else None,
                  'track_id': t.track_id, 'category': t.category,
                  'confidence': round(t.confidence, 4),
                  'reward': _round(getattr(reward_of.get(t.epc), 'reward', None)),
                  'normalised_reward': _round(getattr(reward_of.get(t.epc), 'normalised_reward',
                                                      None)),
                  'reads': t.reads} for t in tags],
        'tracks': [{'track_id': tr.track_id, 'epc': result.epc_of_track.get(tr.track_id),
                    'centroid': [round(float(v), 4) for v in tr.centroid],
                    'points': len(tr.points), 'seen_frames': int(tr.seen_count),
                    'expected_frames': int(tr.expected_count)} for tr in result.tracks],
        'unmatched_tags': [{'epc': t.epc, 'reason': t.reason} for t in tags if t.track_id is None],
        'unmatched_tracks': [tr.track_id for tr in result.tracks
                             if tr.track_id not in result.epc_of_track],
    }


def _round(v: float | None) -> float | None:
    return None if v is None else round(float(v), 4)


def _report_inputs(annotator: SceneAnnotator, result: SceneResult) -> dict[str, Any]:
    """What the report draws: arrays and lists only (a worker process may draw it)."""
    m = result.match
    inputs = getattr(m, 'inputs', None)
    return {'frame_stamps_ns': np.array([r.stamp_ns for r in annotator.records], dtype=np.int64),
            'delta_s_x': getattr(m, 'delta_s_x', getattr(inputs, 'delta_s_x', None)),
            'delta_s_y': getattr(m, 'delta_s_y', getattr(inputs, 'delta_s_y', None)),
            'w': m.weights, 'normalised': m.normalised_matrix, 'reward': m.reward_matrix,
            'pairs': list(m.pairs),
            'track_ids': [t.track_id for t in result.tracks], 'epcs': list(result.epcs)}


def draw_report(path: Path, **inputs: Any) -> None:
    """Draw ``report.png`` (see :func:`rf_annotate_core.report.write_scene_report`)."""
    from rf_annotate_core.report import write_scene_report

    writer: Callable[..., Any] = write_scene_report
    writer(path, **inputs)
