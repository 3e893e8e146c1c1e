"""The reader's clock mapped onto the host's.

An LLRP reader stamps each read with its own UTC clock (microseconds). That clock is neither
the host's nor, in general, synchronised with it. Every report gives one sample of
``host receipt time - reader timestamp of its newest read``: the offset between the clocks plus
the report's delay (network, the reader's report trigger). The delay is never negative, so the
smallest sample over a sliding window is the best estimate of the offset (the one-way
lower-envelope method of network time transfer); the window is short enough that the clocks'
relative drift (tens of ppm for a reader's crystal) moves the offset by little within it, and
long enough to hold a few quick reports. The estimate errs late by the smallest delay seen in
the window (on a LAN well under a millisecond) and by at most drift x window.

A reconnection starts the estimate afresh: a rebooted reader's clock starts again.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

CLOCKS = ('aligned', 'reader', 'host')
"""``aligned``: reader stamps shifted by the estimated offset (default); ``reader``: the reader's
UTC stamps as they are (both clocks disciplined by the same NTP/PTP server); ``host``: the host's
receipt time of the report for all its reads."""


@dataclass(frozen=True)
class ClockSample:
    """One report's clock sample: host receipt (ns) and the reader's newest stamp (us)."""

    host_ns: int
    reader_us: int

    @property
    def offset_ns(self) -> int:
        """host - reader (ns): offset plus delay."""
        return self.host_ns - self.reader_us * 1000


class ClockAligner:
    """Running lower-envelope estimate of ``host - reader`` over a window of host time.

    Args:
        window_s: Length of the window (s).
    """

    def __init__(self, window_s: float = 10.0) -> None:
        if window_s <= 0:
            raise ValueError(f'window_s must be positive, got {window_s}')
        self.window_ns = int(window_s * 1e9)
        self._mins: deque[tuple[int, int]] = deque()  # (host_ns, offset_ns), offsets increasing
        self.samples = 0

    def reset(self) -> None:
        """Forget every sample (a new connection: the reader's clock may have restarted)."""
        self._mins.clear()

    def add(self, sample: ClockSample) -> None:
        """Take a report's sample."""
        off = sample.offset_ns
        while self._mins and self._mins[-1][1] >= off:
            self._mins.pop()
        self._mins.append((sample.host_ns, off))
        while self._mins[0][0] < sample.host_ns - self.window_ns:
            self._mins.popleft()
        self.samples += 1

    @property
    def offset_ns(self) -> int | None:
        """The estimate (ns), None before the first sample."""
        return self._mins[0][1] if self._mins else None

    def to_host_ns(self, reader_us: int) -> int:
        """Host time (ns) of a reader timestamp (us).

        Raises:
            ValueError: No sample yet.
        """
        off = self.offset_ns
        if off is None:
            raise ValueError('no clock sample yet')
        return reader_us * 1000 + off


def stamps(aligner: ClockAligner, clock: str, host_ns: int, reader_us: list[int]) -> list[int]:
    """Host stamps (ns) of one report's reads under a clock mode (see :data:`CLOCKS`).

    Takes the report's sample first when the mode is ``aligned`` and the report has stamps.
    Reads without a reader stamp (0) get the receipt time.
    """
    if clock == 'host':
        return [host_ns] * len(reader_us)
    if clock == 'reader':
        return [us * 1000 if us else host_ns for us in reader_us]
    newest = max(reader_us, default=0)
    if newest:
        aligner.add(ClockSample(host_ns, newest))
    return [aligner.to_host_ns(us) if us else host_ns for us in reader_us]
