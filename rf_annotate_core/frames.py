"""Frame assembly shared by the offline reader and the camera/pose bridge node.

Pure, streaming helpers: a static transform tree (/tf_static chains), a pose buffer that
interpolates the tracker pose at an image stamp, and an approximate-time synchroniser that
pairs colour, depth and camera_info by header stamp.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from rf_annotate_core.errors import ConfigError, TransformError
from rf_annotate_core.geometry import interpolate_poses, invert
from rf_annotate_core.types import FloatArray

T = TypeVar('T')


class TransformTree:
    """Static transforms between named frames, resolved along chains in either direction."""

    def __init__(self) -> None:
        self._edges: dict[str, dict[str, FloatArray]] = {}

    def add(self, parent: str, child: str, t_parent_child: FloatArray) -> None:
        """Add the pose of ``child`` in ``parent`` (a later edge replaces an earlier one)."""
        if not parent or not child or parent == child:
            msg = f'Transform needs two distinct frame names, got {parent!r} -> {child!r}'
            raise TransformError(msg)
        t = np.asarray(t_parent_child, dtype=np.float64)
        self._edges.setdefault(parent, {})[child] = t
        self._edges.setdefault(child, {})[parent] = invert(t)

    @property
    def frames(self) -> list[str]:
        """All frame names known, sorted."""
        return sorted(self._edges)

    def __len__(self) -> int:
        return sum(len(v) for v in self._edges.values()) // 2

    def lookup(self, target: str, source: str) -> FloatArray:
        """Pose of frame ``source`` in frame ``target`` (``T_target_source``), breadth-first."""
        if target == source:
            return np.eye(4)
        if target not in self._edges or source not in self._edges:
            missing = target if target not in self._edges else source
            msg = (f'Frame {missing!r} is not in /tf_static (known frames: '
                   f'{", ".join(self.frames) or "none"})')
            raise TransformError(msg)
        best: dict[str, FloatArray] = {target: np.eye(4)}
        queue = deque([target])
        while queue:
            frame = queue.popleft()
            for nxt, t in self._edges[frame].items():
                if nxt not in best:
                    best[nxt] = best[frame] @ t
                    if nxt == source:
                        return best[nxt]
                    queue.append(nxt)
        msg = f'No /tf_static chain links {target!r} and {source!r}'
        raise TransformError(msg)


@dataclass
class PoseBuffer:
    """Tracker poses in the world frame, kept sorted by stamp, interpolated on demand.

    Attributes:
        max_gap_ns: Largest gap between two poses that may be interpolated across (ns).
        max_age_ns: Poses older than the newest by more than this are dropped (ns); 0 keeps all.
    """

    max_gap_ns: int = 200_000_000
    max_age_ns: int = 0
    _stamps: list[int] = field(default_factory=list)
    _poses: list[FloatArray] = field(default_factory=list)

    def add(self, stamp_ns: int, t_world_tracker: FloatArray) -> None:
        """Insert a pose (out-of-order stamps are placed in order; duplicates replace)."""
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            self._poses[i] = t_world_tracker
            return
        self._stamps.insert(i, stamp_ns)
        self._poses.insert(i, t_world_tracker)
        if self.max_age_ns > 0:
            cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.max_age_ns)
            if cut > 1:
                del self._stamps[: cut - 1]
                del self._poses[: cut - 1]

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def latest_ns(self) -> int | None:
        """Stamp of the newest pose."""
        return self._stamps[-1] if self._stamps else None

    def at(self, stamp_ns: int) -> FloatArray | None:
        """Pose at ``stamp_ns``; None outside the buffer or across a gap over ``max_gap_ns``."""
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            return self._poses[i]
        if i == 0 or i == len(self._stamps):
            return None
        s0, s1 = self._stamps[i - 1], self._stamps[i]
        if s1 - s0 > self.max_gap_ns:
            return None
        pair = np.stack([self._poses[i - 1], self._poses[i]])
        return interpolate_poses(np.array([s0, s1]), pair, np.array([stamp_ns]))[0]


@dataclass
class Synchronised(Generic[T]):
    """Colour, depth and camera_info items whose stamps agree within the tolerance."""

    stamp_ns: int
    color: T
    depth: T
    info: T


class FrameSynchronizer(Generic[T]):
    """Approximate-time pairing of colour, depth and camera_info by header stamp.

    Items are pushed per stream with their stamp; a colour item is released with the depth
    and camera_info items nearest to it once both are within ``tolerance_ns``. Items that can
    no longer be paired are dropped and counted in ``dropped``.
    """

    STREAMS = ('color', 'depth', 'info')

    def __init__(self, tolerance_ns: int = 20_000_000, queue_size: int = 30) -> None:
        if tolerance_ns < 0 or queue_size < 1:
            msg = (f'Synchroniser needs tolerance >= 0 and queue_size >= 1, '
                   f'got {tolerance_ns}, {queue_size}')
            raise ConfigError(msg)
        self.tolerance_ns = tolerance_ns
        self.queue_size = queue_size
        self._queues: dict[str, deque[tuple[int, T]]] = {s: deque() for s in self.STREAMS}
        self.dropped: dict[str, int] = dict.fromkeys(self.STREAMS, 0)
        self.info_latched: tuple[int, T] | None = None

    def push(self, stream: str, stamp_ns: int, item: T) -> list[Synchronised[T]]:
        """Add an item of ``stream`` ('color', 'depth' or 'info'); return what is now paired."""
        if stream not in self._queues:
            msg = f'Unknown stream {stream!r}; use one of {self.STREAMS}'
            raise ConfigError(msg)
        q = self._queues[stream]
        q.append((stamp_ns, item))
        if stream == 'info':
            self.info_latched = (stamp_ns, item)
        while len(q) > self.queue_size:
            q.popleft()
            self.dropped[stream] += 1
        return self._release()

    def _nearest(self, stream: str, stamp_ns: int) -> int | None:
        q = self._queues[stream]
        if not q:
            return None
        i = min(range(len(q)), key=lambda k: abs(q[k][0] - stamp_ns))
        return i if abs(q[i][0] - stamp_ns) <= self.tolerance_ns else None

    def _release(self) -> list[Synchronised[T]]:
        out: list[Synchronised[T]] = []
        colors = self._queues['color']
        while colors:
            stamp, color = colors[0]
            di = self._nearest('depth', stamp)
            ii = self._nearest('info', stamp)
            if di is None or ii is None:
                if self._hopeless(stamp):
                    colors.popleft()
                    self.dropped['color'] += 1
                    continue
                break
            colors.popleft()
            depth = self._take('depth', di)
            info = self._take('info', ii)
            out.append(Synchronised(stamp, color, depth, info))
        return out

    def _take(self, stream: str, index: int) -> T:
        q = self._queues[stream]
        for _ in range(index):
            q.popleft()
            self.dropped[stream] += 1
        return q.popleft()[1]

    def _hopeless(self, stamp_ns: int) -> bool:
        """True when depth or info has moved past the colour stamp without a partner."""
        for s in ('depth', 'info'):
            q = self._queues[s]
            if q and q[-1][0] > stamp_ns + self.tolerance_ns and self._nearest(s, stamp_ns) is None:
                return True
        return False
