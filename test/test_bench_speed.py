"""Tests of the speed benchmark's helpers (tables, child protocol, mask agreement)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import load_benchmark

from rf_annotate_core.commands import simulate as simulate_cmd
from rf_annotate_core.output import write_png16

bench: Any = load_benchmark('bench_speed')


def _run(**kw: Any) -> Any:
    data = {'timings': {'segmentation': 1.0, 'registration': 2.0}, 'seconds': 4.0,
            'recording_s': 16.0, 'frames': 8, 'tracks': 2, 'maxrss_kib': 3072,
            'assignments': {'A': 1, 'B': None}, 'cpu': 1}
    data.update(kw)
    return bench.Run.from_json(data)


def test_format_table_aligns_columns_and_writes_short_rows_as_messages() -> None:
    text = bench.format_table(['name', 'value', 'n'], [['a', '1.5', '3'],
                                                       ['long name', '12.25', '10'],
                                                       ['x', 'refused: too many objects']])
    lines = text.splitlines()
    assert lines[0] == 'name       value   n'
    assert lines[1] == '---------  -----  --'
    assert lines[2] == 'a            1.5   3'
    assert lines[3] == 'long name  12.25  10'
    assert lines[4] == 'x          refused: too many objects'


def test_ordered_stages_follow_the_pipeline_with_unknown_names_last() -> None:
    names = ['output writing', 'extra', 'matching', 'bag decode', 'profiles', 'segmentation']
    assert bench.ordered_stages(names) == ['bag decode', 'segmentation', 'profiles', 'matching',
                                           'output writing', 'extra']
    assert bench.ordered_stages(['reprojection', 'profiles+matching', 'registration']) == [
        'registration', 'profiles+matching', 'reprojection']


def test_scene_arguments_parse_back_to_the_scene_with_the_simulate_parser(tmp_path: Path) -> None:
    scene = bench.Scene(frames=30, objects=3, width=224, height=168, clutter='stacked', seed=4)
    parser = argparse.ArgumentParser()
    simulate_cmd.add_arguments(parser)
    args = parser.parse_args(scene.simulate_args(tmp_path / 'bag')[1:])
    assert (args.frames, args.objects, args.width, args.height, args.clutter, args.seed) == (
        30, 3, 224, 168, 'stacked', 4)
    assert args.no_progress
    for part in ('stacked', 'seed4', '3obj', '30f', '224x168'):
        assert part in scene.name


def test_run_figures_are_derived_from_the_child_line() -> None:
    run = _run()
    assert run.rtf == pytest.approx(0.25)
    assert run.peak_mib == pytest.approx(3.0)
    assert run.ms_per_frame(2.0) == pytest.approx(250.0)
    assert _run(timings={'profiles': 0.5, 'matching': 0.25}).matching_s == pytest.approx(0.75)
    assert _run(timings={'profiles+matching': 0.5}).matching_s == pytest.approx(0.5)
    assert bench.kib_to_mib(1536) == pytest.approx(1.5)


def test_parse_child_output_takes_the_last_json_object_line() -> None:
    out = 'INFO something\n{"seconds": 1}\nnot json\n{"seconds": 2}\n{broken\n'
    assert bench.parse_child_output(out) == {'seconds': 2}
    assert bench.parse_child_output('no figures here\n') is None


def test_compare_masks_gives_the_mean_per_frame_iou_of_each_label(tmp_path: Path) -> None:
    a, b = tmp_path / 'a', tmp_path / 'b'
    a.mkdir()
    b.mkdir()
    m = np.zeros((4, 4), dtype=np.uint16)
    m[:2, :2] = 1
    n = m.copy()
    n[:2, 2] = 1
    write_png16(a / '000000.png', m)
    write_png16(b / '000000.png', n)
    write_png16(a / '000001.png', m)
    write_png16(b / '000001.png', m)
    write_png16(a / '000002.png', np.full((4, 4), 3, dtype=np.uint16))
    got = {g.label: g for g in bench.compare_masks(a, b, [1, 2, 3])}
    assert got[1].mean_iou == pytest.approx((4 / 6 + 1.0) / 2, abs=1e-12)
    assert got[1].frames == 2
    assert np.isnan(got[2].mean_iou)
    assert (got[2].in_a, got[2].in_b) == (False, False)
    assert got[3].mean_iou == pytest.approx(0.0)
    assert (got[3].in_a, got[3].in_b) == (True, False)


def test_same_labels_needs_the_same_labelled_epcs_and_agreeing_masks() -> None:
    agree = bench.LabelAgreement
    assert bench.same_labels([agree(1, 0.95, 10, True, True), agree(2, float('nan'), 0, False,
                                                                     False)])
    assert not bench.same_labels([agree(1, 0.5, 10, True, True)])
    assert not bench.same_labels([agree(1, 0.0, 3, True, False)])


def test_epc_labels_number_distinct_epcs_from_one_in_sorted_order() -> None:
    assert bench.epc_labels(['C', 'A', 'C', 'B']) == {'A': 1, 'B': 2, 'C': 3}


def test_scaling_axes_share_the_base_row_and_grid_has_every_combination() -> None:
    base = bench.Scene(200, 5, 64, 48, 'free', 0)
    axes = bench.scaling_scenes(base, 'axes', [100, 200, 400, 800], [3, 5, 10, 20])
    assert [(s.frames, s.objects) for s in axes] == [
        (100, 5), (200, 5), (400, 5), (800, 5), (200, 3), (200, 10), (200, 20)]
    assert len(bench.scaling_scenes(base, 'grid', [100, 200, 400, 800], [3, 5, 10, 20])) == 16
    assert bench.scaling_scenes(base, 'none', [100], [3]) == []
    assert bench.memory_base_frames([20, 40], 20) == 20
    assert bench.memory_base_frames([100, 200], 20) == 200


def test_simulate_scene_reuses_a_cached_bag_and_reports_a_refusal(tmp_path: Path) -> None:
    cached = bench.Scene(10, 2, 64, 48, 'free', 0)
    bag = tmp_path / 'bags' / cached.name
    bag.mkdir(parents=True)
    (bag / 'metadata.yaml').write_text('cached\n')
    assert bench.simulate_scene(cached, tmp_path) == (bag, 'cached')
    refused = bench.Scene(10, 1000, 64, 48, 'free', 0)
    path, message = bench.simulate_scene(refused, tmp_path)
    assert path is None
    assert '1000 objects' in message


def test_annotate_child_reports_figures_of_a_tiny_scene(tmp_path: Path) -> None:
    scene = bench.Scene(6, 1, 64, 48, 'free', 3)
    bag, _ = bench.simulate_scene(scene, tmp_path)
    assert bag is not None
    run = bench.run_annotate(bag, tmp_path / 'out', path='fast', cpu=bench.default_cpu())
    assert run.frames == 6
    assert run.peak_mib > 10
    assert 'segmentation' in run.timings
    assert len(run.assignments) == 1
    assert (tmp_path / 'out' / 'masks' / '000005.png').exists()
