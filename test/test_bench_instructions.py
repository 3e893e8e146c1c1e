"""Tests of the instruction-count benchmark's helpers (valgrind itself is not run here)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from conftest import load_benchmark

bench: Any = load_benchmark('bench_instructions')


def test_the_last_count_callgrind_reports_is_read() -> None:
    stderr = ('==1== Callgrind, a call-graph generating cache profiler\n'
              '==2== Collected : 1,234\n==1== Collected : 5,903,553,850\n'
              '==1== I   refs:      5,903,553,850\n')
    assert bench.collected(stderr) == 5_903_553_850


def test_no_count_is_an_error_that_says_so() -> None:
    with pytest.raises(RuntimeError, match='no instruction count'):
        bench.collected('valgrind: command not found\n')


def test_the_table_gives_the_ratio_of_this_checkout_to_the_other() -> None:
    this = bench.Counts(segment_per_frame=300e6, annotate_total=30e9, frames=40)
    other = bench.Counts(segment_per_frame=400e6, annotate_total=40e9, frames=40)
    assert this.annotate_per_frame == pytest.approx(750e6)
    table = bench.report([('this checkout', this), ('/old', other)])
    last = table.splitlines()[-1].split()
    assert last[-3:] == ['0.750', '0.750', '0.750']
    assert '300.0' in table
    assert '30.00' in table
    assert bench.Counts(segment_per_frame=1.0).annotate_per_frame is None


def test_a_comparison_without_the_project_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        bench.parse_args(['--compare', str(tmp_path)])


def test_callgrind_annotate_rows_are_read_without_their_object_files() -> None:
    text = ('--------------------------------------------------------------------------------\n'
            '5,903,553,850 (100.0%)  PROGRAM TOTALS\n'
            "391,314,995 ( 6.63%)  Python/ceval.c:_PyEval_EvalFrameDefault'2 "
            '[/usr/lib/libpython3.11.so.1.0]\n'
            '    344,084,700 ( 5.83%)  ???:mapiter_get [/x/_multiarray_umath.so]\n'
            'Ir                    file:function\n')
    assert bench.annotate_rows(text) == [
        ("Python/ceval.c:_PyEval_EvalFrameDefault'2", 391_314_995),
        ('???:mapiter_get', 344_084_700)]


def test_the_top_table_gives_each_function_a_frame_and_a_share() -> None:
    table = bench.top_table([('???:take', 30e6), ('???:erode', 10e6)], 100e6)
    lines = table.splitlines()
    assert lines[1].split() == ['30.0', '30.0%', '???:take']
    assert lines[2].split() == ['10.0', '10.0%', '???:erode']
