"""Reading a recording that was never closed: no ``metadata.yaml``, an MCAP file cut short.

A robot that loses power while recording leaves its storage files without what rosbag2
writes on close: ``metadata.yaml``, and for MCAP the summary, footer and end magic. The
readers here take such files as they are, as ``ros2 bag reindex`` would rebuild them:

- :class:`McapSalvage` walks an MCAP file record by record from the start and keeps every
  chunk that is complete and whose checksum holds; the first record that runs past the end of
  the file (or a chunk that fails to decode) ends the data, and everything before it is read;
- :class:`Sqlite3Salvage` reads a rosbag2 ``.db3`` database through its own ``topics`` and
  ``messages`` tables.

Both offer what :class:`~rf_annotate_core.bagio.Recording` uses of rosbags' ``AnyReader``
(``connections``, ``messages``, ``deserialize``, ``start_time``, ``end_time``, ``close``), and
describe what they read in a :class:`Salvage`.
"""

from __future__ import annotations

import heapq
import io
import logging
import re
import sqlite3
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from rf_annotate_core.errors import BagError

log = logging.getLogger(__name__)

STORAGE_SUFFIXES = ('.mcap', '.db3')
"""Suffixes of rosbag2 storage files this module reads."""

MCAP_MAGIC = b'\x89MCAP0\r\n'
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0F
_RECORD_HEAD = struct.Struct('<BQ')


@dataclass(frozen=True)
class Connection:
    """A topic of a salvaged recording (the fields of rosbags' connections that are used)."""

    id: int
    topic: str
    msgtype: str
    msgcount: int = 0


@dataclass(frozen=True)
class Salvage:
    """What was read of a recording that was not closed.

    Attributes:
        storage: ``mcap`` or ``sqlite3``.
        problem: What was wrong, e.g. ``'no metadata.yaml; mcap file cut short'``.
        cut: True when the data itself ends early (the tail of a file could not be read).
        files: The storage files read.
        bytes_read: Bytes of the files that were used (up to the last complete record).
        bytes_total: Size of the files.
        messages: Messages read.
        chunks: Complete MCAP chunks read (0 for sqlite3).
    """

    storage: str
    problem: str
    cut: bool
    files: tuple[str, ...]
    bytes_read: int
    bytes_total: int
    messages: int
    chunks: int = 0

    def describe(self) -> str:
        """One line for people."""
        mb = 1e6
        share = self.bytes_read / self.bytes_total if self.bytes_total else 1.0
        parts = [f'recording {"cut short" if self.cut else "not closed"} ({self.problem}): '
                 f'read {self.messages} messages']
        if self.storage == 'mcap':
            parts.append(f' in {self.chunks} complete chunks, {self.bytes_read / mb:.1f} of '
                         f'{self.bytes_total / mb:.1f} MB ({100 * share:.0f} %)')
        return ''.join(parts)

    def as_json(self) -> dict[str, Any]:
        """The fields, for ``assignments.json``."""
        return {'complete': not self.cut, 'problem': self.problem, 'storage': self.storage,
                'files': list(self.files), 'bytes_read': self.bytes_read,
                'bytes_total': self.bytes_total, 'messages': self.messages,
                'chunks': self.chunks}


def storage_files(path: Path) -> tuple[str, list[Path]]:
    """The storage plugin and files of a recording directory (or of one storage file).

    Raises:
        BagError: Neither ``.mcap`` nor ``.db3`` files are there, or both kinds are.
    """
    if path.is_file():
        files = [path]
    else:
        files = sorted((p for p in path.iterdir() if p.suffix in STORAGE_SUFFIXES),
                       key=_natural_key)
    kinds = {p.suffix for p in files}
    if not files:
        msg = f'{path}: not a readable rosbag2 recording (no metadata.yaml, no .mcap or .db3 file)'
        raise BagError(msg)
    if len(kinds) > 1:
        msg = f'{path}: holds both .mcap and .db3 files; give the one storage file to read'
        raise BagError(msg)
    return ('mcap' if kinds == {'.mcap'} else 'sqlite3'), files


def _natural_key(p: Path) -> list[Any]:
    """``bag_2.mcap`` before ``bag_10.mcap``."""
    return [int(s) if s.isdigit() else s for s in re.split(r'(\d+)', p.name)]


def open_salvage(path: Path, problem: str) -> McapSalvage | Sqlite3Salvage:
    """A reader of the storage files at ``path`` (a directory or one file)."""
    storage, files = storage_files(path)
    if storage == 'mcap':
        return McapSalvage(files, problem)
    return Sqlite3Salvage(files, problem)


class _Deserializer:
    """Decoding with the project's typestore (shared by both readers)."""

    def __init__(self) -> None:
        from rf_annotate_core.typestore import typestore

        self._store = typestore()

    def deserialize(self, rawdata: bytes, msgtype: str) -> Any:
        """Decode CDR bytes as ``msgtype``."""
        return self._store.deserialize_cdr(rawdata, msgtype)


# --- MCAP ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Block:
    """Where messages are in one file: a chunk, or one message outside any chunk."""

    file: int
    offset: int
    length: int
    opcode: int
    start_time: int
    end_time: int


@dataclass
class _McapIndex:
    """What the first pass over one MCAP file found."""

    blocks: list[_Block] = field(default_factory=list)
    channels: dict[int, tuple[str, int]] = field(default_factory=dict)
    schemas: dict[int, str] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    messages: int = 0
    used: int = 0
    size: int = 0
    cut: bool = False


class McapSalvage(_Deserializer):
    """MCAP files read up to their last complete chunk, in time order across chunks."""

    def __init__(self, files: Sequence[Path], problem: str) -> None:
        super().__init__()
        self.files = [Path(f) for f in files]
        self._handles: list[BinaryIO] = [f.open('rb') for f in self.files]
        indexes = [_index_mcap(h, f, k) for k, (h, f) in enumerate(zip(self._handles, self.files))]
        keys = {(k, cid): (topic, idx.schemas.get(sid, ''))
                for k, idx in enumerate(indexes) for cid, (topic, sid) in idx.channels.items()}
        counts = dict.fromkeys(keys.values(), 0)
        for (k, cid), key in keys.items():
            counts[key] += indexes[k].counts.get(cid, 0)
        by_name = {key: Connection(n + 1, *key, counts[key]) for n, key in enumerate(counts)}
        self._conn_of = {fc: by_name[key] for fc, key in keys.items()}
        self.connections = list(by_name.values())
        self._blocks = sorted((b for idx in indexes for b in idx.blocks),
                              key=lambda b: (b.start_time, b.file, b.offset))
        cut = any(idx.cut for idx in indexes)
        self.salvage = Salvage(
            'mcap', problem + ('; mcap file cut short' if cut else ''), cut,
            tuple(str(f) for f in self.files), sum(i.used for i in indexes),
            sum(i.size for i in indexes), sum(i.messages for i in indexes),
            sum(1 for b in self._blocks if b.opcode == _OP_CHUNK))
        if not self._blocks:
            self.close()
            msg = f'{self.files[0]}: no complete message in the recording ({self.salvage.problem})'
            raise BagError(msg)
        self.start_time = min(b.start_time for b in self._blocks)
        self.end_time = max(b.end_time for b in self._blocks) + 1  # exclusive, as rosbags has it

    def close(self) -> None:
        """Close the files."""
        for h in self._handles:
            h.close()

    def messages(self, connections: Iterable[Connection] | None = None,
                 ) -> Iterator[tuple[Connection, int, bytes]]:
        """(connection, log time ns, CDR bytes) of the messages on ``connections``, in time
        order (a k-way merge over the chunks, loaded one at a time as time reaches them)."""
        wanted = {c.id for c in (connections if connections is not None else self.connections)}
        heap: list[tuple[int, int, int, Connection, bytes]] = []
        seq = 0
        k = 0
        while k < len(self._blocks) or heap:
            while k < len(self._blocks) and (not heap or self._blocks[k].start_time <= heap[0][0]):
                for conn, t, data in self._read_block(self._blocks[k]):
                    if conn.id in wanted:
                        heapq.heappush(heap, (t, k, seq, conn, data))
                        seq += 1
                k += 1
            if heap:
                t, _k, _s, conn, data = heapq.heappop(heap)
                yield conn, t, data

    def _read_block(self, block: _Block) -> Iterator[tuple[Connection, int, bytes]]:
        handle = self._handles[block.file]
        handle.seek(block.offset)
        body = handle.read(block.length)
        records = _chunk_records(body) if block.opcode == _OP_CHUNK else [_message(body)]
        for rec in records:
            if type(rec).__name__ == 'Message':
                conn = self._conn_of.get((block.file, rec.channel_id))
                if conn is not None:
                    yield conn, int(rec.log_time), bytes(rec.data)


def _index_mcap(handle: BinaryIO, path: Path, file_no: int) -> _McapIndex:
    """Walk one MCAP file's records from the start; stop at the first incomplete one."""
    idx = _McapIndex(size=path.stat().st_size)
    if handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        msg = f'{path}: not an MCAP file (its first bytes are not the MCAP magic)'
        raise BagError(msg)
    pos = len(MCAP_MAGIC)
    while True:
        head = handle.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            idx.cut = True
            break
        opcode, length = _RECORD_HEAD.unpack(head)
        body_at = pos + _RECORD_HEAD.size
        if opcode == _OP_DATA_END:
            break
        if opcode == 0 or body_at + length > idx.size:  # opcode 0 is no record: zeroed tail
            idx.cut = True
            break
        if opcode in (_OP_CHUNK, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
            if not _index_record(idx, file_no, opcode, handle.read(length), body_at, path):
                idx.cut = True
                break
        else:
            handle.seek(length, io.SEEK_CUR)
        pos = body_at + length
        idx.used = pos
    if idx.cut:
        log.warning('%s: data ends inside the record at byte %d of %d; read up to there',
                    path, idx.used, idx.size)
    return idx


def _index_record(idx: _McapIndex, file_no: int, opcode: int, body: bytes, offset: int,
                  path: Path) -> bool:
    """Add one top-level record to the index; False if it does not decode."""
    try:
        records = (_chunk_records(body) if opcode == _OP_CHUNK
                   else [_top_level(opcode, body)])
    except Exception as err:  # a damaged record: the data ends before it
        log.warning('%s: record at byte %d does not decode (%s: %s)', path, offset,
                    type(err).__name__, err)
        return False
    times = []
    for rec in records:
        kind = type(rec).__name__
        if kind == 'Schema':
            idx.schemas[int(rec.id)] = str(rec.name)
        elif kind == 'Channel':
            idx.channels[int(rec.id)] = (str(rec.topic), int(rec.schema_id))
        elif kind == 'Message':
            times.append(int(rec.log_time))
            idx.counts[int(rec.channel_id)] = idx.counts.get(int(rec.channel_id), 0) + 1
    if times:
        idx.blocks.append(_Block(file_no, offset, len(body), opcode, min(times), max(times)))
        idx.messages += len(times)
    return True


def _chunk_records(body: bytes) -> list[Any]:
    from mcap.records import Chunk
    from mcap.stream_reader import ReadDataStream, breakup_chunk

    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    return list(breakup_chunk(chunk, validate_crc=True))


def _message(body: bytes) -> Any:
    from mcap.records import Message
    from mcap.stream_reader import ReadDataStream

    return Message.read(ReadDataStream(io.BytesIO(body)), len(body))


def _top_level(opcode: int, body: bytes) -> Any:
    from mcap.records import Channel, Schema
    from mcap.stream_reader import ReadDataStream

    if opcode == _OP_MESSAGE:
        return _message(body)
    stream = ReadDataStream(io.BytesIO(body))
    return Schema.read(stream) if opcode == _OP_SCHEMA else Channel.read(stream)


# --- sqlite3 -------------------------------------------------------------------------------

class Sqlite3Salvage(_Deserializer):
    """rosbag2 ``.db3`` files read through their own tables, without ``metadata.yaml``."""

    def __init__(self, files: Sequence[Path], problem: str) -> None:
        super().__init__()
        self.files = [Path(f) for f in files]
        self._dbs = [self._connect(f) for f in self.files]
        keys: dict[tuple[int, int], tuple[str, str]] = {}
        counts: dict[tuple[str, str], int] = {}
        first, last = [], []
        for k, (db, f) in enumerate(zip(self._dbs, self.files)):
            sql = ('SELECT t.id, t.name, t.type, count(m.id), min(m.timestamp), max(m.timestamp) '
                   'FROM topics t LEFT JOIN messages m ON m.topic_id = t.id GROUP BY t.id')
            for tid, name, msgtype, n, t0, t1 in self._query(db, f, sql):
                key = keys[(k, int(tid))] = (str(name), str(msgtype))
                counts[key] = counts.get(key, 0) + int(n)
                if n:
                    first.append(int(t0))
                    last.append(int(t1))
        by_name = {key: Connection(n + 1, *key, counts[key]) for n, key in enumerate(counts)}
        self._topic_ids = [{tid: by_name[key] for (kk, tid), key in keys.items() if kk == k}
                           for k in range(len(self.files))]
        self.connections = list(by_name.values())
        messages = sum(counts.values())
        if not messages:
            self.close()
            msg = f'{self.files[0]}: the database holds no message ({problem})'
            raise BagError(msg)
        self.start_time, self.end_time = min(first), max(last) + 1
        size = sum(f.stat().st_size for f in self.files)
        self.salvage = Salvage('sqlite3', problem, False, tuple(map(str, self.files)), size,
                               size, messages)

    @staticmethod
    def _connect(path: Path) -> sqlite3.Connection:
        try:
            return sqlite3.connect(f'file:{path}?mode=ro', uri=True)
        except sqlite3.Error as err:
            msg = f'{path}: cannot open the database ({err})'
            raise BagError(msg) from None

    @staticmethod
    def _query(db: sqlite3.Connection, path: Path, sql: str) -> list[tuple[Any, ...]]:
        try:
            return list(db.execute(sql))
        except sqlite3.Error as err:
            msg = f'{path}: not a rosbag2 sqlite3 database ({err})'
            raise BagError(msg) from None

    def close(self) -> None:
        """Close the databases."""
        for db in self._dbs:
            db.close()

    def messages(self, connections: Iterable[Connection] | None = None,
                 ) -> Iterator[tuple[Connection, int, bytes]]:
        """(connection, time ns, CDR bytes) on ``connections``, in time order over the files."""
        wanted = {c.id for c in (connections if connections is not None else self.connections)}
        streams = [self._rows(k, wanted) for k in range(len(self._dbs))]
        for t, _k, conn, data in heapq.merge(*streams, key=lambda r: (r[0], r[1])):
            yield conn, t, data

    def _rows(self, k: int, wanted: set[int]) -> Iterator[tuple[int, int, Connection, bytes]]:
        ids = {tid: c for tid, c in self._topic_ids[k].items() if c.id in wanted}
        if not ids:
            return
        marks = ','.join('?' * len(ids))
        sql = (f'SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) '
               'ORDER BY timestamp, id')
        try:
            for tid, t, data in self._dbs[k].execute(sql, list(ids)):
                yield int(t), k, ids[int(tid)], bytes(data)
        except sqlite3.DatabaseError as err:
            log.warning('%s: the database is damaged past this point (%s); read up to there',
                        self.files[k], err)
