"""One recording over several cores: the frame-local work in worker processes, ahead of the rest.

Segmenting a frame, back-projecting its instances, finding its joints and making its overlay
thumbnail depend on that frame alone (:meth:`SceneAnnotator.prepare`); registering it depends
on the frames before. :class:`FramePool` runs the first part in worker processes while the
parent decodes the recording and registers the frames in order, as they come back: the same
functions on the same frames, so the outputs are the same as with one process, byte for byte.
At most ``2 x workers + 1`` frames are in flight, so memory stays flat whatever the length.
A frame's colour and depth images travel through a file mapped into memory (under
``/dev/shm`` where there is one), one slot per frame in flight: the parent copies them in,
the worker copies them out, and only the frame's small fields are pickled (sending a 640x480
frame through the pool's pipe cost the parent 3.6 ms of CPU with idle workers).

After the solve the pool also draws the report (matplotlib, about two seconds) and reprojects
and writes the frames' outputs (:meth:`FramePool.ordered` of
:func:`rf_annotate_core.annotate.write_frame`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.pipeline import PipelineConfig, PreparedFrame, SceneAnnotator
from rf_annotate_core.types import RGBDFrame

_WORKER: SceneAnnotator | None = None
T = TypeVar('T')


def available_cores() -> int:
    """Cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def check_threads(threads: int) -> int:
    """``threads`` checked: at least 1.

    Raises:
        ConfigError: Below 1.
    """
    if threads < 1:
        raise ConfigError(f'--threads must be at least 1, got {threads}')
    return threads


@dataclass(frozen=True)
class Prepared:
    """One frame's frame-local work, back from a worker.

    Attributes:
        frame: The frame (as the parent decoded it).
        work: Segmentation, instances and joints.
        thumb: JPEG of its colour image when it gets an overlay, else None.
    """

    frame: RGBDFrame
    work: PreparedFrame
    thumb: bytes | None


def _init(config: PipelineConfig) -> None:
    global _WORKER
    for var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
        os.environ.setdefault(var, '1')
    _WORKER = SceneAnnotator(config)


def _prepare(frame: RGBDFrame | _SlotFrame, thumb: bool) -> tuple[PreparedFrame, bytes | None]:
    from rf_annotate_core import output as out_mod

    if _WORKER is None:
        raise RuntimeError('worker not initialised')
    if isinstance(frame, _SlotFrame):
        frame = frame.load()
    work = _WORKER.prepare(frame)
    return work, (out_mod.jpeg_bytes(frame.color) if thumb else None)


_NO_COLOUR = np.zeros((0, 0, 3), np.uint8)
_NO_DEPTH = np.zeros((0, 0), np.float32)
_MAPS: dict[str, NDArray[np.uint8]] = {}
"""The slot files a worker has mapped, by path (each is mapped once)."""


@dataclass(frozen=True)
class _SlotFrame:
    """A frame whose images wait in a slot of a :class:`_FrameSlots` file."""

    path: str
    slot: int
    rest: RGBDFrame  # the frame with empty images
    color_shape: tuple[int, ...]
    depth_shape: tuple[int, ...]

    def load(self) -> RGBDFrame:
        """The frame, its images copied out of the slot (which the parent then reuses)."""
        slots = _MAPS.get(self.path)
        if slots is None:
            slots = _MAPS[self.path] = np.memmap(self.path, dtype=np.uint8, mode='r')
        n_colour = int(np.prod(self.color_shape))
        row = _slot_row(slots, self.slot, n_colour, 4 * int(np.prod(self.depth_shape)))
        color = np.array(row[:n_colour]).reshape(self.color_shape)
        depth = np.array(row[n_colour:]).view(np.float32).reshape(self.depth_shape)
        return dataclasses.replace(self.rest, color=color, depth=depth)


def _slot_bytes(n_colour: int, n_depth: int) -> int:
    """A slot's size: a frame's images, rounded up to whole 64-byte lines."""
    return -(-(n_colour + n_depth) // 64) * 64


def _slot_row(slots: NDArray[np.uint8], slot: int, n_colour: int, n_depth: int,
              ) -> NDArray[np.uint8]:
    """The bytes of slot ``slot`` that hold a frame's colour then depth bytes (a view)."""
    return slots[slot * _slot_bytes(n_colour, n_depth):][:n_colour + n_depth]


class _FrameSlots:
    """``count`` slots for the images of frames of one size, in a file mapped by the parent
    and the workers; made at the first frame, removed by :meth:`close`."""

    def __init__(self, count: int) -> None:
        self.count = count
        self.free: deque[int] = deque(range(count))
        self._path: str | None = None
        self._map: NDArray[np.uint8] | None = None
        self._shapes: tuple[tuple[int, ...], tuple[int, ...]] | None = None

    def put(self, frame: RGBDFrame) -> RGBDFrame | _SlotFrame:
        """The frame to send: in a free slot, or as it is when none is free or its images
        are not those of the first frame (size, type)."""
        color, depth = frame.color, frame.depth
        if (not self.free or not isinstance(color, np.ndarray) or color.dtype != np.uint8
                or not isinstance(depth, np.ndarray) or depth.dtype != np.float32):
            return frame
        shapes = (color.shape, depth.shape)
        if self._shapes is None:
            self._open(shapes)
        if shapes != self._shapes or self._map is None or self._path is None:
            return frame
        slot = self.free.popleft()
        row = _slot_row(self._map, slot, color.size, 4 * depth.size)
        row[:color.size] = color.reshape(-1)
        row[color.size:] = np.ascontiguousarray(depth).reshape(-1).view(np.uint8)
        rest = dataclasses.replace(frame, color=_NO_COLOUR, depth=_NO_DEPTH)
        return _SlotFrame(self._path, slot, rest, color.shape, depth.shape)

    def release(self, sent: RGBDFrame | _SlotFrame) -> None:
        """The worker has copied this frame out: its slot is free again."""
        if isinstance(sent, _SlotFrame):
            self.free.append(sent.slot)

    def _open(self, shapes: tuple[tuple[int, ...], tuple[int, ...]]) -> None:
        """Make the file, its space taken up front: a mapped page that a full ``/dev/shm``
        cannot back would kill the process at the write. Without the space (or the file),
        frames go through the pipe as before."""
        self._shapes = shapes
        size = _slot_bytes(int(np.prod(shapes[0])), 4 * int(np.prod(shapes[1]))) * self.count
        shm = '/dev/shm'
        where = shm if os.path.isdir(shm) and os.access(shm, os.W_OK) else None
        try:
            fd, path = tempfile.mkstemp(prefix='rf_annotate_frames_', dir=where)
        except OSError:
            return
        try:
            if hasattr(os, 'posix_fallocate'):
                os.posix_fallocate(fd, 0, size)
            else:
                os.ftruncate(fd, size)
        except OSError:
            os.close(fd)
            os.unlink(path)
            return
        os.close(fd)
        self._path = path
        self._map = np.memmap(path, dtype=np.uint8, mode='r+')

    def close(self) -> None:
        """Unmap and remove the file (the workers have stopped)."""
        self._map = None
        if self._path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._path)
            self._path = None


_InFlight = tuple[RGBDFrame, 'RGBDFrame | _SlotFrame',
                  Future[tuple[PreparedFrame, bytes | None]]]


class FramePool:
    """Worker processes doing :meth:`SceneAnnotator.prepare` ahead of the parent.

    Args:
        config: The pipeline configuration (each worker builds its own segmenter from it).
        workers: Worker processes (>= 1).
    """

    def __init__(self, config: PipelineConfig, workers: int) -> None:
        self.workers = max(1, workers)
        self.waited_s = 0.0
        """Seconds the parent spent waiting for a frame's work (it had nothing else to do)."""
        ctx = multiprocessing.get_context('spawn')
        self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init,
                                         initargs=(config,))
        self._slots = _FrameSlots(2 * self.workers + 1)

    def __enter__(self) -> FramePool:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(cancel=exc is not None)

    def map(self, frames: Iterable[RGBDFrame],
            wants_thumb: Callable[[RGBDFrame], bool]) -> Iterator[Prepared]:
        """The frames' frame-local work, in the frames' order.

        Args:
            frames: Frames as they are decoded.
            wants_thumb: Whether a frame gets an overlay (its JPEG is made in the worker).
        """
        window = self._slots.count
        pending: deque[_InFlight] = deque()
        for frame in frames:
            sent = self._slots.put(frame)
            pending.append((frame, sent, self._pool.submit(_prepare, sent, wants_thumb(frame))))
            if len(pending) >= window:
                yield self._take(pending)
        while pending:
            yield self._take(pending)

    def _take(self, pending: deque[_InFlight]) -> Prepared:
        frame, sent, future = pending.popleft()
        t0 = time.perf_counter()
        try:
            work, thumb = future.result()
        finally:
            self._slots.release(sent)
        self.waited_s += time.perf_counter() - t0
        return Prepared(frame, work, thumb)

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future[Any]:
        """Run a picklable function in a worker (the report)."""
        return self._pool.submit(fn, *args, **kwargs)

    def ordered(self, fn: Callable[..., T], items: Iterable[Any], *args: Any) -> Iterator[T]:
        """``fn(item, *args)`` of each item in the workers, in the items' order, with at most
        ``2 x workers + 1`` in flight (the frames' outputs)."""
        window = 2 * self.workers + 1
        pending: deque[Future[T]] = deque()
        for item in items:
            pending.append(self._pool.submit(fn, item, *args))
            if len(pending) >= window:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

    def close(self, *, cancel: bool = False) -> None:
        """Stop the workers (``cancel``: drop what has not started) and remove the frames'
        slot file."""
        try:
            self._pool.shutdown(wait=True, cancel_futures=cancel)
        finally:
            self._slots.close()
