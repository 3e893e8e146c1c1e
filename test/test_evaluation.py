"""Scoring a hand-made output directory against hand-made ground truth."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from PIL import Image

from rf_annotate_core.cli import main
from rf_annotate_core.errors import ConfigError, GroundTruthError, OutputError
from rf_annotate_core.evaluation import (
    EvaluationConfig,
    PixelFates,
    _pixel_fates,
    aggregate,
    evaluate_scene,
    find_ground_truth,
    format_table_i,
    format_table_ii,
    format_table_iii,
    load_output,
    pixel_rows,
)
from rf_annotate_core.ground_truth import (
    GroundTruth,
    GroundTruthObject,
    GroundTruthTag,
    write_ground_truth,
)
from rf_annotate_core.types import CameraIntrinsics

H, W = 40, 60
STAMPS = [1_000_000_000, 1_066_666_666, 1_133_333_333]
EXTRA_STAMP = 1_200_000_000
EXACT = EvaluationConfig(boundary_tolerance_px=0)


def box(top, left, h, w):
    m = np.zeros((H, W), dtype=bool)
    m[top:top + h, left:left + w] = True
    return m


OBJ1, OBJ2, OBJ3 = box(5, 5, 15, 15), box(5, 30, 15, 15), box(25, 5, 10, 10)


def make_bag(root, clutter='free'):
    """Objects 1 (EPC A1) and 2 (B2) tagged, 3 untagged, distractor DD; 1 hidden in frame 2."""
    bag = root / f'scene_{clutter}'
    bag.mkdir()
    masks = np.zeros((3, H, W), dtype=np.uint8)
    for k in range(3):
        if k < 2:
            masks[k][OBJ1] = 1
        masks[k][OBJ2] = 2
        masks[k][OBJ3] = 3
    eye = np.tile(np.eye(4), (3, 1, 1))
    objects = tuple(GroundTruthObject(i, 'cuboid', (0.1, 0.1, 0.1), np.eye(4), (200, 50, 50),
                                      epc, np.zeros(3) if epc else None,
                                      np.array([1.0, 0, 0]) if epc else None)
                    for i, epc in ((1, 'A1'), (2, 'B2'), (3, None)))
    truth = GroundTruth(seed=0, clutter=clutter, hopping=True, config={}, objects=objects,
                        distractor_tags=(GroundTruthTag('DD', np.ones(3)),),
                        frame_stamps_ns=np.array(STAMPS, dtype=np.int64), t_world_camera=eye,
                        t_world_antenna=eye, intrinsics=CameraIntrinsics(50, 50, 30, 20, W, H))
    write_ground_truth(bag, truth, masks)
    return bag


def rle(mask):
    from pycocotools import mask as mask_utils

    coded = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {'size': [H, W], 'counts': coded['counts'].decode('ascii')}


def png16(path, image):
    Image.fromarray(image.astype(np.uint16)).save(path)


def frame_images(k):
    """Labels (1 = A1, 2 = B2, 3 = DD) and track ids of output frame k."""
    labels = np.zeros((H, W), dtype=np.uint16)
    tracks = np.zeros((H, W), dtype=np.uint16)
    if k == 0:
        labels[box(5, 10, 15, 15)] = 1
    elif k == 1:
        labels[OBJ1] = 1
    if k < 2:
        tracks[OBJ1] = 1
    tracks[box(5, 30, 15, 7)] = 2
    tracks[box(5, 37, 15, 8)] = 4
    tracks[OBJ3] = 3
    labels[OBJ3] = 2
    labels[box(30, 40, 5, 5)] = 3
    return labels, tracks


def make_output(root, bag, matcher='paper'):
    out = root / f'out_{bag.name}_{matcher}'
    (out / 'masks').mkdir(parents=True)
    (out / 'track_masks').mkdir()
    images, annotations = [], []
    epc_of = {1: 'A1', 2: 'B2', 3: 'DD'}
    track_of = {1: 1, 2: 3, 3: 4}
    for k, stamp in enumerate([*STAMPS, EXTRA_STAMP]):
        labels, tracks = frame_images(min(k, 2))
        png16(out / 'masks' / f'{k:06d}.png', labels)
        png16(out / 'track_masks' / f'{k:06d}.png', tracks)
        images.append({'id': k + 1, 'file_name': f'masks/{k:06d}.png', 'width': W, 'height': H,
                       'stamp_ns': stamp})
        for lab in np.unique(labels[labels > 0]).tolist():
            annotations.append({'id': len(annotations) + 1, 'image_id': k + 1,
                                'category_id': lab, 'segmentation': rle(labels == lab),
                                'area': int((labels == lab).sum()), 'bbox': [0, 0, 1, 1],
                                'iscrowd': 0, 'epc': epc_of[lab], 'track_id': track_of[lab],
                                'score': 0.5, 'label': lab})
    coco = {'images': images, 'annotations': annotations,
            'categories': [{'id': i, 'name': e} for i, e in epc_of.items()]}
    (out / 'annotations.json').write_text(json.dumps(coco))
    assignments = {'bag': str(bag.resolve()), 'matcher': matcher,
                   'tags': [{'epc': epc_of[lab], 'track_id': track_of[lab], 'label': lab,
                             'confidence': 0.5, 'reward': 10.0} for lab in epc_of],
                   'tracks': [{'track_id': t, 'epc': None} for t in (1, 2, 3, 4)],
                   'unmatched_tags': [], 'unmatched_tracks': [2]}
    (out / 'assignments.json').write_text(json.dumps(assignments))
    return out


@pytest.fixture
def scene(tmp_path):
    bag = make_bag(tmp_path)
    return make_output(tmp_path, bag), bag


def test_scene_level_metrics_of_the_hand_made_scene(scene):
    out, bag = scene
    score = evaluate_scene(out, find_ground_truth(bag), config=EXACT)
    assert score.tagged_objects == 2
    assert score.registered == 1
    assert score.instance_recall == pytest.approx(0.5)
    assert (score.assignments, score.correct) == (3, 1)
    assert score.matching_precision == pytest.approx(1 / 3)
    assert score.clutter == 'free'
    assert score.name == bag.name


def test_frame_level_metrics_average_over_visible_object_frames(scene):
    out, bag = scene
    score = evaluate_scene(out, find_ground_truth(bag), config=EXACT)
    assert (score.frames, score.frames_unpaired, score.samples) == (3, 1, 5)
    assert score.mask.f == pytest.approx((2 / 3 + 1.0) / 5)
    assert score.mask.precision == pytest.approx((2 / 3 + 1.0) / 5)
    assert score.boundary.f == pytest.approx((20 / 56 + 1.0) / 5)
    assert score.recall_at == pytest.approx(1 / 5)
    first, second = score.objects
    assert (first.samples, first.tracks, first.correct) == (2, (1,), True)
    assert first.mask.f == pytest.approx(5 / 6)
    assert first.recall_at == pytest.approx(0.5)
    assert first.registered
    assert (second.samples, second.tracks, second.assigned_track) == (3, (2, 4), 3)
    assert not second.registered
    assert second.correct is False
    assert second.mask.f == 0.0


def test_without_track_masks_instance_recall_is_unknown_but_precision_is_scored(scene):
    out, bag = scene
    shutil.rmtree(out / 'track_masks')
    score = evaluate_scene(out, find_ground_truth(bag), config=EXACT)
    assert score.registered is None
    assert math.isnan(score.instance_recall)
    assert score.matching_precision == pytest.approx(1 / 3)


def test_the_pixels_of_the_hand_made_scene_are_counted_where_they_went(scene):
    """Object 1 (225 px, seen in frames 0-1): 150 + 225 px labelled A1, 75 px unlabelled on
    its track; object 2 (225 px, frames 0-2) unlabelled on tracks 2 and 4; A1 spills 75 px on
    the background in frame 0, B2 100 px on object 3 and DD 25 px on the background in each
    frame."""
    out, bag = scene
    score = evaluate_scene(out, find_ground_truth(bag), config=EXACT)
    assert score.pixels == PixelFates(right=375, untagged_track=750, spill_background=150,
                                      spill_objects=300)
    assert score.pixels.object_pixels == 1125
    assert score.pixels.shares()['right'] == pytest.approx(1 / 3)
    shutil.rmtree(out / 'track_masks')  # every unlabelled pixel is then on no track
    score = evaluate_scene(out, find_ground_truth(bag), config=EXACT)
    assert score.pixels == PixelFates(right=375, no_track=750, spill_background=150,
                                      spill_objects=300)


def test_another_tag_is_a_wrong_tag_on_the_objects_own_track_and_another_object_elsewhere():
    # (object, scored, label, track) -> pixels; label 1 is object 1's EPC, 2 object 2's;
    # track 1 belongs to object 1, track 2 to object 2, track 5 to none
    fates = {(1, True, 1, 1): 50, (1, True, 2, 1): 20, (1, True, 2, 2): 7, (1, True, 2, 5): 3,
             (1, True, 0, 9): 4, (1, True, 0, 0): 6, (1, False, 1, 1): 1000,
             (2, True, 1, 1): 11, (0, True, 2, 2): 13, (3, True, 1, 1): 17, (0, True, 0, 0): 99}
    got = _pixel_fates(fates, {1: 1, 2: 2}, tagged=[1, 2], owner={1: 1, 2: 2, 5: None})
    assert got == PixelFates(right=50, wrong_tag=20, other_object=10 + 11, untagged_track=4,
                             no_track=6, spill_background=13, spill_objects=11 + 17 + 30)
    # pixels of an object not scored in a frame (its 1000) count only where they spill
    assert got.object_pixels == 50 + 20 + 21 + 4 + 6
    assert sum(got.shares()[k] for k in ('right', 'wrong_tag', 'other_object', 'untagged_track',
                                         'no_track')) == pytest.approx(1.0)
    assert math.isnan(PixelFates().shares()['right'])


def test_a_missing_mask_png_is_rebuilt_from_the_coco_rle(scene):
    out, bag = scene
    truth = find_ground_truth(bag)
    before = evaluate_scene(out, truth, config=EXACT)
    (out / 'masks' / '000000.png').unlink()
    after = evaluate_scene(out, truth, config=EXACT)
    assert after.mask == pytest.approx(before.mask)
    assert after.boundary == pytest.approx(before.boundary)


def test_an_output_of_another_recording_is_rejected(scene, tmp_path):
    out, bag = scene
    coco = json.loads((out / 'annotations.json').read_text())
    for im in coco['images']:
        im['stamp_ns'] += 7
    (out / 'annotations.json').write_text(json.dumps(coco))
    with pytest.raises(GroundTruthError, match='none of its 4 frames has the stamp'):
        evaluate_scene(out, find_ground_truth(bag))


def test_a_directory_without_annotations_is_not_an_output(tmp_path):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(OutputError, match=r'annotations.json is missing'):
        load_output(tmp_path / 'empty')


def test_ground_truth_root_is_searched_before_the_bag(scene, tmp_path):
    _out, bag = scene
    moved = tmp_path / 'archive'
    moved.mkdir()
    shutil.copytree(bag, moved / bag.name)
    shutil.rmtree(bag / 'ground_truth')
    assert find_ground_truth(bag, moved).clutter == 'free'
    with pytest.raises(GroundTruthError, match=r'scene\.json is missing'):
        find_ground_truth(bag)


def test_levels_pool_scene_counts_and_tables_show_the_paper_beside(tmp_path):
    bags = [make_bag(tmp_path, 'free'), make_bag(tmp_path, 'stacked')]
    scores = [evaluate_scene(make_output(tmp_path, b), find_ground_truth(b), config=EXACT)
              for b in bags]
    scores.append(evaluate_scene(make_output(tmp_path, bags[0], 'paper-unweighted'),
                                 find_ground_truth(bags[0]), config=EXACT))
    levels = aggregate(scores)
    assert [(lv.matcher, lv.clutter) for lv in levels] == [
        ('paper', 'free'), ('paper', 'stacked'), ('paper-unweighted', 'free')]
    assert levels[0].values['instance_recall'] == pytest.approx(0.5)
    assert levels[0].values['mask_f'] == pytest.approx(1 / 3)
    assert levels[1].paper['matching_precision'] == 0.88
    assert levels[2].paper['mask_f'] == 0.84
    assert levels[0].values['px_right'] == pytest.approx(1 / 3)  # 375 of 1125 in each scene
    assert levels[0].values['px_spill_objects'] == pytest.approx(300 / 1125)
    table_iii = format_table_iii(levels)
    assert 'Table III' in table_iii
    assert 'wrong tag' in table_iii
    assert '  0.33      0.00      0.00      0.67      0.00  |    0.13    0.27' in table_iii
    table_i, table_ii = format_table_i(levels), format_table_ii(levels)
    assert 'Instance recall' in table_i
    assert ' 0.50 / 0.96' in table_i
    assert '  paper' in table_ii
    assert ' 0.88' in table_ii


def test_evaluate_command_prints_tables_and_writes_json(scene, tmp_path, capsys):
    out, _bag = scene
    report = tmp_path / 'scores' / 'eval.json'
    assert main(['evaluate', str(out), '--json', str(report), '--per-scene']) == 0
    printed = capsys.readouterr().out
    assert 'Table I' in printed
    assert 'Table II' in printed
    assert 'Table III' in printed
    data = json.loads(report.read_text())
    assert data['scenes'][0]['pixels']['px_untagged_track'] == pytest.approx(2 / 3)
    assert data['levels'][0]['px_right'] == pytest.approx(1 / 3)
    assert data['scenes'][0]['matching_precision'] == pytest.approx(1 / 3)
    assert data['levels'][0]['paper']['instance_recall'] == 0.96
    assert data['scenes'][0]['objects'][1]['registered'] is False


def test_evaluate_command_needs_one_bag_per_output(scene, capsys):
    out, bag = scene
    assert main(['evaluate', str(out), str(out), '--bag', str(bag)]) == 2
    assert 'ERROR: --bag was given 1 times for 2 outputs' in capsys.readouterr().err


def test_evaluate_command_asks_for_bag_when_the_output_records_none(scene, capsys):
    out, bag = scene
    doc = json.loads((out / 'assignments.json').read_text())
    del doc['bag']
    (out / 'assignments.json').write_text(json.dumps(doc))
    assert main(['evaluate', str(out)]) == 2
    assert 'records no "bag"; pass --bag BAG' in capsys.readouterr().err
    assert main(['evaluate', str(out), '--bag', str(bag)]) == 0


def test_the_pixel_figure_draws_each_share_as_its_length_of_bar(tmp_path):
    from rf_annotate_core.evaluation import PIXEL_FATES
    from rf_annotate_core.report import FATE_COLOURS, write_pixel_figure

    assert tuple(FATE_COLOURS) == PIXEL_FATES  # one colour per fate, in the table's order

    shares = {'px_right': 0.5, 'px_wrong_tag': 0.25, 'px_no_track': 0.25,
              'px_spill_objects': 0.1}
    path = write_pixel_figure(tmp_path / 'sub' / 'pixels.png', [('a scene', shares)])
    with Image.open(path) as img:
        rgb = np.asarray(img.convert('RGB')).astype(int)
        assert round(img.info['dpi'][0]) == 150
    runs = {}
    for fate in ('right', 'wrong_tag', 'no_track'):
        want = np.array([int(FATE_COLOURS[fate][i:i + 2], 16) for i in (1, 3, 5)])
        hit = np.all(np.abs(rgb - want) <= 2, axis=2)
        row = int(np.argmax(hit.sum(axis=1)))  # the bar's row
        runs[fate] = int(hit[row].sum())
    total = sum(runs.values())
    assert runs['right'] / total == pytest.approx(0.5, abs=0.02)
    assert runs['wrong_tag'] / total == pytest.approx(0.25, abs=0.02)
    assert runs['no_track'] / total == pytest.approx(0.25, abs=0.02)
    with pytest.raises(ConfigError, match='no rows'):
        write_pixel_figure(tmp_path / 'none.png', [])
    (tmp_path / 'file').write_text('')
    with pytest.raises(OutputError, match='cannot be written'):
        write_pixel_figure(tmp_path / 'file' / 'pixels.png', [('a scene', shares)])


def test_evaluate_command_draws_the_pixel_figure_with_a_bar_per_scene_and_level(scene, tmp_path,
                                                                                capsys):
    out, bag = scene
    figure = tmp_path / 'pixels.png'
    assert main(['evaluate', str(out), '--figure', str(figure)]) == 0
    assert f'figure written to {figure}' in capsys.readouterr().out
    assert figure.stat().st_size > 0
    score = evaluate_scene(out, find_ground_truth(bag), config=EXACT)
    rows = pixel_rows([score])
    assert [label for label, _ in rows] == [score.name, 'free (all)']
    assert rows[0][1]['px_right'] == pytest.approx(1 / 3)
    assert rows[1][1]['px_untagged_track'] == pytest.approx(2 / 3)
