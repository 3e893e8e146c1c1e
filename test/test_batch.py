"""Batch annotation (rf_annotate_core.batch, ``rf-annotate batch``): planning, skipping,
retries, killed workers, byte-identical outputs, on the local pool and on a local Ray
cluster (inside the test run's ``unshare -n``: the cluster binds 127.0.0.1)."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from batch_helpers import (
    CrashingSpec,
    HangingSpec,
    local_workers,
    ray_task_workers,
    wait_for_partial,
)

from rf_annotate_core.annotate import AnnotateOptions, annotate_bag
from rf_annotate_core.batch import (
    DONE,
    FAILED,
    SKIPPED,
    BatchItem,
    LocalEngine,
    TaskSpec,
    annotate_recording,
    clean_partials,
    expand_recordings,
    output_name,
    partials,
    plan_batch,
    run_batch,
)
from rf_annotate_core.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
SHIPPED = [REPO / 'bags' / n for n in ('free', 'touching', 'stacked')]
CLI = [sys.executable, '-m', 'rf_annotate_core.cli']
QUICK = ['--no-progress', '--no-report', '--overlay-stride', '8']


def _env() -> dict[str, str]:
    return dict(os.environ, RAY_USAGE_STATS_ENABLED='0')


def _simulate(path: Path, seed: int, clutter: str = 'free') -> Path:
    proc = subprocess.run([*CLI, 'simulate', '--out', str(path), '--clutter', clutter,
                           '--seed', str(seed), '--objects', '2', '--frames', '24',
                           '--width', '128', '--height', '96', '--no-progress'],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return path


@pytest.fixture(scope='module')
def recordings(tmp_path_factory) -> dict[str, Path]:
    """Three small simulated recordings (with ground truth), a corrupt one, and the shipped
    bags; their names are their output names."""
    root = tmp_path_factory.mktemp('recs')
    recs = {f'sim{i}': _simulate(root / f'sim{i}', seed=20 + i,
                                 clutter=('free', 'touching', 'stacked')[i]) for i in range(3)}
    bad = root / 'broken'
    bad.mkdir()
    (bad / 'metadata.yaml').write_text('rosbag2_bagfile_information: [not, a, bag\n')
    recs['broken'] = bad
    for p in SHIPPED:
        recs[p.name] = p
    return recs


def _options() -> AnnotateOptions:
    return AnnotateOptions(progress=False, report=False, overlay_stride=8)


@pytest.fixture(scope='module')
def references(recordings, tmp_path_factory) -> dict[str, Path]:
    """Each good recording annotated on its own by annotate_bag, as `annotate --out` does."""
    root = tmp_path_factory.mktemp('refs')
    return {name: annotate_bag(bag, root / name, None, _options()).out
            for name, bag in recordings.items() if name != 'broken'}


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob('*')) if p.is_file()}


def assert_same_output(a: Path, b: Path) -> None:
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb), f'{a} and {b} hold different files'
    different = [n for n in fa if fa[n] != fb[n]]
    assert not different, f'{a} and {b} differ in {different[:5]}'


def _no_partials(root: Path) -> None:
    left = [p.name for p in root.iterdir() if p.name.startswith('.')]
    assert not left, f'half-written outputs left under {root}: {left}'


def _journal(root: Path) -> dict:
    return json.loads((root / 'batch.json').read_text())


def _rows(root: Path) -> dict[str, dict]:
    return {r['name']: r for r in _journal(root)['recordings']}


# --- planning --------------------------------------------------------------------------------

def test_recordings_come_from_paths_globs_and_list_files_each_once(tmp_path):
    for n in ('a1', 'a2', 'b1'):
        (tmp_path / n).mkdir()
    (tmp_path / 'todo.txt').write_text('# the day\nb1\n\n  a1  # again\n')
    (tmp_path / 'more.list').write_text(f'{tmp_path / "a2"}\n')
    got = expand_recordings([str(tmp_path / 'a*'), f'@{tmp_path / "todo.txt"}',
                             str(tmp_path / 'more.list'), str(tmp_path / 'b1') + '/'])
    assert got == [tmp_path / 'a1', tmp_path / 'a2', tmp_path / 'b1']


@pytest.mark.parametrize(('spec', 'message'), [
    ('{tmp}/nope', 'does not exist'),
    ('{tmp}/nope-*', 'matches nothing'),
    ('@{tmp}/missing.txt', 'cannot be read'),
])
def test_a_recording_that_is_not_there_is_refused_by_name(tmp_path, spec, message):
    spec = spec.format(tmp=tmp_path)
    with pytest.raises(ConfigError, match=message) as err:
        expand_recordings([spec])
    assert spec.lstrip('@') in str(err.value)


def test_outputs_are_named_after_the_recording_and_may_not_collide(tmp_path):
    (tmp_path / 'x').mkdir()
    (tmp_path / 'x' / 'scene.mcap').write_bytes(b'')
    (tmp_path / 'y').mkdir()
    (tmp_path / 'y' / 'scene').mkdir()
    assert output_name(tmp_path / 'x' / 'scene.mcap') == 'scene'
    assert output_name(tmp_path / 'x') == 'x'
    items = plan_batch([tmp_path / 'x'], tmp_path / 'out')
    assert items == [BatchItem(tmp_path / 'x', tmp_path / 'out' / 'x')]
    with pytest.raises(ConfigError, match='would both write'):
        plan_batch([tmp_path / 'x' / 'scene.mcap', tmp_path / 'y' / 'scene'], tmp_path / 'o')


def test_leftovers_of_an_interrupted_attempt_are_found_and_only_those(tmp_path):
    out = tmp_path / 'scene'
    mine = ['.scene.partial-ab12', '.scene.redo-1f', '..scene.redo-1f.partial-9z', '.scene.old-1f']
    others = ['.scene2.partial-ab12', 'scene', '.scenery.redo-1', 'other']
    for n in mine + others:
        (tmp_path / n).mkdir()
    assert [p.name for p in partials(out)] == sorted(mine)
    assert clean_partials(out) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(others)


# --- one recording as a task -----------------------------------------------------------------

def test_a_corrupt_recording_is_a_failed_outcome_not_an_exception(recordings, tmp_path):
    out = tmp_path / 'broken'
    o = annotate_recording(recordings['broken'], out)
    assert o.status == FAILED
    assert not o.retryable
    assert 'broken' in o.error
    assert 'metadata.yaml' in o.error
    assert not out.exists()
    assert not partials(out)


def test_force_never_replaces_a_folder_that_is_not_an_output(recordings, tmp_path):
    out = tmp_path / 'sim0'
    out.mkdir()
    (out / 'notes.txt').write_text('mine')
    o = annotate_recording(recordings['sim0'], out, None, _options(), force=True)
    assert o.status == FAILED
    assert not o.retryable
    assert 'exists' in o.error
    assert (out / 'notes.txt').read_text() == 'mine'
    assert not partials(out)


def test_a_task_scores_a_recording_that_carries_ground_truth(recordings, references, tmp_path):
    o = annotate_recording(recordings['sim0'], tmp_path / 'sim0', None, _options())
    assert o.status == DONE
    assert o.frames == 24
    assert o.tags == 2
    assert o.scores is not None
    assert set(o.scores) >= {'instance_recall', 'mask_f'}
    assert 0.0 <= o.scores['mask_f'] <= 1.0
    assert_same_output(tmp_path / 'sim0', references['sim0'])
    again = annotate_recording(recordings['sim0'], tmp_path / 'sim0', None, _options())
    assert again.status == SKIPPED
    assert again.frames == 24
    assert again.matched == o.matched


# --- the local engine ------------------------------------------------------------------------

def test_local_batch_matches_annotate_one_by_one_and_a_rerun_skips_everything(
        recordings, references, tmp_path):
    names = ['sim0', 'broken', 'sim1', 'sim2']
    items = plan_batch([recordings[n] for n in names], tmp_path)
    spec = TaskSpec(None, _options())
    report = run_batch(items, LocalEngine(spec, jobs=2), progress=False,
                       journal=tmp_path / 'batch.json')
    status = {i.name: report.outcomes[i].status for i in items}
    assert status == {'sim0': DONE, 'broken': FAILED, 'sim1': DONE, 'sim2': DONE}
    assert report.outcomes[items[1]].attempts == 1  # an unreadable recording is not retried
    for n in ('sim0', 'sim1', 'sim2'):
        assert_same_output(tmp_path / n, references[n])
    rows = _rows(tmp_path)
    assert rows['broken']['status'] == FAILED
    assert 'metadata.yaml' in rows['broken']['error']
    assert rows['sim1']['frames'] == 24
    assert rows['sim1']['scores']['mask_f'] is not None
    assert _journal(tmp_path)['totals'] == {**_journal(tmp_path)['totals'], 'done': 3,
                                            'failed': 1, 'skipped': 0, 'pending': 0}
    assert not (tmp_path / 'broken').exists()
    _no_partials(tmp_path)
    stamps = {n: (tmp_path / n / 'annotations.json').stat().st_mtime_ns for n in rows
              if n != 'broken'}
    again = run_batch(items, LocalEngine(spec, jobs=2), progress=False,
                      journal=tmp_path / 'batch.json')
    assert {i.name: again.outcomes[i].status for i in items if i.name != 'broken'} == {
        'sim0': SKIPPED, 'sim1': SKIPPED, 'sim2': SKIPPED}
    assert {n: (tmp_path / n / 'annotations.json').stat().st_mtime_ns for n in stamps} == stamps
    rerun = _rows(tmp_path)
    assert rerun['sim1']['scores'] == rows['sim1']['scores']  # kept from the first run
    assert rerun['sim1']['attempts'] == 0


def test_force_replaces_a_complete_output_only_once_the_new_one_is_whole(recordings, references,
                                                                         tmp_path):
    items = plan_batch([recordings['sim1']], tmp_path)
    (tmp_path / 'sim1').mkdir()
    shutil.copytree(references['sim1'], tmp_path / 'sim1', dirs_exist_ok=True)
    (tmp_path / 'sim1' / 'masks' / '000000.png').write_bytes(b'stale')
    report = run_batch(items, LocalEngine(TaskSpec(None, _options(), force=True)),
                       force=True, progress=False)
    assert report.outcomes[items[0]].status == DONE
    assert_same_output(tmp_path / 'sim1', references['sim1'])
    _no_partials(tmp_path)


def test_an_output_path_taken_by_something_else_is_reported_not_overwritten(recordings,
                                                                            tmp_path):
    (tmp_path / 'sim0').mkdir()
    (tmp_path / 'sim0' / 'notes.txt').write_text('mine')
    items = plan_batch([recordings['sim0']], tmp_path)
    report = run_batch(items, LocalEngine(TaskSpec(None, _options())), force=True,
                       progress=False)
    o = report.outcomes[items[0]]
    assert o.status == FAILED
    assert 'is not an RF-Annotate output' in o.error
    assert (tmp_path / 'sim0' / 'notes.txt').read_text() == 'mine'


def test_a_recording_that_keeps_killing_its_worker_is_reported_after_its_retries(
        recordings, tmp_path):
    crash = tmp_path / 'recs' / 'crash0'
    shutil.copytree(recordings['sim0'], crash)
    items = plan_batch([crash, recordings['sim1']], tmp_path / 'out')
    report = run_batch(items, LocalEngine(CrashingSpec(None, _options()), jobs=2), retries=1,
                       progress=False, journal=tmp_path / 'out' / 'batch.json')
    bad, good = (report.outcomes[i] for i in items)
    assert good.status == DONE
    assert good.attempts == 1
    assert bad.status == FAILED
    assert bad.attempts == 2
    assert bad.retryable
    assert 'was killed by SIGKILL' in bad.error
    assert 'crash0' in bad.error
    row = _rows(tmp_path / 'out')['crash0']
    assert len(row['earlier_errors']) == 1
    assert 'SIGKILL' in row['earlier_errors'][0]
    assert sorted(p.name for p in (tmp_path / 'out').iterdir()) == ['batch.json', 'sim1']


def _kill_mid_write(cmd: list[str], root: Path, workers: object) -> tuple[subprocess.Popen,
                                                                          list[int]]:
    """Start the batch ``cmd``; when the first output is half-written, SIGKILL the worker
    processes that ``workers(driver_pid)`` lists."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env())
    partial = wait_for_partial(root, 240, lambda: proc.poll() is None)
    assert partial is not None, 'no output was being written'
    killed = list(workers(proc.pid))  # type: ignore[operator]
    for pid in killed:
        os.kill(pid, signal.SIGKILL)
    return proc, killed


needs_ray = pytest.mark.skipif(importlib.util.find_spec('ray') is None,
                               reason='the fleet extra (Ray) is not installed')


@pytest.mark.parametrize(('engine', 'names', 'workers', 'error'), [
    pytest.param([], ['free', 'sim1'], local_workers, 'was killed by SIGKILL', id='local'),
    pytest.param(['--engine', 'ray'], ['stacked', 'sim2'], lambda _driver: ray_task_workers(),
                 'the Ray task failed', id='ray', marks=needs_ray),
])
def test_a_worker_killed_mid_write_leaves_every_output_whole(recordings, references, tmp_path,
                                                             engine, names, workers, error):
    """The first recording's worker is killed (SIGKILL) while it writes the output; the
    retry gives the same output as annotate, and nothing half-written stays."""
    root = tmp_path / 'out'
    proc, killed = _kill_mid_write(
        [*CLI, 'batch', *(str(recordings[n]) for n in names), '--out-root', str(root),
         *engine, '--jobs', '1', *QUICK], root, workers)
    out, err = proc.communicate(timeout=600)
    assert killed, 'no worker was running an annotation task'
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
    first = _rows(root)[names[0]]
    assert first['status'] == DONE
    assert first['attempts'] == 2
    assert error in first['earlier_errors'][0]
    for n in names:
        assert_same_output(root / n, references[n])
    _no_partials(root)
    assert f'{len(names)} done' in out


# --- Ray -------------------------------------------------------------------------------------


@needs_ray
def test_ray_batch_matches_annotate_one_by_one_reports_the_corrupt_one_and_resumes(
        recordings, references, tmp_path):
    names = ['free', 'sim0', 'touching', 'broken', 'sim1', 'stacked', 'sim2']
    root = tmp_path / 'out'
    cmd = [*CLI, 'batch', *(str(recordings[n]) for n in names), '--out-root', str(root),
           '--engine', 'ray', '--jobs', '2', *QUICK]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=_env())
    assert proc.returncode == 2, proc.stderr
    assert 'Traceback' not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith('ERROR:')]
    assert len(errors) == 1, proc.stderr
    assert 'broken' in errors[0]
    for n in names:
        if n != 'broken':
            assert_same_output(root / n, references[n])
    rows = _rows(root)
    assert _journal(root)['engine'] == 'ray'
    assert {n: r['status'] for n, r in rows.items()} == {
        n: FAILED if n == 'broken' else DONE for n in names}
    assert 'free' in proc.stdout
    assert '6 done, 0 skipped, 1 failed' in proc.stdout
    assert rows['free']['scores']['matching_precision'] is not None
    _no_partials(root)
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=_env())
    assert again.returncode == 2, again.stderr
    assert '0 done, 6 skipped, 1 failed' in again.stdout, again.stdout
    assert {n: r['status'] for n, r in _rows(root).items() if n != 'broken'} == {
        n: SKIPPED for n in names if n != 'broken'}


@needs_ray
def test_a_ray_cluster_that_is_not_there_is_one_clear_error(tmp_path, recordings):
    t0 = time.monotonic()
    proc = subprocess.run([*CLI, 'batch', str(recordings['sim0']), '--out-root',
                           str(tmp_path / 'o'), '--engine', 'ray', '--address',
                           '127.0.0.1:9', '--no-progress'],
                          capture_output=True, text=True, timeout=300, env=_env())
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('ERROR:')]
    assert len(lines) == 1, proc.stderr
    assert '127.0.0.1:9' in lines[0]
    assert 'Traceback' not in proc.stderr
    assert not (tmp_path / 'o' / 'sim0').exists()
    assert time.monotonic() - t0 < 240


@needs_ray
def test_a_running_ray_cluster_is_joined_with_address_auto(recordings, references, tmp_path):
    ray_bin = Path(sys.executable).parent / 'ray'
    temp = Path(tempfile.mkdtemp(prefix='rfa-ray-', dir='/tmp'))  # short: Ray's socket paths
    start = subprocess.run([str(ray_bin), 'start', '--head', '--node-ip-address', '127.0.0.1',
                            '--num-cpus', '2', '--include-dashboard', 'false',
                            '--disable-usage-stats', '--temp-dir', str(temp)],
                           capture_output=True, text=True, timeout=300, env=_env())
    try:
        assert start.returncode == 0, start.stderr
        root = tmp_path / 'out'
        proc = subprocess.run([*CLI, 'batch', str(recordings['sim0']), str(recordings['free']),
                               '--out-root', str(root), '--engine', 'ray', '--address', 'auto',
                               *QUICK], capture_output=True, text=True, timeout=600, env=_env())
        assert proc.returncode == 0, proc.stderr
        for n in ('sim0', 'free'):
            assert_same_output(root / n, references[n])
        # the batch leaves the cluster it joined running
        status = subprocess.run([str(ray_bin), 'status', '--address', 'auto'],
                                capture_output=True, text=True, timeout=120, env=_env())
        assert status.returncode == 0, status.stderr
    finally:
        subprocess.run([str(ray_bin), 'stop', '--force'], capture_output=True, timeout=120,
                       env=_env())
        shutil.rmtree(temp, ignore_errors=True)


@needs_ray
def test_a_task_the_cluster_cannot_hold_is_refused_before_any_work(recordings, tmp_path):
    proc = subprocess.run([*CLI, 'batch', str(recordings['sim0']), '--out-root',
                           str(tmp_path / 'o'), '--engine', 'ray', '--jobs', '1',
                           '--gpus-per-task', '1', '--no-progress'],
                          capture_output=True, text=True, timeout=300, env=_env())
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('ERROR:')]
    assert len(lines) == 1
    assert 'cannot run one task' in lines[0]
    assert '0 GPUs' in lines[0]
    assert not (tmp_path / 'o' / 'sim0').exists()


@needs_ray
def test_a_users_own_ray_pipeline_runs_one_recording_as_a_task(recordings, references,
                                                              tmp_path):
    import ray

    from rf_annotate_core.batch import TaskResources, ray_remote

    temp = tempfile.mkdtemp(prefix='rfa-ray-', dir='/tmp')
    ray.init(num_cpus=1, include_dashboard=False, _node_ip_address='127.0.0.1',
             _temp_dir=temp, log_to_driver=False)
    try:
        task = ray_remote(TaskResources(cpus=1, memory_bytes=1 << 30))
        refs = [task.remote(str(recordings[n]), str(tmp_path / n), TaskSpec(None, _options()))
                for n in ('sim2', 'broken')]
        good, bad = ray.get(refs)
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
    assert good.status == DONE
    assert good.frames == 24
    assert_same_output(tmp_path / 'sim2', references['sim2'])
    assert bad.status == FAILED
    assert 'metadata.yaml' in bad.error


def test_a_cuda_segmenter_asks_each_task_for_a_gpu():
    import argparse

    from rf_annotate_core.commands.batch import _gpus
    from rf_annotate_core.pipeline import PipelineConfig

    ns = argparse.Namespace(gpus_per_task=None)
    assert _gpus(ns, PipelineConfig(segmenter='onnx',
                                    segmenter_options={'providers': 'cuda,cpu'})) == 1.0
    assert _gpus(ns, PipelineConfig(segmenter='onnx', segmenter_options={})) == 0.0
    assert _gpus(ns, PipelineConfig()) == 0.0
    assert _gpus(argparse.Namespace(gpus_per_task=0.5), PipelineConfig()) == 0.5


def test_a_second_batch_into_the_same_output_root_is_refused_while_the_first_runs(
        recordings, tmp_path):
    from rf_annotate_core.batch.runner import output_root_lock
    from rf_annotate_core.errors import OutputError

    root = tmp_path / 'out'
    with output_root_lock(root):
        items = plan_batch([recordings['sim0']], root)
        with pytest.raises(OutputError, match=r'another batch \(pid \d+ on .*\) is writing'):
            run_batch(items, LocalEngine(TaskSpec(None, _options())), progress=False,
                      journal=root / 'batch.json')
    assert not (root / 'sim0').exists()
    report = run_batch(items, LocalEngine(TaskSpec(None, _options())), progress=False,
                       journal=root / 'batch.json')
    assert report.ok
    assert sorted(p.name for p in root.iterdir()) == ['batch.json', 'sim0']


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background shell may have ignored it


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['ctrl-c', 'sigterm'])
def test_a_stopped_batch_stops_its_workers_and_batch_json_says_what_is_pending(
        recordings, tmp_path, signum):
    root = tmp_path / 'out'
    names = ['touching', 'sim0', 'sim1']
    proc = subprocess.Popen([*CLI, 'batch', *(str(recordings[n]) for n in names), '--out-root',
                             str(root), '--jobs', '1', *QUICK], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(),
                            preexec_fn=_default_sigint)
    assert wait_for_partial(root, 240, lambda: proc.poll() is None) is not None
    workers = local_workers(proc.pid)
    assert workers
    proc.send_signal(signum)
    _out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert 'Traceback' not in err
    doc = _journal(root)
    assert doc['interrupted'] is True
    assert {r['name']: r['status'] for r in doc['recordings']} == {
        'touching': 'pending', 'sim0': 'pending', 'sim1': 'pending'}
    assert sorted(p.name for p in root.iterdir()) == ['batch.json']
    time.sleep(0.5)
    assert not [w for w in workers if Path(f'/proc/{w}').exists()], 'workers outlived the batch'


def test_an_attempt_that_hangs_is_stopped_after_the_timeout_and_retried(recordings, tmp_path):
    hang = tmp_path / 'recs' / 'hang0'
    shutil.copytree(recordings['sim0'], hang)
    items = plan_batch([hang, recordings['sim1']], tmp_path / 'out')
    t0 = time.monotonic()
    report = run_batch(items, LocalEngine(HangingSpec(None, _options()), jobs=2), retries=1,
                       timeout_s=4.0, progress=False)
    assert time.monotonic() - t0 < 120  # two attempts of 4 s, not an hour
    bad, good = (report.outcomes[i] for i in items)
    assert good.status == DONE
    assert bad.status == FAILED
    assert bad.attempts == 2
    assert 'took longer than --timeout 4 s' in bad.error
    assert report.earlier_errors[items[0]][0].startswith(f'{hang}: took longer')
    assert sorted(p.name for p in (tmp_path / 'out').iterdir()) == ['sim1']


@needs_ray
def test_a_ray_task_over_the_timeout_is_cancelled_and_reported(recordings, tmp_path):
    root = tmp_path / 'out'
    proc = subprocess.run([*CLI, 'batch', str(recordings['free']), '--out-root', str(root),
                           '--engine', 'ray', '--jobs', '1', '--timeout', '0.5', '--retries',
                           '1', *QUICK], capture_output=True, text=True, timeout=600,
                          env=_env())
    assert proc.returncode == 2, proc.stderr
    row = _rows(root)['free']
    assert row['status'] == FAILED
    assert row['attempts'] == 2
    assert 'took longer than --timeout 0.5 s; its Ray task was cancelled' in row['error']
    _no_partials(root)
    assert sorted(p.name for p in root.iterdir()) == ['batch.json']
