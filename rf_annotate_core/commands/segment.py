"""``rf-annotate segment``: segment single RGB-D frames, no RFID (check a camera first).

Frames come from colour + depth PNG pairs with an intrinsics JSON, from a folder in the
UnseenObjectClustering demo layout (``NNNNNN-color.png``, ``NNNNNN-depth.png``,
``camera_params.json``) or from a recording (``--bag``, real world poses). Each frame is
segmented on its own and written to ``DIR/labels/NNNNNN.png`` (16-bit instance labels, 0 =
background), ``DIR/overlays/NNNNNN.png`` (each instance tinted and numbered) and
``DIR/segments.json``; the directory appears whole or not at all.

A frame read from PNGs has no pose: its ``t_world_camera`` is the rotation that maps ``--up``
(the world's up direction in the camera's optical frame: x right, y down, z forward) to world
+z, so the segmenter's support-plane prior (a plane whose normal is near world +z) sees the
table as level when ``--up`` is its normal. The frame-loading functions here are public so the
benchmarks can read frames the same way.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rf_annotate_core.commands.annotate import add_topic_arguments, key_values, topic_config
from rf_annotate_core.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from rf_annotate_core.bagio import Recording
    from rf_annotate_core.segmentation import Segmenter
    from rf_annotate_core.types import CameraIntrinsics, FloatArray, RGBDFrame

HELP = ('segment single RGB-D frames without RFID (PNG pairs, a folder or a recording): '
        'instance labels and overlays')

LABELS = 'labels'
OVERLAYS = 'overlays'
SEGMENTS_JSON = 'segments.json'
COLOR_SUFFIX = '-color.png'
DEPTH_SUFFIX = '-depth.png'
CAMERA_PARAMS = 'camera_params.json'
FALLBACK_UP = (0.0, -1.0, 0.0)
"""The world's up in the camera's optical frame when no plane is found: image-up."""
DEFAULT_DEPTH_SCALE = 0.001
"""Metres per depth PNG unit (millimetres)."""
PROGRESS_FROM = 4
"""A progress bar is shown from this many frames on."""

_FOLDER_NAME = re.compile(r'^(\d+)-color\.png$')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rf-annotate segment``."""
    parser.add_argument('inputs', nargs='*', type=Path, metavar='INPUT',
                        help='COLOR DEPTH: a colour PNG and its 16-bit depth PNG, repeatable '
                             '(pairs may also follow the options); or one FOLDER of '
                             'NNNNNN-color.png / NNNNNN-depth.png pairs with camera_params.json')
    parser.set_defaults(_intermixed='inputs')
    parser.add_argument('--bag', type=Path, help='segment the frames of this recording instead')
    parser.add_argument('--out', type=Path, required=True, help='output directory (must not exist)')
    parser.add_argument('--intrinsics', type=Path, metavar='JSON',
                        help='camera intrinsics: {fx, fy, cx, cy, width, height}, UCN '
                             'camera_params.json {fx, fy, x_offset, y_offset, img_width, '
                             "img_height} or {k: [9 numbers], width, height}; a folder's "
                             'camera_params.json by default')
    parser.add_argument('--depth-scale', type=float, default=DEFAULT_DEPTH_SCALE, metavar='M',
                        help='metres per depth PNG unit (default 0.001: millimetres)')
    parser.add_argument('--up', type=float, nargs=3, default=None, metavar=('X', 'Y', 'Z'),
                        help="the world's up direction in the camera's optical frame (x right, "
                             'y down, z forward) for frames without a pose, the normal of the '
                             'table the camera looks at (default: the normal of the largest '
                             'plane of each frame)')
    parser.add_argument('--every', type=int, default=1, metavar='N',
                        help='segment every N-th frame (default 1: all)')
    parser.add_argument('--max-frames', type=int, default=0, metavar='K',
                        help='segment at most K frames (default 0: no limit)')
    parser.add_argument('--segmenter', default=None,
                        help='segmenter name (default: the pipeline default; surface, '
                             'classical, onnx)')
    parser.add_argument('--model', type=Path, help='ONNX model for --segmenter onnx')
    parser.add_argument('--segmenter-option', action='append', default=[], metavar='KEY=VALUE',
                        help='segmenter option, repeatable (e.g. max_plane_tilt_deg=60)')
    parser.add_argument('--no-overlays', action='store_true', help='skip the overlay pictures')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    add_topic_arguments(parser)


# --- reading frames from files ---------------------------------------------------------------

@dataclass(frozen=True)
class FramePair:
    """A colour and a depth file of one frame.

    Attributes:
        name: Output name of the frame (``NNNNNN``).
        color: Colour image (8-bit RGB PNG; RGBA / greyscale are converted).
        depth: Depth PNG, 16-bit, one channel, ``depth_scale`` metres per unit, 0 = none.
    """

    name: str
    color: Path
    depth: Path


@dataclass(frozen=True)
class IntrinsicsFile:
    """Pinhole intrinsics read from a JSON file; the image size may be missing.

    Attributes:
        path: The file.
        fx: Focal length along x (px).
        fy: Focal length along y (px).
        cx: Principal point x (px).
        cy: Principal point y (px).
        width: Image width (px), or None where the file gives none.
        height: Image height (px), or None where the file gives none.
    """

    path: Path
    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None
    height: int | None

    def for_size(self, width: int, height: int, where: Path) -> CameraIntrinsics:
        """The intrinsics of an image of ``width`` x ``height`` px read from ``where``.

        Raises:
            ConfigError: The file names another size.
        """
        from rf_annotate_core.types import CameraIntrinsics

        if (self.width, self.height) not in ((None, None), (width, height)):
            msg = (f'{where}: the image is {width}x{height} px but intrinsics {self.path} are for '
                   f'{self.width}x{self.height}; give the intrinsics of this camera mode')
            raise ConfigError(msg)
        return CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, width, height)


@dataclass(frozen=True)
class SourcedFrame:
    """A frame to segment and where it came from.

    Attributes:
        name: Output name (``NNNNNN``).
        frame: The frame.
        source: What ``segments.json`` records of its origin (files, or bag and stamp).
    """

    name: str
    frame: RGBDFrame
    source: dict[str, Any]


_INTRINSICS_FORMS = ('{"fx", "fy", "cx", "cy", "width", "height"}, '
                     '{"fx", "fy", "x_offset", "y_offset", "img_width", "img_height"} or '
                     '{"k": [9 numbers], "width", "height"}')


def read_intrinsics(path: Path) -> IntrinsicsFile:
    """Read intrinsics from JSON in any of the three accepted forms.

    Args:
        path: ``{fx, fy, cx, cy, width, height}``, UnseenObjectClustering's
            ``{fx, fy, x_offset, y_offset, img_width, img_height}`` or ROS CameraInfo-like
            ``{k: [9 numbers, row-major K], width, height}`` (``K`` also accepted); the size
            may be left out, the images' size is then taken.

    Raises:
        ConfigError: The file is missing, not JSON, or in none of the forms.
    """
    import json

    try:
        data = json.loads(path.read_text(encoding='utf-8'))
    except OSError as err:
        msg = f'Intrinsics {path}: cannot be read ({err.strerror}); give an existing JSON file'
        raise ConfigError(msg) from None
    except ValueError as err:
        msg = f'Intrinsics {path}: not valid JSON ({err}); expected {_INTRINSICS_FORMS}'
        raise ConfigError(msg) from None
    if not isinstance(data, dict):
        msg = f'Intrinsics {path}: expected a JSON object, {_INTRINSICS_FORMS}'
        raise ConfigError(msg)
    fx, fy, cx, cy = _focal_and_centre(data, path)
    width = _size(data, ('width', 'img_width'), path)
    height = _size(data, ('height', 'img_height'), path)
    if (width is None) != (height is None):
        msg = f'Intrinsics {path}: give both width and height, or neither'
        raise ConfigError(msg)
    if not (fx > 0 and fy > 0):
        msg = f'Intrinsics {path}: focal lengths must be positive, got fx={fx}, fy={fy}'
        raise ConfigError(msg)
    return IntrinsicsFile(path, fx, fy, cx, cy, width, height)


def _focal_and_centre(data: dict[str, Any], path: Path) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in px from whichever form ``data`` has."""
    k = data.get('k', data.get('K'))
    if k is not None:
        if not isinstance(k, list) or len(k) != 9:
            msg = f'Intrinsics {path}: "k" must be 9 numbers (row-major K), got {k!r}'
            raise ConfigError(msg)
        m = [_number(v, 'k', path) for v in k]
        return m[0], m[4], m[2], m[5]
    keys = [('fx',), ('fy',), ('cx', 'x_offset'), ('cy', 'y_offset')]
    out = []
    for names in keys:
        name = next((n for n in names if n in data), None)
        if name is None:
            msg = (f'Intrinsics {path}: no {" or ".join(repr(n) for n in names)}; expected '
                   f'{_INTRINSICS_FORMS}')
            raise ConfigError(msg)
        out.append(_number(data[name], name, path))
    return out[0], out[1], out[2], out[3]


def _number(value: Any, name: str, path: Path) -> float:
    import math

    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        msg = f'Intrinsics {path}: {name} must be a finite number, got {value!r}'
        raise ConfigError(msg)
    return float(value)


def _size(data: dict[str, Any], names: tuple[str, ...], path: Path) -> int | None:
    name = next((n for n in names if n in data), None)
    if name is None:
        return None
    value = data[name]
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        msg = f'Intrinsics {path}: {name} must be a positive whole number of pixels, got {value!r}'
        raise ConfigError(msg)
    return value


def folder_pairs(folder: Path) -> tuple[list[FramePair], Path]:
    """The ``NNNNNN-color.png`` / ``NNNNNN-depth.png`` pairs of ``folder``, in name order, and
    its ``camera_params.json`` (which may not exist); a colour file without its depth file is
    left out with a note on stderr.

    Raises:
        ConfigError: The folder holds no pair.
    """
    pairs = []
    for color in sorted(folder.iterdir()):
        match = _FOLDER_NAME.match(color.name)
        if match is None:
            continue
        depth = folder / f'{match.group(1)}{DEPTH_SUFFIX}'
        if not depth.is_file():
            print(f'note: {color} has no {depth.name}; left out', file=sys.stderr)
            continue
        pairs.append(FramePair(f'{int(match.group(1)):06d}', color, depth))
    if not pairs:
        msg = (f'{folder}: no NNNNNN{COLOR_SUFFIX} / NNNNNN{DEPTH_SUFFIX} pairs in this folder; '
               'give a folder in that layout or COLOR DEPTH file pairs')
        raise ConfigError(msg)
    return pairs, folder / CAMERA_PARAMS


def image_inputs(inputs: Sequence[Path], intrinsics: Path | None,
                 ) -> tuple[list[FramePair], IntrinsicsFile]:
    """The frame pairs and intrinsics of the positional arguments.

    Args:
        inputs: One folder, or COLOR DEPTH file pairs (named 000000, 000001, ... in order).
        intrinsics: ``--intrinsics``; for a folder its ``camera_params.json`` when None.

    Raises:
        ConfigError: A missing path, an odd number of files, no intrinsics.
    """
    for p in inputs:
        if not p.exists():
            msg = f'{p}: no such file or directory; give existing COLOR DEPTH files or a folder'
            raise ConfigError(msg)
    if len(inputs) == 1 and inputs[0].is_dir():
        pairs, params = folder_pairs(inputs[0])
        if intrinsics is None and not params.is_file():
            msg = f'{inputs[0]}: no {CAMERA_PARAMS} in this folder; give --intrinsics FILE'
            raise ConfigError(msg)
        return pairs, read_intrinsics(intrinsics or params)
    folders = [p for p in inputs if p.is_dir()]
    if folders:
        msg = f'{folders[0]}: a folder must be the only input; give it alone, or COLOR DEPTH files'
        raise ConfigError(msg)
    if len(inputs) % 2:
        msg = (f'{len(inputs)} image files given: expected COLOR DEPTH pairs (the colour PNG, '
               f'then its depth PNG); {inputs[-1]} has no partner')
        raise ConfigError(msg)
    if intrinsics is None:
        msg = 'COLOR DEPTH files need --intrinsics FILE (JSON: fx, fy, cx, cy, width, height)'
        raise ConfigError(msg)
    pairs = [FramePair(f'{i // 2:06d}', inputs[i], inputs[i + 1])
             for i in range(0, len(inputs), 2)]
    return pairs, read_intrinsics(intrinsics)


_DEPTH_MODES = ('I;16', 'I;16B', 'I;16L', 'I;16N', 'I')


def _open_image(path: Path) -> Any:
    """A Pillow image (header read, pixels not yet decoded)."""
    from PIL import Image, UnidentifiedImageError

    try:
        return Image.open(path)
    except FileNotFoundError:
        msg = f'{path}: no such file; give an existing image'
        raise ConfigError(msg) from None
    except (UnidentifiedImageError, OSError) as err:
        msg = f'{path}: not a readable image ({err}); give a PNG file'
        raise ConfigError(msg) from None


def check_pair(pair: FramePair, intrinsics: IntrinsicsFile) -> CameraIntrinsics:
    """Check a pair from its image headers alone (no pixels decoded).

    Returns:
        The frame's intrinsics.

    Raises:
        ConfigError: An unreadable file, a depth that is not a 16-bit single-channel PNG, a
            colour that looks like a depth image, sizes that differ.
    """
    with _open_image(pair.color) as color, _open_image(pair.depth) as depth:
        if color.mode in _DEPTH_MODES:
            msg = (f'{pair.color}: a 16-bit single-channel image, not colour (a depth PNG?); '
                   'give the colour PNG first, then its depth PNG')
            raise ConfigError(msg)
        if depth.format != 'PNG' or depth.mode not in _DEPTH_MODES:
            bits = 'a ' + (depth.format or 'unknown') + f' image of mode {depth.mode}'
            msg = (f'{pair.depth}: {bits}, not a 16-bit single-channel depth PNG; give the '
                   'depth aligned to colour as a 16-bit PNG (millimetres, or --depth-scale)')
            raise ConfigError(msg)
        if color.size != depth.size:
            msg = (f'{pair.depth}: depth is {depth.size[0]}x{depth.size[1]} px but colour '
                   f'{pair.color} is {color.size[0]}x{color.size[1]}; give depth aligned to '
                   'the colour image (same size)')
            raise ConfigError(msg)
        return intrinsics.for_size(color.size[0], color.size[1], pair.color)


def read_color(path: Path) -> tuple[NDArray[np.uint8], str]:
    """(H, W, 3) uint8 RGB of an image, and a note ('' when none) where it was converted."""
    import numpy as np

    with _open_image(path) as img:
        note = '' if img.mode == 'RGB' else f'note: {path}: {img.mode} image converted to 8-bit RGB'
        pixels = np.array(_decoded(img, path, 'RGB'), dtype=np.uint8)
    return pixels, note


def read_depth(path: Path, depth_scale: float) -> NDArray[np.float32]:
    """(H, W) float32 depth (m) of a 16-bit depth PNG with ``depth_scale`` m per unit."""
    import numpy as np

    with _open_image(path) as img:
        raw = np.asarray(_decoded(img, path, None))
    return (raw.astype(np.float32) * np.float32(depth_scale)).astype(np.float32)


def _decoded(img: Any, path: Path, mode: str | None) -> Any:
    """The image's pixels decoded (converted to ``mode`` unless None).

    Raises:
        ConfigError: The file is cut short or corrupt.
    """
    try:
        img.load()
        return img if mode is None or img.mode == mode else img.convert(mode)
    except (OSError, ValueError, SyntaxError) as err:
        msg = f'{path}: cannot be decoded ({err}); the file is cut short or corrupt'
        raise ConfigError(msg) from None


def camera_pose(up: Sequence[float]) -> FloatArray:
    """A camera pose whose rotation maps ``up`` (camera optical frame) to world +z.

    Args:
        up: The world's up direction in the camera's optical frame (x right, y down,
            z forward); any length but zero.

    Returns:
        (4, 4) ``t_world_camera``: world x is the camera's x made orthogonal to ``up`` (or its
        z where ``up`` is along x), world z is ``up``; no translation.

    Raises:
        ConfigError: ``up`` is not 3 finite numbers of non-zero length.
    """
    import numpy as np

    u = np.asarray(up, dtype=np.float64)
    norm = float(np.linalg.norm(u)) if u.shape == (3,) else 0.0
    if not (np.isfinite(norm) and norm > 1e-9):
        msg = f'--up must be 3 finite numbers, not all zero, got {list(up)}'
        raise ConfigError(msg)
    u = u / norm
    seed = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    a = seed - (seed @ u) * u
    a /= np.linalg.norm(a)
    t = np.eye(4)
    t[:3, :3] = np.stack([a, np.cross(u, a), u])
    return t


def load_pair(pair: FramePair, intrinsics: CameraIntrinsics, index: int, depth_scale: float,
              t_world_camera: FloatArray | None, note: Callable[[str], None] | None = None,
              ) -> SourcedFrame:
    """Read one pair as a frame (checked with :func:`check_pair` first).

    Args:
        pair: The files.
        intrinsics: Its intrinsics.
        index: Position of the frame in the run.
        depth_scale: Metres per depth unit.
        t_world_camera: (4, 4) camera pose (see :func:`camera_pose`); None takes the
            world's up from the frame's largest plane (:func:`~rf_annotate_core.segmentation.
            plane.dominant_up`).
        note: Called with a note when the colour image was converted.
    """
    from rf_annotate_core.types import RGBDFrame

    color, text = read_color(pair.color)
    if text and note is not None:
        note(text)
    depth = read_depth(pair.depth, depth_scale)
    if t_world_camera is None:
        from rf_annotate_core.segmentation.plane import dominant_up

        up = dominant_up(depth, intrinsics)
        t_world_camera = camera_pose(FALLBACK_UP if up is None else tuple(up.tolist()))
    frame = RGBDFrame(index, 0, color, depth, intrinsics, t_world_camera, t_world_camera)
    source = {'color': str(pair.color), 'depth': str(pair.depth)}
    return SourcedFrame(pair.name, frame, source)


def image_frames(pairs: Sequence[FramePair], intrinsics: IntrinsicsFile, depth_scale: float,
                 up: Sequence[float] | None, note: Callable[[str], None] | None = None,
                 ) -> Iterator[SourcedFrame]:
    """Every pair checked first (headers only, before any pixel is read), then read one by one.

    Args:
        pairs: The files.
        intrinsics: Their intrinsics.
        depth_scale: Metres per depth unit (> 0).
        up: The world's up in the camera's optical frame (see :func:`camera_pose`); None
            takes it from each frame's largest plane.
        note: Called with notes (colour images converted).

    Raises:
        ConfigError: A bad pair (:func:`check_pair`), a bad ``depth_scale`` or ``up``.
    """
    import math

    if not (math.isfinite(depth_scale) and depth_scale > 0):
        msg = f'--depth-scale must be a positive number of metres per unit, got {depth_scale}'
        raise ConfigError(msg)
    pose = camera_pose(up) if up is not None else None
    checked = [check_pair(p, intrinsics) for p in pairs]
    return (load_pair(p, k, i, depth_scale, pose, note)
            for i, (p, k) in enumerate(zip(pairs, checked)))


# --- reading frames from a recording -----------------------------------------------------------

def bag_frame_count(rec: Recording, every: int, max_frames: int) -> int:
    """How many frames :func:`bag_frames` will give at most (colour messages)."""
    n = sum(c.msgcount for c in rec._connections(rec.topics.color, ('sensor_msgs/msg/Image',)))
    n = -(-n // every)
    return min(n, max_frames) if max_frames else n


def bag_frames(rec: Recording, every: int, max_frames: int) -> Iterator[SourcedFrame]:
    """Every ``every``-th frame of an open recording, at most ``max_frames`` (0: all)."""
    given = 0
    for frame in rec.frames():
        if frame.index % every:
            continue
        yield SourcedFrame(f'{frame.index:06d}', frame,
                           {'bag': str(rec.path), 'frame': frame.index,
                            'stamp_ns': int(frame.stamp_ns)})
        given += 1
        if max_frames and given >= max_frames:
            return


# --- the command ---------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameResult:
    """What was found in one frame.

    Attributes:
        name: Output name (``NNNNNN``).
        source: Its origin (files, or bag and stamp).
        width: Image width (px).
        height: Image height (px).
        areas: Pixel area of instance 1, 2, ... (px).
        ms: Segmentation time (ms).
    """

    name: str
    source: dict[str, Any]
    width: int
    height: int
    areas: tuple[int, ...]
    ms: float

    @property
    def line(self) -> str:
        """The line printed for the frame."""
        n = len(self.areas)
        return f'{self.name}: {n} instance{"" if n == 1 else "s"}, {self.ms:.0f} ms'

    def record(self, overlays: bool) -> dict[str, Any]:
        """The frame's entry of ``segments.json``."""
        out = {'name': self.name, **self.source, 'width': self.width, 'height': self.height,
               'labels': f'{LABELS}/{self.name}.png', 'instances': len(self.areas),
               'area_px': {str(k): a for k, a in enumerate(self.areas, start=1)},
               'ms': round(self.ms, 2)}
        if overlays:
            out['overlay'] = f'{OVERLAYS}/{self.name}.png'
        return out


def renumbered(labels: NDArray[Any]) -> tuple[NDArray[np.uint16], tuple[int, ...]]:
    """Labels renumbered 1..N in order of their value (0 stays background) and the pixel
    area of each (px).

    Raises:
        ConfigError: More than 65535 instances (they do not fit a 16-bit PNG).
    """
    import numpy as np

    lab = np.maximum(np.asarray(labels, dtype=np.int64), 0)
    counts = np.bincount(lab.ravel())
    present = counts > 0
    present[0] = False
    new = np.cumsum(present) * present  # value -> its rank among the present values, 0 if absent
    if int(new[-1]) > 65535:
        msg = f'{int(new[-1])} instances do not fit a 16-bit label PNG'
        raise ConfigError(msg)
    return new[lab].astype(np.uint16), tuple(int(c) for c in counts[present])


def segment_frame(segmenter: Segmenter, item: SourcedFrame,
                  ) -> tuple[NDArray[np.uint16], FrameResult]:
    """Segment one frame and time it (segmentation alone).

    Returns:
        (H, W) uint16 labels 1..N (0 = background) and what was found.
    """
    import time

    t0 = time.perf_counter()
    raw = segmenter.segment(item.frame)
    ms = (time.perf_counter() - t0) * 1e3
    labels, areas = renumbered(raw)
    h, w = labels.shape
    return labels, FrameResult(item.name, item.source, w, h, areas, ms)


def overlay(frame: RGBDFrame, labels: NDArray[np.uint16]) -> NDArray[np.uint8]:
    """The colour image with each instance tinted, outlined and numbered."""
    from rf_annotate_core import output

    n = int(labels.max(initial=0))
    return output.overlay_image(frame.color, labels, {k: str(k) for k in range(1, n + 1)}, n)


def _segmenter(args: argparse.Namespace) -> tuple[Segmenter, dict[str, Any]]:
    from rf_annotate_core.segmentation import DEFAULT_SEGMENTER, make_segmenter

    options = key_values(args.segmenter_option, '--segmenter-option')
    if args.model is not None:
        options['model'] = str(args.model)
    name = args.segmenter or DEFAULT_SEGMENTER
    return make_segmenter(name, **options), {'name': name, 'options': options}


def _check_args(args: argparse.Namespace) -> None:
    if args.bag is not None and args.inputs:
        msg = 'give COLOR DEPTH files, a FOLDER or --bag BAG, not both'
        raise ConfigError(msg)
    if args.bag is None and not args.inputs:
        msg = 'nothing to segment: give COLOR DEPTH files, a FOLDER, or --bag BAG'
        raise ConfigError(msg)
    if args.bag is not None and args.intrinsics is not None:
        msg = '--intrinsics is for image files; a recording carries its camera_info'
        raise ConfigError(msg)
    if args.every < 1 or args.max_frames < 0:
        msg = f'--every must be >= 1 and --max-frames >= 0, got {args.every} and {args.max_frames}'
        raise ConfigError(msg)


def _note(text: str) -> None:
    print(text, file=sys.stderr)


def _image_source(args: argparse.Namespace) -> tuple[Iterator[SourcedFrame], int, dict[str, Any]]:
    pairs, intrinsics = image_inputs([Path(i) for i in args.inputs], args.intrinsics)
    pairs = pairs[::args.every][:args.max_frames or None]
    up = tuple(args.up) if args.up is not None else None
    frames = image_frames(pairs, intrinsics, args.depth_scale, up, _note)
    about = {'intrinsics': str(intrinsics.path), 'depth_scale_m': args.depth_scale,
             'up_camera': list(up) if up is not None else 'largest plane of each frame'}
    return frames, len(pairs), about


def _progress(items: Iterator[SourcedFrame], total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(items, total=total, desc='segment', unit='frame', leave=False,
                disable=not enabled or total < PROGRESS_FROM)


def _write_all(frames: Iterator[SourcedFrame], total: int, segmenter: Segmenter,
               args: argparse.Namespace, about: dict[str, Any]) -> list[FrameResult]:
    """Segment every frame into the output directory (whole or not at all)."""
    from PIL import Image

    from rf_annotate_core import output

    overlays = not args.no_overlays
    results = []
    subdirs = (LABELS, OVERLAYS) if overlays else (LABELS,)
    with output.OutputDirectory(args.out, subdirs) as od:
        bar = _progress(frames, total, not args.no_progress)
        for item in bar:
            labels, result = segment_frame(segmenter, item)
            output.write_png16(od.path(LABELS, f'{item.name}.png'), labels)
            if overlays:
                Image.fromarray(overlay(item.frame, labels)).save(
                    od.path(OVERLAYS, f'{item.name}.png'), compress_level=1)
            results.append(result)
            bar.write(result.line, file=sys.stdout)
        bar.close()
        od.write_json(SEGMENTS_JSON, {**about, 'frames': [r.record(overlays) for r in results],
                                      **_totals(results)})
    return results


def _totals(results: Sequence[FrameResult]) -> dict[str, Any]:
    import statistics

    ms = [r.ms for r in results]
    return {'total': {'frames': len(results), 'instances': sum(len(r.areas) for r in results),
                      'ms': round(sum(ms), 2),
                      'median_ms': round(statistics.median(ms), 2) if ms else 0.0}}


def run(args: argparse.Namespace) -> int:
    """Segment every frame; write labels, overlays and ``segments.json`` into ``--out``."""
    from contextlib import ExitStack

    from rf_annotate_core.output import check_output_dir

    _check_args(args)
    check_output_dir(args.out)
    segmenter, described = _segmenter(args)
    about: dict[str, Any] = {'segmenter': described}
    with ExitStack() as stack:
        if args.bag is not None:
            frames, total = _bag_source(args, stack)
            about['bag'] = str(args.bag)
        else:
            frames, total, more = _image_source(args)
            about.update(more)
        results = _write_all(frames, total, segmenter, args, about)
    t = _totals(results)['total']
    print(f'{t["frames"]} frames, {t["instances"]} instances, {t["ms"]:.0f} ms segmenting '
          f'(median {t["median_ms"]:.0f} ms a frame) -> {args.out}')
    return 0


def _bag_source(args: argparse.Namespace, stack: Any) -> tuple[Iterator[SourcedFrame], int]:
    from rf_annotate_core.bagio import Recording, SyncConfig

    if args.sync_tolerance_ms < 0:
        msg = f'--sync-tolerance-ms must be >= 0, got {args.sync_tolerance_ms}'
        raise ConfigError(msg)
    if args.up is not None:
        _note("note: --up is ignored with --bag: the recording's poses give the world's up")
    sync = SyncConfig(tolerance_ns=int(args.sync_tolerance_ms * 1e6))
    rec = stack.enter_context(Recording(args.bag, topic_config(args), sync, tag_reads=False))
    return bag_frames(rec, args.every, args.max_frames), bag_frame_count(rec, args.every,
                                                                          args.max_frames)
