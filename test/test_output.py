"""Tests of the output writers: 16-bit label PNGs, COCO RLE and the overlay pictures."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image
from pycocotools import mask as mask_utils

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.output import (
    LabelMap,
    encode_rle,
    label_boxes,
    overlay_image,
    png16_bytes,
    read_png16,
    write_png16,
)


@pytest.mark.parametrize('shape', [(1, 1), (37, 53), (480, 640)])
def test_label_pngs_decode_to_the_written_labels_with_any_png_reader(tmp_path, shape):
    rng = np.random.default_rng(shape[0])
    labels = rng.integers(0, 65536, size=shape).astype(np.uint16)
    labels[: shape[0] // 2] = 7  # flat rows, as real label images have
    decoded = np.asarray(Image.open(io.BytesIO(png16_bytes(labels))))
    np.testing.assert_array_equal(decoded, labels)
    write_png16(tmp_path / 'm.png', labels)
    np.testing.assert_array_equal(read_png16(tmp_path / 'm.png'), labels)


def test_a_label_png_of_no_pixels_is_refused():
    with pytest.raises(ConfigError, match='non-empty'):
        png16_bytes(np.zeros((0, 4), dtype=np.uint16))


def test_rle_of_a_column_major_mask_equals_that_of_the_row_major_copy():
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 3, size=(48, 64))
    row_major = labels == 1
    column_major = (np.ascontiguousarray(labels.T) == 1).T
    assert column_major.flags.f_contiguous
    assert encode_rle(column_major) == encode_rle(row_major)
    decoded = mask_utils.decode({'size': [48, 64],
                                 'counts': encode_rle(row_major)['counts'].encode()})
    np.testing.assert_array_equal(decoded.astype(bool), row_major)


def test_overlays_tint_labelled_pixels_and_leave_the_rest():
    rgb = np.full((40, 60, 3), 100, dtype=np.uint8)
    labels = np.zeros((40, 60), dtype=np.uint16)
    labels[10:30, 10:30] = 1
    pic = overlay_image(rgb, labels, {1: 'a'}, 1)
    assert pic.shape == rgb.shape
    np.testing.assert_array_equal(pic[0:5, 40:60], rgb[0:5, 40:60])
    assert np.any(pic[15:25, 15:18] != rgb[15:25, 15:18])


def _bbox(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of a mask's true pixels, from their rows and columns."""
    rows, cols = np.nonzero(mask)
    return [int(cols.min()), int(rows.min()), int(cols.max() - cols.min() + 1),
            int(rows.max() - rows.min() + 1)]


def test_label_boxes_give_each_present_value_its_area_and_box() -> None:
    rng = np.random.default_rng(3)
    labels = np.zeros((48, 64), dtype=np.uint16)
    for value in (1, 2, 5, 9):
        y, x = rng.integers(0, 40, 2)
        labels[y:y + rng.integers(1, 8), x:x + rng.integers(1, 20)] = value
    labels[rng.random(labels.shape) < 0.02] = 5  # scattered pixels widen 5's box
    labels[47, 63] = 2
    want = [(v, int((labels == v).sum()), _bbox(labels == v))
            for v in np.unique(labels).tolist() if v]
    assert label_boxes(labels) == want
    assert [v for v, _a, _b in want] == [1, 2, 5, 9]  # 3, 4, 6, 7, 8 are absent
    assert label_boxes(np.zeros((4, 4), dtype=np.uint16)) == []


def test_label_map_names_each_label_by_its_longest_prefix_class_or_by_the_epc() -> None:
    labels = LabelMap({'30AB': 'box', '30ABCD': 'cup'})
    epcs = ['30ABCD000001', '30AB00000002', '3099FF123456']
    assert [labels.category_of(e) for e in epcs] == ['cup', 'box', '3099FF123456']
    assert labels.short_names(epcs) == {1: 'cup ..0001', 2: 'box ..0002', 3: '..123456'}
    assert labels.short_names([]) == {}
