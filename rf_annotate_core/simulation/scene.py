"""Tagged tabletop scenes: objects, their tags, distractor tags and the room around them.

Objects are upright cuboids and cylinders standing on a table, arranged at one of the three
clutter levels of the paper's experiments (after ARID): ``free`` (gaps of at least 4 cm),
``touching`` (faces in contact with gaps of at most 3 mm, cuboids side by side) and
``stacked`` (some objects resting on others, not perfectly aligned). Every tagged object
carries one tag on a side face. Layout happens in a room frame (z up, floor at z = 0) and
is then moved into the world (odometry) frame by one rigid transform. The room is the table
(with legs), the floor and the back wall.

Textured scenes (``make_layout(..., look_rng=...)``) draw everything above from the layout
stream exactly as a plain scene does, and then, from their own appearance stream: turn some
objects into bowls, mugs and bottles (``shapes.py``; layout then follows their round
footprints, a mug's with its handle), let a small object of a ``stacked`` scene stand inside
a bowl (a can in a bowl is two objects), give every object its artwork (``artwork.py``) and
the room its finishes (wood table, carpet or concrete floor, painted wall with a skirting
board) and one or two chairs standing on the floor beside or behind the table (background,
id 0, like the rest of the room). Tags of bowls, mugs and bottles lie on their outer side.

Scenes of up to ``BASE_TABLE_MAX_OBJECTS`` objects stand on the configured table (their
layouts, and so their recordings, are fixed by the seed). Larger scenes are packed tightly
into a band across the camera's view (room y), short objects in front of tall ones: largest
footprint first, each next one set against an earlier one (touching, or at a small gap)
where the band stays smallest. Their table grows to hold every footprint with a margin (the
back wall moves back by as much).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.simulation.artwork import Artwork, ArtworkConfig, draw_artwork, hsv_to_rgb
from rf_annotate_core.simulation.shapes import (
    BOWL_FLOOR_M,
    NEW_KINDS,
    ShapeConfig,
    bowl_inner_floor,
    draw_new_shape,
    footprint_local,
    footprint_reach,
    tag_on_outer,
)
from rf_annotate_core.types import FloatArray

CLUTTER_LEVELS = ('free', 'touching', 'stacked')
KINDS = ('cuboid', 'cylinder', *NEW_KINDS)
_SUPPORT_KINDS = ('cuboid', 'cylinder')
"""Kinds that other objects can be stacked on (a bowl holds one inside instead)."""
EPC_HEX_CHARS = 24

_FREE_GAP_M = 0.04
_TOUCH_GAP_M = (0.0005, 0.003)
_CONTACT_CLEARANCE_M = 0.0003
_CIRCLE_VERTICES = 64
_MAX_ATTEMPTS = 400
BASE_TABLE_MAX_OBJECTS = 12
"""Most objects (tagged and untagged) laid out on the configured table as drawn."""
_TABLE_MARGIN_M = 0.05
_PACK_ASPECT = 2.0
"""Packed layouts grow this many times faster along room y (across the camera's view) than
along x (towards the back wall)."""
_PACK_PROPOSALS = 48
_PACK_TIER = 1.5
"""How far back (m) per metre of height above the mean an object's preferred place lies, so
that short objects stand in front of tall ones (seen from the camera on -x)."""
_PACK_SLIDE_STEPS = 24
_PACKED_FREE_GAP_M = (0.04, 0.05)
_PACKED_STACK_GAP_M = (0.01, 0.02)


@dataclass(frozen=True)
class LayoutConfig:
    """How objects and tags are drawn.

    Attributes:
        cuboid_side_m: Range of cuboid side lengths (m).
        cylinder_radius_m: Range of cylinder radii (m).
        cylinder_height_m: Range of cylinder heights (m).
        cylinder_share: Probability that an object is a cylinder.
        table_height_m: Height of the table top above the floor (m).
        table_size_m: Table top size (x, y) (m); scenes of more than
            ``BASE_TABLE_MAX_OBJECTS`` objects grow it to hold their footprints.
        wall_distance_m: Range of the distance of the back wall from the scene centre (m),
            moved back by as much as the table grows.
        stacked_share: Share of objects resting on other objects in ``stacked`` scenes.
    """

    cuboid_side_m: tuple[float, float] = (0.05, 0.20)
    cylinder_radius_m: tuple[float, float] = (0.03, 0.05)
    cylinder_height_m: tuple[float, float] = (0.08, 0.20)
    cylinder_share: float = 0.4
    table_height_m: float = 0.75
    table_size_m: tuple[float, float] = (1.4, 0.9)
    wall_distance_m: tuple[float, float] = (1.3, 1.8)
    stacked_share: float = 0.4


@dataclass(frozen=True)
class SimObject:
    """One object of the scene (world frame).

    The object frame sits at the geometric centre with z up (the cylinder axis).

    Attributes:
        id: Object id >= 1 (the value in the ground-truth masks).
        kind: ``cuboid``, ``cylinder``, ``bowl``, ``mug`` or ``bottle``.
        size: Cuboid (x, y, z) extents, or (radius, height) of the round kinds (m; see
            ``shapes.py``).
        t_world_object: (4, 4) pose of the object frame in the world frame.
        color: Albedo (r, g, b), 0-255 (a textured object's dominant colour).
        epc: EPC of the object's tag, or None for an untagged object.
        tag_position: (3,) tag position in the world frame (m), or None.
        tag_normal: (3,) outward unit normal of the face carrying the tag, or None.
        artwork: How a textured scene's object looks (None: flat ``color``).
    """

    id: int
    kind: str
    size: tuple[float, ...]
    t_world_object: FloatArray
    color: tuple[int, int, int]
    epc: str | None = None
    tag_position: FloatArray | None = None
    tag_normal: FloatArray | None = None
    artwork: Artwork | None = None

    @property
    def height(self) -> float:
        """Vertical extent (m)."""
        return float(self.size[2] if self.kind == 'cuboid' else self.size[1])


@dataclass(frozen=True)
class TagSpec:
    """A tag as the reader model sees it (world frame).

    Attributes:
        epc: EPC, 24 upper-case hex characters.
        position: (3,) position (m).
        normal: (3,) unit normal of the surface the tag lies on.
        extra_loss_db: One-way attenuation by material between antenna and tag (dB).
        object_id: Id of the carrying object, 0 for a distractor tag.
    """

    epc: str
    position: FloatArray
    normal: FloatArray
    extra_loss_db: float = 0.0
    object_id: int = 0


@dataclass(frozen=True)
class Slab:
    """A box of the surroundings (table top, table leg, floor, wall; in textured scenes also
    ``skirting`` and ``chair`` parts).

    Attributes:
        name: What it is (``table``, ``leg``, ``floor``, ``wall``, ``skirting``, ``chair``).
        size: (x, y, z) extents (m).
        t_world_box: (4, 4) pose of the box centre in the world frame.
        color: Albedo (r, g, b), 0-255.
        finish: Surface texture of a textured scene (``artwork.FINISHES``); empty: plain.
        pattern_seed: Seed of that texture.
    """

    name: str
    size: tuple[float, float, float]
    t_world_box: FloatArray
    color: tuple[int, int, int]
    finish: str = ''
    pattern_seed: int = 0


@dataclass(frozen=True)
class Layout:
    """Objects, tags and surroundings of one scene, all in the world frame.

    Attributes:
        objects: The objects, ids 1..N in order.
        distractor_tags: Tags carried by no visible object.
        slabs: Table, legs, floor and wall.
        centre: (3,) point the camera looks at (m).
        table_normal: (3,) unit normal of the table top (world up).
        t_world_room: (4, 4) pose of the room frame in the world frame.
    """

    objects: tuple[SimObject, ...]
    distractor_tags: tuple[TagSpec, ...]
    slabs: tuple[Slab, ...]
    centre: FloatArray
    table_normal: FloatArray
    t_world_room: FloatArray = field(default_factory=lambda: np.eye(4))

    @property
    def tags(self) -> tuple[TagSpec, ...]:
        """Every tag: those on objects (in id order), then the distractors."""
        on_objects = tuple(
            TagSpec(o.epc, o.tag_position, o.tag_normal, 0.0, o.id) for o in self.objects
            if o.epc is not None and o.tag_position is not None and o.tag_normal is not None)
        return on_objects + self.distractor_tags


# --- 2-D footprints ----------------------------------------------------------------------

@dataclass(frozen=True)
class _Placed:
    kind: str
    size: tuple[float, ...]
    x: float
    y: float
    yaw: float
    z_bottom: float

    @property
    def height(self) -> float:
        return float(self.size[2] if self.kind == 'cuboid' else self.size[1])

    @property
    def z_top(self) -> float:
        return self.z_bottom + self.height

    def footprint(self) -> FloatArray:
        """(K, 2) counter-clockwise polygon of the object seen from above (m)."""
        if self.kind == 'cuboid':
            hx, hy = self.size[0] / 2, self.size[1] / 2
            local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        elif self.kind in NEW_KINDS:
            local = footprint_local(self.kind, self.size, _CIRCLE_VERTICES)
        else:
            a = np.linspace(0.0, 2 * np.pi, _CIRCLE_VERTICES, endpoint=False)
            local = self.size[0] * np.stack([np.cos(a), np.sin(a)], axis=1)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])

    def area(self) -> float:
        if self.kind == 'cuboid':
            return float(self.size[0] * self.size[1])
        return float(np.pi * self.size[0] ** 2)


def _overlap(a: FloatArray, b: FloatArray) -> bool:
    """Separating-axis test of two convex polygons."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def _point_segment_distances(points: FloatArray, poly: FloatArray) -> FloatArray:
    start, end = poly, np.roll(poly, -1, axis=0)
    seg = end - start
    rel = points[:, None, :] - start[None, :, :]
    t = np.clip(np.einsum('nkd,kd->nk', rel, seg) / np.einsum('kd,kd->k', seg, seg), 0.0, 1.0)
    closest = start[None] + t[..., None] * seg[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2)


def polygon_gap(a: FloatArray, b: FloatArray) -> float:
    """Smallest distance between two convex polygons (m); negative when they overlap."""
    if _overlap(a, b):
        return -1.0
    return float(min(_point_segment_distances(a, b).min(), _point_segment_distances(b, a).min()))


def _point_in_convex(point: FloatArray, poly: FloatArray, margin: float) -> bool:
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return bool(np.all(np.einsum('kd,kd->k', point[None] - poly, normals) <= -margin))


def _vertical_overlap(a: _Placed, b: _Placed) -> bool:
    return a.z_bottom < b.z_top - 1e-6 and b.z_bottom < a.z_top - 1e-6


def _min_gap(cand: _Placed, placed: list[_Placed]) -> float:
    gaps = [polygon_gap(cand.footprint(), p.footprint()) for p in placed
            if _vertical_overlap(cand, p)]
    return min(gaps, default=np.inf)


# --- drawing objects -------------------------------------------------------------------------

def _draw_shape(rng: np.random.Generator, cfg: LayoutConfig) -> tuple[str, tuple[float, ...]]:
    if rng.random() < cfg.cylinder_share:
        return 'cylinder', (float(rng.uniform(*cfg.cylinder_radius_m)),
                            float(rng.uniform(*cfg.cylinder_height_m)))
    return 'cuboid', tuple(float(v) for v in rng.uniform(*cfg.cuboid_side_m, size=3))


def _random_color(rng: np.random.Generator) -> tuple[int, int, int]:
    """A random colour in HSV (hue uniform, saturation 0.25-0.9, value 0.3-0.95)."""
    h, s, v = rng.random(), rng.uniform(0.25, 0.9), rng.uniform(0.3, 0.95)
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    r, g, b = (int(np.rint(255 * c)) for c in rgb)
    return r, g, b


def random_epc(rng: np.random.Generator) -> str:
    """A 96-bit EPC as 24 upper-case hex characters (SGTIN-96 header 0x30)."""
    return '30' + ''.join(f'{int(x):X}' for x in rng.integers(0, 16, EPC_HEX_CHARS - 2))


def _layout_free(shapes: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                 *, min_gap: float, z0: float) -> list[_Placed]:
    placed: list[_Placed] = []
    radius = 0.10 + 0.05 * len(shapes)
    for kind, size in shapes:
        for _ in range(_MAX_ATTEMPTS):
            r, a = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            cand = _Placed(kind, size, r * np.cos(a), r * np.sin(a), rng.uniform(0, 2 * np.pi), z0)
            if _min_gap(cand, placed) >= min_gap:
                placed.append(cand)
                break
            radius *= 1.003
        else:
            msg = f'Cannot place {len(shapes)} objects with gaps of {min_gap} m; use fewer objects'
            raise ConfigError(msg)
    return placed


def _slide(anchor: _Placed, cand: _Placed, direction: FloatArray, gap: float, *,
           steps: int = 40) -> _Placed | None:
    """Move ``cand`` from the anchor's centre along ``direction`` until its gap is ``gap``
    (bisection over 0-0.6 m in ``steps`` steps)."""
    def at(s: float) -> _Placed:
        return replace(cand, x=cand.x + direction[0] * s, y=cand.y + direction[1] * s)

    anchor_fp = anchor.footprint()
    if polygon_gap(anchor_fp, at(0.0).footprint()) >= 0:
        return None
    lo, hi = 0.0, 0.6
    for _ in range(steps):
        mid = (lo + hi) / 2
        if polygon_gap(anchor_fp, at(mid).footprint()) < gap:
            lo = mid
        else:
            hi = mid
    return at(hi)


def _touching_candidate(anchor: _Placed, kind: str, size: tuple[float, ...],
                        rng: np.random.Generator, gap: float) -> _Placed | None:
    if anchor.kind == 'cuboid' and kind == 'cuboid' and rng.random() < 0.75:
        yaw = anchor.yaw + rng.integers(0, 4) * np.pi / 2
        face = int(rng.integers(0, 4))
        cand, normal = _at_face(anchor, kind, size, face, rng.uniform(-0.35, 0.35), yaw)
        return _slide(anchor, cand, normal, gap)
    return _slide(anchor, *_uniform_proposal(anchor, kind, size, rng), gap)


def _at_face(anchor: _Placed, kind: str, size: tuple[float, ...], face: int, share: float,
             yaw: float) -> tuple[_Placed, FloatArray]:
    """An unslid candidate at ``anchor``'s face ``face`` (0..3), shifted along the face by
    ``share`` of its length, and the face's outward (2,) normal."""
    normal_angle = anchor.yaw + face * np.pi / 2
    normal = np.array([np.cos(normal_angle), np.sin(normal_angle)])
    tangent = np.array([-normal[1], normal[0]])
    along = anchor.size[1] if face % 2 == 0 else anchor.size[0]
    offset = share * along
    return _Placed(kind, size, anchor.x + tangent[0] * offset, anchor.y + tangent[1] * offset,
                   float(yaw), anchor.z_bottom), normal


def _uniform_proposal(anchor: _Placed, kind: str, size: tuple[float, ...],
                      rng: np.random.Generator) -> tuple[_Placed, FloatArray]:
    """An unslid candidate on ``anchor`` with a uniform yaw and a uniform (2,) direction."""
    a = rng.uniform(0, 2 * np.pi)
    cand = _Placed(kind, size, anchor.x, anchor.y, rng.uniform(0, 2 * np.pi), anchor.z_bottom)
    return cand, np.array([np.cos(a), np.sin(a)])


def _layout_touching(shapes: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                     *, z0: float) -> list[_Placed]:
    kind, size = shapes[0]
    placed = [_Placed(kind, size, 0.0, 0.0, rng.uniform(0, 2 * np.pi), z0)]
    for kind, size in shapes[1:]:
        for _ in range(_MAX_ATTEMPTS):
            cuboids = [p for p in placed if p.kind == 'cuboid']
            pool = cuboids if kind == 'cuboid' and cuboids and rng.random() < 0.8 else placed
            anchor = pool[int(rng.integers(0, len(pool)))]
            cand = _touching_candidate(anchor, kind, size, rng, rng.uniform(*_TOUCH_GAP_M))
            others = [p for p in placed if p is not anchor]
            if cand is not None and _min_gap(cand, others) >= _CONTACT_CLEARANCE_M:
                placed.append(cand)
                break
        else:
            msg = f'Cannot place {len(shapes)} touching objects; use fewer objects'
            raise ConfigError(msg)
    return placed


def _reach(p: _Placed) -> float:
    """Radius of a circle about the centre that holds the footprint (m)."""
    if p.kind in NEW_KINDS:
        return footprint_reach(p.kind, p.size)
    return float(np.hypot(p.size[0], p.size[1]) / 2 if p.kind == 'cuboid' else p.size[0])


def _core(p: _Placed) -> float:
    """Radius of a circle about the centre that the footprint holds (m)."""
    if p.kind == 'cuboid':
        return float(min(p.size[0], p.size[1]) / 2)
    return float(p.size[0] * np.cos(np.pi / _CIRCLE_VERTICES))


def _blocked(cand: _Placed, others: list[_Placed], clearance: float) -> bool:
    """Whether ``cand`` surely comes closer than ``clearance`` (m) to one of ``others`` at
    its height (their core circles do)."""
    return any(_vertical_overlap(cand, p)
               and np.hypot(p.x - cand.x, p.y - cand.y) < _core(cand) + _core(p) + clearance
               for p in others)


def _clear_of(cand: _Placed, placed: list[_Placed], clearance: float) -> bool:
    """Whether ``cand`` keeps at least ``clearance`` (m) to every object at its height."""
    fp = cand.footprint()
    for p in placed:
        if not _vertical_overlap(cand, p):
            continue
        if np.hypot(p.x - cand.x, p.y - cand.y) - _reach(cand) - _reach(p) >= clearance:
            continue
        if polygon_gap(fp, p.footprint()) < clearance:
            return False
    return True


def _proposal(anchor: _Placed, kind: str, size: tuple[float, ...], rng: np.random.Generator,
              *, aligned: bool) -> tuple[_Placed, FloatArray]:
    """An unslid candidate near ``anchor`` and the (2,) direction to slide it out along.

    With ``aligned``, a cuboid next to a cuboid is mostly turned like it and slid out of one
    of its faces (side by side); otherwise the yaw and direction are uniform.
    """
    if aligned and anchor.kind == 'cuboid' and kind == 'cuboid' and rng.random() < 0.75:
        face = int(rng.integers(0, 4))
        share = rng.uniform(-0.35, 0.35)
        return _at_face(anchor, kind, size, face, share,
                        anchor.yaw + rng.integers(0, 4) * np.pi / 2)
    return _uniform_proposal(anchor, kind, size, rng)


def _band_cost(x: float, y: float, rise: float) -> float:
    """How far an object at (x, y) (m) lies out of the packed band (m^2).

    The iso-lines are ellipses ``_PACK_ASPECT`` times longer along y than along x, centred
    ``_PACK_TIER * rise`` behind the origin for an object ``rise`` (m) taller than the mean.
    """
    return float((_PACK_ASPECT * (x - _PACK_TIER * rise)) ** 2 + y ** 2)


def _layout_packed(shapes: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                   *, z0: float, gap_m: tuple[float, float], clearance: float,
                   aligned: bool) -> list[_Placed]:
    """Pack objects tightly into a band along room y, largest footprint first.

    Each object after the first (at the origin) gets ``_PACK_PROPOSALS`` proposals: an
    earlier object (a cuboid prefers a cuboid), a side and a yaw. The proposals are tried in
    the order of where they would roughly end up (``_band_cost``, which puts short objects in
    front of tall ones), slid out of the earlier object to a gap drawn from ``gap_m``; the
    first one that keeps ``clearance`` to every object is taken.

    Args:
        shapes: (kind, size) of each object.
        rng: Random generator.
        z0: Height of the table top (m).
        gap_m: Range of the gap to the object it is set against (m).
        clearance: Least gap to every other object (m), at most ``gap_m[0]``.
        aligned: Put cuboids side by side (touching scenes).

    Returns:
        The placed objects in the order of ``shapes``.

    Raises:
        ConfigError: If an object finds no place.
    """
    drawn = [_Placed(k, s, 0.0, 0.0, 0.0, z0) for k, s in shapes]
    order = [int(i) for i in np.argsort([-p.area() for p in drawn], kind='stable')]
    mean_height = float(np.mean([p.height for p in drawn]))
    kind, size = shapes[order[0]]
    placed = [_Placed(kind, size, 0.0, 0.0, rng.uniform(0, 2 * np.pi), z0)]
    for kind, size in (shapes[i] for i in order[1:]):
        proposals = []
        for _ in range(_PACK_PROPOSALS):
            cuboids = [p for p in placed if p.kind == 'cuboid']
            pool = (cuboids if aligned and kind == 'cuboid' and cuboids and rng.random() < 0.8
                    else placed)
            anchor = pool[int(rng.integers(0, len(pool)))]
            cand, direction = _proposal(anchor, kind, size, rng, aligned=aligned)
            gap = float(rng.uniform(*gap_m))
            reach = float((anchor.footprint() @ direction).max()
                          - (cand.footprint() @ direction).min()) + gap
            far = replace(cand, x=cand.x + direction[0] * reach, y=cand.y + direction[1] * reach)
            if not _blocked(far, [p for p in placed if p is not anchor], clearance):
                proposals.append((_band_cost(far.x, far.y, far.height - mean_height), anchor,
                                  cand, direction, gap))
        for _, anchor, cand, direction, gap in sorted(proposals, key=lambda q: q[0]):
            slid = _slide(anchor, cand, direction, gap, steps=_PACK_SLIDE_STEPS)
            if slid is not None and _clear_of(slid, placed, clearance):
                placed.append(slid)
                break
        else:
            msg = f'Cannot pack {len(shapes)} objects on the table; use fewer objects'
            raise ConfigError(msg)
    by_shape = dict(zip(order, placed))
    return [by_shape[i] for i in range(len(shapes))]


def _stack_on(support: _Placed, kind: str, size: tuple[float, ...],
              rng: np.random.Generator) -> _Placed:
    c, s = np.cos(support.yaw), np.sin(support.yaw)
    half = (np.array(support.size[:2]) / 2 if support.kind == 'cuboid'
            else np.array([support.size[0], support.size[0]]) / np.sqrt(2))
    local = rng.uniform(-0.45, 0.45, size=2) * half
    x = support.x + c * local[0] - s * local[1]
    y = support.y + s * local[0] + c * local[1]
    yaw = support.yaw + rng.choice([-1.0, 1.0]) * rng.uniform(np.radians(6), np.radians(40))
    return _Placed(kind, size, float(x), float(y), float(yaw), support.z_top)


def _into_bowl(bowl: _Placed, kind: str, size: tuple[float, ...],
               rng: np.random.Generator | None) -> _Placed | None:
    """A cuboid or cylinder standing on the flat inner floor of ``bowl`` (3 mm clear of the
    wall), or None when it does not fit (without ``rng``: any placement, centred)."""
    reach = float(np.hypot(size[0], size[1]) / 2 if kind == 'cuboid' else size[0])
    room = bowl_inner_floor(bowl.size[0]) - 0.003 - reach
    if kind not in _SUPPORT_KINDS or room < 0:
        return None
    if rng is None:
        return _Placed(kind, size, bowl.x, bowl.y, 0.0, bowl.z_bottom + BOWL_FLOOR_M)
    a, r = rng.uniform(0, 2 * np.pi), room * np.sqrt(rng.random())
    return _Placed(kind, size, float(bowl.x + r * np.cos(a)), float(bowl.y + r * np.sin(a)),
                   float(rng.uniform(0, 2 * np.pi)), bowl.z_bottom + BOWL_FLOOR_M)


def _supports(placed: list[_Placed], inside: set[int], full: set[int]) -> list[int]:
    """Indices of the objects a next one may rest on (cuboids and cylinders not inside a
    bowl) or go into (bowls that hold nothing yet)."""
    return [i for i, p in enumerate(placed) if i not in inside and (
        p.kind in _SUPPORT_KINDS or (p.kind == 'bowl' and i not in full))]


def _layout_stacked(shapes: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                    *, z0: float, share: float, dense: bool = False,
                    in_bowl: bool = False) -> list[_Placed]:
    """Place the larger objects (``1 - share`` of them) on the table and rest the others on
    boxes and cylinders, offset and turned; with ``in_bowl``, an object that fits on an
    empty bowl's inner floor goes there instead."""
    if len(shapes) < 2:
        msg = 'Clutter level stacked needs at least 2 objects; use --objects 2 or more'
        raise ConfigError(msg)
    n_top = max(1, int(np.rint(share * len(shapes))))
    order = np.argsort([-(s[0] * s[1] if k == 'cuboid' else np.pi * s[0] ** 2)
                        for k, s in shapes])
    base = [shapes[i] for i in order[: len(shapes) - n_top]]
    tops = [shapes[i] for i in order[len(shapes) - n_top:]]
    if dense:
        placed = _layout_packed(base, rng, z0=z0, gap_m=_PACKED_STACK_GAP_M, clearance=0.01,
                                aligned=False)
    else:
        placed = _layout_free(base, rng, min_gap=0.01, z0=z0)
    inside: set[int] = set()
    full: set[int] = set()
    for kind, size in tops:
        bowls = [i for i in _supports(placed, inside, full) if placed[i].kind == 'bowl'
                 and _into_bowl(placed[i], kind, size, None) is not None]
        if bowls and in_bowl:
            index = bowls[int(rng.integers(0, len(bowls)))]
            cand_in = _into_bowl(placed[index], kind, size, rng)
            others = [p for j, p in enumerate(placed) if j != index]
            if cand_in is not None and _min_gap(cand_in, others) >= 0.002:
                inside.add(len(placed))
                full.add(index)
                placed.append(cand_in)
                continue
        for _ in range(_MAX_ATTEMPTS):
            pool = [i for i in _supports(placed, inside, full)
                    if placed[i].kind in _SUPPORT_KINDS]
            if not pool:
                msg = 'Cannot stack objects: no box or cylinder to rest them on'
                raise ConfigError(msg)
            index = pool[int(rng.integers(0, len(pool)))]
            support = placed[index]
            cand = _stack_on(support, kind, size, rng)
            centre_ok = _point_in_convex(np.array([cand.x, cand.y]), support.footprint(), 0.01)
            if (centre_ok and cand.z_top - z0 <= 0.45
                    and _min_gap(cand, placed) >= 0.002):
                placed.append(cand)
                break
        else:
            msg = f'Cannot stack {len(tops)} objects on {len(base)}; use fewer objects'
            raise ConfigError(msg)
    return placed


# --- tags, surroundings ---------------------------------------------------------------------

def _footprint_bounds(placed: list[_Placed]) -> FloatArray:
    """(2, 2) [[x_min, y_min], [x_max, y_max]] of all footprints (m)."""
    points = np.concatenate([p.footprint() for p in placed])
    return np.stack([points.min(axis=0), points.max(axis=0)])


def _object_pose(p: _Placed) -> FloatArray:
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    t = np.eye(4)
    t[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = [p.x, p.y, p.z_bottom + p.height / 2]
    return t


def _tag_on_side(kind: str, size: tuple[float, ...], rng: np.random.Generator,
                 ) -> tuple[FloatArray, FloatArray]:
    """Tag point and outward normal on a side face, in the object frame."""
    if kind in NEW_KINDS:
        return tag_on_outer(kind, size, rng)
    if kind == 'cuboid':
        face = int(rng.integers(0, 4))
        axis, sign = face % 2, (1.0 if face < 2 else -1.0)
        normal = np.zeros(3)
        normal[axis] = sign
        point = np.zeros(3)
        point[axis] = sign * size[axis] / 2
        point[1 - axis] = rng.uniform(-0.3, 0.3) * size[1 - axis]
        point[2] = rng.uniform(-0.2, 0.2) * size[2]
        return point, normal
    a = rng.uniform(0, 2 * np.pi)
    normal = np.array([np.cos(a), np.sin(a), 0.0])
    point = normal * size[0]
    point[2] = rng.uniform(-0.2, 0.2) * size[1]
    return point, normal


def _rgb(values: NDArray[np.floating]) -> tuple[int, int, int]:
    r, g, b = (int(np.rint(v)) for v in np.clip(values, 0, 255))
    return r, g, b


def _slab(name: str, size: tuple[float, float, float], centre: tuple[float, float, float],
          color: tuple[int, int, int]) -> Slab:
    t = np.eye(4)
    t[:3, 3] = centre
    return Slab(name, size, t, color)


def _table_size(cfg: LayoutConfig, offset: FloatArray, bounds: FloatArray | None,
                ) -> tuple[float, float]:
    """Table top size (x, y) (m): the configured one, grown where ``bounds`` needs it.

    Args:
        cfg: The configured table.
        offset: (2,) position of the table centre (m).
        bounds: (2, 2) [[x_min, y_min], [x_max, y_max]] of the footprints to hold (m), or None.
    """
    sx, sy = cfg.table_size_m
    if bounds is None:
        return sx, sy
    reach = np.maximum(np.abs(bounds[0] - offset), np.abs(bounds[1] - offset)) + _TABLE_MARGIN_M
    return max(sx, 2 * float(reach[0])), max(sy, 2 * float(reach[1]))


def _surroundings(cfg: LayoutConfig, rng: np.random.Generator,
                  bounds: FloatArray | None = None) -> list[Slab]:
    """Table (with legs), floor and back wall; the table grows to hold ``bounds``."""
    top = cfg.table_height_m
    ox, oy = rng.uniform(-0.08, 0.08, size=2)
    sx, sy = _table_size(cfg, np.array([ox, oy]), bounds)
    wood = _rgb(np.array([150.0, 105.0, 70.0]) * rng.uniform(0.6, 1.3) + rng.normal(0, 6, 3))
    wall = _rgb(225 - rng.uniform(0, 40) + rng.normal(0, 6, 3))
    floor = _rgb(np.clip(110 + rng.normal(0, 15, 3), 30, 200))
    thick = 0.03
    slabs = [_slab('table', (sx, sy, thick), (ox, oy, top - thick / 2), wood)]
    for dx in (-1, 1):
        for dy in (-1, 1):
            centre = (ox + dx * (sx / 2 - 0.05), oy + dy * (sy / 2 - 0.05), (top - thick) / 2)
            slabs.append(_slab('leg', (0.05, 0.05, top - thick), centre, wood))
    slabs.append(_slab('floor', (8.0, 8.0, 0.02), (0.0, 0.0, -0.01), floor))
    wall_x = float(rng.uniform(*cfg.wall_distance_m)) + (sx - cfg.table_size_m[0]) / 2
    slabs.append(_slab('wall', (0.02, 8.0, 3.0), (wall_x, 0.0, 1.5), wall))
    return slabs


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31))


def _floor_finish(rng: np.random.Generator) -> tuple[str, tuple[int, int, int]]:
    """Carpet (grey-blue, beige, rust or green-grey) or concrete, and its colour."""
    if rng.random() < 0.5:
        hue = (0.6, 0.1, 0.03, 0.3)[int(rng.integers(0, 4))]
        return 'carpet', hsv_to_rgb(hue, rng.uniform(0.12, 0.4), rng.uniform(0.25, 0.55))
    return 'concrete', hsv_to_rgb(0.1, rng.uniform(0.0, 0.06), rng.uniform(0.45, 0.65))


def _chair(rng: np.random.Generator, centre: tuple[float, float], facing: tuple[int, int],
           ) -> list[Slab]:
    """An axis-aligned chair on the floor: four legs, a seat and a back on the side away
    from ``facing`` (the unit direction, along x or y, that the sitter looks)."""
    finish = 'wood' if rng.random() < 0.5 else 'metal'
    color = (hsv_to_rgb(0.07, rng.uniform(0.4, 0.7), rng.uniform(0.3, 0.6)) if finish == 'wood'
             else hsv_to_rgb(float(rng.random()), rng.uniform(0.0, 0.6), rng.uniform(0.1, 0.7)))
    seat, z_seat = float(rng.uniform(0.4, 0.46)), float(rng.uniform(0.43, 0.48))
    leg, z_back = float(rng.uniform(0.025, 0.04)), float(rng.uniform(0.85, 0.98))
    seed = _seed(rng)
    cx, cy = centre
    fx, fy = facing
    inset = seat / 2 - 0.02 - leg / 2
    parts = [Slab('chair', (seat, seat, 0.03), _translation((cx, cy, z_seat - 0.015)), color,
                  finish, seed)]
    for dx in (-1, 1):
        for dy in (-1, 1):
            back = dx * fx + dy * fy < 0
            top = z_back if back else z_seat - 0.03
            parts.append(Slab('chair', (leg, leg, top), _translation(
                (cx + dx * inset, cy + dy * inset, top / 2)), color, finish, seed))
    rail = (0.02, seat, 0.08) if fx else (seat, 0.02, 0.08)
    parts.append(Slab('chair', rail, _translation(
        (cx - fx * inset, cy - fy * inset, z_back - 0.05)), color, finish, seed))
    return parts


def _translation(centre: tuple[float, float, float]) -> FloatArray:
    t = np.eye(4)
    t[:3, 3] = centre
    return t


def _textured_room(slabs: list[Slab], rng: np.random.Generator, cfg: ShapeConfig,
                   ) -> list[Slab]:
    """The plain room with finishes (wood table, carpet or concrete floor, painted wall), a
    skirting board and ``cfg.chairs`` chairs beside (or, with room to the wall, behind) the
    table, in the far half of its length, facing it."""
    by_name = {s.name: s for s in slabs}
    floor_finish, floor_color = _floor_finish(rng)
    wall_color = hsv_to_rgb(float(rng.random()), rng.uniform(0.02, 0.14), rng.uniform(0.75, 0.9))
    out = []
    for s in slabs:
        if s.name in ('table', 'leg'):
            out.append(replace(s, finish='wood', pattern_seed=_seed(rng) if s.name == 'table'
                               else 7))
        elif s.name == 'floor':
            out.append(replace(s, color=floor_color, finish=floor_finish,
                               pattern_seed=_seed(rng)))
        else:
            out.append(replace(s, color=wall_color, finish='paint', pattern_seed=_seed(rng)))
    table, wall = by_name['table'], by_name['wall']
    (ox, oy), (sx, sy) = table.t_world_box[:2, 3], table.size[:2]
    wall_front = float(wall.t_world_box[0, 3]) - wall.size[0] / 2
    board = float(rng.uniform(0.07, 0.12))
    out.append(Slab('skirting', (0.015, wall.size[1], board),
                    _translation((wall_front - 0.0075, 0.0, board / 2)),
                    hsv_to_rgb(0.1, 0.05, 0.9), 'paint', _seed(rng)))
    lo, hi = cfg.chairs
    side = 1 if rng.random() < 0.5 else -1
    for k in range(int(rng.integers(lo, hi + 1))):
        gap = float(rng.uniform(0.04, 0.15)) + 0.25
        behind = ox + sx / 2 + gap
        if k == 1 and wall_front - behind > 0.3:
            out += _chair(rng, (behind, oy + float(rng.uniform(-0.3, 0.3)) * sy), (-1, 0))
            continue
        sign = side if k % 2 == 0 else -side
        x = ox + float(rng.uniform(0.05, 0.45)) * sx
        out += _chair(rng, (x, oy + sign * (sy / 2 + gap)), (0, -sign))
    return out


def _new_shapes(drawn: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                cfg: ShapeConfig, *, clutter: str, stacked_share: float,
                ) -> list[tuple[str, tuple[float, ...]]]:
    """Some of the drawn cuboids and cylinders turned into bowls, mugs and bottles.

    In ``stacked`` scenes at least one object that stays on the table is a cuboid or a
    cylinder (something to stack on): replacements are undone, largest drawn shape first,
    until one is. When a bowl stays on the table, with probability ``cfg.in_bowl_share``
    the smallest object to be stacked becomes a can that fits inside the largest such bowl
    (unless it fits already).
    """
    shapes = list(drawn)
    to_new = {'cylinder': cfg.cylinder_to_new,
              'cuboid': 0.0 if clutter == 'touching' else cfg.cuboid_to_new}
    for i, (kind, _) in enumerate(drawn):
        share = to_new[kind]
        if rng.random() < share:
            shapes[i] = draw_new_shape(rng, cfg)
    if clutter != 'stacked' or len(shapes) < 2:
        return shapes
    n_top = max(1, int(np.rint(stacked_share * len(shapes))))

    def has_support(sh: list[tuple[str, tuple[float, ...]]]) -> bool:
        order = np.argsort([-_Placed(k, s, 0, 0, 0, 0).area() for k, s in sh])
        return any(sh[i][0] in _SUPPORT_KINDS for i in order[: len(sh) - n_top])

    by_area = np.argsort([-_Placed(k, s, 0, 0, 0, 0).area() for k, s in drawn], kind='stable')
    for i in by_area:
        if has_support(shapes):
            break
        shapes[int(i)] = drawn[int(i)]
    return _can_for_a_bowl(shapes, rng, cfg, n_top)


def _can_for_a_bowl(shapes: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                    cfg: ShapeConfig, n_top: int) -> list[tuple[str, tuple[float, ...]]]:
    """``shapes`` with its smallest top turned into a can that fits the largest bowl on the
    table, with probability ``cfg.in_bowl_share`` (when there is such a bowl)."""
    areas = [_Placed(k, s, 0, 0, 0, 0).area() for k, s in shapes]
    order = [int(i) for i in np.argsort([-a for a in areas])]
    base, tops = order[: len(shapes) - n_top], order[len(shapes) - n_top:]
    bowls = [shapes[i][1][0] for i in base if shapes[i][0] == 'bowl']
    if not bowls or rng.random() >= cfg.in_bowl_share:
        return shapes
    floor = bowl_inner_floor(max(bowls)) - 0.003
    kind, size = shapes[tops[-1]]
    reach = float(np.hypot(size[0], size[1]) / 2 if kind == 'cuboid' else size[0])
    if kind in _SUPPORT_KINDS and reach <= floor:
        return shapes
    out = list(shapes)
    radius = float(rng.uniform(0.6, 0.95)) * floor
    out[tops[-1]] = ('cylinder', (radius, float(rng.uniform(0.07, 0.13))))
    return out


def _distractors(n: int, cfg: LayoutConfig, rng: np.random.Generator, epcs: list[str],
                 ) -> list[TagSpec]:
    tags = []
    for i in range(n):
        if i % 2 == 0:
            position = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25),
                                 cfg.table_height_m - 0.03 - rng.uniform(0.01, 0.15)])
            loss = 4.0
        else:
            a = np.pi + rng.choice([-1.0, 1.0]) * rng.uniform(np.radians(80), np.radians(130))
            r = rng.uniform(1.0, 1.8)
            position = np.array([r * np.cos(a), r * np.sin(a),
                                 cfg.table_height_m + rng.uniform(-0.4, 0.6)])
            loss = 0.0
        normal = rng.normal(size=3)
        tags.append(TagSpec(epcs[i], position, normal / np.linalg.norm(normal), loss, 0))
    return tags


def _unique_epcs(n: int, rng: np.random.Generator) -> list[str]:
    epcs: list[str] = []
    while len(epcs) < n:
        epc = random_epc(rng)
        if epc not in epcs:
            epcs.append(epc)
    return epcs


def to_world(layout: Layout, t_world_room: FloatArray) -> Layout:
    """The layout moved by ``t_world_room`` (a layout built in the room frame)."""
    r = t_world_room[:3, :3]

    def point(p: FloatArray | None) -> FloatArray | None:
        return None if p is None else r @ p + t_world_room[:3, 3]

    def vec(v: FloatArray | None) -> FloatArray | None:
        return None if v is None else r @ v

    objects = tuple(replace(o, t_world_object=t_world_room @ o.t_world_object,
                            tag_position=point(o.tag_position), tag_normal=vec(o.tag_normal))
                    for o in layout.objects)
    tags = tuple(replace(t, position=r @ t.position + t_world_room[:3, 3], normal=r @ t.normal)
                 for t in layout.distractor_tags)
    slabs = tuple(replace(s, t_world_box=t_world_room @ s.t_world_box) for s in layout.slabs)
    centre = r @ layout.centre + t_world_room[:3, 3]
    return Layout(objects, tags, slabs, centre, r @ layout.table_normal, t_world_room)


def _place(shapes: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator, *,
           clutter: str, config: LayoutConfig, dense: bool,
           in_bowl: bool = False) -> list[_Placed]:
    """Place the drawn shapes on the table at the clutter level."""
    z0 = config.table_height_m
    if dense and clutter == 'free':
        return _layout_packed(shapes, rng, z0=z0, gap_m=_PACKED_FREE_GAP_M,
                              clearance=_FREE_GAP_M, aligned=False)
    if dense and clutter == 'touching':
        return _layout_packed(shapes, rng, z0=z0, gap_m=_TOUCH_GAP_M,
                              clearance=_CONTACT_CLEARANCE_M, aligned=True)
    if clutter == 'free':
        return _layout_free(shapes, rng, min_gap=_FREE_GAP_M, z0=z0)
    if clutter == 'touching':
        return _layout_touching(shapes, rng, z0=z0)
    return _layout_stacked(shapes, rng, z0=z0, share=config.stacked_share, dense=dense,
                           in_bowl=in_bowl)


def _place_textured(drawn: list[tuple[str, tuple[float, ...]]], rng: np.random.Generator,
                    look_rng: np.random.Generator, shapes_cfg: ShapeConfig, *, clutter: str,
                    config: LayoutConfig, dense: bool) -> list[_Placed]:
    """Turn some shapes into bowls, mugs and bottles and place them; should they find no
    place, the drawn shapes are placed instead, from the same layout state."""
    shapes = _new_shapes(drawn, look_rng, shapes_cfg, clutter=clutter,
                         stacked_share=config.stacked_share)
    state = rng.bit_generator.state
    try:
        return _place(shapes, rng, clutter=clutter, config=config, dense=dense, in_bowl=True)
    except ConfigError:
        if shapes == drawn:
            raise
        rng.bit_generator.state = state
        return _place(drawn, rng, clutter=clutter, config=config, dense=dense)


def make_layout(*, clutter: str, n_objects: int, n_untagged: int, n_distractor_tags: int,
                t_world_room: FloatArray, rng: np.random.Generator,
                config: LayoutConfig = LayoutConfig(),
                look_rng: np.random.Generator | None = None,
                shapes: ShapeConfig | None = None,
                artwork: ArtworkConfig | None = None) -> Layout:
    """Draw a scene: objects on the table, one tag per tagged object, distractors, room.

    Args:
        clutter: ``free``, ``touching`` or ``stacked``.
        n_objects: Number of tagged objects (>= 1).
        n_untagged: Number of objects without a tag.
        n_distractor_tags: Number of tags on no visible object (under the table, or beside
            and behind the camera's path).
        t_world_room: (4, 4) pose of the room frame in the world frame (z stays up).
        rng: Random generator (fixes the layout).
        config: Size ranges and the room.
        look_rng: Random generator of a textured scene's shapes, artwork, finishes and
            chairs (None: a plain scene, exactly as drawn from ``rng`` alone).
        shapes: New shapes and chairs of a textured scene (default ``ShapeConfig()``).
        artwork: Artwork of a textured scene (default ``ArtworkConfig()``).

    Returns:
        The layout in the world frame.
    """
    if clutter not in CLUTTER_LEVELS:
        msg = f'Unknown clutter level {clutter!r}; use one of {", ".join(CLUTTER_LEVELS)}'
        raise ConfigError(msg)
    n_total = n_objects + n_untagged
    dense = n_total > BASE_TABLE_MAX_OBJECTS
    drawn = [_draw_shape(rng, config) for _ in range(n_total)]
    z0 = config.table_height_m
    shapes_cfg = shapes or ShapeConfig()
    if look_rng is None:
        placed = _place(drawn, rng, clutter=clutter, config=config, dense=dense)
    else:
        placed = _place_textured(drawn, rng, look_rng, shapes_cfg, clutter=clutter,
                                 config=config, dense=dense)
    shift = np.mean([[p.x, p.y] for p in placed], axis=0)
    placed = [replace(p, x=p.x - shift[0], y=p.y - shift[1]) for p in placed]
    bounds = _footprint_bounds(placed) if dense else None
    tagged = set(rng.permutation(n_total)[:n_objects].tolist())
    epcs = _unique_epcs(n_objects + n_distractor_tags, rng)
    objects = []
    for i, p in enumerate(placed):
        t = _object_pose(p)
        epc = pos = nrm = None
        if i in tagged:
            local_p, local_n = _tag_on_side(p.kind, p.size, rng)
            epc, pos, nrm = epcs.pop(0), t[:3, :3] @ local_p + t[:3, 3], t[:3, :3] @ local_n
        color = _random_color(rng)
        art = None
        if look_rng is not None:
            art = draw_artwork(look_rng, p.kind, artwork or ArtworkConfig())
            color = art.base
        objects.append(SimObject(i + 1, p.kind, p.size, t, color, epc, pos, nrm, art))
    heights = [p.z_bottom + p.height / 2 for p in placed]
    centre = np.array([0.0, 0.0, float(np.mean(heights)) * 0.5 + z0 * 0.5])
    distractors = _distractors(n_distractor_tags, config, rng, epcs)
    slabs = _surroundings(config, rng, bounds)
    if look_rng is not None:
        slabs = _textured_room(slabs, look_rng, shapes_cfg)
    room = Layout(tuple(objects), tuple(distractors), tuple(slabs), centre,
                  np.array([0.0, 0.0, 1.0]))
    return to_world(room, np.asarray(t_world_room, dtype=np.float64))


def color_array(colors: list[tuple[int, int, int]]) -> NDArray[np.float64]:
    """(N, 3) albedos in [0, 1] from 0-255 tuples."""
    return np.asarray(colors, dtype=np.float64).reshape(-1, 3) / 255.0
