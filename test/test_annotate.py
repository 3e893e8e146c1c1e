"""Bag replay: annotate the shipped recordings end to end and score them like the paper.

Floors are regression guards set below the scores measured when they were written with the
default (coherent) matcher: instance recall 1.00 / 1.00 / 1.00, matching precision
1.00 / 1.00 / 1.00, mask F 0.98 / 0.90 / 0.95 (free / touching / stacked). One wrong
assignment out of four or five tags stays above the touching and stacked precision floors.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import BAGS

from rf_annotate_core import evaluation as ev
from rf_annotate_core.annotate import AnnotateOptions, annotate_bag
from rf_annotate_core.errors import OutputError
from rf_annotate_core.output import read_png16

FLOORS = {  # instance recall, matching precision, mask F
    'free': (0.95, 0.99, 0.90),
    'touching': (0.95, 0.74, 0.80),
    'stacked': (0.95, 0.74, 0.85),
}


@pytest.fixture(scope='module', params=sorted(FLOORS))
def annotated(request, tmp_path_factory):
    bag = BAGS / request.param
    out = tmp_path_factory.mktemp('annotate') / request.param
    summary = annotate_bag(bag, out, options=AnnotateOptions(progress=False, overlay_stride=10))
    return request.param, bag, out, summary


def test_scores_stay_above_the_floors(annotated):
    level, bag, out, _summary = annotated
    score = ev.evaluate_scene(ev.load_output(out), ev.find_ground_truth(bag), bag=bag)
    recall_floor, precision_floor, mask_f_floor = FLOORS[level]
    assert score.instance_recall >= recall_floor
    assert score.matching_precision >= precision_floor
    assert score.mask.f >= mask_f_floor


def test_coco_file_loads_and_its_masks_decode_to_the_written_pngs(annotated):
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO

    _level, _bag, out, summary = annotated
    coco = COCO(str(out / 'annotations.json'))
    images = coco.loadImgs(coco.getImgIds())
    assert len(images) == summary.frames
    stamps = [im['stamp_ns'] for im in images]
    assert stamps == sorted(stamps)
    checked = 0
    for im in images[::7]:
        labels = read_png16(out / im['file_name'])
        assert labels.shape == (im['height'], im['width'])
        for ann in coco.loadAnns(coco.getAnnIds(imgIds=im['id'])):
            decoded = mask_utils.decode(ann['segmentation']).astype(bool)
            np.testing.assert_array_equal(decoded, labels == ann['label'])
            assert ann['area'] == int(decoded.sum())
            assert coco.loadCats(ann['category_id'])[0]['name'] == ann['epc']
            checked += 1
    assert checked > 0


def test_assignments_json_names_every_tag_once(annotated):
    _level, bag, out, summary = annotated
    data = json.loads((out / 'assignments.json').read_text())
    assert data['bag'] == str(bag.resolve())
    epcs = [t['epc'] for t in data['tags']]
    assert epcs == sorted(set(epcs))
    matched = [t for t in data['tags'] if t['track_id'] is not None]
    assert len(matched) == len(summary.assignments)
    assert {t['epc'] for t in data['unmatched_tags']} == set(epcs) - {t['epc'] for t in matched}
    assert (out / 'report.png').stat().st_size > 10_000
    assert (out / 'overlays' / 'summary.jpg').exists()


def test_min_confidence_leaves_only_the_less_confident_pairs_unmatched(annotated, tmp_path):
    from rf_annotate_core.matching import REASON_UNCERTAIN

    _level, bag, out, _summary = annotated
    default = {t['epc']: t for t in json.loads((out / 'assignments.json').read_text())['tags']}
    confidences = sorted({t['confidence'] for t in default.values() if t['track_id'] is not None})
    # between two of the stated (rounded) confidences: the pairs below drop, the rest stay
    k = max(len(confidences) // 2, 1)
    threshold = (confidences[k - 1] + confidences[k]) / 2 if len(confidences) > 1 else \
        confidences[0] - 0.01
    strict = tmp_path / 'strict'
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate', str(bag),
                           '--out', str(strict), '--min-confidence', str(threshold),
                           '--no-overlays', '--no-report', '--no-progress'],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((strict / 'assignments.json').read_text())
    reasons = {u['epc']: u['reason'] for u in data['unmatched_tags']}
    for tag in data['tags']:
        before = default[tag['epc']]
        if before['track_id'] is not None and before['confidence'] < threshold:
            assert tag['track_id'] is None
            assert reasons[tag['epc']] == REASON_UNCERTAIN
        else:
            assert tag['track_id'] == before['track_id']


def test_the_summary_names_close_calls_and_how_to_settle_them(annotated):
    import dataclasses

    from rf_annotate_core.annotate import CLOSE_CALL

    _level, _bag, _out, summary = annotated
    assert summary.assignments
    sure = dataclasses.replace(summary, tags=tuple(
        dataclasses.replace(t, confidence=max(t.confidence, CLOSE_CALL)) for t in summary.tags))
    assert not any('close call' in line for line in sure.lines())
    first = summary.assignments[0].epc
    unsure = dataclasses.replace(summary, tags=tuple(
        dataclasses.replace(t, confidence=0.55) if t.epc == first else t for t in sure.tags))
    [line] = [ln for ln in unsure.lines() if 'close call' in ln]
    assert line.strip().startswith(f'1 of {len(summary.assignments)} assignments')
    assert '--min-confidence 0.6' in line


def test_the_summary_advises_a_longer_sweep_for_close_calls_of_a_short_hopping_recording(
        annotated):
    import dataclasses

    from rf_annotate_core.annotate import SETTLING_S, AnnotateSummary

    _level, _bag, _out, summary = annotated
    assert summary.channels >= 1  # counted from the bag's reads
    first = summary.assignments[0].epc
    unsure = dataclasses.replace(summary, tags=tuple(
        dataclasses.replace(t, confidence=0.55) if t.epc == first else t for t in summary.tags))

    def advice(s: AnnotateSummary) -> list[str]:
        return [ln for ln in s.lines() if 'hopped' in ln]

    short = dataclasses.replace(unsure, channels=50, recording_s=13.0)
    [line] = advice(short)
    assert 'over 50 channels' in line
    assert f'{SETTLING_S:.0f} s or more' in line
    assert not advice(dataclasses.replace(short, channels=1))  # a fixed channel
    assert not advice(dataclasses.replace(short, recording_s=SETTLING_S + 1))
    sure = dataclasses.replace(short, tags=tuple(
        dataclasses.replace(t, confidence=1.0) for t in summary.tags))
    assert not advice(sure)  # no close call, nothing to settle


def test_a_still_recording_names_the_still_antenna_as_every_tags_reason(tmp_path):
    from rf_annotate_core.matching import REASON_STILL
    from rf_annotate_core.simulation import PathConfig
    from rf_annotate_core.simulation.recording import write_recording
    from rf_annotate_core.simulation.sequence import SceneConfig

    still = PathConfig(radius_m=(0.7, 0.7), sweep_deg=(0.0, 0.0), elevation_wave_deg=(0.0, 0.0),
                       tremor_m=0.0, look_jitter_m=0.0, roll_deg=0.0)
    bag = tmp_path / 'still'
    write_recording(SceneConfig(clutter='free', n_objects=3, n_frames=40, width=160, height=120,
                                seed=5, path=still), bag, progress=False)
    summary = annotate_bag(bag, tmp_path / 'out', options=AnnotateOptions(progress=False,
                                                                          overlays=False))
    assert summary.assignments == ()
    assert len(summary.tags) == 3
    assert all(t.reads > 20 for t in summary.tags)
    lines = [ln for ln in summary.lines() if 'unmatched (' in ln]
    assert len(lines) == 3
    assert all(REASON_STILL in ln for ln in lines), lines
    doc = json.loads((tmp_path / 'out' / 'assignments.json').read_text())
    assert [t['reason'] for t in doc['unmatched_tags']] == [REASON_STILL] * 3


def test_overlays_mark_a_close_call_with_its_confidence():
    from rf_annotate_core.annotate import _overlay_names
    from rf_annotate_core.output import LabelMap
    from rf_annotate_core.pipeline import SceneResult

    epcs = ('30000000000000000000AAAA', '30000000000000000000BBBB', '30000000000000000000CCCC')
    result = SceneResult(tracks=(), epcs=epcs, match=None,  # type: ignore[arg-type]
                         epc_of_track={4: epcs[0], 7: epcs[1]},
                         confidence_of_track={4: 0.55, 7: 0.93}, frame_tracks=(),
                         matcher='coherent')
    names = _overlay_names(LabelMap({'30000000000000000000B': 'mug'}), result)
    assert names == {1: '..00AAAA ?0.55', 2: 'mug ..BBBB', 3: '..00CCCC'}


def test_an_existing_output_directory_is_refused_before_any_work(tmp_path):
    out = tmp_path / 'exists'
    out.mkdir()
    with pytest.raises(OutputError, match='exists; choose another --out'):
        annotate_bag(BAGS / 'free', out)
    assert list(tmp_path.iterdir()) == [out]


def test_a_failure_mid_run_leaves_no_output_behind(tmp_path, monkeypatch):
    from rf_annotate_core import annotate as mod

    def boom(*_a, **_k):
        raise RuntimeError('disk full')

    monkeypatch.setattr(mod.out_mod, 'write_png16', boom)
    with pytest.raises(RuntimeError, match='disk full'):
        annotate_bag(BAGS / 'free', tmp_path / 'out', options=AnnotateOptions(progress=False))
    assert list(tmp_path.iterdir()) == []


def test_the_shipped_recording_cut_in_half_by_a_crash_is_annotated_up_to_the_cut(tmp_path):
    bag = tmp_path / 'free'
    bag.mkdir()
    shutil.copytree(BAGS / 'free' / 'ground_truth', bag / 'ground_truth')
    whole = (BAGS / 'free' / 'free.mcap').read_bytes()
    (bag / 'free.mcap').write_bytes(whole[:len(whole) // 2])  # no footer, no metadata.yaml
    run = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate', str(bag),
                          '--out', str(tmp_path / 'out'), '--no-progress', '--no-overlays'],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert 'recording cut short (no metadata.yaml; mcap file cut short)' in run.stdout
    doc = json.loads((tmp_path / 'out' / 'assignments.json').read_text())
    rec = doc['recording']
    assert rec['complete'] is False
    assert rec['bytes_total'] == len(whole) // 2
    assert 0.8 * rec['bytes_total'] < rec['bytes_read'] < rec['bytes_total']
    assert 40 <= doc['frames'] < 60  # 120 frames in the whole file; half its bytes, less a chunk
    assert all(t['track_id'] is not None for t in doc['tags'])
    strict = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate', str(bag),
                             '--out', str(tmp_path / 'strict'), '--strict'],
                            capture_output=True, text=True, timeout=600)
    assert strict.returncode == 2
    assert 'the recording was not closed' in strict.stderr
    assert not (tmp_path / 'strict').exists()


def test_a_closed_recording_says_it_is_complete(annotated):
    _level, _bag, out, summary = annotated
    assert json.loads((out / 'assignments.json').read_text())['recording'] == {'complete': True}
    assert not any('cut short' in ln for ln in summary.lines())


@pytest.mark.parametrize(('args', 'message'), [
    (['annotate', 'no/such/bag', '--out', '{tmp}/o'], 'no such file or directory'),
    (['annotate', str(BAGS / 'free'), '--out', '{tmp}', '--no-progress'], 'exists'),
    (['annotate', str(BAGS / 'free'), '--out', '{tmp}/o', '--matcher', 'nope'],
     "Unknown matcher 'nope'"),
    (['annotate', str(BAGS / 'free'), '--out', '{tmp}/o', '--segmenter', 'nope'],
     'nope'),
    (['annotate', str(BAGS / 'free'), '--out', '{tmp}/o', '--color-topic', '/cam/rgb'],
     "topic '/cam/rgb' is missing"),
])
def test_cli_errors_are_one_line_with_exit_status_2(tmp_path, args, message):
    argv = [a.replace('{tmp}', str(tmp_path)) for a in args]
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', *argv],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('ERROR:')]
    assert len(lines) == 1, proc.stderr
    assert message in lines[0]
    assert 'Traceback' not in proc.stderr
    assert not (tmp_path / 'o').exists()


def test_many_bags_with_jobs_finish_the_good_ones_and_report_the_bad_one(tmp_path):
    bag = tmp_path / 'bags' / 'one'
    bag.parent.mkdir()
    sim = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'simulate', '--out',
                          str(bag), '--clutter', 'free', '--seed', '3', '--objects', '2',
                          '--frames', '24', '--width', '128', '--height', '96', '--no-progress'],
                         capture_output=True, text=True, timeout=300)
    assert sim.returncode == 0, sim.stderr
    twin = tmp_path / 'bags' / 'two'
    shutil.copytree(bag, twin)
    bad = tmp_path / 'bags' / 'broken'
    bad.mkdir()
    (bad / 'metadata.yaml').write_text('rosbag2_bagfile_information: [not, a, bag\n')
    root = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate', str(bag),
                           str(bad), str(twin), '--out-root', str(root), '--jobs', '2',
                           '--no-progress', '--no-report'],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr
    assert 'Traceback' not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith('ERROR:')]
    assert len(errors) == 1, proc.stderr
    assert 'broken' in errors[0]
    assert '2/3 bags annotated' in proc.stdout
    for name in ('one', 'two'):
        coco = json.loads((root / name / 'annotations.json').read_text())
        assert len(coco['images']) == 24
    assert not (root / 'broken').exists()
    assert sorted(p.name for p in root.iterdir()) == ['one', 'two']


def test_a_matcher_option_on_the_command_line_reaches_the_matcher(annotated, tmp_path):
    """--matcher-option temperature=2 halves T: the same pairs, every stated confidence c
    below 0.999 has twice the logit (to the 3-decimal rounding of assignments.json)."""
    level, bag, out, _summary = annotated
    if level != 'touching':
        pytest.skip('one recording is enough')
    sharp = tmp_path / 'sharp'
    proc = subprocess.run([sys.executable, '-m', 'rf_annotate_core.cli', 'annotate', str(bag),
                           '--out', str(sharp), '--matcher-option', 'temperature=2',
                           '--no-overlays', '--no-report', '--no-progress'],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    before = {t['epc']: t for t in json.loads((out / 'assignments.json').read_text())['tags']}
    after = {t['epc']: t for t in json.loads((sharp / 'assignments.json').read_text())['tags']}
    assert {e: t['track_id'] for e, t in after.items()} == \
        {e: t['track_id'] for e, t in before.items()}
    pairs = [(before[e]['confidence'], after[e]['confidence']) for e in before
             if before[e]['track_id'] is not None and 0.5 < before[e]['confidence'] < 0.99]
    assert pairs  # the touching recording has pairs at 0.94
    assert json.loads((sharp / 'assignments.json').read_text())['matcher_options'] == {
        'temperature': 2}
    assert json.loads((out / 'assignments.json').read_text())['matcher_options'] == {}
    for c4, c2 in pairs:
        expected = 1 / (1 + ((1 - c4) / c4) ** 2)
        assert c2 == pytest.approx(expected, abs=2e-3)
