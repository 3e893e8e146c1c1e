"""Printed packaging artwork, glossy finishes and room textures of textured scenes.

Every object of a textured scene gets an :class:`Artwork` drawn from the scene's appearance
stream: most are printed (a palette of 2-6 colours and a design of bands, stripes, gradients,
photographic insets of multi-octave value noise, logos and blocks of glyph-like lettering,
small print and bar codes), the rest plain; some are dark (their dominant colour has an
albedo below 0.12) and some glossy (Blinn-Phong highlights that move with the view).

A design lives on panels in surface coordinates (s, t) in [0, 1] with the panel's size in
metres, so that lettering and stripes keep a physical size: a box's two larger side faces
carry the main design, its smaller side faces a side design (the bands run on round the box,
small print, a bar code) and its top and bottom a top design; a cylinder, bottle or mug
carries the main design on a label wrapped round its side by angle and height (``label``, a
share of its height), a bowl on its whole outer wall. Where there is no print, a part (cap,
lid, rim, inner wall, handle, neck) takes its own colour.

Everything here is vectorised over the pixels of one surface: :func:`paint` evaluates a
design on (N,) surface points with numpy, with no per-pixel Python.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.simulation.shapes import (
    PART_BOTTOM,
    PART_CAP,
    PART_HANDLE,
    PART_INNER,
    PART_NECK,
    PART_RIM,
    PART_SIDE,
    PART_TOP,
)
from rf_annotate_core.types import FloatArray

RGB = tuple[int, int, int]
PANEL_NONE, PANEL_MAIN, PANEL_SIDE, PANEL_TOP = -1, 0, 1, 2
N_PARTS = 8
FINISHES = ('wood', 'carpet', 'concrete', 'paint', 'metal')
"""Surface finishes of the room's boxes (table, floor, wall, skirting, chairs)."""
DARK_ALBEDO = 0.12

_U64 = np.uint64
_WHITE: RGB = (238, 236, 228)
_BLACK: RGB = (22, 22, 24)


@dataclass(frozen=True)
class ArtworkConfig:
    """How the objects of a textured scene look.

    Attributes:
        printed_share: Probability that an object carries printed artwork (else plain).
        dark_share: Probability that an object's dominant colour is dark (albedo < 0.12).
        glossy_share: Probability that a box or can is glossy (bowls, mugs and bottles, being
            glazed or glass, are glossy twice as often, at most always).
        colours: Least and most colours of a printed design.
        specular: Range of the specular strength of glossy objects (share of white light).
        shininess: Range of their Blinn-Phong exponent (higher: smaller, sharper highlights).
        room_contrast: Scale of the floor, wall, table and chair textures (1: as designed).
    """

    printed_share: float = 0.8
    dark_share: float = 0.15
    glossy_share: float = 0.3
    colours: tuple[int, int] = (2, 6)
    specular: tuple[float, float] = (0.35, 0.8)
    shininess: tuple[float, float] = (25.0, 90.0)
    room_contrast: float = 1.0

    def __post_init__(self) -> None:
        problems = []
        for name in ('printed_share', 'dark_share', 'glossy_share'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f'{name} = {getattr(self, name)} (need 0..1)')
        lo, hi = self.colours
        if not 2 <= lo <= hi <= 6:
            problems.append(f'colours {self.colours} (need 2 <= least <= most <= 6)')
        if not 0.0 <= self.specular[0] <= self.specular[1] <= 2.0:
            problems.append(f'specular {self.specular} (need 0 <= low <= high <= 2)')
        if not 1.0 <= self.shininess[0] <= self.shininess[1] <= 1000.0:
            problems.append(f'shininess {self.shininess} (need 1 <= low <= high <= 1000)')
        if not 0.0 <= self.room_contrast <= 3.0:
            problems.append(f'room_contrast {self.room_contrast} (need 0..3)')
        if problems:
            msg = 'Impossible artwork parameters: ' + '; '.join(problems)
            raise ConfigError(msg)


@dataclass(frozen=True)
class Element:
    """One printed element of a design.

    Attributes:
        kind: ``fill``, ``gradient``, ``photo``, ``band``, ``stripes``, ``dots``, ``text``,
            ``smallprint``, ``barcode``, ``disc``, ``ring`` or ``burst``.
        colors: Its colours (the first is the ink; gradients and photos blend them all).
        box: (s0, t0, s1, t1) panel region (shares of the panel); for logos (``disc``,
            ``ring``, ``burst``) the centre (s, t), the radius as a share of the panel
            height and the aspect (width / height).
        scale_m: Physical scale (m): glyph height, stripe or dot period, bar-code module,
            noise cell.
        angle: Stripe angle (rad); band wave amplitude (share of the height); gradient
            direction (0 along t, else along s); ring width or burst rays.
        seed: Seed of its glyphs, bars and noise.
    """

    kind: str
    colors: tuple[RGB, ...]
    box: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    scale_m: float = 0.01
    angle: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Artwork:
    """How one object looks.

    Attributes:
        finish: ``printed`` or ``plain``.
        base: Dominant colour, 0-255 (the object's albedo in the ground truth).
        parts: Colour of each part code (``PART_*``, 8 entries) where nothing is printed.
        main: Design of a box's larger side faces and of a round object's label.
        side: Design of a box's smaller side faces.
        top: Design of a box's top and bottom.
        label: (low, high) shares of a round object's height that its label covers.
        gloss: Specular strength (0: matte).
        shininess: Blinn-Phong exponent of the highlights.
    """

    finish: str
    base: RGB
    parts: tuple[RGB, ...]
    main: tuple[Element, ...] = ()
    side: tuple[Element, ...] = ()
    top: tuple[Element, ...] = ()
    label: tuple[float, float] = (0.0, 1.0)
    gloss: float = 0.0
    shininess: float = 40.0

    @property
    def dark(self) -> bool:
        """Whether the dominant colour has an albedo below ``DARK_ALBEDO``."""
        return max(self.base) / 255.0 < DARK_ALBEDO


# --- hashing and noise ------------------------------------------------------------------

def _mix(h: NDArray[np.uint64]) -> NDArray[np.uint64]:
    h = (h ^ (h >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> _U64(27))) * _U64(0x94D049BB133111EB)
    return h ^ (h >> _U64(31))


def hash_unit(seed: int, *keys: NDArray[np.integer]) -> FloatArray:
    """Deterministic uniform values in [0, 1) per integer key tuple (splitmix64 mixing)."""
    arrays = [np.ascontiguousarray(k, dtype=np.int64).view(np.uint64) for k in keys]
    shape = np.broadcast_shapes(*(a.shape for a in arrays)) if arrays else ()
    h = np.full(shape, _U64(seed & 0xFFFFFFFFFFFFFFFF))
    for a in arrays:
        h = _mix(h ^ (a + _U64(0x9E3779B97F4A7C15)))
    return (_mix(h) >> _U64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


_LATTICE_BITS = 8
_LATTICE_MASK = (1 << _LATTICE_BITS) - 1


def _lattice() -> FloatArray:
    """A 256 x 256 table of uniform corner values (hashed, so fixed on every platform)."""
    i = np.arange(1 << _LATTICE_BITS, dtype=np.int64)
    return hash_unit(0x5EED, i[:, None], i[None, :])


_CORNERS = _lattice()


def value_noise(x: FloatArray, y: FloatArray, seed: int) -> FloatArray:
    """Smooth value noise in [0, 1] on a unit lattice (smoothstep-blended corner values).

    Corner values come from a fixed 256 x 256 table, shifted by the seed, so the pattern
    repeats every 256 cells.
    """
    shift = hash_unit(seed, np.arange(2))
    sx, sy = (shift * (1 << _LATTICE_BITS)).astype(np.int64)
    xi, yi = np.floor(x), np.floor(y)
    fx, fy = x - xi, y - yi
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    ix = (xi.astype(np.int64) + sx) & _LATTICE_MASK
    iy = (yi.astype(np.int64) + sy) & _LATTICE_MASK
    jx, jy = (ix + 1) & _LATTICE_MASK, (iy + 1) & _LATTICE_MASK
    t = _CORNERS
    bottom = t[ix, iy] + (t[jx, iy] - t[ix, iy]) * fx
    top = t[ix, jy] + (t[jx, jy] - t[ix, jy]) * fx
    return bottom + (top - bottom) * fy


def fbm(x: FloatArray, y: FloatArray, seed: int, octaves: int = 4) -> FloatArray:
    """Multi-octave value noise in [0, 1] (each octave twice the frequency, half the weight)."""
    total = np.zeros(np.shape(x))
    weight, norm = 1.0, 0.0
    for o in range(octaves):
        f = 2.0 ** o
        total += weight * value_noise(x * f + 17.3 * o, y * f - 9.1 * o, seed + 101 * o)
        norm += weight
        weight *= 0.5
    return total / norm


# --- colours ------------------------------------------------------------------------------

def hsv_to_rgb(h: float, s: float, v: float) -> RGB:
    """An HSV colour (all in [0, 1]) as 0-255 RGB."""
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    r, g, b = (int(np.rint(255 * np.clip(c, 0, 1))) for c in rgb)
    return r, g, b


def luminance(c: RGB) -> float:
    """Relative luminance in [0, 1] (Rec. 709 weights on the 0-255 values)."""
    return (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]) / 255.0


def contrasting(palette: list[RGB], against: RGB) -> RGB:
    """The palette colour of most luminance contrast to ``against``; black or white when no
    palette colour differs by 0.3."""
    best = max(palette, key=lambda c: abs(luminance(c) - luminance(against)))
    if abs(luminance(best) - luminance(against)) >= 0.3:
        return best
    return _BLACK if luminance(against) > 0.5 else _WHITE


def _palette(rng: np.random.Generator, n: int, dark: bool) -> list[RGB]:
    """``n`` colours: a dominant one (dark, or a light, mid or saturated one) and accents from
    a colour scheme round its hue, with white or black among them now and then."""
    h0 = float(rng.random())
    if dark:
        base = hsv_to_rgb(h0, rng.uniform(0.2, 0.9), rng.uniform(0.04, 0.11))
    elif rng.random() < 0.2:
        base = hsv_to_rgb(h0, rng.uniform(0.0, 0.12), rng.uniform(0.85, 0.96))
    else:
        base = hsv_to_rgb(h0, rng.uniform(0.4, 0.95), rng.uniform(0.45, 0.95))
    offsets = [(0.5, 0.08, 0.58), (1 / 3, 2 / 3, 0.5), (0.08, -0.08, 0.16),
               (0.42, 0.58, 0.0)][int(rng.integers(0, 4))]
    colours = [base]
    for i in range(1, n):
        r = rng.random()
        if r < 0.18:
            colours.append(_WHITE)
        elif r < 0.3:
            colours.append(_BLACK)
        else:
            hue = (h0 + offsets[i % 3] + rng.normal(0, 0.03)) % 1.0
            colours.append(hsv_to_rgb(hue, rng.uniform(0.5, 1.0), rng.uniform(0.35, 1.0)))
    return colours


def _other(rng: np.random.Generator, palette: list[RGB], not_this: RGB) -> RGB:
    choices = [c for c in palette if c != not_this] or [contrasting(palette, not_this)]
    return choices[int(rng.integers(0, len(choices)))]


# --- designs ------------------------------------------------------------------------------

def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31))


def _bands(rng: np.random.Generator, palette: list[RGB], bg: RGB) -> list[Element]:
    out = []
    for _ in range(int(rng.integers(1, 4))):
        t0 = float(rng.uniform(0.0, 0.85))
        height = float(rng.uniform(0.04, 0.3))
        wave = float(rng.uniform(0.02, 0.1)) if rng.random() < 0.35 else 0.0
        out.append(Element('band', (_other(rng, palette, bg),), (0.0, t0, 1.0, t0 + height),
                           angle=wave, seed=_seed(rng)))
    return out


def _logo(rng: np.random.Generator, palette: list[RGB], bg: RGB, centre: tuple[float, float],
          ) -> list[Element]:
    kind = ('disc', 'ring', 'burst', 'disc')[int(rng.integers(0, 4))]
    radius = float(rng.uniform(0.1, 0.3))
    aspect = float(rng.uniform(1.0, 1.8)) if rng.random() < 0.4 else 1.0
    ink = _other(rng, palette, bg)
    box = (centre[0], centre[1], radius, aspect)
    angle = float(rng.uniform(0.2, 0.45)) if kind == 'ring' else float(rng.integers(5, 13))
    out = [Element(kind, (ink,), box, angle=angle, seed=_seed(rng))]
    if rng.random() < 0.5:
        inner = (centre[0], centre[1], radius * float(rng.uniform(0.3, 0.6)), aspect)
        out.append(Element('disc', (contrasting(palette, ink),), inner))
    return out


def _text_block(rng: np.random.Generator, palette: list[RGB], bg: RGB, *, big: bool,
                region: tuple[float, float, float, float]) -> Element:
    s0, t0, s1, t1 = region
    glyph = float(rng.uniform(0.01, 0.03)) if big else float(rng.uniform(0.003, 0.006))
    kind = 'text' if big or rng.random() < 0.5 else 'smallprint'
    return Element(kind, (contrasting(palette, bg),), (s0, t0, s1, t1), scale_m=glyph,
                   seed=_seed(rng))


def _region(rng: np.random.Generator, width: tuple[float, float], height: tuple[float, float],
            ) -> tuple[float, float, float, float]:
    w, h = rng.uniform(*width), rng.uniform(*height)
    s0, t0 = rng.uniform(0.04, max(0.05, 0.96 - w)), rng.uniform(0.04, max(0.05, 0.96 - h))
    return float(s0), float(t0), float(min(s0 + w, 0.97)), float(min(t0 + h, 0.97))


def _background(rng: np.random.Generator, palette: list[RGB]) -> list[Element]:
    bg = palette[0]
    r = rng.random()
    if r < 0.22 and len(palette) >= 2:
        return [Element('gradient', (bg, palette[1]), angle=float(rng.integers(0, 2)))]
    if r < 0.34 and len(palette) >= 3:
        return [Element('photo', (bg, palette[1], palette[2]), scale_m=float(
            rng.uniform(0.015, 0.05)), seed=_seed(rng))]
    return [Element('fill', (bg,))]


def _main_design(rng: np.random.Generator, palette: list[RGB], *, wrapped: bool,
                 ) -> list[Element]:
    """Front of a box or label of a round object: background, bands, stripes, a photo,
    logos and lettering (twice round a wrapped label, front and back)."""
    bg = palette[0]
    els = _background(rng, palette) + _bands(rng, palette, bg)
    if rng.random() < 0.25:
        box = _region(rng, (0.3, 0.9), (0.1, 0.35))
        els.append(Element('stripes', (_other(rng, palette, bg),), box,
                           scale_m=float(rng.uniform(0.006, 0.02)),
                           angle=float(rng.uniform(0, np.pi))))
    if rng.random() < 0.5:
        box = _region(rng, (0.25, 0.5) if not wrapped else (0.12, 0.25), (0.25, 0.5))
        colours = (_other(rng, palette, bg), _other(rng, palette, bg), _WHITE)
        els.append(Element('photo', colours, box, scale_m=float(rng.uniform(0.008, 0.03)),
                           seed=_seed(rng)))
    fronts = (0.2, 0.7) if wrapped else (0.5,)
    for s_front in fronts:
        span = 0.3 if wrapped else 0.85
        lo = max(0.03, s_front - span / 2)
        if rng.random() < 0.85:
            els += _logo(rng, palette, bg, (float(s_front + rng.uniform(-0.08, 0.08) * span),
                                            float(rng.uniform(0.35, 0.75))))
        t0 = float(rng.uniform(0.55, 0.8))
        els.append(_text_block(rng, palette, bg, big=True,
                               region=(lo, t0, lo + span, min(t0 + 0.25, 0.97))))
        for _ in range(int(rng.integers(1, 3))):
            t_lo = float(rng.uniform(0.05, 0.35))
            els.append(_text_block(rng, palette, bg, big=False,
                                   region=(lo, t_lo, lo + span * float(rng.uniform(0.4, 1.0)),
                                           t_lo + float(rng.uniform(0.06, 0.2)))))
    return els


def _side_design(rng: np.random.Generator, palette: list[RGB], main: list[Element],
                 ) -> list[Element]:
    """Smaller side faces of a box: the main background and bands, small print, a bar code."""
    els = [e for e in main if e.kind in ('fill', 'gradient', 'band')] or [
        Element('fill', (palette[0],))]
    els.append(_text_block(rng, palette, palette[0], big=False,
                           region=(0.1, 0.45, 0.9, float(rng.uniform(0.6, 0.9)))))
    if rng.random() < 0.5:
        s0, t0 = float(rng.uniform(0.1, 0.45)), float(rng.uniform(0.06, 0.2))
        els.append(Element('barcode', (_BLACK, _WHITE), (s0, t0, s0 + 0.45, t0 + 0.2),
                           scale_m=0.0008, seed=_seed(rng)))
    return els


def _top_design(rng: np.random.Generator, palette: list[RGB]) -> list[Element]:
    bg = palette[int(rng.integers(0, min(2, len(palette))))]
    els = [Element('fill', (bg,))]
    if rng.random() < 0.5:
        els.append(_text_block(rng, palette, bg, big=rng.random() < 0.5,
                               region=_region(rng, (0.4, 0.8), (0.15, 0.4))))
    return els


def _decor_design(rng: np.random.Generator, palette: list[RGB]) -> list[Element]:
    """Outer wall of a bowl: bands near the rim, stripes or dots, no lettering."""
    bg = palette[0]
    els = [Element('fill', (bg,))]
    t_band = float(rng.uniform(0.7, 0.85))
    els.append(Element('band', (_other(rng, palette, bg),), (0.0, t_band, 1.0, t_band + 0.08)))
    pick = rng.random()
    ink = _other(rng, palette, bg)
    if pick < 0.4:
        els.append(Element('dots', (ink,), (0.0, 0.25, 1.0, 0.65),
                           scale_m=float(rng.uniform(0.012, 0.025)), angle=0.3))
    elif pick < 0.75:
        els.append(Element('stripes', (ink,), (0.0, 0.15, 1.0, 0.65),
                           scale_m=float(rng.uniform(0.01, 0.025)),
                           angle=float(rng.uniform(0.3, 1.3))))
    else:
        els.append(Element('photo', (bg, ink, contrasting(palette, bg)), (0.0, 0.1, 1.0, 0.68),
                           scale_m=float(rng.uniform(0.01, 0.03)), seed=_seed(rng)))
    return els


def _part_colours(rng: np.random.Generator, kind: str, palette: list[RGB]) -> tuple[RGB, ...]:
    """Colours of the unprinted parts: caps and lids of another colour or metal, white or
    coloured insides of bowls and mugs, a bottle's cap."""
    base = palette[0]
    metal = hsv_to_rgb(0.6, rng.uniform(0.0, 0.08), rng.uniform(0.6, 0.8))
    accent = palette[int(rng.integers(1, len(palette)))] if len(palette) > 1 else metal
    parts = [base] * N_PARTS
    if kind == 'cylinder':
        lid = metal if rng.random() < 0.5 else accent
        parts[PART_TOP] = parts[PART_BOTTOM] = lid
        parts[PART_SIDE] = metal if rng.random() < 0.5 else base
    elif kind in ('bowl', 'mug'):
        inner = _WHITE if rng.random() < 0.55 else base
        parts[PART_INNER] = parts[PART_RIM] = inner
        if kind == 'bowl' and rng.random() < 0.5:
            parts[PART_BOTTOM] = hsv_to_rgb(0.09, 0.25, 0.75)
    elif kind == 'bottle':
        parts[PART_CAP] = accent if rng.random() < 0.6 else metal
        parts[PART_NECK] = base
    parts[PART_HANDLE] = base
    return tuple(parts)


def _glass(rng: np.random.Generator, dark: bool) -> RGB:
    """Colour of a bottle's body: dark green or brown glass when dark, else green, amber,
    pale blue glass or a plastic colour."""
    if dark:
        return hsv_to_rgb((0.3, 0.08)[int(rng.integers(0, 2))], rng.uniform(0.5, 0.9),
                          rng.uniform(0.05, 0.11))
    pick = int(rng.integers(0, 4))
    if pick == 0:
        return hsv_to_rgb(0.33, rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.6))
    if pick == 1:
        return hsv_to_rgb(0.08, rng.uniform(0.6, 0.9), rng.uniform(0.35, 0.6))
    if pick == 2:
        return hsv_to_rgb(0.55, rng.uniform(0.05, 0.2), rng.uniform(0.75, 0.9))
    return hsv_to_rgb(float(rng.random()), rng.uniform(0.5, 0.95), rng.uniform(0.5, 0.95))


def _label_span(rng: np.random.Generator, kind: str) -> tuple[float, float]:
    if kind == 'cylinder':
        if rng.random() < 0.5:
            return 0.0, 1.0
        return float(rng.uniform(0.03, 0.15)), float(rng.uniform(0.85, 0.97))
    if kind == 'bottle':
        return float(rng.uniform(0.06, 0.14)), float(rng.uniform(0.38, 0.52))
    if kind == 'mug':
        return float(rng.uniform(0.12, 0.25)), float(rng.uniform(0.75, 0.9))
    return 0.0, 1.0


def draw_artwork(rng: np.random.Generator, kind: str, cfg: ArtworkConfig) -> Artwork:
    """The look of one object of ``kind`` (``cuboid``, ``cylinder``, ``bowl``, ``mug`` or
    ``bottle``), drawn from ``rng``."""
    printed = bool(rng.random() < cfg.printed_share)
    dark = bool(rng.random() < cfg.dark_share)
    glossy_p = cfg.glossy_share if kind in ('cuboid', 'cylinder') else 2 * cfg.glossy_share
    glossy = bool(rng.random() < min(glossy_p, 1.0))
    lo, hi = cfg.colours
    n = int(rng.integers(lo, hi + 1)) if printed else 2
    palette = _palette(rng, n, dark and kind != 'bottle')
    parts = _part_colours(rng, kind, palette)
    base = palette[0]
    if kind == 'bottle':
        base = _glass(rng, dark)
        parts = tuple(base if i in (PART_SIDE, PART_NECK, PART_BOTTOM) else c
                      for i, c in enumerate(parts))
    main: list[Element] = []
    side: list[Element] = []
    top: list[Element] = []
    if printed and kind == 'bowl':
        main = _decor_design(rng, palette)
    elif printed:
        main = _main_design(rng, palette, wrapped=kind != 'cuboid')
        if kind == 'cuboid':
            side = _side_design(rng, palette, main)
            top = _top_design(rng, palette)
    label = _label_span(rng, kind)
    gloss = float(rng.uniform(*cfg.specular)) if glossy else 0.0
    shininess = float(rng.uniform(*cfg.shininess))
    return Artwork('printed' if printed else 'plain', base, parts, tuple(main),
                   tuple(side), tuple(top), label, gloss, shininess)


# --- painting -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Panel:
    """Surface coordinates of N points on one kind of panel.

    Attributes:
        s: (N,) horizontal share of the panel, left to right seen from outside.
        t: (N,) vertical share, bottom to top.
        width: (N,) panel width (m).
        height: (N,) panel height (m).
    """

    s: FloatArray
    t: FloatArray
    width: FloatArray
    height: FloatArray

    def take(self, sel: NDArray[np.bool_]) -> Panel:
        """The points where ``sel`` holds."""
        return Panel(self.s[sel], self.t[sel], self.width[sel], self.height[sel])


def _rgb(c: RGB) -> FloatArray:
    return np.asarray(c, dtype=np.float64) / 255.0


def _in_box(p: Panel, box: tuple[float, float, float, float]) -> NDArray[np.bool_]:
    s0, t0, s1, t1 = box
    return (p.s >= s0) & (p.s <= s1) & (p.t >= t0) & (p.t <= t1)


def _glyphs(p: Panel, el: Element, *, bars: bool) -> NDArray[np.bool_]:
    """Rows of glyph-like marks (seven-segment strokes, a stem and a diagonal picked per
    glyph by hash), or of small rectangles (``bars``), left-aligned in ``el.box``."""
    s0, t0, s1, t1 = el.box
    g = np.minimum(el.scale_m, 0.3 * (t1 - t0) * p.height)
    x = (p.s - s0) * p.width
    y = (t1 - p.t) * p.height
    pitch_y, pitch_x, glyph_w = 1.5 * g, 0.8 * g, 0.62 * g
    row = np.floor(y / pitch_y).astype(np.int64)
    col = np.floor(x / pitch_x).astype(np.int64)
    gx = (x - col * pitch_x) / glyph_w
    gy = 1.0 - (y - row * pitch_y) / g
    length = (0.45 + 0.55 * hash_unit(el.seed, row)) * (s1 - s0) * p.width
    inside = (gx < 1.0) & (gy >= 0.0) & (x <= length) & _in_box(p, el.box)
    inside &= hash_unit(el.seed + 1, row, col) >= 0.16
    if bars:
        return inside & (gy < 0.72)
    bits = (hash_unit(el.seed + 2, row, col) * 512).astype(np.int64) | 0b000000101
    w = 0.2
    strokes = (gy > 1 - w, np.abs(gy - 0.5) < w / 2, gy < w, (gx < w) & (gy > 0.5),
               (gx < w) & (gy <= 0.5), (gx > 1 - w) & (gy > 0.5), (gx > 1 - w) & (gy <= 0.5),
               np.abs(gx - 0.5) < w / 2, np.abs(gx - gy) < 0.7 * w)
    on = np.zeros(p.s.shape, dtype=bool)
    for k, stroke in enumerate(strokes):
        on |= stroke & ((bits >> k) & 1).astype(bool)
    return inside & on


def _logo_mask(p: Panel, el: Element) -> NDArray[np.bool_]:
    cs, ct, radius, aspect = el.box
    r = radius * p.height
    dx = (p.s - cs) * p.width / (r * aspect)
    dy = (p.t - ct) * p.height / r
    d = np.hypot(dx, dy)
    if el.kind == 'ring':
        return (d <= 1.0) & (d >= 1.0 - el.angle)
    if el.kind == 'burst':
        rays = max(int(el.angle), 3)
        sector = np.mod(np.arctan2(dy, dx) * rays / (2 * np.pi), 1.0)
        return (d <= 1.0) & ((sector < 0.5) | (d < 0.35))
    return d <= 1.0


def _element(p: Panel, el: Element) -> tuple[NDArray[np.bool_], FloatArray]:
    """Where an element inks the panel and with what colour ((N,) mask, (N, 3) or (3,))."""
    ink = _rgb(el.colors[0])
    if el.kind == 'fill':
        return _in_box(p, el.box), ink
    if el.kind == 'gradient':
        s0, t0, s1, t1 = el.box
        w = (p.s - s0) / (s1 - s0) if el.angle else (p.t - t0) / (t1 - t0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        return _in_box(p, el.box), ink * (1 - w) + _rgb(el.colors[1]) * w
    if el.kind == 'photo':
        return _in_box(p, el.box), _photo(p, el)
    if el.kind == 'band':
        s0, t0, s1, t1 = el.box
        wave = el.angle * np.sin(2 * np.pi * (p.s * 2 + (el.seed % 97) / 97))
        return (p.t >= t0 + wave) & (p.t <= t1 + wave) & (p.s >= s0) & (p.s <= s1), ink
    if el.kind == 'stripes':
        q = (p.s * p.width * np.cos(el.angle) + p.t * p.height * np.sin(el.angle)) / el.scale_m
        return _in_box(p, el.box) & (np.mod(q, 1.0) < 0.5), ink
    if el.kind == 'dots':
        u, v = p.s * p.width / el.scale_m, p.t * p.height / el.scale_m
        d = np.hypot(np.mod(u, 1.0) - 0.5, np.mod(v, 1.0) - 0.5)
        return _in_box(p, el.box) & (d < el.angle), ink
    if el.kind in ('text', 'smallprint'):
        return _glyphs(p, el, bars=el.kind == 'smallprint'), ink
    if el.kind == 'barcode':
        s0, t0, s1, t1 = el.box
        module = np.floor((p.s - s0) * p.width / el.scale_m).astype(np.int64)
        width = (s1 - s0) * p.width / el.scale_m
        quiet = (module >= 6) & (module < width - 6)
        bar = quiet & (hash_unit(el.seed, module) < 0.5)
        colour = np.where(bar[:, None], ink, _rgb(el.colors[1]))
        return _in_box(p, el.box), colour
    return _logo_mask(p, el), ink


def _photo(p: Panel, el: Element) -> FloatArray:
    """Photographic-like content: multi-octave value noise mapped through the colours, with
    a sharper second layer for shapes within the picture."""
    u, v = p.s * p.width / el.scale_m, p.t * p.height / el.scale_m
    n = fbm(u, v, el.seed, octaves=5)
    n = np.clip((n - 0.25) / 0.5, 0.0, 1.0)[:, None]
    c = [_rgb(c) for c in el.colors]
    first = c[0] * (1 - n) + c[1] * n
    shapes = fbm(u * 0.5 + 3.1, v * 0.5 - 1.7, el.seed + 7, octaves=3)
    blend = np.clip((shapes - 0.55) / 0.05, 0.0, 1.0)[:, None]
    return first * (1 - blend) + c[-1] * blend * (0.8 + 0.2 * n)


def paint_panel(design: tuple[Element, ...], p: Panel, background: RGB) -> FloatArray:
    """(N, 3) albedo in [0, 1] of a panel: ``background``, then each element in order."""
    out = np.broadcast_to(_rgb(background), (p.s.size, 3)).copy()
    for el in design:
        mask, colour = _element(p, el)
        if not mask.any():
            continue
        out[mask] = colour[mask] if np.ndim(colour) == 2 else colour
    return out


def box_panels(size: tuple[float, ...], local: FloatArray,
               ) -> tuple[NDArray[np.int8], NDArray[np.int8], Panel]:
    """Part (``PART_SIDE``, ``PART_TOP`` or ``PART_BOTTOM``), panel kind and coordinates of
    (N, 3) points on a box of extents ``size`` (object frame)."""
    half = np.asarray(size[:3], dtype=np.float64) / 2
    ratio = np.abs(local) / half
    axis = np.argmax(ratio, axis=1)
    sign = np.sign(local[np.arange(local.shape[0]), axis])
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    s = np.select([(axis == 0) & (sign > 0), axis == 0, (axis == 1) & (sign > 0), axis == 1],
                  [(y + half[1]) / (2 * half[1]), (half[1] - y) / (2 * half[1]),
                   (half[0] - x) / (2 * half[0]), (x + half[0]) / (2 * half[0])],
                  (x + half[0]) / (2 * half[0]))
    t = np.where(axis == 2, (y + half[1]) / (2 * half[1]), (z + half[2]) / (2 * half[2]))
    width = np.where(axis == 0, 2 * half[1], 2 * half[0])
    height = np.where(axis == 2, 2 * half[1], 2 * half[2])
    part = np.where(axis < 2, PART_SIDE, np.where(sign > 0, PART_TOP, PART_BOTTOM))
    larger = 0 if half[0] >= half[1] else 1
    panel = np.where(axis == 2, PANEL_TOP, np.where(axis == 1 - larger, PANEL_MAIN, PANEL_SIDE))
    return part.astype(np.int8), panel.astype(np.int8), Panel(s, t, width, height)


def round_panels(size: tuple[float, ...], local: FloatArray, part: NDArray[np.int8],
                 label: tuple[float, float]) -> tuple[NDArray[np.int8], Panel]:
    """Panel kind (``PANEL_MAIN`` on the label, else ``PANEL_NONE``) and label coordinates of
    (N, 3) points on a round object of (radius, height) ``size``."""
    radius, height = float(size[0]), float(size[1])
    phi = np.arctan2(local[:, 1], local[:, 0])
    s = (phi + np.pi) / (2 * np.pi)
    t_full = local[:, 2] / height + 0.5
    lo, hi = label
    t = (t_full - lo) / max(hi - lo, 1e-6)
    on_label = (part == PART_SIDE) & (t >= 0.0) & (t <= 1.0)
    n = local.shape[0]
    panel = np.where(on_label, PANEL_MAIN, PANEL_NONE).astype(np.int8)
    return panel, Panel(s, t, np.full(n, 2 * np.pi * radius), np.full(n, (hi - lo) * height))


def paint(art: Artwork, kind: str, size: tuple[float, ...], local: FloatArray,
          part: NDArray[np.int8]) -> FloatArray:
    """(N, 3) albedo in [0, 1] of (N, 3) object-frame points with their part codes (a box's
    parts are found here from the points)."""
    if kind == 'cuboid':
        part, panel, coords = box_panels(size, local)
    else:
        panel, coords = round_panels(size, local, part, art.label)
    out = np.asarray([_rgb(c) for c in art.parts])[part]
    designs = {PANEL_MAIN: art.main, PANEL_SIDE: art.side, PANEL_TOP: art.top}
    for code, design in designs.items():
        sel = panel == code
        if design and sel.any():
            out[sel] = paint_panel(design, coords.take(sel), art.base)
    return out


# --- room textures --------------------------------------------------------------------------

def room_albedo(finish: str, color: RGB, local: FloatArray, seed: int, contrast: float,
                ) -> FloatArray:
    """(N, 3) albedo in [0, 1] of (N, 3) points (box frame) of a room surface.

    ``wood``: planks along y with their own tone, dark seams and a warped grain; ``carpet``:
    fine fibre noise over a mottled pile; ``concrete``: multi-octave blotches, pores and
    joints every 1.2 m; ``paint``: faint large-scale unevenness; ``metal``: nearly even.
    """
    x, y = local[:, 0], local[:, 1]
    base = _rgb(color)
    k = contrast
    if finish == 'wood':
        plank = np.floor(x / 0.14).astype(np.int64)
        tone = 1.0 + 0.2 * k * (hash_unit(seed, plank) - 0.5)
        offset = 0.37 * hash_unit(seed + 1, plank)
        streak = fbm(x / 0.004, y / 0.15 + offset * 40, seed + 2, octaves=3) - 0.5
        figure = np.sin(2 * np.pi * (x + 0.02 * value_noise(x / 0.03, y / 0.3, seed + 3))
                        / 0.025 + 20 * offset)
        seam = np.mod(x, 0.14) < 0.0025
        shade = tone * (1.0 + k * (0.3 * streak + 0.05 * figure))
        shade = np.where(seam, 0.55, shade)
        return np.clip(base[None] * shade[:, None], 0, 1)
    if finish == 'carpet':
        fibre = hash_unit(seed, np.floor(x / 0.002).astype(np.int64),
                          np.floor(y / 0.002).astype(np.int64)) - 0.5
        pile = fbm(x / 0.06, y / 0.06, seed + 3, octaves=3) - 0.5
        shade = 1.0 + k * (0.35 * fibre + 0.3 * pile)
        return np.clip(base[None] * shade[:, None], 0, 1)
    if finish == 'concrete':
        blotch = fbm(x / 0.12, y / 0.12, seed, octaves=4) - 0.5
        pores = hash_unit(seed + 5, np.floor(x / 0.003).astype(np.int64),
                          np.floor(y / 0.003).astype(np.int64)) > 0.985
        joint = (np.mod(x, 1.2) < 0.006) | (np.mod(y, 1.2) < 0.006)
        shade = 1.0 + k * 0.45 * blotch
        shade = np.where(pores, shade * 0.6, shade)
        shade = np.where(joint, 0.5, shade)
        return np.clip(base[None] * shade[:, None], 0, 1)
    if finish == 'paint':
        z = local[:, 2]
        shade = 1.0 + k * (0.07 * (fbm(y / 0.5, z / 0.5, seed, octaves=3) - 0.5)
                           + 0.03 * (hash_unit(seed + 1, np.floor(y / 0.004).astype(np.int64),
                                               np.floor(z / 0.004).astype(np.int64)) - 0.5))
        return np.clip(base[None] * shade[:, None], 0, 1)
    shade = 1.0 + k * 0.04 * (fbm(x / 0.02, y / 0.02, seed, octaves=2) - 0.5)
    return np.clip(base[None] * shade[:, None], 0, 1)


FINISH_GLOSS = {'wood': (0.12, 30.0), 'carpet': (0.0, 10.0), 'concrete': (0.04, 12.0),
                'paint': (0.03, 8.0), 'metal': (0.35, 60.0)}
"""(specular strength, shininess) of each room finish."""
