"""Recordings that were never closed: no metadata.yaml, an MCAP file cut short by a crash.

Known answers come from a twin: the same messages, as many as the complete chunks of the cut
file hold (counted with the ``mcap`` package's own index of the complete file), written as a
closed recording and read by rosbags.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from bagtools import write_bag
from rosbags.rosbag2 import StoragePlugin

from rf_annotate_core.bagio import Recording
from rf_annotate_core.errors import BagError
from rf_annotate_core.salvage import McapSalvage

FRAMES = 200  # three 1 MiB chunks with bagtools' messages


def _chunks(mcap_file: Path) -> list[tuple[int, int, int]]:
    """(start offset, length, messages) of each chunk, from the mcap package's summary."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    with mcap_file.open('rb') as f:
        index = sorted(make_reader(f).get_summary().chunk_indexes,
                       key=lambda c: c.chunk_start_offset)
    with mcap_file.open('rb') as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    counts = [sum(isinstance(r, Message) for r in breakup_chunk(c)) for c in chunks]
    return [(c.chunk_start_offset, c.chunk_length, n) for c, n in zip(index, counts)]


def _first(n: int):
    """An ``edit`` for write_bag that keeps the first ``n`` messages written."""
    seen = [0]

    def edit(_topic, msg, _stamp):
        seen[0] += 1
        return msg if seen[0] <= n else None

    return edit


def _frames(bag: Path, **kwargs) -> tuple[list, Recording]:
    """The frames of a recording, and the recording (closed; its duration kept)."""
    with Recording(bag, **kwargs) as rec:
        frames = list(rec.frames())
        rec.duration = rec.duration_s
    return frames, rec


def _crash(bag: Path, size: int) -> Path:
    """What a crash leaves: the storage file cut to ``size`` bytes, no metadata.yaml."""
    (bag / 'metadata.yaml').unlink()
    [mcap] = bag.glob('*.mcap')
    with mcap.open('r+b') as f:
        f.truncate(size)
    return bag


@pytest.fixture(scope='module')
def closed(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp('closed') / 'bag', frames=FRAMES)


def test_an_mcap_cut_inside_a_chunk_is_read_up_to_the_last_complete_chunk(closed, tmp_path):
    chunks = _chunks(closed / 'bag.mcap')
    assert len(chunks) >= 3
    (start, length, _n) = chunks[2]
    kept = chunks[0][2] + chunks[1][2]
    bag = _crash(shutil.copytree(closed, tmp_path / 'bag'), start + length // 2)
    twin = write_bag(tmp_path / 'twin', frames=FRAMES, edit=_first(kept))

    got, rec = _frames(bag)
    want, _ = _frames(twin)
    assert 0 < len(got) < FRAMES
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in want]
    np.testing.assert_array_equal(got[-1].color, want[-1].color)
    np.testing.assert_array_equal(got[-1].t_world_camera, want[-1].t_world_camera)
    assert rec.salvage is not None
    assert rec.salvage.cut
    assert rec.salvage.messages == kept
    assert rec.salvage.chunks == 2
    assert rec.salvage.bytes_read == start  # everything before the cut chunk
    assert rec.salvage.problem == 'no metadata.yaml; mcap file cut short'


def test_a_tail_of_zeros_after_a_power_cut_ends_the_data_like_a_cut(closed, tmp_path):
    chunks = _chunks(closed / 'bag.mcap')
    (start, length, _n) = chunks[1]
    cut = _crash(shutil.copytree(closed, tmp_path / 'cut'), start + 100)
    zeroed = _crash(shutil.copytree(closed, tmp_path / 'zeroed'), start + 100)
    with (zeroed / 'bag.mcap').open('ab') as f:
        f.write(bytes(length))  # blocks the file system had allocated, never written
    a, rec_a = _frames(cut)
    b, rec_b = _frames(zeroed)
    assert [f.stamp_ns for f in a] == [f.stamp_ns for f in b]
    assert rec_a.salvage.messages == rec_b.salvage.messages == chunks[0][2]
    assert rec_b.salvage.cut


def test_a_closed_mcap_without_metadata_gives_every_frame(closed, tmp_path):
    bag = shutil.copytree(closed, tmp_path / 'bag')
    (bag / 'metadata.yaml').unlink()
    got, rec = _frames(bag)
    want, ref = _frames(closed)
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in want]
    assert len(got) == FRAMES
    assert not rec.salvage.cut
    assert rec.salvage.problem == 'no metadata.yaml'
    assert rec.salvage.messages == sum(n for _s, _l, n in _chunks(closed / 'bag.mcap'))
    assert rec.duration == ref.duration
    # the storage file alone is a recording too
    alone, _ = _frames(bag / 'bag.mcap')
    assert len(alone) == FRAMES


def test_a_sqlite3_recording_without_metadata_gives_the_frames_of_the_closed_one(tmp_path):
    closed = write_bag(tmp_path / 'closed', frames=12, storage=StoragePlugin.SQLITE3)
    want, ref = _frames(closed)
    bag = shutil.copytree(closed, tmp_path / 'bag')
    (bag / 'metadata.yaml').unlink()
    got, rec = _frames(bag)
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in want]
    assert len(got) == 12
    np.testing.assert_array_equal(got[5].depth, want[5].depth)
    assert rec.salvage.storage == 'sqlite3'
    assert not rec.salvage.cut
    assert rec.stats.tag_reads == ref.stats.tag_reads == 12
    assert rec.duration == ref.duration


def test_strict_refuses_a_recording_that_was_not_closed(closed, tmp_path):
    bag = _crash(shutil.copytree(closed, tmp_path / 'bag'), 2_000_000)
    with pytest.raises(BagError, match=r'no metadata.yaml: the recording was not closed '
                                       r'\(drop --strict'):
        Recording(bag, strict=True)


def test_a_cut_before_the_first_complete_chunk_is_a_clear_error(closed, tmp_path):
    bag = _crash(shutil.copytree(closed, tmp_path / 'bag'), 5000)
    with pytest.raises(BagError, match='no complete message in the recording'):
        Recording(bag)
    not_mcap = tmp_path / 'junk'
    not_mcap.mkdir()
    (not_mcap / 'junk.mcap').write_bytes(b'not an mcap file at all')
    with pytest.raises(BagError, match='not an MCAP file'):
        Recording(not_mcap)


def test_chunks_whose_times_overlap_are_merged_into_time_order(tmp_path):
    from mcap.writer import CompressionType, Writer

    path = tmp_path / 'overlap.mcap'
    times = [50, 10, 60, 20, 70, 30, 80, 40, 90, 0]  # each chunk of two spans the others
    with path.open('wb') as f:
        w = Writer(f, chunk_size=64, compression=CompressionType.NONE)
        w.start('ros2', 'test')
        schema = w.register_schema('std_msgs/msg/Header', 'ros2msg', b'')
        channel = w.register_channel('/t', 'cdr', schema)
        for t in times:
            w.add_message(channel, log_time=t, publish_time=t, data=t.to_bytes(8, 'little'))
        w.finish()
    reader = McapSalvage([path], 'test')
    try:
        got = [(t, int.from_bytes(data, 'little')) for _c, t, data in reader.messages()]
    finally:
        reader.close()
    assert got == [(t, t) for t in sorted(times)]
    assert reader.salvage.chunks >= 5
