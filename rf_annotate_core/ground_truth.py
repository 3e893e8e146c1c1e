"""Ground truth stored inside a simulated bag directory.

``BAG/ground_truth/scene.json`` describes the objects, their tags, the distractor tags, the
camera and antenna pose of every colour frame and the intrinsics (format
``rf-annotate-ground-truth/1``, documented in bags/README.md); ``BAG/ground_truth/masks.npz``
holds ``masks`` (F, H, W) uint8 object ids (0 = table/background) aligned to the colour
frames in time order and ``stamp_ns`` (F,) int64 colour stamps.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import GroundTruthError
from rf_annotate_core.types import CameraIntrinsics, FloatArray

FORMAT = 'rf-annotate-ground-truth/1'
GT_DIR = 'ground_truth'
SCENE_FILE = 'scene.json'
MASKS_FILE = 'masks.npz'
WORLD_FRAME = 'camera_odom_frame'


@dataclass(frozen=True)
class GroundTruthObject:
    """One object of the scene (world frame).

    Attributes:
        id: Object id >= 1 (its value in the masks).
        kind: ``cuboid``, ``cylinder``, ``bowl``, ``mug`` or ``bottle``.
        size: Cuboid (x, y, z) extents, or (radius, height) of the round kinds (m; the
            mesh of each follows from them, ``simulation/shapes.py``).
        t_world_object: (4, 4) pose of the object's centre frame (z up) in the world frame.
        color: Albedo (r, g, b), 0-255.
        epc: EPC of its tag, None for an untagged object.
        tag_position: (3,) tag position (world, m), or None.
        tag_normal: (3,) unit normal of the face carrying the tag, or None.
    """

    id: int
    kind: str
    size: tuple[float, ...]
    t_world_object: FloatArray
    color: tuple[int, int, int]
    epc: str | None = None
    tag_position: FloatArray | None = None
    tag_normal: FloatArray | None = None

    @property
    def tagged(self) -> bool:
        """Whether the object carries a tag."""
        return self.epc is not None

    @property
    def centre(self) -> FloatArray:
        """(3,) geometric centre (world, m)."""
        return np.asarray(self.t_world_object[:3, 3], dtype=np.float64)


@dataclass(frozen=True)
class GroundTruthTag:
    """A distractor tag: carried by no visible object.

    Attributes:
        epc: Its EPC.
        position: (3,) position (world, m).
    """

    epc: str
    position: FloatArray


@dataclass(frozen=True)
class GroundTruth:
    """What a simulated recording really contains.

    Attributes:
        seed: Seed of the simulation.
        clutter: ``free``, ``touching`` or ``stacked``.
        hopping: Whether the reader hopped over channels.
        config: All simulation parameters (JSON values).
        objects: Objects in id order.
        distractor_tags: Tags on no visible object.
        frame_stamps_ns: (F,) colour stamps (ns).
        t_world_camera: (F, 4, 4) colour optical frame poses at the colour stamps.
        t_world_antenna: (F, 4, 4) antenna poses at the colour stamps.
        intrinsics: Colour camera intrinsics.
        world_frame: Name of the world frame.
        masks_path: ``masks.npz`` to load masks from lazily (None: no masks).
    """

    seed: int
    clutter: str
    hopping: bool
    config: Mapping[str, Any]
    objects: tuple[GroundTruthObject, ...]
    distractor_tags: tuple[GroundTruthTag, ...]
    frame_stamps_ns: NDArray[np.int64]
    t_world_camera: FloatArray
    t_world_antenna: FloatArray
    intrinsics: CameraIntrinsics
    world_frame: str = WORLD_FRAME
    masks_path: Path | None = field(default=None, compare=False)

    @property
    def n_frames(self) -> int:
        """Number of colour frames."""
        return int(self.frame_stamps_ns.shape[0])

    @property
    def epcs(self) -> list[str]:
        """EPCs of the tagged objects, in object order."""
        return [o.epc for o in self.objects if o.epc is not None]

    @property
    def all_epcs(self) -> list[str]:
        """Every EPC in the scene: tagged objects, then distractor tags."""
        return self.epcs + [t.epc for t in self.distractor_tags]

    def object(self, object_id: int) -> GroundTruthObject:
        """The object with this id."""
        for obj in self.objects:
            if obj.id == object_id:
                return obj
        ids = ', '.join(str(o.id) for o in self.objects)
        msg = f'No object with id {object_id} in the ground truth (ids: {ids})'
        raise GroundTruthError(msg)

    def epc_of(self, object_id: int) -> str | None:
        """EPC of an object's tag, None when it is untagged."""
        return self.object(object_id).epc

    def object_of(self, epc: str) -> GroundTruthObject | None:
        """The object carrying ``epc``; None for a distractor tag or an unknown EPC."""
        key = epc.upper()
        return next((o for o in self.objects if o.epc == key), None)

    @cached_property
    def _masks(self) -> NDArray[np.uint8]:
        if self.masks_path is None:
            msg = 'This ground truth has no masks file'
            raise GroundTruthError(msg)
        masks, stamps = _read_masks(self.masks_path)
        if masks.shape[0] != self.n_frames or not np.array_equal(stamps, self.frame_stamps_ns):
            msg = (f'{self.masks_path}: {masks.shape[0]} masks and their stamps do not match '
                   f'the {self.n_frames} frames of {SCENE_FILE}; simulate the bag again')
            raise GroundTruthError(msg)
        return masks

    def masks(self) -> NDArray[np.uint8]:
        """(F, H, W) uint8 object ids of all frames (loaded on first use)."""
        return self._masks

    def mask(self, index: int) -> NDArray[np.uint8]:
        """(H, W) uint8 object ids of colour frame ``index``."""
        if not -self.n_frames <= index < self.n_frames:
            msg = f'Frame index {index} is outside 0..{self.n_frames - 1}'
            raise GroundTruthError(msg)
        return self._masks[index]

    def frame_index(self, stamp_ns: int) -> int:
        """Index of the colour frame with this exact stamp."""
        i = int(np.searchsorted(self.frame_stamps_ns, stamp_ns))
        if i < self.n_frames and int(self.frame_stamps_ns[i]) == int(stamp_ns):
            return i
        near = int(self.frame_stamps_ns[min(i, self.n_frames - 1)])
        msg = f'No colour frame has stamp {stamp_ns} ns (nearest: {near} ns)'
        raise GroundTruthError(msg)

    def mask_at(self, stamp_ns: int) -> NDArray[np.uint8]:
        """(H, W) uint8 object ids of the colour frame with this stamp (exact)."""
        return self.mask(self.frame_index(stamp_ns))

    def to_json(self) -> dict[str, Any]:
        """The ``scene.json`` content."""
        i = self.intrinsics
        return {
            'format': FORMAT, 'seed': self.seed, 'clutter': self.clutter,
            'hopping': self.hopping, 'config': dict(self.config),
            'world_frame': self.world_frame,
            'objects': [_object_json(o) for o in self.objects],
            'distractor_tags': [{'epc': t.epc, 'position': _list(t.position)}
                                for t in self.distractor_tags],
            'frames': [{'index': k, 'stamp_ns': int(s), 't_world_camera': _list(c),
                        't_world_antenna': _list(a)}
                       for k, (s, c, a) in enumerate(zip(self.frame_stamps_ns,
                                                         self.t_world_camera,
                                                         self.t_world_antenna))],
            'intrinsics': {'fx': i.fx, 'fy': i.fy, 'cx': i.cx, 'cy': i.cy,
                           'width': i.width, 'height': i.height},
        }


def _list(a: NDArray[np.floating] | None) -> Any:
    return None if a is None else np.asarray(a, dtype=np.float64).tolist()


def _object_json(o: GroundTruthObject) -> dict[str, Any]:
    return {'id': o.id, 'kind': o.kind, 'size': list(o.size),
            't_world_object': _list(o.t_world_object), 'color': list(o.color), 'epc': o.epc,
            'tag_position': _list(o.tag_position), 'tag_normal': _list(o.tag_normal)}


def _read_masks(path: Path) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    if not path.is_file():
        msg = f'Ground-truth masks {path} are missing; simulate the bag again'
        raise GroundTruthError(msg)
    try:
        with np.load(path) as data:
            masks, stamps = np.asarray(data['masks']), np.asarray(data['stamp_ns'])
    except (OSError, ValueError, KeyError) as err:
        msg = f'Ground-truth masks {path} cannot be read ({err}); simulate the bag again'
        raise GroundTruthError(msg) from err
    if masks.dtype != np.uint8 or masks.ndim != 3 or stamps.shape != (masks.shape[0],):
        msg = (f'{path}: expected masks (F, H, W) uint8 and stamp_ns (F,), got '
               f'{masks.dtype} {masks.shape} and {stamps.shape}')
        raise GroundTruthError(msg)
    return masks, stamps.astype(np.int64)


def _array(value: Any, shape: tuple[int, ...], what: str, where: Path) -> FloatArray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        msg = f'{where}: {what} is not numeric'
        raise GroundTruthError(msg) from err
    if a.shape != shape:
        msg = f'{where}: {what} has shape {a.shape}, expected {shape}'
        raise GroundTruthError(msg)
    return a


def _optional(value: Any, what: str, where: Path) -> FloatArray | None:
    return None if value is None else _array(value, (3,), what, where)


def _parse_object(d: Mapping[str, Any], where: Path) -> GroundTruthObject:
    kind = str(d['kind'])
    n_size = {'cuboid': 3, 'cylinder': 2, 'bowl': 2, 'mug': 2, 'bottle': 2}.get(kind)
    if n_size is None or len(d['size']) != n_size:
        msg = f'{where}: object {d.get("id")} has kind {kind!r} and size {d["size"]}'
        raise GroundTruthError(msg)
    r, g, b = (int(c) for c in d['color'])
    epc = None if d['epc'] is None else str(d['epc'])
    return GroundTruthObject(
        int(d['id']), kind, tuple(float(s) for s in d['size']),
        _array(d['t_world_object'], (4, 4), f'object {d["id"]} t_world_object', where),
        (r, g, b), epc, _optional(d['tag_position'], 'tag_position', where),
        _optional(d['tag_normal'], 'tag_normal', where))


def _parse(doc: Mapping[str, Any], scene: Path, masks: Path) -> GroundTruth:
    if doc.get('format') != FORMAT:
        msg = f'{scene}: format is {doc.get("format")!r}, expected {FORMAT!r}'
        raise GroundTruthError(msg)
    frames = doc['frames']
    n = len(frames)
    stamps = np.array([int(f['stamp_ns']) for f in frames], dtype=np.int64)
    cams = _array([f['t_world_camera'] for f in frames], (n, 4, 4), 't_world_camera', scene)
    ants = _array([f['t_world_antenna'] for f in frames], (n, 4, 4), 't_world_antenna', scene)
    i = doc['intrinsics']
    intr = CameraIntrinsics(float(i['fx']), float(i['fy']), float(i['cx']), float(i['cy']),
                            int(i['width']), int(i['height']))
    tags = tuple(GroundTruthTag(str(t['epc']), _array(t['position'], (3,), 'distractor', scene))
                 for t in doc['distractor_tags'])
    return GroundTruth(int(doc['seed']), str(doc['clutter']), bool(doc['hopping']),
                       dict(doc['config']), tuple(_parse_object(o, scene) for o in doc['objects']),
                       tags, stamps, cams, ants, intr, str(doc['world_frame']),
                       masks if masks.is_file() else None)


def load_ground_truth(bag_path: str | Path) -> GroundTruth:
    """Read ``BAG/ground_truth/scene.json``; masks load lazily on first use.

    Raises:
        GroundTruthError: The directory, ``scene.json`` or ``masks.npz`` is missing, or
            ``scene.json`` is malformed.
    """
    gt = Path(bag_path) / GT_DIR
    scene, masks = gt / SCENE_FILE, gt / MASKS_FILE
    if not scene.is_file():
        msg = f'No ground truth: {scene} is missing (only simulated bags have it)'
        raise GroundTruthError(msg)
    if not masks.is_file():
        msg = f'Ground-truth masks {masks} are missing; simulate the bag again'
        raise GroundTruthError(msg)
    try:
        doc = json.loads(scene.read_text(encoding='utf-8'))
        return _parse(doc, scene, masks)
    except GroundTruthError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as err:
        msg = f'{scene} is malformed ({type(err).__name__}: {err}); simulate the bag again'
        raise GroundTruthError(msg) from err


def write_ground_truth(bag_path: str | Path, ground_truth: GroundTruth,
                       masks: NDArray[np.uint8] | Sequence[NDArray[np.uint8]]) -> Path:
    """Write ``scene.json`` and ``masks.npz`` into ``BAG/ground_truth`` (created).

    Args:
        bag_path: The bag directory.
        ground_truth: What to write into scene.json.
        masks: (F, H, W) uint8 object ids, one per colour frame in time order.

    Returns:
        The ground_truth directory.
    """
    m = np.asarray(masks)
    i = ground_truth.intrinsics
    if m.dtype != np.uint8 or m.shape != (ground_truth.n_frames, i.height, i.width):
        msg = (f'Masks must be ({ground_truth.n_frames}, {i.height}, {i.width}) uint8, got '
               f'{m.dtype} {m.shape}')
        raise GroundTruthError(msg)
    out = Path(bag_path) / GT_DIR
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(ground_truth.to_json(), indent=1)
    (out / SCENE_FILE).write_text(text + '\n', encoding='utf-8')
    np.savez_compressed(out / MASKS_FILE, masks=m,
                        stamp_ns=np.asarray(ground_truth.frame_stamps_ns, dtype=np.int64))
    return out
