"""The hand-held rig: its fixed extrinsics and a smooth camera path around the scene.

The rig carries a tracker (``camera_pose_frame``, x forward, y left, z up), the RGB-D
camera (``camera_link`` in the same convention, and its colour optical frame, z forward,
x right, y down) and the RFID antenna (``rfid_antenna``, boresight along +x). The path
sweeps sideways on an arc around the scene centre, moves towards and away from it, and
looks roughly at the centre, with hand tremor; it is an analytic function of time, so
camera, tracker and antenna poses can be sampled at any stamp.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.geometry import invert, transform_from
from rf_annotate_core.types import FloatArray

WORLD_FRAME = 'camera_odom_frame'
TRACKER_FRAME = 'camera_pose_frame'
LINK_FRAME = 'camera_link'
OPTICAL_FRAME = 'camera_color_optical_frame'
ANTENNA_FRAME = 'rfid_antenna'

NS_PER_S = 1_000_000_000

PAN_PERIOD_S = (5.0, 7.0)
"""Range of the period of a pan across the scene (s)."""

_BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Rotation of an optical frame (z forward, x right, y down) in a body frame (x forward)."""


def _pose(translation: tuple[float, float, float], rpy_deg: tuple[float, float, float],
          ) -> FloatArray:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler('xyz', rpy_deg, degrees=True).as_quat()
    return transform_from(np.asarray(translation), q)


@dataclass(frozen=True)
class Rig:
    """Fixed extrinsics of the hand-held rig (published on /tf_static).

    Attributes:
        t_tracker_link: (4, 4) pose of ``camera_link`` in ``camera_pose_frame``.
        t_link_optical: (4, 4) pose of ``camera_color_optical_frame`` in ``camera_link``.
        t_tracker_antenna: (4, 4) pose of ``rfid_antenna`` in ``camera_pose_frame``.
    """

    t_tracker_link: FloatArray = field(
        default_factory=lambda: _pose((0.012, 0.004, -0.032), (0.4, -1.2, 0.7)))
    t_link_optical: FloatArray = field(default_factory=lambda: _optical_in_link(0.015))
    t_tracker_antenna: FloatArray = field(
        default_factory=lambda: _pose((-0.015, 0.006, 0.068), (0.0, -2.0, 0.5)))

    @property
    def t_tracker_optical(self) -> FloatArray:
        """(4, 4) pose of the colour optical frame in the tracker frame."""
        return self.t_tracker_link @ self.t_link_optical

    @property
    def t_optical_antenna(self) -> FloatArray:
        """(4, 4) pose of the antenna in the colour optical frame."""
        return invert(self.t_tracker_optical) @ self.t_tracker_antenna

    def static_edges(self) -> list[tuple[str, str, FloatArray]]:
        """The /tf_static edges (parent, child, T_parent_child)."""
        return [(TRACKER_FRAME, LINK_FRAME, self.t_tracker_link),
                (LINK_FRAME, OPTICAL_FRAME, self.t_link_optical),
                (TRACKER_FRAME, ANTENNA_FRAME, self.t_tracker_antenna)]


def _optical_in_link(y_offset: float) -> FloatArray:
    t = np.eye(4)
    t[:3, :3] = _BODY_TO_OPTICAL
    t[:3, 3] = [0.0, y_offset, 0.0]
    return t


@dataclass(frozen=True)
class Waves:
    """A sum of sinusoids, ``sum_k a_k sin(2 pi f_k t + phi_k)``.

    Attributes:
        amplitude: (K,) amplitudes.
        frequency_hz: (K,) frequencies (Hz).
        phase: (K,) phases (rad).
    """

    amplitude: FloatArray
    frequency_hz: FloatArray
    phase: FloatArray

    def __call__(self, t_s: NDArray[np.floating]) -> FloatArray:
        """Values at times ``t_s`` (s), shape of ``t_s``."""
        t = np.asarray(t_s, dtype=np.float64)[..., None]
        return np.sum(self.amplitude * np.sin(2 * np.pi * self.frequency_hz * t + self.phase),
                      axis=-1)

    @classmethod
    def random(cls, rng: np.random.Generator, n: int, amplitude: float,
               frequency_hz: tuple[float, float]) -> Waves:
        """``n`` components with random frequencies and phases, RMS about ``amplitude``."""
        return cls(np.full(n, amplitude * np.sqrt(2.0 / n)), rng.uniform(*frequency_hz, n),
                   rng.uniform(0, 2 * np.pi, n))


@dataclass(frozen=True)
class PathConfig:
    """Shape of the hand-held path (paper: hand-held sweeps around a tabletop scene).

    Attributes:
        radius_m: Range of the distance from the scene centre (m).
        sweep_deg: Range of the sideways sweep amplitude (+- degrees of azimuth).
        sweep_period_s: Range of the sweep period (s).
        elevation_deg: Range of the mean elevation above the table (degrees).
        elevation_wave_deg: Range of the amplitude of the slow up-and-down wave (degrees).
        tremor_m: RMS hand tremor per axis (m), 1.5-7 Hz.
        look_jitter_m: RMS wander of the look-at point per axis (m), 0.1-0.8 Hz.
        roll_deg: RMS roll about the optical axis (degrees).
    """

    radius_m: tuple[float, float] = (0.5, 1.0)
    sweep_deg: tuple[float, float] = (30.0, 45.0)
    sweep_period_s: tuple[float, float] = (9.0, 14.0)
    elevation_deg: tuple[float, float] = (35.0, 55.0)
    elevation_wave_deg: tuple[float, float] = (3.0, 8.0)
    tremor_m: float = 0.0012
    look_jitter_m: float = 0.012
    roll_deg: float = 2.0


@dataclass(frozen=True)
class HandHeldPath:
    """Camera path around ``centre``: an analytic function of time (world frame).

    Attributes:
        start_ns: Stamp of t = 0 (ns).
        centre: (3,) scene centre the camera looks at (m).
        up: (3,) world up.
        azimuth0: Mean azimuth of the camera around the centre (rad, room frame).
        t_world_room: (4, 4) pose of the room frame (azimuth reference) in the world.
        azimuth: Sideways sweep (rad) around ``azimuth0``.
        radius: Distance from the centre (m) as mean + waves.
        radius_mean: Mean distance (m).
        elevation: Elevation above the table plane (rad) as mean + waves.
        elevation_mean: Mean elevation (rad).
        tremor: Three waves, hand tremor along x, y, z (m).
        look_jitter: Three waves, look-at point wander (m).
        roll: Roll about the optical axis (rad).
        pan: Two waves, a pan of the whole path (camera and look-at point) along the room's
            x and y axes (m), or None for a path around a fixed centre.
    """

    start_ns: int
    centre: FloatArray
    up: FloatArray
    azimuth0: float
    t_world_room: FloatArray
    azimuth: Waves
    radius_mean: float
    radius: Waves
    elevation_mean: float
    elevation: Waves
    tremor: tuple[Waves, Waves, Waves]
    look_jitter: tuple[Waves, Waves, Waves]
    roll: Waves
    pan: tuple[Waves, Waves] | None = None

    def _seconds(self, stamps_ns: NDArray[np.integer]) -> FloatArray:
        return (np.asarray(stamps_ns, dtype=np.int64) - self.start_ns).astype(np.float64) * 1e-9

    def eye_and_target(self, stamps_ns: NDArray[np.integer]) -> tuple[FloatArray, FloatArray]:
        """(N, 3) camera centres and (N, 3) look-at points (world, m)."""
        t = self._seconds(stamps_ns)
        az = self.azimuth0 + self.azimuth(t)
        el = self.elevation_mean + self.elevation(t)
        r = self.radius_mean + self.radius(t)
        offset_room = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
        offset = offset_room @ self.t_world_room[:3, :3].T
        tremor = np.stack([w(t) for w in self.tremor], axis=1)
        jitter = np.stack([w(t) for w in self.look_jitter], axis=1)
        target = self.centre
        if self.pan is not None:
            pan_room = np.stack([self.pan[0](t), self.pan[1](t), np.zeros_like(t)], axis=1)
            target = self.centre + pan_room @ self.t_world_room[:3, :3].T
        return target + r[:, None] * offset + tremor, target + jitter

    def camera_poses(self, stamps_ns: NDArray[np.integer]) -> FloatArray:
        """(N, 4, 4) poses of the colour optical frame in the world frame."""
        eye, target = self.eye_and_target(stamps_ns)
        z = target - eye
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        x = np.cross(z, self.up)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        y = np.cross(z, x)
        roll = self.roll(self._seconds(stamps_ns))
        c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
        x, y = c * x + s * y, -s * x + c * y
        out = np.tile(np.eye(4), (eye.shape[0], 1, 1))
        out[:, :3, 0], out[:, :3, 1], out[:, :3, 2], out[:, :3, 3] = x, y, z, eye
        return out


def make_path(*, start_ns: int, centre: FloatArray, t_world_room: FloatArray,
              rng: np.random.Generator, config: PathConfig = PathConfig()) -> HandHeldPath:
    """Draw a smooth hand-held path within the ranges of ``config``.

    The camera stays between ``radius_m`` of the centre: the distance oscillates between the
    range's ends (towards/away motion) while the azimuth sweeps sideways.
    """
    r_lo, r_hi = config.radius_m
    r_mean = float(rng.uniform(r_lo + 0.35 * (r_hi - r_lo), r_hi - 0.35 * (r_hi - r_lo)))
    r_amp = float(min(r_mean - r_lo, r_hi - r_mean) * rng.uniform(0.75, 0.95))
    sweep = np.radians(rng.uniform(*config.sweep_deg))
    period = rng.uniform(*config.sweep_period_s)
    el_mean = np.radians(rng.uniform(*config.elevation_deg))

    def one(amplitude: float, period_s: tuple[float, float]) -> Waves:
        return Waves(np.array([amplitude]), np.array([1.0 / rng.uniform(*period_s)]),
                     np.array([rng.uniform(0, 2 * np.pi)]))

    return HandHeldPath(
        start_ns=int(start_ns), centre=np.asarray(centre, dtype=np.float64),
        up=t_world_room[:3, 2].copy(), azimuth0=float(np.pi), t_world_room=t_world_room,
        azimuth=Waves(np.array([sweep]), np.array([1.0 / period]),
                      np.array([rng.uniform(-0.5, 0.5)])),
        radius_mean=r_mean, radius=one(r_amp, (5.0, 8.0)),
        elevation_mean=float(el_mean),
        elevation=one(np.radians(rng.uniform(*config.elevation_wave_deg)), (6.0, 11.0)),
        tremor=(Waves.random(rng, 4, config.tremor_m, (1.5, 7.0)),
                Waves.random(rng, 4, config.tremor_m, (1.5, 7.0)),
                Waves.random(rng, 4, config.tremor_m, (1.5, 7.0))),
        look_jitter=(Waves.random(rng, 3, config.look_jitter_m, (0.1, 0.8)),
                     Waves.random(rng, 3, config.look_jitter_m, (0.1, 0.8)),
                     Waves.random(rng, 3, config.look_jitter_m * 0.5, (0.1, 0.8))),
        roll=Waves.random(rng, 3, np.radians(config.roll_deg), (0.1, 0.6)),
    )


def with_pan(path: HandHeldPath, *, amplitude_m: tuple[float, float],
             centre_m: tuple[float, float], rng: np.random.Generator) -> HandHeldPath:
    """The path panned to and fro across the scene (camera and look-at point together).

    The pan runs along the room's y axis in a period drawn from ``PAN_PERIOD_S``, starting at
    one end, and along x in twice that period; the sideways sweep of the azimuth follows the
    y pan, so that the camera turns outwards towards either end of the scene.

    Args:
        path: A path around a fixed centre.
        amplitude_m: Pan amplitude along room x and y (m).
        centre_m: Mean offset of the look-at point from the path's centre along room x and y
            (m).
        rng: Random generator (period and phases).

    Returns:
        The panned path.
    """
    period = rng.uniform(*PAN_PERIOD_S)
    phase = rng.choice([-0.5, 0.5]) * np.pi
    steady = np.pi / 2
    pan = (Waves(np.array([amplitude_m[0], centre_m[0]]), np.array([0.5 / period, 0.0]),
                 np.array([rng.uniform(0, 2 * np.pi), steady])),
           Waves(np.array([amplitude_m[1], centre_m[1]]), np.array([1.0 / period, 0.0]),
                 np.array([phase, steady])))
    azimuth = Waves(path.azimuth.amplitude, np.array([1.0 / period]), np.array([phase]))
    return replace(path, pan=pan, azimuth=azimuth)


@dataclass(frozen=True)
class RigMotion:
    """Where each rig frame is at any stamp: the path plus the rig's extrinsics."""

    path: HandHeldPath
    rig: Rig

    def camera_poses(self, stamps_ns: NDArray[np.integer]) -> FloatArray:
        """(N, 4, 4) T_world_optical."""
        return self.path.camera_poses(stamps_ns)

    def tracker_poses(self, stamps_ns: NDArray[np.integer]) -> FloatArray:
        """(N, 4, 4) T_world_tracker (what the pose topic reports)."""
        return self.camera_poses(stamps_ns) @ invert(self.rig.t_tracker_optical)

    def antenna_poses(self, stamps_ns: NDArray[np.integer]) -> FloatArray:
        """(N, 4, 4) T_world_antenna."""
        return self.camera_poses(stamps_ns) @ self.rig.t_optical_antenna


def frame_stamps(start_ns: int, n_frames: int, fps: float, rng: np.random.Generator,
                 *, jitter_s: float = 0.0008) -> NDArray[np.int64]:
    """(F,) colour stamps at ``fps`` with small uniform jitter (ns), strictly increasing."""
    nominal = np.arange(n_frames) / fps
    jitter = rng.uniform(-jitter_s, jitter_s, n_frames)
    return start_ns + np.round((nominal + jitter) * NS_PER_S).astype(np.int64)


def pose_stamps(first_ns: int, last_ns: int, rate_hz: float, rng: np.random.Generator,
                ) -> NDArray[np.int64]:
    """(P,) tracker stamps at ``rate_hz`` covering [first_ns, last_ns], not frame-aligned."""
    period = 1.0 / rate_hz
    offset = rng.uniform(0.1, 0.9) * period
    n = int(np.ceil((last_ns - first_ns) * 1e-9 / period + 2))
    t = offset - period + np.arange(n) * period + rng.normal(0, period * 0.02, n)
    return first_ns + np.round(t * NS_PER_S).astype(np.int64)
