"""Tests of the frame-level segmentation benchmark's scoring (known answers) and one small run."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import load_benchmark


@pytest.fixture(scope='module')
def seg_frames() -> Any:
    return load_benchmark('seg_frames')


def test_a_split_a_merge_and_a_spurious_instance_are_counted(seg_frames):
    ids = np.zeros((20, 40), np.uint8)
    ids[:, 0:10] = 1     # object 1: split in two instances
    ids[:, 10:20] = 2    # objects 2 and 3: merged into one instance
    ids[:, 20:30] = 3
    labels = np.zeros((20, 40), np.int32)
    labels[:10, 0:10] = 1
    labels[10:, 0:10] = 2
    labels[:, 10:30] = 3
    labels[:5, 32:40] = 4  # on no object: spurious
    t = seg_frames.score_frame(labels, ids, min_pixels=10)
    assert (t.objects, t.instances, t.frames) == (3, 4, 1)
    assert (t.splits, t.merges, t.spurious) == (1, 1, 1)
    # best IoUs: 0.5 for the split object, 200 / 400 for each merged one
    assert t.ious == pytest.approx([0.5, 0.5, 0.5])
    # best matches at IoU >= 0.5: instance 1 (object 1) and instance 3 (objects 2 and 3)
    assert t.extra == 2


def test_a_perfect_segmentation_scores_one(seg_frames):
    ids = np.zeros((10, 30), np.uint8)
    ids[:, :10], ids[:, 10:20] = 1, 2
    t = seg_frames.score_frame(ids.astype(np.int32), ids, min_pixels=10)
    assert t.ious == [1.0, 1.0]
    assert (t.splits, t.merges, t.spurious, t.extra) == (0, 0, 0, 0)


def test_one_small_scene_runs_and_prints_the_table(seg_frames, capsys, monkeypatch):
    for var in seg_frames.THREAD_VARS:  # main pins them: restored after the test
        monkeypatch.setenv(var, '1')
    assert seg_frames.main(['--segmenter', 'surface', '--clutter', 'free', '--seeds', '41',
                            '--frames', '11', '--every', '10', '--width', '320',
                            '--height', '240']) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith(('free', 'all'))]
    assert [r[0] for r in rows] == ['free', 'all']
    frames, objects, mean_iou = int(rows[1][1]), int(rows[1][2]), float(rows[1][4])
    assert frames == 2
    assert objects >= 4
    assert 0.3 < mean_iou <= 1.0
