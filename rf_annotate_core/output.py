"""Writing the output contract of ``rf-annotate annotate`` (design.md).

``DIR/annotations.json`` (COCO instance segmentation, compressed RLE), ``DIR/masks/NNNNNN.png``
(16-bit EPC labels), ``DIR/assignments.json``, ``DIR/overlays/`` (pictures for people) and,
as an extension, ``DIR/track_masks/NNNNNN.png`` (16-bit track ids of every registered track,
matched or not, used to score instance recall) and ``DIR/report.png``. The directory is built
in a temporary sibling and renamed into place, so it appears whole or not at all.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import tempfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from rf_annotate_core.errors import ConfigError, OutputError

MASKS = 'masks'
TRACK_MASKS = 'track_masks'
OVERLAYS = 'overlays'


# --- label map ---------------------------------------------------------------------------

@dataclass(frozen=True)
class LabelMap:
    """EPC or EPC prefix -> class name; the longest matching prefix wins."""

    entries: Mapping[str, str]

    def category_of(self, epc: str) -> str:
        """Class name for an EPC; the EPC itself when no prefix matches."""
        best = ''
        for prefix in self.entries:
            if epc.startswith(prefix) and len(prefix) > len(best):
                best = prefix
        return self.entries[best] if best else epc

    def short_names(self, epcs: Sequence[str]) -> dict[int, str]:
        """Label (1-based position in ``epcs``) -> the name an overlay shows: the class and the
        EPC's last 4 characters, or the last 6 where the class is the EPC itself."""
        names = {}
        for label, epc in enumerate(epcs, start=1):
            cat = self.category_of(epc)
            names[label] = f'{cat} ..{epc[-4:]}' if cat != epc else f'..{epc[-6:]}'
        return names

    @classmethod
    def load(cls, path: str | Path) -> LabelMap:
        """Read a JSON or YAML mapping ``{EPC or prefix: class name}``."""
        p = Path(path)
        try:
            text = p.read_text(encoding='utf-8')
        except OSError as err:
            msg = f'Label map {p}: cannot be read ({err.strerror})'
            raise ConfigError(msg) from None
        try:
            if p.suffix.lower() in ('.yaml', '.yml'):
                import yaml

                data = yaml.safe_load(text)
            else:
                data = json.loads(text)
        except Exception as err:  # yaml and json raise different types
            msg = f'Label map {p}: not valid {p.suffix.lstrip(".") or "JSON"} ({err})'
            raise ConfigError(msg) from None
        if not isinstance(data, dict) or not all(
                isinstance(k, str) and isinstance(v, str) and k for k, v in data.items()):
            msg = f'Label map {p}: expected a mapping of EPC or EPC prefix to class name'
            raise ConfigError(msg)
        return cls({k.upper(): v for k, v in data.items()})


# --- COCO ----------------------------------------------------------------------------------

def encode_rle(mask: NDArray[np.bool_]) -> dict[str, Any]:
    """Compressed RLE of a binary mask, pycocotools' encoding (``counts`` as str)."""
    from pycocotools import mask as mask_utils

    m = np.asarray(mask)
    if m.dtype == np.bool_ and m.flags.f_contiguous:
        m = m.view(np.uint8)  # already pycocotools' column-major layout: no copy
    rle = mask_utils.encode(np.asfortranarray(m, dtype=np.uint8))
    return {'size': [int(rle['size'][0]), int(rle['size'][1])],
            'counts': rle['counts'].decode('ascii')}


def label_boxes(labels: NDArray[np.integer]) -> list[tuple[int, int, list[int]]]:
    """(value, area, [x, y, w, h]) of every non-zero value of a label image, by value.

    Two passes over the image in all (areas and boxes), however many values there are.
    """
    from scipy import ndimage

    lab = np.asarray(labels)
    if lab.size == 0:
        return []
    areas = np.bincount(lab.ravel())
    out = []
    for k, box in enumerate(ndimage.find_objects(lab), start=1):
        if box is not None:
            rows, cols = box
            out.append((k, int(areas[k]), [int(cols.start), int(rows.start),
                                           int(cols.stop - cols.start),
                                           int(rows.stop - rows.start)]))
    return out


PNG_COMPRESS_LEVEL = 1
"""zlib level of the label PNGs: label images are flat, so level 1 is nearly as small as 6
and several times faster to write."""

_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


def png16_bytes(labels: NDArray[np.integer]) -> bytes:
    """A 16-bit greyscale PNG of ``labels`` (H, W) in 0..65535.

    Every row is stored with PNG's "Up" filter (its byte-wise difference to the row above), so
    the long runs of equal labels compress to almost nothing at zlib level 1.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2 or lab.size == 0:
        msg = f'png16_bytes needs a non-empty (H, W) label image, got shape {lab.shape}'
        raise ConfigError(msg)
    h, w = lab.shape
    rows = np.ascontiguousarray(lab, dtype='>u2').view(np.uint8).reshape(h, 2 * w)
    filtered = np.empty((h, 2 * w + 1), dtype=np.uint8)
    filtered[:, 0] = 2  # Up
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])
    ihdr = struct.pack('>IIBBBBB', w, h, 16, 0, 0, 0, 0)  # 16-bit greyscale, no interlace
    idat = zlib.compress(filtered.tobytes(), PNG_COMPRESS_LEVEL)
    return b''.join([_PNG_SIGNATURE, _chunk(b'IHDR', ihdr), _chunk(b'IDAT', idat),
                     _chunk(b'IEND', b'')])


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack('>I', len(data)) + kind + data
            + struct.pack('>I', zlib.crc32(kind + data) & 0xFFFFFFFF))


def write_png16(path: Path, labels: NDArray[np.integer]) -> None:
    """Write a 16-bit single-channel PNG (see :func:`png16_bytes`)."""
    Path(path).write_bytes(png16_bytes(labels))


def read_png16(path: str | Path) -> NDArray[np.uint16]:
    """Read a 16-bit single-channel PNG written by :func:`write_png16`."""
    with Image.open(path) as img:
        return np.asarray(img).astype(np.uint16)


# --- overlays --------------------------------------------------------------------------------

def palette(n: int) -> NDArray[np.uint8]:
    """(n + 1, 3) distinct colours; entry 0 is black (unlabelled)."""
    golden = 0.618033988749895
    hues = (np.arange(n) * golden) % 1.0
    out = np.zeros((n + 1, 3), dtype=np.uint8)
    for i, h in enumerate(hues, start=1):
        k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
        rgb = 1.0 - 0.85 * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
        out[i] = np.round(rgb * 255).astype(np.uint8)
    return out


def overlay_image(rgb: NDArray[np.uint8], labels: NDArray[np.integer],
                  names: Mapping[int, str], n_labels: int) -> NDArray[np.uint8]:
    """Colour image with labelled masks tinted, outlined and named."""
    lab = np.asarray(labels)
    top = int(lab.max(initial=0))
    colours = palette(max(n_labels, top)).astype(np.uint16)
    out = np.array(rgb, dtype=np.uint8, copy=True)
    has = lab > 0
    if top > 0:
        tinted = (45 * out[has].astype(np.uint16) + 55 * colours[lab[has]] + 50) // 100
        out[has] = tinted.astype(np.uint8)
    edge = np.zeros_like(has)
    edge[:-1] |= lab[:-1] != lab[1:]
    edge[:, :-1] |= lab[:, :-1] != lab[:, 1:]
    out[edge & (has | np.roll(has, 1, 0) | np.roll(has, 1, 1))] = 255
    img = Image.fromarray(out)
    draw = ImageDraw.Draw(img)
    for value, (x, y) in _label_centres(lab, has, names).items():
        name = names[value]
        draw.text((x + 1, y + 1), name, fill=(0, 0, 0), anchor='mm')
        draw.text((x, y), name, fill=(255, 255, 255), anchor='mm')
    return np.asarray(img)


def _label_centres(lab: NDArray[np.integer], has: NDArray[np.bool_],
                   names: Mapping[int, str]) -> dict[int, tuple[int, int]]:
    """(x, y) mean pixel of each named label present in ``lab`` (px)."""
    values = lab[has].astype(np.int64)
    if values.size == 0:
        return {}
    ys, xs = np.nonzero(has)
    counts = np.bincount(values)
    sx = np.bincount(values, weights=xs)
    sy = np.bincount(values, weights=ys)
    out = {}
    for value in names:
        if 0 < value < counts.size and counts[value]:
            out[value] = (int(sx[value] / counts[value]), int(sy[value] / counts[value]))
    return out


def jpeg_bytes(rgb: NDArray[np.uint8], quality: int = 85) -> bytes:
    """JPEG-compress an RGB image (to keep overlay frames small in memory)."""
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format='JPEG', quality=quality)
    return buf.getvalue()


def from_jpeg(data: bytes) -> NDArray[np.uint8]:
    """Decode :func:`jpeg_bytes`."""
    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert('RGB'))


def thumbnail(image: NDArray[np.uint8], width: int = 320) -> NDArray[np.uint8]:
    """An RGB image scaled to ``width`` columns (aspect kept)."""
    pil = Image.fromarray(image)
    if pil.width == width:
        return np.asarray(pil)
    h = max(1, round(pil.height * width / pil.width))
    return np.asarray(pil.resize((width, h)))


def contact_sheet(images: list[NDArray[np.uint8]], columns: int = 4,
                  width: int = 320) -> NDArray[np.uint8]:
    """Grid of thumbnails, for a first look at a whole sequence."""
    thumbs = [thumbnail(im, width) for im in images]
    if not thumbs:
        return np.zeros((1, 1, 3), dtype=np.uint8)
    h = max(t.shape[0] for t in thumbs)
    rows = (len(thumbs) + columns - 1) // columns
    sheet = np.full((rows * h, columns * width, 3), 255, dtype=np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, columns)
        sheet[r * h:r * h + t.shape[0], c * width:(c + 1) * width] = t
    return sheet


# --- the directory -------------------------------------------------------------------------

def check_output_dir(out: Path) -> None:
    """Raise OutputError if ``out`` exists or its parent cannot be written."""
    if out.exists():
        msg = f'Output directory {out} exists; choose another --out or remove it'
        raise OutputError(msg)
    parent = out.parent if str(out.parent) else Path('.')
    if parent.exists() and not os.access(parent, os.W_OK):
        msg = f'Output directory {out}: {parent} is not writable'
        raise OutputError(msg)


class OutputDirectory:
    """A directory built in a temporary sibling and renamed into place on success."""

    def __init__(self, out: str | Path,
                 subdirs: Sequence[str] = (MASKS, TRACK_MASKS, OVERLAYS)) -> None:
        """Check ``out`` and create the temporary sibling.

        Args:
            out: The directory to create (must not exist).
            subdirs: Folders created inside it (default: those of ``rf-annotate annotate``).
        """
        self.out = Path(out)
        check_output_dir(self.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f'.{self.out.name}.partial-', dir=self.out.parent))
        for sub in subdirs:
            (self.tmp / sub).mkdir()

    def __enter__(self) -> OutputDirectory:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        self.commit()

    def path(self, *parts: str) -> Path:
        """Path inside the (temporary) directory."""
        return self.tmp.joinpath(*parts)

    def write_json(self, name: str, data: Any) -> None:
        """Write a JSON file (UTF-8, indented)."""
        with self.path(name).open('w', encoding='utf-8') as f:
            json.dump(data, f, indent=1)
            f.write('\n')

    def commit(self) -> None:
        """Rename the finished directory into place."""
        if self.out.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)
            msg = f'Output directory {self.out} appeared while writing; nothing was replaced'
            raise OutputError(msg)
        os.replace(self.tmp, self.out)
