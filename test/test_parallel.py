"""One recording over several processes (``annotate --threads``): the same outputs, byte for
byte, as one process; errors in a worker reach the caller as they would without workers; the
frames in flight stay bounded."""

from __future__ import annotations

import filecmp
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from conftest import BAGS

from rf_annotate_core import annotate as annotate_mod
from rf_annotate_core import pipeline as pipeline_mod
from rf_annotate_core.annotate import AnnotateOptions, annotate_bag
from rf_annotate_core.errors import ConfigError
from rf_annotate_core.parallel import FramePool, check_threads
from rf_annotate_core.pipeline import PipelineConfig


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob('*') if p.is_file())


def test_two_processes_write_the_same_bytes_as_one(tmp_path):
    bag = BAGS / 'touching'
    opts = {'progress': False, 'overlay_stride': 10}
    before = set(Path(tempfile.gettempdir()).glob('rf-annotate-tracks-*'))
    one = annotate_bag(bag, tmp_path / 'one', options=AnnotateOptions(threads=1, **opts))
    two = annotate_bag(bag, tmp_path / 'two', options=AnnotateOptions(threads=2, **opts))
    files = _tree(tmp_path / 'one')
    assert files == _tree(tmp_path / 'two')
    assert 'report.png' in files
    assert any(f.startswith('overlays/') for f in files)
    _, mismatch, errors = filecmp.cmpfiles(tmp_path / 'one', tmp_path / 'two', files,
                                           shallow=False)
    assert (mismatch, errors) == ([], [])
    assert one.frames == two.frames >= annotate_mod.MIN_PARALLEL_FRAMES
    # with workers, each frame is reprojected in a worker with its outputs (output writing)
    assert set(two.timings) == {*one.timings, 'waiting for workers'} - {'reprojection'}
    assert set(Path(tempfile.gettempdir()).glob('rf-annotate-tracks-*')) == before  # removed


def test_frames_are_reprojected_in_the_workers_as_in_the_parent(tmp_path, monkeypatch):
    bag = BAGS / 'free'
    opts = AnnotateOptions(progress=False, threads=2, report=False, overlays=False)
    one = annotate_bag(bag, tmp_path / 'one', options=AnnotateOptions(
        progress=False, threads=1, report=False, overlays=False))
    parent_reprojections = []
    original = annotate_mod.reprojector

    def counted(config, tracks):
        parent_reprojections.append(len(tracks))
        return original(config, tracks)

    monkeypatch.setattr(annotate_mod, 'reprojector', counted)
    monkeypatch.setattr(pipeline_mod, 'reprojector', counted)  # SceneAnnotator.solve's
    annotate_bag(bag, tmp_path / 'two', options=opts)
    assert parent_reprojections == []  # built in the worker processes, not here
    for sub in ('masks', 'track_masks'):
        files = _tree(tmp_path / 'one' / sub)
        assert files
        assert files == _tree(tmp_path / 'two' / sub)
        _, mismatch, errors = filecmp.cmpfiles(tmp_path / 'one' / sub, tmp_path / 'two' / sub,
                                               files, shallow=False)
        assert (mismatch, errors) == ([], [])
    assert one.timings['reprojection'] > 0


def test_an_error_in_a_worker_is_the_callers_error_and_leaves_no_output(tmp_path):
    config = PipelineConfig(segmenter_options={'no_such_option': 1})
    messages = []
    slot_files = _slot_files()
    for threads in (1, 2):
        out = tmp_path / f'out{threads}'
        with pytest.raises(ConfigError, match='Unknown surface segmenter options') as info:
            annotate_bag(BAGS / 'free', out, config,
                         AnnotateOptions(progress=False, threads=threads))
        assert not out.exists()
        messages.append(str(info.value))
    assert messages[0] == messages[1]
    assert _slot_files() == slot_files


def test_a_short_recording_is_annotated_in_one_process(tmp_path, monkeypatch):
    from bagtools import write_bag

    def no_pool(*_a, **_k):
        raise AssertionError('a pool was started for a short recording')

    monkeypatch.setattr(annotate_mod, 'FramePool', no_pool)
    bag = write_bag(tmp_path / 'short', frames=annotate_mod.MIN_PARALLEL_FRAMES - 1)
    summary = annotate_bag(bag, tmp_path / 'out', options=AnnotateOptions(progress=False,
                                                                           threads=4))
    assert summary.frames == annotate_mod.MIN_PARALLEL_FRAMES - 1


def test_frames_in_flight_stay_bounded():
    from rf_annotate_core.bagio import Recording

    taken = 0
    with Recording(BAGS / 'free') as rec:
        frames = list(rec.frames())[:12]

    def source():
        nonlocal taken
        for f in frames:
            taken += 1
            yield f

    with FramePool(PipelineConfig(), 1) as pool:
        out = []
        for done in pool.map(source(), lambda f: f.index % 5 == 0):
            assert taken - len(out) <= 2 * pool.workers + 1
            out.append(done)
    assert [d.frame.index for d in out] == [f.index for f in frames]
    assert [d.thumb is not None for d in out] == [f.index % 5 == 0 for f in frames]


def _slot_files() -> set[Path]:
    return {*Path('/dev/shm').glob('rf_annotate_frames_*'),
            *Path(tempfile.gettempdir()).glob('rf_annotate_frames_*')}


def test_frames_reach_the_workers_through_slots_that_are_removed_after(monkeypatch):
    """The pool sends each frame's images through a slot of a mapped file (not the pipe);
    the workers' work on them is that of the frame itself; the file is gone after."""
    from rf_annotate_core import parallel
    from rf_annotate_core.bagio import Recording
    from rf_annotate_core.pipeline import SceneAnnotator

    with Recording(BAGS / 'free') as rec:
        frames = list(rec.frames())[:8]
    sent = []
    original = parallel._FrameSlots.put

    def spy(self, frame):
        out = original(self, frame)
        sent.append(type(out).__name__)
        return out

    monkeypatch.setattr(parallel._FrameSlots, 'put', spy)
    before = _slot_files()
    with FramePool(PipelineConfig(), 2) as pool:
        done = list(pool.map(iter(frames), lambda f: False))
        assert len(_slot_files() - before) == 1
    assert _slot_files() == before
    assert sent == ['_SlotFrame'] * len(frames)
    here = SceneAnnotator(PipelineConfig())
    for d, f in zip(done, frames):
        assert d.frame is f
        assert d.work.labels_z == here.prepare(f).labels_z


def _small_frame(i: int, rng, h: int = 6, w: int = 8):
    """A frame of random images, ``h`` x ``w``."""
    import numpy as np

    from rf_annotate_core.types import CameraIntrinsics, RGBDFrame

    return RGBDFrame(i, 1000 + i, rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                     rng.random((h, w), dtype=np.float32),
                     CameraIntrinsics(5.0, 5.0, w / 2, h / 2, w, h), np.eye(4), np.eye(4))


def test_frame_slots_copy_images_exactly_and_fall_back_to_the_frame():
    import numpy as np

    from rf_annotate_core.parallel import _FrameSlots

    rng = np.random.default_rng(5)

    def frame(i, h=6, w=8):
        return _small_frame(i, rng, h, w)

    before = _slot_files()
    slots = _FrameSlots(2)
    a, b, c = frame(0), frame(1), frame(2)
    sa, sb = slots.put(a), slots.put(b)
    assert slots.put(c) is c  # no slot free: sent as it is
    for original, sent in ((a, sa), (b, sb)):
        back = sent.load()
        assert back.color.tobytes() == original.color.tobytes()
        assert back.depth.tobytes() == original.depth.tobytes()
        assert (back.index, back.stamp_ns, back.intrinsics) == (
            original.index, original.stamp_ns, original.intrinsics)
        assert np.array_equal(back.t_world_camera, original.t_world_camera)
    slots.release(sa)
    other = frame(3, h=4)
    assert slots.put(other) is other  # another size: sent as it is
    assert slots.put(c).load().depth.tobytes() == c.depth.tobytes()  # the freed slot
    slots.close()
    assert _slot_files() == before


def test_frames_go_through_the_pipe_when_the_slots_have_no_space(monkeypatch):
    import errno
    import os

    import numpy as np

    from rf_annotate_core.parallel import _FrameSlots

    def full(*_a):
        raise OSError(errno.ENOSPC, 'No space left on device')

    monkeypatch.setattr(os, 'posix_fallocate', full, raising=False)
    before = _slot_files()
    slots = _FrameSlots(3)
    frame = _small_frame(0, np.random.default_rng(6), 4, 5)
    assert slots.put(frame) is frame
    assert slots.put(frame) is frame
    assert _slot_files() == before  # the file made for the slots is gone
    slots.close()


def test_threads_below_one_are_refused():
    with pytest.raises(ConfigError, match='at least 1, got 0'):
        check_threads(0)


@pytest.mark.parametrize('top', [0, 255, 256, 4000])
def test_compressed_labels_come_back_the_same(top: int) -> None:
    from rf_annotate_core.pipeline import compress_labels, decompress_labels

    rng = np.random.default_rng(top)
    labels = rng.integers(0, top + 1, (48, 64)).astype(np.int32)
    labels[0, 0] = top
    data, shape = compress_labels(labels)
    back = decompress_labels(data, shape)
    assert back.dtype == np.uint16
    assert shape == (48, 64)
    assert np.array_equal(back, labels)
    assert len(zlib.decompress(data)) == labels.size * (1 if top < 256 else 2)


def test_compressed_labels_of_another_size_are_refused() -> None:
    from rf_annotate_core.pipeline import decompress_labels

    with pytest.raises(ConfigError, match='not one or two a pixel'):
        decompress_labels(zlib.compress(b'\x00' * 10), (4, 4))
