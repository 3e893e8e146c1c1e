"""Object shapes beyond boxes and cylinders: bowls, mugs with a handle and bottles.

Each is a surface of revolution about the object's z axis, built by :func:`revolve` from a
2-D (r, z) profile, in the object frame (geometric centre at the origin, z up, so the shape
spans z = -height / 2 .. height / 2 like a cylinder). A mug adds a handle, part of a torus
with an elliptical cross-section in the x-z plane on the +x side, whose ends sink into the
cup wall. Every triangle carries a part code (outer side, rim, inner wall, handle, neck,
cap, ...) that the textured renderer paints by.

Sizes are ``(radius, height)`` for every round kind: the rim radius of a bowl, the cup
radius of a mug (its handle reaches ``mug_handle_reach(radius, height)`` from the axis) and
the body radius of a bottle. Every other proportion (wall thickness, foot, neck, cap, handle)
follows from these two numbers, so a ground-truth object rebuilds its mesh exactly.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.types import FloatArray

ROUND_KINDS = ('cylinder', 'bowl', 'mug', 'bottle')
NEW_KINDS = ('bowl', 'mug', 'bottle')
KINDS = ('cuboid', 'cylinder', *NEW_KINDS)

PART_SIDE, PART_TOP, PART_BOTTOM, PART_INNER, PART_RIM, PART_HANDLE, PART_NECK, PART_CAP = (
    range(8))
"""Part codes of mesh triangles (and of rendered pixels)."""

SEGMENTS = 64
"""Segments around the axis of a revolved mesh (as Open3D's cylinders have)."""

BOWL_WALL_M = 0.004
BOWL_FLOOR_M = 0.006
BOWL_FOOT_SHARE = 0.6
"""Radius of a bowl's foot (and of its flat inner floor) as a share of its rim radius."""
MUG_WALL_M = 0.005
MUG_FLOOR_M = 0.008
BOTTLE_CAP_M = 0.02

_ARC_POINTS = 16
_HANDLE_ARC = 28
_HANDLE_TUBE = 14


@dataclass(frozen=True)
class MeshData:
    """A triangle mesh in numpy arrays (object frame).

    Attributes:
        vertices: (V, 3) vertex positions (m).
        triangles: (T, 3) vertex indices, counter-clockwise seen from outside.
        parts: (T,) part code of each triangle (``PART_*``).
    """

    vertices: FloatArray
    triangles: NDArray[np.int32]
    parts: NDArray[np.int8]


@dataclass(frozen=True)
class ShapeConfig:
    """What a textured scene adds to the geometry: new object shapes and chairs.

    Objects are first drawn as cuboids and cylinders exactly like a plain scene (from the
    layout stream); then, from the appearance stream, some become bowls, mugs or bottles.

    Attributes:
        cylinder_to_new: Probability that a drawn cylinder becomes a bowl, mug or bottle.
        cuboid_to_new: Probability that a drawn cuboid does (not in ``touching`` scenes,
            whose cuboids stand side by side).
        new_weights: Relative weights of (bowl, mug, bottle) among the new shapes.
        bowl_diameter_m: Range of bowl rim diameters (m).
        bowl_height_m: Range of bowl heights (m).
        mug_diameter_m: Range of mug cup diameters, handle not included (m).
        mug_height_m: Range of mug heights (m).
        bottle_diameter_m: Range of bottle body diameters (m).
        bottle_height_m: Range of bottle heights, cap included (m).
        in_bowl_share: In ``stacked`` scenes, probability that an object to be stacked goes
            into a bowl that holds nothing yet, when it fits on the bowl's flat floor.
        chairs: Least and most chairs standing on the floor beside or behind the table.
    """

    cylinder_to_new: float = 0.55
    cuboid_to_new: float = 0.15
    new_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    bowl_diameter_m: tuple[float, float] = (0.12, 0.18)
    bowl_height_m: tuple[float, float] = (0.05, 0.08)
    mug_diameter_m: tuple[float, float] = (0.07, 0.09)
    mug_height_m: tuple[float, float] = (0.08, 0.10)
    bottle_diameter_m: tuple[float, float] = (0.06, 0.08)
    bottle_height_m: tuple[float, float] = (0.18, 0.26)
    in_bowl_share: float = 0.7
    chairs: tuple[int, int] = (1, 2)

    def __post_init__(self) -> None:
        problems = []
        for name in ('cylinder_to_new', 'cuboid_to_new', 'in_bowl_share'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f'{name} = {getattr(self, name)} (need 0..1)')
        if len(self.new_weights) != 3 or min(self.new_weights) < 0 or sum(self.new_weights) <= 0:
            problems.append(f'new_weights {self.new_weights} (need 3 weights >= 0, not all 0)')
        limits = {'bowl_diameter_m': (0.08, 0.30), 'bowl_height_m': (0.03, 0.15),
                  'mug_diameter_m': (0.05, 0.12), 'mug_height_m': (0.06, 0.15),
                  'bottle_diameter_m': (0.04, 0.12), 'bottle_height_m': (0.10, 0.35)}
        for name, (lo, hi) in limits.items():
            a, b = getattr(self, name)
            if not lo <= a <= b <= hi:
                problems.append(f'{name} {(a, b)} (need {lo} <= low <= high <= {hi})')
        lo_c, hi_c = self.chairs
        if not 0 <= lo_c <= hi_c <= 4:
            problems.append(f'chairs {self.chairs} (need 0 <= least <= most <= 4)')
        if problems:
            msg = 'Impossible shape parameters: ' + '; '.join(problems)
            raise ConfigError(msg)


# --- meshes ---------------------------------------------------------------------------------

def revolve(profile: FloatArray, parts: NDArray[np.integer] | None = None, *,
            segments: int = SEGMENTS) -> MeshData:
    """Triangle mesh of a 2-D (r, z) profile swept once round the z axis.

    Consecutive profile points bound one band of quads (a fan where one end lies on the axis,
    r = 0). The profile runs so that the solid lies on its left: outward normals are the
    profile direction turned clockwise, (dz, -dr); so a solid cup runs from the bottom centre
    out, up the outer wall, over the rim and down the inner wall to the axis. A profile whose
    first and last points lie on the axis gives a closed (watertight) mesh, otherwise the
    open ends stay open.

    Args:
        profile: (K, 2) points (r, z) (m), r >= 0, K >= 2.
        parts: (K - 1,) part code of each profile segment (default ``PART_SIDE``).
        segments: Segments around the axis (>= 3).

    Returns:
        The mesh.

    Raises:
        ConfigError: On a malformed profile.
    """
    prof = np.asarray(profile, dtype=np.float64)
    if prof.ndim != 2 or prof.shape[1] != 2 or prof.shape[0] < 2 or np.any(prof[:, 0] < 0):
        msg = f'A profile must be (K >= 2, 2) points (r >= 0, z); got shape {prof.shape}'
        raise ConfigError(msg)
    if segments < 3:
        msg = f'revolve needs at least 3 segments, got {segments}'
        raise ConfigError(msg)
    seg_parts = (np.full(prof.shape[0] - 1, PART_SIDE) if parts is None
                 else np.asarray(parts).reshape(-1))
    if seg_parts.size != prof.shape[0] - 1:
        msg = f'{seg_parts.size} part codes for {prof.shape[0] - 1} profile segments'
        raise ConfigError(msg)
    angles = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    on_axis = prof[:, 0] <= 1e-12
    verts: list[FloatArray] = []
    first: list[int] = []
    for (r, z), axis in zip(prof, on_axis):
        first.append(sum(int(v.shape[0]) for v in verts))
        verts.append(np.array([[0.0, 0.0, z]]) if axis else
                     np.column_stack([r * ring, np.full(segments, z)]))
    j = np.arange(segments)
    k = (j + 1) % segments
    tris, tri_parts = [], []
    for i in range(prof.shape[0] - 1):
        a, b = first[i], first[i + 1]
        if on_axis[i] and on_axis[i + 1]:
            continue
        if on_axis[i]:
            band = np.column_stack([np.full(segments, a), b + k, b + j])
        elif on_axis[i + 1]:
            band = np.column_stack([a + j, a + k, np.full(segments, b)])
        else:
            band = np.concatenate([np.column_stack([a + j, a + k, b + j]),
                                   np.column_stack([a + k, b + k, b + j])])
        tris.append(band)
        tri_parts.append(np.full(band.shape[0], seg_parts[i]))
    return MeshData(np.concatenate(verts), np.concatenate(tris).astype(np.int32),
                    np.concatenate(tri_parts).astype(np.int8))


def merge(*meshes: MeshData) -> MeshData:
    """One mesh holding all of ``meshes`` (their triangles keep their parts)."""
    offsets = np.cumsum([0, *(m.vertices.shape[0] for m in meshes[:-1])])
    return MeshData(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]
                                   ).astype(np.int32),
                    np.concatenate([m.parts for m in meshes]).astype(np.int8))


def _quarter_arc(centre: tuple[float, float], axes: tuple[float, float], *,
                 descending: bool) -> FloatArray:
    """(n, 2) points of the elliptical quarter arc r = cr + ar sin(phi), z = cz - az cos(phi),
    phi from 0 to pi/2 (from pi/2 to 0 with ``descending``), without the first point."""
    phi = np.linspace(0.0, np.pi / 2, _ARC_POINTS + 1)[1:]
    if descending:
        phi = np.linspace(np.pi / 2, 0.0, _ARC_POINTS + 1)[1:]
    return np.column_stack([centre[0] + axes[0] * np.sin(phi), centre[1] - axes[1] * np.cos(phi)])


def bowl_profile(radius: float, height: float) -> tuple[FloatArray, NDArray[np.int8]]:
    """(K, 2) profile (r, z from 0 at the foot to ``height`` at the rim) and (K - 1,) parts.

    The outer wall is an elliptical quarter from the foot (radius ``BOWL_FOOT_SHARE`` of the
    rim, horizontal tangent) to the rim (vertical tangent); the inner wall is the same arc
    ``BOWL_WALL_M`` in from the rim and ``BOWL_FLOOR_M`` up from the foot, ending on a flat
    inner floor as wide as the foot.
    """
    foot = BOWL_FOOT_SHARE * radius
    a, b = radius - foot, height
    outer = _quarter_arc((foot, height), (a, b), descending=False)
    inner = _quarter_arc((foot, height), (a - BOWL_WALL_M, b - BOWL_FLOOR_M), descending=True)
    points = np.vstack([[[0.0, 0.0], [foot, 0.0]], outer, [[radius - BOWL_WALL_M, height]],
                        inner, [[0.0, BOWL_FLOOR_M]]])
    parts = np.concatenate([[PART_BOTTOM], np.full(len(outer), PART_SIDE), [PART_RIM],
                            np.full(len(inner), PART_INNER), [PART_INNER]]).astype(np.int8)
    return points, parts


def bowl_inner_floor(radius: float) -> float:
    """Radius of the flat inner floor of a bowl of rim radius ``radius`` (m)."""
    return BOWL_FOOT_SHARE * radius


def mug_profile(radius: float, height: float) -> tuple[FloatArray, NDArray[np.int8]]:
    """Profile and parts of a mug's cup: a rounded foot, a straight wall, a flat rim, the
    inner wall ``MUG_WALL_M`` in and the inner floor ``MUG_FLOOR_M`` up."""
    inner = radius - MUG_WALL_M
    points = np.array([[0.0, 0.0], [radius - 0.004, 0.0], [radius - 0.0012, 0.0012],
                       [radius, 0.004], [radius, height], [inner, height],
                       [inner, MUG_FLOOR_M + 0.003], [inner - 0.003, MUG_FLOOR_M],
                       [0.0, MUG_FLOOR_M]])
    parts = np.array([PART_BOTTOM, PART_SIDE, PART_SIDE, PART_SIDE, PART_RIM, PART_INNER,
                      PART_INNER, PART_INNER], dtype=np.int8)
    return points, parts


@dataclass(frozen=True)
class Handle:
    """A mug handle: the arc of the torus centre circle, x = centre_x + major cos(a),
    z = centre_z + major sin(a), a in [-end, end], swept by an ellipse of half-axes
    ``thickness`` (in the x-z plane) and ``width`` (along y)."""

    centre_x: float
    centre_z: float
    major: float
    end: float
    thickness: float
    width: float

    @property
    def reach(self) -> float:
        """Distance of the handle's outermost point from the mug axis (m)."""
        return self.centre_x + self.major + self.thickness


def mug_handle(radius: float, height: float) -> Handle:
    """The handle of a mug of cup radius ``radius`` and height ``height`` (profile frame,
    z from 0 at the foot): its centre circle meets the wall 1 mm inside the outer surface."""
    major = 0.26 * height
    offset = 0.4 * major
    end = float(np.arccos(-(offset + 0.001) / major))
    return Handle(radius + offset, 0.55 * height, major, end, 0.0042, 0.0065)


def mug_handle_reach(radius: float, height: float) -> float:
    """Distance of the handle's outermost point from a mug's axis (m)."""
    return mug_handle(radius, height).reach


def handle_mesh(h: Handle) -> MeshData:
    """The handle as a closed tube (its end caps are inside the cup wall)."""
    a = np.linspace(-h.end, h.end, _HANDLE_ARC + 1)
    b = 2 * np.pi * np.arange(_HANDLE_TUBE) / _HANDLE_TUBE
    ca, sa = np.cos(a)[:, None], np.sin(a)[:, None]
    x = h.centre_x + (h.major + h.thickness * np.cos(b)[None]) * ca
    z = h.centre_z + (h.major + h.thickness * np.cos(b)[None]) * sa
    y = np.broadcast_to(h.width * np.sin(b)[None], x.shape)
    tube = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    n = _HANDLE_TUBE
    i = np.arange(_HANDLE_ARC)[:, None] * n
    j = np.arange(n)[None]
    k = (j + 1) % n
    quads = [np.stack([i + j, i + k, i + n + j], -1), np.stack([i + k, i + n + k, i + n + j], -1)]
    tris = np.concatenate([q.reshape(-1, 3) for q in quads])
    ends = np.array([[h.centre_x + h.major * np.cos(e), 0.0, h.centre_z + h.major * np.sin(e)]
                     for e in (-h.end, h.end)])
    v0, v1 = tube.shape[0], tube.shape[0] + 1
    last = _HANDLE_ARC * n
    caps = np.concatenate([np.column_stack([np.full(n, v0), k.ravel(), j.ravel()]),
                           np.column_stack([np.full(n, v1), (last + j).ravel(),
                                            (last + k).ravel()])])
    triangles = np.concatenate([tris, caps]).astype(np.int32)
    return MeshData(np.vstack([tube, ends]), triangles,
                    np.full(triangles.shape[0], PART_HANDLE, dtype=np.int8))


def bottle_neck(radius: float) -> float:
    """Neck radius of a bottle of body radius ``radius`` (m)."""
    return float(np.clip(0.38 * radius, 0.011, 0.016))


def bottle_profile(radius: float, height: float) -> tuple[FloatArray, NDArray[np.int8]]:
    """Profile and parts of a bottle: body up to 58 % of the height (``PART_SIDE``), a
    shoulder and a neck (``PART_NECK``) and a cap ``BOTTLE_CAP_M`` tall (``PART_CAP``)."""
    neck = bottle_neck(radius)
    z_shoulder, z_neck, z_cap = 0.58 * height, 0.8 * height, height - BOTTLE_CAP_M
    s = np.linspace(0.0, 1.0, _ARC_POINTS + 1)[1:]
    blend = 0.5 - 0.5 * np.cos(np.pi * s)
    shoulder = np.column_stack([radius + (neck - radius) * blend,
                                z_shoulder + (z_neck - z_shoulder) * s])
    cap = neck + 0.0015
    points = np.vstack([[[0.0, 0.0], [radius - 0.004, 0.0], [radius - 0.0012, 0.0012],
                         [radius, 0.004], [radius, z_shoulder]], shoulder,
                        [[neck, z_cap - 0.004], [neck + 0.0012, z_cap - 0.003], [neck, z_cap],
                         [cap, z_cap], [cap, height - 0.0015], [cap - 0.0015, height],
                         [0.0, height]]])
    parts = np.concatenate([[PART_BOTTOM], np.full(3, PART_SIDE), np.full(len(shoulder), PART_NECK),
                            np.full(3, PART_NECK), np.full(4, PART_CAP)]).astype(np.int8)
    return points, parts


def shape_mesh(kind: str, size: tuple[float, ...]) -> MeshData:
    """Mesh of a bowl, mug or bottle of ``size`` (radius, height) in its object frame.

    Raises:
        ConfigError: For any other kind.
    """
    radius, height = float(size[0]), float(size[1])
    if kind == 'bowl':
        mesh = revolve(*bowl_profile(radius, height))
    elif kind == 'mug':
        cup = revolve(*mug_profile(radius, height))
        mesh = merge(cup, handle_mesh(mug_handle(radius, height)))
    elif kind == 'bottle':
        mesh = revolve(*bottle_profile(radius, height))
    else:
        msg = f'No revolved mesh for kind {kind!r}; use one of {", ".join(NEW_KINDS)}'
        raise ConfigError(msg)
    vertices = mesh.vertices - np.array([0.0, 0.0, height / 2])
    return MeshData(vertices, mesh.triangles, mesh.parts)


# --- footprints, tags, surface samples ----------------------------------------------------

def _turn(o: FloatArray, a: FloatArray, b: FloatArray) -> float:
    """z of the cross product (a - o) x (b - o): > 0 for a left turn."""
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _hull(points: FloatArray) -> FloatArray:
    """(K, 2) counter-clockwise convex hull of (N, 2) points (monotone chain)."""
    pts = points[np.lexsort((points[:, 1], points[:, 0]))]

    def half(seq: FloatArray) -> list[FloatArray]:
        out: list[FloatArray] = []
        for p in seq:
            while len(out) >= 2 and _turn(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def footprint_local(kind: str, size: tuple[float, ...], vertices: int) -> FloatArray:
    """(K, 2) counter-clockwise footprint of a round new kind in its object frame (m): the
    rim or body circle; a mug's is the convex hull of the cup and its handle (read-only,
    cached)."""
    return _footprint_local(kind, tuple(float(v) for v in size), vertices)


@functools.lru_cache(maxsize=256)
def _footprint_local(kind: str, size: tuple[float, ...], vertices: int) -> FloatArray:
    a = np.linspace(0.0, 2 * np.pi, vertices, endpoint=False)
    circle = float(size[0]) * np.stack([np.cos(a), np.sin(a)], axis=1)
    if kind != 'mug':
        circle.flags.writeable = False
        return circle
    h = mug_handle(float(size[0]), float(size[1]))
    tip = np.array([[h.reach, -h.width], [h.reach, h.width]])
    hull = _hull(np.vstack([circle, tip]))
    hull.flags.writeable = False
    return hull


def footprint_reach(kind: str, size: tuple[float, ...]) -> float:
    """Radius of the circle about the axis that holds the footprint (m)."""
    if kind == 'mug':
        h = mug_handle(float(size[0]), float(size[1]))
        return float(np.hypot(h.reach, h.width))
    return float(size[0])


def _bowl_wall(radius: float, height: float, z: float) -> tuple[float, FloatArray]:
    """Radius of a bowl's outer wall at profile height ``z`` and its outward (r, z) normal."""
    foot = BOWL_FOOT_SHARE * radius
    a, b = radius - foot, height
    phi = float(np.arccos(np.clip(1.0 - z / b, -1.0, 1.0)))
    normal = np.array([np.sin(phi) / a, -np.cos(phi) / b])
    return foot + a * np.sin(phi), normal / np.linalg.norm(normal)


def tag_on_outer(kind: str, size: tuple[float, ...], rng: np.random.Generator,
                 ) -> tuple[FloatArray, FloatArray]:
    """Tag point and outward unit normal on the outer side of a bowl, mug or bottle, in the
    object frame: a bowl's outer wall at 35-70 % of its height, a mug's side away from the
    handle, a bottle's body below the shoulder."""
    radius, height = float(size[0]), float(size[1])
    angle = rng.uniform(0, 2 * np.pi)
    if kind == 'bowl':
        z = rng.uniform(0.35, 0.7) * height
        r, (nr, nz) = _bowl_wall(radius, height, z)
    else:
        if kind == 'mug':
            angle = rng.uniform(np.radians(60), np.radians(300))
        z = rng.uniform(0.3, 0.7) * height if kind == 'mug' else rng.uniform(0.15, 0.45) * height
        r, nr, nz = radius, 1.0, 0.0
    c, s = np.cos(angle), np.sin(angle)
    point = np.array([r * c, r * s, z - height / 2])
    normal = np.array([nr * c, nr * s, nz])
    return point, normal / np.linalg.norm(normal)


def sample_surface(mesh: MeshData, n: int, rng: np.random.Generator) -> FloatArray:
    """(n, 3) points uniformly on the mesh surface (area-weighted triangles)."""
    tri = mesh.vertices[mesh.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(area.size, size=n, p=area / area.sum())
    a, b = rng.random((2, n))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


def draw_new_shape(rng: np.random.Generator, cfg: ShapeConfig) -> tuple[str, tuple[float, ...]]:
    """A bowl, mug or bottle with a size drawn from ``cfg``."""
    w = np.asarray(cfg.new_weights, dtype=np.float64)
    kind = NEW_KINDS[int(rng.choice(3, p=w / w.sum()))]
    diameter, height = {'bowl': (cfg.bowl_diameter_m, cfg.bowl_height_m),
                        'mug': (cfg.mug_diameter_m, cfg.mug_height_m),
                        'bottle': (cfg.bottle_diameter_m, cfg.bottle_height_m)}[kind]
    return kind, (float(rng.uniform(*diameter)) / 2, float(rng.uniform(*height)))
