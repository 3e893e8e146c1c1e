"""One recording over several cores: the frame-local work in worker processes, ahead of the rest.

Segmenting a frame, back-projecting its instances, finding its joints and making its overlay
thumbnail depend on that frame alone (:meth:`SceneAnnotator.prepare`); registering it depends
on the frames before. :class:`FramePool` runs the first part in worker processes while the
parent decodes the recording and registers the frames in order, as they come back: the same
functions on the same frames, so the outputs are the same as with one process, byte for byte.
At most ``2 x workers + 1`` frames are in flight, so memory stays flat whatever the length.

After the solve the pool also draws the report (matplotlib, about two seconds) and reprojects
and writes the frames' outputs (:meth:`FramePool.ordered` of
:func:`rf_annotate_core.annotate.write_frame`).
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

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


def _prepare(frame: RGBDFrame, thumb: bool) -> tuple[PreparedFrame, bytes | None]:
    from rf_annotate_core import output as out_mod

    if _WORKER is None:
        raise RuntimeError('worker not initialised')
    work = _WORKER.prepare(frame)
    return work, (out_mod.jpeg_bytes(frame.color) if thumb else None)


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
        window = 2 * self.workers + 1
        pending: deque[tuple[RGBDFrame, Future[tuple[PreparedFrame, bytes | None]]]] = deque()
        for frame in frames:
            pending.append((frame, self._pool.submit(_prepare, frame, wants_thumb(frame))))
            if len(pending) >= window:
                yield self._take(pending)
        while pending:
            yield self._take(pending)

    def _take(self, pending: deque[tuple[RGBDFrame, Future[tuple[PreparedFrame, bytes | None]]]],
              ) -> Prepared:
        frame, future = pending.popleft()
        t0 = time.perf_counter()
        work, thumb = future.result()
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
        """Stop the workers (``cancel``: drop what has not started)."""
        self._pool.shutdown(wait=True, cancel_futures=cancel)
