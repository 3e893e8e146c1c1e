"""One simulated recording before rendering: layout, rig motion, stamps and tag reads.

Every random choice comes from ``seed`` through independent streams (layout, path, timing,
reader, per-frame sensor noise), so a scene is reproducible and, for instance, the layout
does not change with the number of frames.

``SceneConfig.appearance`` picks the look: ``textured`` (the default) turns some objects into
bowls, mugs and bottles, prints artwork on most objects, finishes the room, adds chairs and
the depth faults of dark and glossy surfaces; ``plain`` gives the flat-coloured cuboids and
cylinders of the first simulator, byte for byte. Everything the textured look adds is drawn
from streams of its own (``STREAM_APPEARANCE`` for the scene, ``STREAM_FAULTS`` per frame),
so a plain scene's draws are exactly those it always had, and a plain scene's ``to_json``
leaves the textured parameters out (their absence means plain, as in bags made before).

Scenes of more than ``BASE_TABLE_MAX_OBJECTS`` objects spread wider than one view. Their
camera stays as close as in small scenes and looks down more steeply, and the whole path pans
to and fro across the scene (a sideways pan along the band of objects, turning outwards at
either end, and a slower one towards and away from the back wall), so that every object
comes into view in a good share of the frames, never much farther than 1.2 m away.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.geometry import invert
from rf_annotate_core.simulation.artwork import ArtworkConfig
from rf_annotate_core.simulation.render import (
    ColorConfig,
    DepthFaultConfig,
    DepthNoiseConfig,
    TexturedLook,
)
from rf_annotate_core.simulation.rfid import HopSchedule, ReaderConfig, simulate_reads
from rf_annotate_core.simulation.scene import (
    BASE_TABLE_MAX_OBJECTS,
    CLUTTER_LEVELS,
    Layout,
    LayoutConfig,
    make_layout,
    to_world,
)
from rf_annotate_core.simulation.shapes import ShapeConfig
from rf_annotate_core.simulation.trajectory import (
    NS_PER_S,
    HandHeldPath,
    PathConfig,
    Rig,
    RigMotion,
    frame_stamps,
    make_path,
    pose_stamps,
    with_pan,
)
from rf_annotate_core.types import CameraIntrinsics, FloatArray, TagReads

MAX_OBJECTS = 20
_STREAM_LAYOUT, _STREAM_PATH, _STREAM_TIMING, _STREAM_READER = 1, 2, 3, 4
STREAM_RENDER, STREAM_TRANSPORT = 5, 6
STREAM_APPEARANCE, STREAM_FAULTS = 7, 8
"""Streams of a textured scene: its shapes, artwork and room (7), its depth faults per frame
(8, frame index)."""
APPEARANCES = ('textured', 'plain')
TEXTURED_FIELDS = ('appearance', 'shapes', 'artwork', 'depth_faults')
"""Parameters that only a textured scene writes into ``to_json``."""
_MARGIN_S = 0.2
_PAN_RADIUS_M = (0.7, 1.0)
"""Camera distance range of a panned path (m)."""
_PAN_SWEEP_DEG = (25.0, 35.0)
"""Sweep amplitude range of a panned path (+- degrees of azimuth)."""
_PAN_ELEVATION_DEG = (50.0, 70.0)
"""Mean elevation range of a panned path (degrees)."""
_PAN_REACH = 0.3
"""At either end of the sideways pan, the outermost object centre lies this share of a half
view width beyond the look-at point."""
_VIEW_MARGIN_DEG = 2.0


def stream(seed: int, *keys: int) -> np.random.Generator:
    """An independent random generator for ``seed`` and stream ``keys``."""
    return np.random.default_rng([int(seed), *keys])


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a simulated recording (defaults: the paper's set-up).

    Attributes:
        clutter: ``free``, ``touching`` or ``stacked``.
        n_objects: Tagged objects (paper: 3-5 per scene).
        n_untagged: Objects without a tag.
        n_distractor_tags: Tags on no visible object.
        n_frames: Colour frames (paper: about 200 at 15 Hz).
        fps: Camera rate (Hz).
        width: Image width (px).
        height: Image height (px).
        hopping: Hop over the 50 FCC channels (else one fixed channel).
        seed: Seed of every random choice (>= 0).
        pose_rate_hz: Tracker pose rate (Hz).
        tag_batch_rate_hz: Rate of TagReadArray batches (Hz).
        start_ns: Stamp of the first colour frame (ns).
        focal_px_at_480: Focal length for a 480-row image (px); scales with height.
        layout: Object and room parameters.
        path: Hand-held path parameters (scenes of more than ``BASE_TABLE_MAX_OBJECTS``
            objects take their distance, elevation and sweep ranges from
            ``panning_config`` and pan across the scene).
        reader: RFID reader parameters.
        depth_noise: Depth camera artefacts.
        color: Colour shading.
        appearance: ``textured`` (printed artwork, bowls, mugs and bottles, room finishes
            and chairs, depth faults on dark and glossy surfaces) or ``plain`` (flat-coloured
            cuboids and cylinders, exactly as the first simulator drew them).
        shapes: New shapes and chairs of a textured scene.
        artwork: Artwork and gloss of a textured scene.
        depth_faults: Depth faults of a textured scene.
    """

    clutter: str = 'free'
    n_objects: int = 4
    n_untagged: int = 0
    n_distractor_tags: int = 0
    n_frames: int = 200
    fps: float = 15.0
    width: int = 640
    height: int = 480
    hopping: bool = True
    seed: int = 0
    pose_rate_hz: float = 200.0
    tag_batch_rate_hz: float = 20.0
    start_ns: int = 1_700_000_000 * NS_PER_S
    focal_px_at_480: float = 615.0
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    path: PathConfig = field(default_factory=PathConfig)
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    color: ColorConfig = field(default_factory=ColorConfig)
    appearance: str = 'textured'
    shapes: ShapeConfig = field(default_factory=ShapeConfig)
    artwork: ArtworkConfig = field(default_factory=ArtworkConfig)
    depth_faults: DepthFaultConfig = field(default_factory=DepthFaultConfig)

    def __post_init__(self) -> None:
        problems = []
        if self.appearance not in APPEARANCES:
            problems.append(f'unknown appearance {self.appearance!r} '
                            f'(use {" or ".join(APPEARANCES)})')
        if self.clutter not in CLUTTER_LEVELS:
            problems.append(f'unknown clutter level {self.clutter!r} '
                            f'(use {", ".join(CLUTTER_LEVELS)})')
        if self.n_objects < 1:
            problems.append(f'{self.n_objects} tagged objects (need at least 1)')
        if self.n_untagged < 0 or self.n_distractor_tags < 0:
            problems.append('negative numbers of untagged objects or distractor tags')
        if self.n_objects + self.n_untagged > MAX_OBJECTS:
            problems.append(f'{self.n_objects + self.n_untagged} objects, tagged and untagged '
                            f'(at most {MAX_OBJECTS} fit on the table; use fewer)')
        if self.n_frames < 2:
            problems.append(f'{self.n_frames} frames (need at least 2)')
        if not self.fps > 0 or not self.pose_rate_hz > 0 or not self.tag_batch_rate_hz > 0:
            problems.append('rates (fps, pose and batch rate) must be positive')
        if self.width < 16 or self.height < 16:
            problems.append(f'image size {self.width}x{self.height} (need at least 16x16)')
        if self.seed < 0:
            problems.append(f'seed {self.seed} (need >= 0)')
        if problems:
            msg = 'Impossible simulation parameters: ' + '; '.join(problems)
            raise ConfigError(msg)

    @property
    def textured(self) -> bool:
        """Whether the scene has the textured look."""
        return self.appearance == 'textured'

    @property
    def look(self) -> TexturedLook | None:
        """What the renderer needs of a textured scene (None: plain)."""
        return TexturedLook(self.artwork, self.depth_faults) if self.textured else None

    def to_json(self) -> dict[str, Any]:
        """All parameters as JSON-ready values; a plain scene leaves out those that only a
        textured one uses (``TEXTURED_FIELDS``), so it writes what the first simulator wrote."""
        out = dataclasses.asdict(self)
        if not self.textured:
            for name in TEXTURED_FIELDS:
                out.pop(name)
        return out

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Pinhole intrinsics of the colour camera (square pixels, principal point near the
        centre as on a D435)."""
        f = self.focal_px_at_480 * self.height / 480.0
        return CameraIntrinsics(f, f, (self.width - 1) / 2 + 1.3 * self.width / 640,
                                (self.height - 1) / 2 - 1.1 * self.height / 480,
                                self.width, self.height)


@dataclass(frozen=True)
class Scene:
    """A simulated recording before rendering (world frame ``camera_odom_frame``).

    Attributes:
        config: The parameters.
        layout: Objects, tags and surroundings.
        rig: Rig extrinsics.
        motion: Camera, tracker and antenna poses at any stamp.
        intrinsics: Colour camera intrinsics.
        frame_stamps_ns: (F,) colour stamps (ns).
        pose_stamps_ns: (P,) tracker stamps at ``pose_rate_hz`` (ns).
        batch_stamps_ns: (B,) TagReadArray header stamps; batch b holds the reads in
            (batch_stamps_ns[b - 1], batch_stamps_ns[b]].
        reads: All tag reads, sorted by stamp.
        hops: The reader's channel schedule.
    """

    config: SceneConfig
    layout: Layout
    rig: Rig
    motion: RigMotion
    intrinsics: CameraIntrinsics
    frame_stamps_ns: NDArray[np.int64]
    pose_stamps_ns: NDArray[np.int64]
    batch_stamps_ns: NDArray[np.int64]
    reads: TagReads
    hops: HopSchedule

    @property
    def camera_poses(self) -> FloatArray:
        """(F, 4, 4) T_world_optical at the colour stamps."""
        return self.motion.camera_poses(self.frame_stamps_ns)

    @property
    def antenna_poses(self) -> FloatArray:
        """(F, 4, 4) T_world_antenna at the colour stamps."""
        return self.motion.antenna_poses(self.frame_stamps_ns)

    @property
    def first_ns(self) -> int:
        """First stamp of the recording (ns)."""
        return int(self.pose_stamps_ns[0])

    def batches(self) -> list[tuple[int, TagReads]]:
        """(header stamp, reads) of each TagReadArray, in time order."""
        idx = np.searchsorted(self.reads.stamp_ns, self.batch_stamps_ns, side='right')
        bounds = np.concatenate([[0], idx])
        return [(int(s), self.reads.select(_range_mask(len(self.reads), a, b)))
                for s, a, b in zip(self.batch_stamps_ns, bounds[:-1], bounds[1:])]


def _range_mask(n: int, a: int, b: int) -> NDArray[np.bool_]:
    m = np.zeros(n, dtype=bool)
    m[a:b] = True
    return m


def _odometry_origin(motion: RigMotion, stamp_ns: int) -> FloatArray:
    """Pose of a gravity-aligned frame at the tracker's first pose (its heading, z up)."""
    t = motion.tracker_poses(np.array([stamp_ns]))[0]
    yaw = np.arctan2(t[1, 0], t[0, 0])
    out = np.eye(4)
    out[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    out[:3, 3] = t[:3, 3]
    return out


def simulate_scene(config: SceneConfig) -> Scene:
    """Lay out the scene, move the rig and simulate the reader (no rendering yet).

    The world frame is the tracker's odometry frame: its origin is where the tracker was at
    the first pose stamp, z up, x along the tracker's initial heading.
    """
    look_rng = stream(config.seed, STREAM_APPEARANCE) if config.textured else None
    room = make_layout(clutter=config.clutter, n_objects=config.n_objects,
                       n_untagged=config.n_untagged, n_distractor_tags=config.n_distractor_tags,
                       t_world_room=np.eye(4), rng=stream(config.seed, _STREAM_LAYOUT),
                       config=config.layout, look_rng=look_rng, shapes=config.shapes,
                       artwork=config.artwork)
    rig = Rig()
    timing = stream(config.seed, _STREAM_TIMING)
    frames = frame_stamps(config.start_ns, config.n_frames, config.fps, timing)
    margin = int(_MARGIN_S * NS_PER_S)
    poses = pose_stamps(int(frames[0]) - margin, int(frames[-1]) + margin,
                        config.pose_rate_hz, timing)
    if len(room.objects) > BASE_TABLE_MAX_OBJECTS:
        rng = stream(config.seed, _STREAM_PATH)
        room_path = make_path(start_ns=config.start_ns, centre=room.centre,
                              t_world_room=np.eye(4), rng=rng, config=panning_config(config.path))
        room_path = pan_across(room_path, room, config.intrinsics, rng)
    else:
        room_path = make_path(start_ns=config.start_ns, centre=room.centre,
                              t_world_room=np.eye(4), rng=stream(config.seed, _STREAM_PATH),
                              config=config.path)
    t_room_odom = _odometry_origin(RigMotion(room_path, rig), int(poses[0]))
    t_world_room = invert(t_room_odom)
    layout = to_world(room, t_world_room)
    path = _moved_path(room_path, layout.centre, t_world_room)
    motion = RigMotion(path, rig)
    period = int(np.rint(NS_PER_S / config.tag_batch_rate_hz))
    batches = np.arange(int(poses[0]) + period, int(poses[-1]) + 1, period, dtype=np.int64)
    reads, hops = simulate_reads(layout.tags, int(poses[0]), int(batches[-1]),
                                 motion.antenna_poses, hopping=config.hopping,
                                 rng=stream(config.seed, _STREAM_READER), config=config.reader)
    return Scene(config, layout, rig, motion, config.intrinsics, frames, poses, batches, reads,
                 hops)


def _moved_path(path: HandHeldPath, centre: FloatArray, t_world_room: FloatArray,
                ) -> HandHeldPath:
    return replace(path, centre=centre, t_world_room=t_world_room, up=t_world_room[:3, 2].copy())


def panning_config(config: PathConfig) -> PathConfig:
    """The path parameters of a panned path: distances ``_PAN_RADIUS_M``, elevations
    ``_PAN_ELEVATION_DEG`` and sweeps ``_PAN_SWEEP_DEG``; the rest from ``config``."""
    return replace(config, radius_m=_PAN_RADIUS_M, sweep_deg=_PAN_SWEEP_DEG,
                   elevation_deg=_PAN_ELEVATION_DEG)


def pan_across(path: HandHeldPath, layout: Layout, intrinsics: CameraIntrinsics,
               rng: np.random.Generator) -> HandHeldPath:
    """Pan a path across a layout wider than one view (room frame, camera around -x).

    Along the room's y axis (across the view) the look-at point comes to within
    ``_PAN_REACH`` of a half view width (at the path's mean distance) of the outermost object
    centres. Along x it moves between the offset that brings the nearest-lowest object centre
    into the lower edge of the view and the one that brings the farthest-highest into the
    upper edge (``_aim_range``), so that it rests between the two when both fit at once.

    Args:
        path: The path around the layout centre (drawn with ``panning_config``).
        layout: The scene in its room frame.
        intrinsics: Colour camera intrinsics.
        rng: Random generator (pan period and phases).

    Returns:
        The panned path.
    """
    points = np.array([o.t_world_object[:3, 3] for o in layout.objects]) - layout.centre
    half_view = path.radius_mean * intrinsics.width / (2 * intrinsics.fx)
    amplitude_y = max(0.0, float(np.abs(points[:, 1]).max()) - _PAN_REACH * half_view)
    top_fit, bottom_fit = _aim_range(points, path, intrinsics)
    return with_pan(path, amplitude_m=(abs(top_fit - bottom_fit) / 2, amplitude_y),
                    centre_m=((top_fit + bottom_fit) / 2, 0.0), rng=rng)


def _aim_range(points: FloatArray, path: HandHeldPath, intrinsics: CameraIntrinsics,
               ) -> tuple[float, float]:
    """Look-at offsets along room x (m) at which the (N, 3) points (relative to the layout
    centre, room frame) just fit the vertical view, at the path's mean distance and elevation.

    A point fits when it lies ``_VIEW_MARGIN_DEG`` plus the elevation wave's amplitude inside
    the edge of the view. Offsets are multiples of 1 cm within +-0.5 m.

    Returns:
        The least offset at which the farthest-highest point fits the upper edge, and the
        largest at which the nearest-lowest point fits the lower edge (the first is the
        smaller when both fit at once).
    """
    el = path.elevation_mean
    half = float(np.arctan((intrinsics.height / 2) / intrinsics.fy))
    margin = float(np.radians(_VIEW_MARGIN_DEG) + np.abs(path.elevation.amplitude).sum())
    offsets = np.arange(-50, 51) * 0.01
    eye_x = offsets[:, None] - path.radius_mean * np.cos(el)
    eye_z = path.radius_mean * np.sin(el)
    below = np.arctan2(eye_z - points[None, :, 2], points[None, :, 0] - eye_x)
    top_ok = below.min(axis=1) >= el - half + margin
    bottom_ok = below.max(axis=1) <= el + half - margin
    top_fit = offsets[np.argmax(top_ok)] if top_ok.any() else offsets[-1]
    bottom_fit = offsets[::-1][np.argmax(bottom_ok[::-1])] if bottom_ok.any() else offsets[0]
    return float(top_fit), float(bottom_fit)
