"""Scoring an annotation output directory against a simulated recording's ground truth.

The metrics are the paper's (Experiments, Evaluation Metrics), computed as follows.

Scene level (Table I):

* A track belongs to the object holding the majority of its pixels in ``track_masks/`` over
  all evaluated frames, if that share is at least ``min_purity`` and the majority is not the
  background. A tagged object is *registered* when exactly one track belongs to it.
  Instance recall = registered tagged objects / tagged objects.
* Matching precision = correct tag -> track assignments / assignments made, where an
  assignment is correct when the track belongs to the object carrying the EPC (assignments
  of distractor or unknown EPCs are wrong).

Frame level (Table II): one *sample* per tagged object and output frame in which the
object's ground-truth mask has at least ``min_gt_pixels`` pixels. The predicted mask is
the pixels of ``masks/`` whose label maps to the object's EPC. Mask and boundary
precision / recall / F (:mod:`rf_annotate_core.metrics`) are averaged over a scene's
samples, as the paper averages its per-image metrics over a sequence's images; Recall@.75
is the share of samples whose mask F is at least 0.75.

Clutter levels pool the scene-level counts of their scenes and average the frame-level
scene means (every scene weighs the same, like the paper's five sequences per level).

Where the pixels went (Table III, not in the paper): the pixels of the samples' tagged
objects, each counted once as labelled with the object's EPC (*right*), with another EPC on a
track that belongs to the object (*wrong tag*: the object's track took another tag), with
another EPC on another object's track or on none (*other object*: the object was joined to
another), unlabelled on a track without a tag (*untagged track*) or unlabelled off every track
(*no track*: not segmented, or not registered); and the labelled pixels that lie off the
object of their EPC, on the background or on another object (*spill*), as shares of the same
object pixels. Levels pool the pixels of their scenes.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import GroundTruthError, OutputError
from rf_annotate_core.ground_truth import GroundTruth, load_ground_truth
from rf_annotate_core.metrics import (
    PRF,
    boundary_prf,
    correct_assignments,
    majority_owner,
    mask_prf,
    recall_at,
    registered_objects,
)

ANNOTATIONS = 'annotations.json'
ASSIGNMENTS = 'assignments.json'
MASKS = 'masks'
TRACK_MASKS = 'track_masks'
CLUTTER_ORDER = ('free', 'touching', 'stacked')

PAPER_TABLE_I: dict[str, dict[str, float]] = {
    'free': {'instance_recall': 0.96, 'matching_precision': 1.00},
    'touching': {'instance_recall': 0.86, 'matching_precision': 0.80},
    'stacked': {'instance_recall': 0.91, 'matching_precision': 0.88},
}
"""The paper's Table I (scene-level metrics)."""

_TABLE_II_KEYS = ('mask_f', 'mask_p', 'mask_r', 'boundary_f', 'boundary_p', 'boundary_r',
                  'recall_at_75')
PAPER_TABLE_II: dict[str, dict[str, float]] = {
    level: dict(zip(_TABLE_II_KEYS, values, strict=True)) for level, values in {
        'free': (0.88, 0.94, 0.86, 0.67, 0.71, 0.66, 0.86),
        'touching': (0.78, 0.84, 0.75, 0.49, 0.53, 0.48, 0.62),
        'stacked': (0.75, 0.83, 0.71, 0.51, 0.55, 0.49, 0.77)}.items()}
"""The paper's Table II, top (frame-level metrics with w(t))."""

PAPER_TABLE_II_UNWEIGHTED: dict[str, dict[str, float]] = {
    level: dict(zip(_TABLE_II_KEYS, values, strict=True)) for level, values in {
        'free': (0.84, 0.96, 0.79, 0.65, 0.76, 0.62, 0.80),
        'touching': (0.68, 0.88, 0.63, 0.42, 0.58, 0.39, 0.49),
        'stacked': (0.50, 0.63, 0.43, 0.36, 0.45, 0.32, 0.50)}.items()}
"""The paper's Table II, bottom (the ablation without w(t))."""


@dataclass(frozen=True)
class EvaluationConfig:
    """How outputs are scored.

    Attributes:
        min_gt_pixels: Least ground-truth pixels for an object to count as visible in a frame.
        min_purity: Least share of a track's pixels on its object for the track to belong
            to it.
        boundary_tolerance_px: Boundary match distance (px); None: 0.008 of the image
            diagonal, rounded up (7 px at 640x480), as in DAVIS.
        recall_threshold: Mask F threshold of Recall@ (the paper's 0.75).
    """

    min_gt_pixels: int = 100
    min_purity: float = 0.5
    boundary_tolerance_px: float | None = None
    recall_threshold: float = 0.75


@dataclass(frozen=True)
class OutputImage:
    """One frame of an output directory.

    Attributes:
        image_id: COCO image id.
        stamp_ns: Colour stamp (ns).
        stem: File name stem shared by ``masks/`` and ``track_masks/``.
        width: Image width (px).
        height: Image height (px).
    """

    image_id: int
    stamp_ns: int
    stem: str
    width: int
    height: int


@dataclass(frozen=True)
class AnnotationOutput:
    """What evaluation reads from an ``rf-annotate annotate`` output directory.

    Attributes:
        path: The directory.
        images: Frames in time order.
        epc_of_label: Mask label -> EPC.
        track_of_epc: EPC -> assigned track id (matched tags only).
        matcher: Name of the matcher that produced it ('' if unrecorded).
        bag: Path of the annotated recording, if recorded.
        rle: Image id -> [(label, COCO RLE)], used where a mask PNG is missing.
    """

    path: Path
    images: tuple[OutputImage, ...]
    epc_of_label: Mapping[int, str]
    track_of_epc: Mapping[str, int]
    matcher: str = ''
    bag: Path | None = None
    rle: Mapping[int, list[tuple[int, Any]]] = field(default_factory=dict)

    @property
    def has_track_masks(self) -> bool:
        """Whether ``track_masks/`` exists (needed for instance recall)."""
        return (self.path / TRACK_MASKS).is_dir()

    def labels(self, image: OutputImage) -> NDArray[np.uint16]:
        """(H, W) EPC labels of a frame (0 = unlabelled)."""
        png = self.path / MASKS / f'{image.stem}.png'
        if png.is_file():
            return _read_png16(png)
        if image.image_id in self.rle:
            return _labels_from_rle(self.rle[image.image_id], image.height, image.width)
        return np.zeros((image.height, image.width), dtype=np.uint16)

    def tracks(self, image: OutputImage) -> NDArray[np.uint16] | None:
        """(H, W) track ids of a frame (0 = none), or None without ``track_masks/``."""
        png = self.path / TRACK_MASKS / f'{image.stem}.png'
        return _read_png16(png) if png.is_file() else None


PIXEL_FATES = ('right', 'wrong_tag', 'other_object', 'untagged_track', 'no_track')
"""Where a tagged object's pixel can go, in :class:`PixelFates`' order."""

PIXEL_SPILLS = ('spill_background', 'spill_objects')
"""Where a labelled pixel off its object can lie."""


@dataclass(frozen=True)
class PixelFates:
    """Where the pixels of a scene's samples went (pixel counts; module docs, Table III).

    Attributes:
        right: Object pixels labelled with the object's EPC.
        wrong_tag: Object pixels labelled with another EPC, on a track that belongs to the
            object: the object's track took another tag.
        other_object: Object pixels labelled with another EPC, on a track that belongs to
            another object or to none: the object was joined to another one.
        untagged_track: Object pixels unlabelled, on a track without a tag.
        no_track: Object pixels unlabelled and on no track (without ``track_masks/``, every
            unlabelled pixel).
        spill_background: Background pixels labelled with an EPC.
        spill_objects: Pixels of an object labelled with another object's (or a distractor's)
            EPC.
    """

    right: int = 0
    wrong_tag: int = 0
    other_object: int = 0
    untagged_track: int = 0
    no_track: int = 0
    spill_background: int = 0
    spill_objects: int = 0

    @property
    def object_pixels(self) -> int:
        """The tagged objects' pixels counted."""
        return sum(getattr(self, k) for k in PIXEL_FATES)

    def shares(self) -> dict[str, float]:
        """Each count as a share of :attr:`object_pixels` (NaN without pixels)."""
        n = self.object_pixels
        return {k: getattr(self, k) / n if n else math.nan for k in (*PIXEL_FATES, *PIXEL_SPILLS)}

    def px_shares(self) -> dict[str, float]:
        """:meth:`shares` under the keys of the levels' values and the JSON (``px_<name>``)."""
        return {f'px_{k}': v for k, v in self.shares().items()}

    def __add__(self, other: PixelFates) -> PixelFates:
        return PixelFates(*(getattr(self, k) + getattr(other, k)
                            for k in (*PIXEL_FATES, *PIXEL_SPILLS)))


@dataclass(frozen=True)
class ObjectScore:
    """Scores of one tagged ground-truth object.

    Attributes:
        object_id: Ground-truth object id.
        epc: Its EPC.
        samples: Frames in which it is visible and was scored.
        mask: Mean mask precision / recall / F over its samples (NaN without samples).
        boundary: Mean boundary precision / recall / F.
        recall_at: Share of its samples with mask F >= the threshold.
        tracks: Ids of the tracks that belong to it.
        assigned_track: Track its EPC was assigned to, or None.
        correct: Whether that assignment is correct (None when unassigned).
    """

    object_id: int
    epc: str
    samples: int
    mask: PRF
    boundary: PRF
    recall_at: float
    tracks: tuple[int, ...]
    assigned_track: int | None
    correct: bool | None

    @property
    def registered(self) -> bool:
        """Registered correctly and unambiguously: exactly one track belongs to it."""
        return len(self.tracks) == 1


@dataclass(frozen=True)
class SceneScore:
    """Scores of one output directory against its ground truth.

    Attributes:
        name: Scene name (the recording's directory name).
        output: The output directory.
        bag: The recording.
        clutter: Clutter level of the scene.
        matcher: Matcher that produced the output.
        tagged_objects: Tagged ground-truth objects.
        registered: Tagged objects registered as exactly one track (None without
            ``track_masks/``).
        assignments: Tag -> track assignments made.
        correct: Correct assignments among them.
        mask: Mean mask precision / recall / F over all samples.
        boundary: Mean boundary precision / recall / F over all samples.
        recall_at: Share of samples with mask F >= the threshold (Recall@.75).
        samples: (object, frame) samples scored.
        frames: Output frames paired with a ground-truth frame.
        frames_unpaired: Output frames whose stamp has no ground-truth frame.
        objects: Per-object scores.
        pixels: Where the samples' pixels went.
    """

    name: str
    output: Path
    bag: Path
    clutter: str
    matcher: str
    tagged_objects: int
    registered: int | None
    assignments: int
    correct: int
    mask: PRF
    boundary: PRF
    recall_at: float
    samples: int
    frames: int
    frames_unpaired: int
    objects: tuple[ObjectScore, ...]
    pixels: PixelFates = field(default_factory=PixelFates)

    @property
    def instance_recall(self) -> float:
        """Registered / tagged objects (NaN when unknown or without tagged objects)."""
        if self.registered is None or self.tagged_objects == 0:
            return math.nan
        return self.registered / self.tagged_objects

    @property
    def matching_precision(self) -> float:
        """Correct / assignments made (NaN without assignments)."""
        return self.correct / self.assignments if self.assignments else math.nan

    def to_json(self) -> dict[str, Any]:
        """JSON-ready summary (NaN as null)."""
        return _clean({
            'name': self.name, 'output': str(self.output), 'bag': str(self.bag),
            'clutter': self.clutter, 'matcher': self.matcher,
            'instance_recall': self.instance_recall,
            'matching_precision': self.matching_precision,
            'tagged_objects': self.tagged_objects, 'registered': self.registered,
            'assignments': self.assignments, 'correct': self.correct,
            **_prf_json(self.mask, self.boundary), 'recall_at_75': self.recall_at,
            'samples': self.samples, 'frames': self.frames,
            'frames_unpaired': self.frames_unpaired,
            'pixels': self.pixels.px_shares(),
            'objects': [{'object_id': o.object_id, 'epc': o.epc, 'samples': o.samples,
                         **_prf_json(o.mask, o.boundary), 'recall_at_75': o.recall_at,
                         'tracks': list(o.tracks), 'registered': o.registered,
                         'assigned_track': o.assigned_track, 'correct': o.correct}
                        for o in self.objects]})


@dataclass(frozen=True)
class LevelScore:
    """Scores pooled over the scenes of one matcher and clutter level.

    Attributes:
        matcher: Matcher name.
        clutter: Clutter level.
        scenes: Names of the scenes.
        values: Metric name -> value (keys of Table I and Table II).
    """

    matcher: str
    clutter: str
    scenes: tuple[str, ...]
    values: Mapping[str, float]

    @property
    def paper(self) -> dict[str, float]:
        """The paper's numbers for this level (Table II bottom for ``paper-unweighted``)."""
        table_ii = PAPER_TABLE_II_UNWEIGHTED if self.matcher == 'paper-unweighted' \
            else PAPER_TABLE_II
        return {**PAPER_TABLE_I.get(self.clutter, {}), **table_ii.get(self.clutter, {})}

    def to_json(self) -> dict[str, Any]:
        """JSON-ready summary with the paper's numbers beside (NaN as null)."""
        return _clean({'matcher': self.matcher, 'clutter': self.clutter,
                       'scenes': list(self.scenes), **self.values, 'paper': self.paper})


# --- reading ---------------------------------------------------------------------------------

def _read_png16(path: Path) -> NDArray[np.uint16]:
    from PIL import Image

    try:
        with Image.open(path) as img:
            return np.asarray(img).astype(np.uint16)
    except OSError as err:
        msg = f'{path}: cannot be read as a 16-bit PNG ({err})'
        raise OutputError(msg) from err


def _labels_from_rle(items: list[tuple[int, Any]], height: int, width: int,
                     ) -> NDArray[np.uint16]:
    from pycocotools import mask as mask_utils

    out = np.zeros((height, width), dtype=np.uint16)
    for label, rle in items:
        coded = dict(rle)
        if isinstance(coded.get('counts'), str):
            coded['counts'] = coded['counts'].encode('ascii')
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', DeprecationWarning)
            decoded = mask_utils.decode(coded)
        out[np.asarray(decoded, dtype=bool)] = label
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding='utf-8'))
    except FileNotFoundError:
        msg = f'{path} is missing; is {path.parent} an rf-annotate annotate output directory?'
        raise OutputError(msg) from None
    except (OSError, ValueError) as err:
        msg = f'{path} cannot be read as JSON ({err})'
        raise OutputError(msg) from err


def _images(coco: Mapping[str, Any], where: Path) -> tuple[OutputImage, ...]:
    try:
        images = [OutputImage(int(im['id']), int(im['stamp_ns']), Path(im['file_name']).stem,
                              int(im['width']), int(im['height'])) for im in coco['images']]
    except (KeyError, TypeError, ValueError) as err:
        msg = f'{where}: images need id, stamp_ns, file_name, width and height ({err})'
        raise OutputError(msg) from err
    return tuple(sorted(images, key=lambda im: im.stamp_ns))


def load_output(path: str | Path) -> AnnotationOutput:
    """Read an output directory: annotations.json, assignments.json, masks/, track_masks/.

    Labels map to EPCs through the annotations' ``label``/``epc`` and assignments.json's
    tags; assignments come from assignments.json's tags (else from the annotations).
    """
    out = Path(path)
    if not out.is_dir():
        msg = f'Output directory {out} does not exist'
        raise OutputError(msg)
    coco = _read_json(out / ANNOTATIONS)
    assign_path = out / ASSIGNMENTS
    assign = _read_json(assign_path) if assign_path.is_file() else {}
    epc_of_label: dict[int, str] = {}
    track_of_epc: dict[str, int] = {}
    rle: dict[int, list[tuple[int, Any]]] = {}
    for ann in coco.get('annotations', []):
        if ann.get('label') is not None and ann.get('epc'):
            epc_of_label[int(ann['label'])] = str(ann['epc'])
            rle.setdefault(int(ann['image_id']), []).append((int(ann['label']),
                                                              ann['segmentation']))
        if ann.get('epc') and ann.get('track_id') is not None:
            track_of_epc.setdefault(str(ann['epc']), int(ann['track_id']))
    tags = assign.get('tags', [])
    if tags:
        track_of_epc = {str(t['epc']): int(t['track_id']) for t in tags
                        if t.get('track_id') is not None}
    for t in tags:
        if t.get('label') is not None:
            epc_of_label[int(t['label'])] = str(t['epc'])
    bag = assign.get('bag')
    return AnnotationOutput(out, _images(coco, out / ANNOTATIONS), epc_of_label, track_of_epc,
                            str(assign.get('matcher', '')), Path(bag) if bag else None, rle)


def find_ground_truth(bag: str | Path, root: str | Path | None = None) -> GroundTruth:
    """Load a recording's ground truth: ``ROOT/<bag name>/ground_truth`` when ``root`` is
    given and holds it, else ``BAG/ground_truth``."""
    bag = Path(bag)
    if root is not None:
        moved = Path(root) / bag.name
        if (moved / 'ground_truth').is_dir():
            return load_ground_truth(moved)
    return load_ground_truth(bag)


# --- scoring ---------------------------------------------------------------------------------

def _mean_prf(scores: Sequence[PRF]) -> PRF:
    if not scores:
        return PRF(math.nan, math.nan, math.nan)
    a = np.array(scores, dtype=np.float64)
    return PRF(*(float(v) for v in a.mean(axis=0)))


def _check_shape(labels: NDArray[Any], gt: NDArray[Any], where: str) -> None:
    if labels.shape != gt.shape:
        msg = (f'{where}: mask has shape {labels.shape} but the ground truth has {gt.shape}; '
               'was it annotated from this recording?')
        raise GroundTruthError(msg)


@dataclass
class _Accumulator:
    mask: dict[int, list[PRF]] = field(default_factory=dict)
    boundary: dict[int, list[PRF]] = field(default_factory=dict)
    fates: dict[tuple[int, bool, int, int], int] = field(default_factory=dict)
    frames: int = 0
    unpaired: int = 0


def _score_frame(acc: _Accumulator, labels: NDArray[np.uint16], gt: NDArray[np.uint8],
                 labels_of_object: Mapping[int, list[int]], config: EvaluationConfig) -> None:
    for obj, wanted in labels_of_object.items():
        truth = gt == obj
        if int(truth.sum()) < config.min_gt_pixels:
            continue
        pred = np.isin(labels, wanted) if wanted else np.zeros_like(truth)
        m = mask_prf(pred, truth)
        if m is not None:
            acc.mask.setdefault(obj, []).append(m)
        b = boundary_prf(pred, truth, config.boundary_tolerance_px)
        if b is not None:
            acc.boundary.setdefault(obj, []).append(b)


def _accumulate(output: AnnotationOutput, truth: GroundTruth, config: EvaluationConfig,
                ) -> _Accumulator:
    labels_of_object = {
        o.id: [lab for lab, e in output.epc_of_label.items() if e == o.epc]
        for o in truth.objects if o.epc is not None}
    stamps = {int(s): k for k, s in enumerate(truth.frame_stamps_ns)}
    acc = _Accumulator()
    track_of_label = {lab: output.track_of_epc.get(e) for lab, e in output.epc_of_label.items()}
    for image in output.images:
        if image.stamp_ns not in stamps:
            acc.unpaired += 1
            continue
        gt = truth.mask(stamps[image.stamp_ns])
        labels = output.labels(image)
        _check_shape(labels, gt, f'{output.path} frame {image.stem}')
        acc.frames += 1
        _score_frame(acc, labels, gt, labels_of_object, config)
        tracks = output.tracks(image)
        if tracks is None:
            tracks = _tracks_from_labels(labels, track_of_label)
        _add_fates(acc.fates, labels, tracks, gt, config.min_gt_pixels)
    return acc


def _add_fates(fates: dict[tuple[int, bool, int, int], int], labels: NDArray[np.uint16],
               tracks: NDArray[np.uint16], gt: NDArray[np.uint8], min_gt_pixels: int) -> None:
    """Pixel counts of one frame by (object, scored in this frame, label, track), over the
    pixels on an object, labelled or on a track (what the tracks' owners and Table III are
    read from)."""
    scored = np.bincount(gt.reshape(-1), minlength=256) >= min_gt_pixels
    at = np.flatnonzero(((gt > 0) | (labels > 0) | (tracks > 0)).reshape(-1))
    g = gt.reshape(-1)[at].astype(np.int64)
    key = (g << 32) | (labels.reshape(-1)[at].astype(np.int64) << 16) \
        | tracks.reshape(-1)[at].astype(np.int64)
    keys, n = np.unique(key, return_counts=True)
    for k, count in zip(keys.tolist(), n.tolist(), strict=True):
        obj = k >> 32
        triple = (obj, bool(scored[obj]), (k >> 16) & 0xFFFF, k & 0xFFFF)
        fates[triple] = fates.get(triple, 0) + count


def _track_counts(fates: Mapping[tuple[int, bool, int, int], int],
                  ) -> dict[int, dict[int, int]]:
    """Track -> (object -> pixels of the track on it, background 0 included), from the
    pixel counts of :func:`_add_fates`."""
    counts: dict[int, dict[int, int]] = {}
    for (obj, _scored, _label, track), n in fates.items():
        if track:
            per = counts.setdefault(track, {})
            per[obj] = per.get(obj, 0) + n
    return counts


def _pixel_fates(fates: Mapping[tuple[int, bool, int, int], int],
                 object_of_label: Mapping[int, int], tagged: Iterable[int],
                 owner: Mapping[int, int | None]) -> PixelFates:
    """Classify the pixel counts of :func:`_add_fates` (module docs, Table III)."""
    tagged_ids = set(tagged)
    out = dict.fromkeys((*PIXEL_FATES, *PIXEL_SPILLS), 0)
    for (obj, scored, label, track), n in fates.items():
        if label and object_of_label.get(label) != obj:
            out['spill_background' if obj == 0 else 'spill_objects'] += n
        if not scored or obj not in tagged_ids:
            continue
        if label and object_of_label.get(label) == obj:
            out['right'] += n
        elif label:
            out['wrong_tag' if owner.get(track) == obj else 'other_object'] += n
        else:
            out['untagged_track' if track else 'no_track'] += n
    return PixelFates(**out)


def _tracks_from_labels(labels: NDArray[np.uint16], track_of_label: Mapping[int, int | None],
                        ) -> NDArray[np.uint16]:
    out = np.zeros_like(labels)
    for lab, track in track_of_label.items():
        if track is not None:
            out[labels == lab] = track
    return out


def _object_scores(acc: _Accumulator, output: AnnotationOutput, truth: GroundTruth,
                   owner: Mapping[int, int | None], config: EvaluationConfig,
                   ) -> tuple[ObjectScore, ...]:
    scores = []
    for o in truth.objects:
        if o.epc is None:
            continue
        masks = acc.mask.get(o.id, [])
        assigned = output.track_of_epc.get(o.epc)
        scores.append(ObjectScore(
            object_id=o.id, epc=o.epc, samples=len(masks), mask=_mean_prf(masks),
            boundary=_mean_prf(acc.boundary.get(o.id, [])),
            recall_at=recall_at([m.f for m in masks], config.recall_threshold),
            tracks=tuple(sorted(t for t, obj in owner.items() if obj == o.id)),
            assigned_track=assigned,
            correct=None if assigned is None else owner.get(assigned) == o.id))
    return tuple(scores)


def evaluate_scene(output: str | Path | AnnotationOutput, truth: GroundTruth, *,
                   bag: str | Path | None = None,
                   config: EvaluationConfig | None = None) -> SceneScore:
    """Score one output directory against the ground truth of its recording.

    Args:
        output: The output directory (or its loaded form).
        truth: Ground truth of the recording that was annotated.
        bag: The recording's path (for naming; default: the one the output records).
        config: Scoring parameters.

    Raises:
        GroundTruthError: No output frame pairs with a ground-truth frame, or sizes differ.
    """
    config = config or EvaluationConfig()
    out = output if isinstance(output, AnnotationOutput) else load_output(output)
    acc = _accumulate(out, truth, config)
    if acc.frames == 0:
        msg = (f'{out.path}: none of its {len(out.images)} frames has the stamp of a '
               'ground-truth frame; pair it with the recording it was annotated from')
        raise GroundTruthError(msg)
    owner = majority_owner(_track_counts(acc.fates), background=0,
                           min_purity=config.min_purity)
    tagged = {o.id for o in truth.objects if o.epc is not None}
    epc_object = {o.epc: o.id for o in truth.objects if o.epc is not None}
    samples_m = [m for ms in acc.mask.values() for m in ms]
    samples_b = [b for bs in acc.boundary.values() for b in bs]
    object_of_label = {lab: epc_object[e] for lab, e in out.epc_of_label.items()
                       if e in epc_object}
    bag_path = Path(bag) if bag is not None else (out.bag or out.path)
    return SceneScore(
        name=bag_path.name, output=out.path, bag=bag_path, clutter=truth.clutter,
        matcher=out.matcher, tagged_objects=len(tagged),
        registered=len(registered_objects(owner, tagged)) if out.has_track_masks else None,
        assignments=len(out.track_of_epc),
        correct=correct_assignments(out.track_of_epc, epc_object, owner),
        mask=_mean_prf(samples_m), boundary=_mean_prf(samples_b),
        recall_at=recall_at([m.f for m in samples_m], config.recall_threshold),
        samples=len(samples_m), frames=acc.frames, frames_unpaired=acc.unpaired,
        objects=_object_scores(acc, out, truth, owner, config),
        pixels=_pixel_fates(acc.fates, object_of_label, tagged, owner))


# --- aggregation and tables ------------------------------------------------------------------

def _nanmean(values: Iterable[float]) -> float:
    a = np.array([v for v in values if not math.isnan(v)], dtype=np.float64)
    return float(a.mean()) if a.size else math.nan


def _level_values(scenes: Sequence[SceneScore]) -> dict[str, float]:
    with_tracks = [s for s in scenes if s.registered is not None]
    tagged = sum(s.tagged_objects for s in with_tracks)
    registered = sum(s.registered or 0 for s in with_tracks)
    made = sum(s.assignments for s in scenes)
    return {
        'instance_recall': registered / tagged if tagged else math.nan,
        'matching_precision': sum(s.correct for s in scenes) / made if made else math.nan,
        'mask_f': _nanmean(s.mask.f for s in scenes),
        'mask_p': _nanmean(s.mask.precision for s in scenes),
        'mask_r': _nanmean(s.mask.recall for s in scenes),
        'boundary_f': _nanmean(s.boundary.f for s in scenes),
        'boundary_p': _nanmean(s.boundary.precision for s in scenes),
        'boundary_r': _nanmean(s.boundary.recall for s in scenes),
        'recall_at_75': _nanmean(s.recall_at for s in scenes),
        **sum((s.pixels for s in scenes), PixelFates()).px_shares(),
    }


def _level_order(level: str) -> tuple[int, str]:
    return (CLUTTER_ORDER.index(level) if level in CLUTTER_ORDER else len(CLUTTER_ORDER), level)


def aggregate(scenes: Sequence[SceneScore]) -> list[LevelScore]:
    """Scores per matcher and clutter level (see the module docs for how they pool)."""
    groups: dict[tuple[str, str], list[SceneScore]] = {}
    for s in scenes:
        groups.setdefault((s.matcher, s.clutter), []).append(s)
    keys = sorted(groups, key=lambda k: (k[0], _level_order(k[1])))
    return [LevelScore(m, c, tuple(s.name for s in groups[(m, c)]), _level_values(groups[(m, c)]))
            for m, c in keys]


def _fmt(value: float | None) -> str:
    return '  -  ' if value is None or math.isnan(value) else f'{value:5.2f}'


def format_table_i(levels: Sequence[LevelScore]) -> str:
    """The paper's Table I (scene level) per matcher, ours beside the paper's."""
    lines = []
    for matcher in sorted({lv.matcher for lv in levels}):
        group = [lv for lv in levels if lv.matcher == matcher]
        lines.append(f'Table I: scene-level metrics (matcher {matcher or "?"}), ours / paper')
        lines.append(f'{"metric":<20}' + ''.join(f'{lv.clutter:>16}' for lv in group))
        for key, title in (('instance_recall', 'Instance recall'),
                           ('matching_precision', 'Matching precision')):
            cells = ''.join(f'{_fmt(lv.values[key]):>9} /{_fmt(lv.paper.get(key)):>5}'
                            for lv in group)
            lines.append(f'{title:<20}{cells}')
        lines.append(f'{"scenes":<20}' + ''.join(f'{len(lv.scenes):>16}' for lv in group))
        lines.append('')
    return '\n'.join(lines)


def format_table_ii(levels: Sequence[LevelScore]) -> str:
    """The paper's Table II (frame level) per matcher, a paper row under each level."""
    head = (f'{"condition":<20}{"mask F":>7}{"P":>6}{"R":>6}  |{"bnd F":>7}{"P":>6}{"R":>6}  |'
            f'{"R@.75":>7}')
    lines = []
    for matcher in sorted({lv.matcher for lv in levels}):
        lines.append(f'Table II: frame-level metrics (matcher {matcher or "?"})')
        lines.append(head)
        for lv in (lv for lv in levels if lv.matcher == matcher):
            for label, row in ((lv.clutter, lv.values), ('  paper', lv.paper)):
                if not row and label.strip() == 'paper':
                    continue
                v = [_fmt(row.get(k)) for k in _TABLE_II_KEYS]
                lines.append(f'{label:<20}{v[0]:>7}{v[1]:>6}{v[2]:>6}  |'
                             f'{v[3]:>7}{v[4]:>6}{v[5]:>6}  |{v[6]:>7}')
        lines.append('')
    return '\n'.join(lines)


_FATE_TITLES = {'right': 'right', 'wrong_tag': 'wrong tag', 'other_object': 'other obj',
                'untagged_track': 'untagged', 'no_track': 'no track',
                'spill_background': 'on bg', 'spill_objects': 'on objs'}


def format_table_iii(levels: Sequence[LevelScore]) -> str:
    """Where the tagged objects' pixels went (module docs), per matcher and level."""
    keys = (*PIXEL_FATES, *PIXEL_SPILLS)
    head = f'{"condition":<20}' + ''.join(f'{_FATE_TITLES[k]:>10}' for k in keys[:5]) + '  |' \
        + ''.join(f'{_FATE_TITLES[k]:>8}' for k in keys[5:])
    lines = []
    for matcher in sorted({lv.matcher for lv in levels}):
        lines.append(f'Table III: where the pixels of the tagged objects went (matcher '
                     f'{matcher or "?"}), shares of them; spill: labelled pixels off their object')
        lines.append(head)
        for lv in (lv for lv in levels if lv.matcher == matcher):
            v = [_fmt(lv.values.get(f'px_{k}', math.nan)) for k in keys]
            lines.append(f'{lv.clutter:<20}' + ''.join(f'{x:>10}' for x in v[:5]) + '  |'
                         + ''.join(f'{x:>8}' for x in v[5:]))
        lines.append('')
    return '\n'.join(lines)


def pixel_rows(scenes: Sequence[SceneScore], *, per_scene: bool = True,
               ) -> list[tuple[str, dict[str, float]]]:
    """(label, ``px_*`` shares) rows of Table III for
    :func:`rf_annotate_core.report.write_pixel_figure`: per matcher, each scene (with
    ``per_scene``) and then each level."""
    rows: list[tuple[str, dict[str, float]]] = []
    levels = aggregate(scenes)
    for matcher in sorted({s.matcher for s in scenes}):
        tag = f' ({matcher})' if len({s.matcher for s in scenes}) > 1 else ''
        if per_scene:
            rows += [(f'{s.name}{tag}', s.pixels.px_shares())
                     for s in scenes if s.matcher == matcher]
        rows += [(f'{lv.clutter} (all){tag}', {k: v for k, v in lv.values.items()
                                                if k.startswith('px_')})
                 for lv in levels if lv.matcher == matcher]
    return rows


def format_scenes(scenes: Sequence[SceneScore]) -> str:
    """One line per scene."""
    lines = [f'{"scene":<24}{"clutter":<10}{"matcher":<18}{"IR":>6}{"MP":>6}{"mask F":>8}'
             f'{"bnd F":>7}{"R@.75":>7}{"samples":>9}']
    for s in scenes:
        lines.append(f'{s.name:<24}{s.clutter:<10}{s.matcher or "?":<18}'
                     f'{_fmt(s.instance_recall):>6}{_fmt(s.matching_precision):>6}'
                     f'{_fmt(s.mask.f):>8}{_fmt(s.boundary.f):>7}{_fmt(s.recall_at):>7}'
                     f'{s.samples:>9}')
    return '\n'.join(lines)


def report_json(scenes: Sequence[SceneScore], config: EvaluationConfig) -> dict[str, Any]:
    """Everything the evaluation found, JSON-ready."""
    return _clean({'config': {'min_gt_pixels': config.min_gt_pixels,
                              'min_purity': config.min_purity,
                              'boundary_tolerance_px': config.boundary_tolerance_px,
                              'recall_threshold': config.recall_threshold},
                   'scenes': [s.to_json() for s in scenes],
                   'levels': [lv.to_json() for lv in aggregate(scenes)]})


def _prf_json(mask: PRF, boundary: PRF) -> dict[str, float]:
    return {'mask_f': mask.f, 'mask_p': mask.precision, 'mask_r': mask.recall,
            'boundary_f': boundary.f, 'boundary_p': boundary.precision,
            'boundary_r': boundary.recall}


def _clean(value: Any) -> Any:
    """Replace NaN floats by None, recursively, so the JSON is standard."""
    if isinstance(value, float):
        return None if math.isnan(value) else value
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value
