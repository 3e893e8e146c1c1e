"""The whole node graph on a shipped recording, against ground truth and the offline tool.

The four installed executables run as processes over real DDS; ``rf-annotate play`` plays
the recording (its tag reads are replayed by rfid_reader). The final assignments must equal
``rf-annotate annotate`` on the same bag, the final masks must equal its masks pixel for
pixel, and the live masks must overlap the ground truth above stated floors.
"""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
from conftest import BAGS
from ros_harness import VENV, drop_summary, graph, ros_test

from rf_annotate_core import conversions as cv

BAG = BAGS / 'free'
TAG_READS = '/rfid/tag_reads'
FINAL_MASK_F = 0.85
"""Floor of the mean mask F of every tagged object over the final masks (the paper: 0.88)."""
LIVE_MASK_F = 0.8
"""Floor of the same over the live masks of the second half of the sequence."""

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not BAG.is_dir(), reason=f'shipped recording {BAG} missing')]


def _start_offline(tmp_path):
    """``rf-annotate annotate`` on the bag, in a process that runs beside the graph.

    It runs niced: it is the reference, not the system under test, and at full priority it
    takes a core from the graph, whose background work (live solves) yields to the frames.
    """
    out = tmp_path / 'offline'
    argv = ['nice', '-n', '15', str(VENV / 'bin' / 'rf-annotate'), 'annotate', str(BAG),
            '--out', str(out), '--no-overlays', '--no-report', '--no-progress']
    return out, subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True)


def _offline_result(out, proc):
    from rf_annotate_core.output import read_png16

    stdout, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout
    doc = json.loads((out / 'assignments.json').read_text())
    masks = [read_png16(p) for p in sorted((out / 'masks').glob('*.png'))]
    return {t['epc']: t['track_id'] for t in doc['tags']}, masks


def _mean_f(masks, stamps, truth, epc_of_label):
    """Mean mask F per tagged object over the given labelled masks."""
    from rf_annotate_core.metrics import mask_prf

    scores: dict[str, list[float]] = {}
    for labels, stamp in zip(masks, stamps):
        gt = truth.mask_at(stamp)
        for epc in truth.epcs:
            obj = truth.object_of(epc)
            label = next((k for k, e in epc_of_label.items() if e == epc), None)
            pred = labels == label if label is not None else np.zeros(labels.shape, bool)
            prf = mask_prf(pred, gt == obj.id)
            if prf is not None:
                scores.setdefault(epc, []).append(prf.f)
    return {epc: float(np.mean(v)) for epc, v in scores.items()}


def _finalize(g):
    from rf_annotate_msgs.srv import Finalize

    # without a reset, a second finalize gives the same answer: it may be sent again
    return g.call(Finalize, '/rf_annotate/finalize', Finalize.Request(reset=False),
                  timeout_s=60.0, resend_after_s=20.0)


@ros_test
def test_graph_on_a_shipped_bag_equals_offline_and_meets_the_mask_floors(tmp_path):
    from rf_annotate_core.ground_truth import load_ground_truth

    offline = _start_offline(tmp_path)
    truth = load_ground_truth(BAG)
    frames = truth.n_frames
    with graph(tmp_path, 'graph') as g:
        from rf_annotate_msgs.msg import AssignmentArray, LabelledInstanceArray
        from sensor_msgs.msg import Image

        from rf_annotate_ros import qos

        # the probe keeps every message of a stream (a starved probe must not lose any)
        live = g.collect(Image, '/rf_annotate/labelled_mask', qos.output(300))
        live_instances = g.collect(LabelledInstanceArray, '/rf_annotate/labelled_instances',
                                   qos.output(300))
        final = g.collect(Image, '/rf_annotate/final/labelled_mask', qos.output(300))
        overlays = g.collect(Image, '/rf_annotate/overlay', qos.output(300))
        assignments = g.collect(AssignmentArray, '/rf_annotate/assignments', qos.latched())
        nodes = {
            'matcher': g.start_node('matcher', {'republish_final': True,
                                                'finalize_after_idle_s': 0.0}),
            'instance_registrar': g.start_node('instance_registrar'),
            'camera_pose_bridge': g.start_node('camera_pose_bridge'),
            'rfid_reader': g.start_node('rfid_reader', {'source': 'replay', 'bag': str(BAG),
                                                        'wait_for_subscribers': 2}),
        }
        for topic in ('/rf_annotate/labelled_mask', '/rf_annotate/final/labelled_mask'):
            g.wait_for_publishers(topic)
        play = g.start_command('play', [str(VENV / 'bin' / 'rf-annotate'), 'play', str(BAG),
                                        '--exclude', TAG_READS, '--wait-for-subscribers',
                                        '--quiet'])
        if play.wait(120) != 0:
            g.fail('rf-annotate play failed')
        if not live.wait_for(frames, 180.0):
            g.fail(f'{len(live.messages)} of {frames} live labelled masks arrived')
        time.sleep(1.0)  # the registrar's last TrackArray (tracks_period_s 0.5)
        response = _finalize(g)
        if not final.wait_for(frames, 60.0):
            g.fail(f'{len(final.messages)} of {frames} final masks arrived')
        alive = {name: p.alive for name, p in nodes.items()}
        logs = {name: g.stop(p) for name, p in nodes.items()}

    offline_assignments, offline_masks = _offline_result(*offline)
    assert len(offline_masks) == frames
    assert alive == dict.fromkeys(nodes, True), logs
    assert response.success, response.message
    got = {a.epc: (a.track_id if a.matched else None) for a in response.assignments.assignments}
    assert got == offline_assignments
    assert assignments.messages[-1].is_final
    assert {a.epc: a.track_id for a in assignments.messages[-1].assignments} == {
        e: t or 0 for e, t in offline_assignments.items()}

    final_masks = [cv_labels(m) for m in final.messages]
    assert len(final_masks) == len(offline_masks)
    for k, (a, b) in enumerate(zip(final_masks, offline_masks)):
        assert np.array_equal(a, b), f'final mask {k} differs from the offline mask'

    epc_of_label = {a.label: a.epc for a in response.assignments.assignments if a.matched}
    stamps = [cv.stamp_to_ns(m.header.stamp) for m in final.messages]
    final_f = _mean_f(final_masks, stamps, truth, epc_of_label)
    print(f'mean mask F per tag, final masks: {final_f}')
    assert set(final_f) == set(truth.epcs)
    assert min(final_f.values()) >= FINAL_MASK_F, final_f

    half = frames // 2
    live_masks = [cv_labels(m) for m in live.messages[half:]]
    live_stamps = [cv.stamp_to_ns(m.header.stamp) for m in live.messages[half:]]
    live_f = _mean_f(live_masks, live_stamps, truth, epc_of_label)
    print(f'mean mask F per tag, live masks of the second half: {live_f}')
    assert min(live_f.values()) >= LIVE_MASK_F, live_f
    assert [cv.stamp_to_ns(m.header.stamp) for m in live_instances.messages] == [
        cv.stamp_to_ns(m.header.stamp) for m in live.messages]
    assert overlays.messages
    assert overlays.messages[0].encoding == 'rgb8'
    for name in ('camera_pose_bridge', 'instance_registrar', 'matcher'):
        assert 'dropped 0' in drop_summary(logs[name]), (name, logs[name])


def cv_labels(msg):
    """(H, W) uint16 of a 16UC1 image message."""

    return cv.image_to_labels(msg, 'labelled_mask')
