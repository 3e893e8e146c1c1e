"""Data passed between pipeline stages: small frozen dataclasses on numpy arrays.

Conventions: units are metres, radians, seconds; stamps are integer nanoseconds of ROS time;
poses are 4x4 float64 homogeneous matrices ``T_parent_child`` (the pose of the child frame in
the parent frame, REP 103); images are row-major (H, W[, C]).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the colour camera (depth is aligned to it).

    Attributes:
        fx: Focal length along x (px).
        fy: Focal length along y (px).
        cx: Principal point x (px).
        cy: Principal point y (px).
        width: Image width (px).
        height: Image height (px).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            msg = f'Intrinsics need positive focal lengths and size, got {self}'
            raise ConfigError(msg)

    @property
    def k(self) -> FloatArray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_k(cls, k: NDArray[np.floating], width: int, height: int) -> CameraIntrinsics:
        """Build from a row-major 3x3 (or flat 9) camera matrix."""
        m = np.asarray(k, dtype=np.float64).reshape(3, 3)
        return cls(float(m[0, 0]), float(m[1, 1]), float(m[0, 2]), float(m[1, 2]),
                   int(width), int(height))


@dataclass(frozen=True)
class RGBDFrame:
    """One synchronised colour + depth frame with poses in the world frame.

    Attributes:
        index: Position of the frame in the sequence (0-based).
        stamp_ns: Colour header stamp (ns).
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 depth along the optical axis (m); 0 where there is no data.
        intrinsics: Camera intrinsics of the colour image.
        t_world_camera: (4, 4) pose of the colour optical frame in the world frame.
        t_world_antenna: (4, 4) pose of the antenna frame in the world frame.
    """

    index: int
    stamp_ns: int
    color: NDArray[np.uint8]
    depth: NDArray[np.float32]
    intrinsics: CameraIntrinsics
    t_world_camera: FloatArray
    t_world_antenna: FloatArray


@dataclass(frozen=True)
class TagReads:
    """Column-wise tag reads of a whole sequence, sorted by stamp.

    Attributes:
        stamp_ns: (N,) int64 receive stamps (ns).
        epc: (N,) EPC strings, upper-case hex.
        antenna: (N,) int64 reader port, 1-based.
        rssi: (N,) float64 dBm.
        phase: (N,) float64 radians in [0, phase_period).
        phase_period: (N,) float64 radians (pi for 180-degree-ambiguous readers).
        frequency_khz: (N,) int64 carrier frequency (kHz).
    """

    stamp_ns: IntArray
    epc: NDArray[np.str_]
    antenna: IntArray
    rssi: FloatArray
    phase: FloatArray
    phase_period: FloatArray
    frequency_khz: IntArray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def epcs(self) -> list[str]:
        """Distinct EPCs, sorted."""
        return sorted({str(e) for e in self.epc})

    def select(self, mask: NDArray[np.bool_]) -> TagReads:
        """The reads where ``mask`` is true."""
        return TagReads(self.stamp_ns[mask], self.epc[mask], self.antenna[mask], self.rssi[mask],
                        self.phase[mask], self.phase_period[mask], self.frequency_khz[mask])

    @classmethod
    def empty(cls) -> TagReads:
        """No reads."""
        return cls(np.zeros(0, np.int64), np.zeros(0, dtype='<U1'), np.zeros(0, np.int64),
                   np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, np.int64))

    @classmethod
    def of_reads(cls, reads: Sequence[ReadLike]) -> TagReads:
        """Column-wise reads of a reader driver's read objects, sorted by stamp (stable)."""
        if not reads:
            return cls.empty()
        out = cls(np.array([r.stamp_ns for r in reads], dtype=np.int64),
                  np.array([r.epc for r in reads], dtype=np.str_),
                  np.array([r.antenna for r in reads], dtype=np.int64),
                  np.array([r.rssi for r in reads], dtype=np.float64),
                  np.array([r.phase for r in reads], dtype=np.float64),
                  np.array([r.phase_period for r in reads], dtype=np.float64),
                  np.array([r.frequency for r in reads], dtype=np.int64))
        order = np.argsort(out.stamp_ns, kind='stable')
        return cls(*(getattr(out, f)[order] for f in _TAG_FIELDS))

    @classmethod
    def concatenate(cls, parts: list[TagReads]) -> TagReads:
        """Join reads and sort them by stamp (stable)."""
        if not parts:
            return cls.empty()
        joined = cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _TAG_FIELDS))
        order = np.argsort(joined.stamp_ns, kind='stable')
        return cls(*(getattr(joined, f)[order] for f in _TAG_FIELDS))


class ReadLike(Protocol):
    """One read of a reader driver (M6e, LLRP): what :meth:`TagReads.of_reads` takes."""

    @property
    def stamp_ns(self) -> int: ...
    @property
    def epc(self) -> str: ...
    @property
    def antenna(self) -> int: ...
    @property
    def rssi(self) -> float: ...
    @property
    def phase(self) -> float: ...
    @property
    def phase_period(self) -> float: ...
    @property
    def frequency(self) -> int: ...


_TAG_FIELDS = ('stamp_ns', 'epc', 'antenna', 'rssi', 'phase', 'phase_period', 'frequency_khz')

SPEED_OF_LIGHT = 299_792_458.0
"""Speed of light in vacuum (m/s)."""


def wavelength(frequency_khz: NDArray[np.integer] | float) -> FloatArray:
    """Carrier wavelength lambda = c / f (m) for a frequency in kHz."""
    return SPEED_OF_LIGHT / (np.asarray(frequency_khz, dtype=np.float64) * 1e3)
