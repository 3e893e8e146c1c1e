"""The per-scene matching report: the figure to look at when a match goes wrong.

Top left: every track's differential profile Delta s_x(t); bottom left: every tag's
Delta s_y(t) (paper III-B), matched pairs in the same colour and unmatched ones in grey, with
the informative instants (w(t) = 1) shaded. Right: the reward matrix r (paper eq. reward),
or its normalised form when given, as a heat map with the chosen assignment outlined. Drawn
with matplotlib's Agg canvas only (no pyplot, no window).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rf_annotate_core.errors import ConfigError, OutputError

DPI = 150
_GREY = '#9a9a9a'
_SHADE = '#ffe9a8'
_MM_PER_M = 1000.0
_MAX_ANNOTATED_CELLS = 120


def _pair_indices(pairs: Sequence[Any]) -> list[tuple[int, int]]:
    out = []
    for p in pairs:
        if hasattr(p, 'track_index'):
            out.append((int(p.track_index), int(p.tag_index)))
        else:
            out.append((int(p[0]), int(p[1])))
    return out


def short_epc(epc: str, keep: int = 6) -> str:
    """An EPC shortened to its last ``keep`` characters for labels."""
    return epc if len(epc) <= keep + 2 else f'..{epc[-keep:]}'


def _check(dsx: NDArray[np.float64], dsy: NDArray[np.float64], w: NDArray[np.float64],
           r: NDArray[np.float64], stamps: NDArray[np.int64], n_tracks: int, n_tags: int,
           ) -> None:
    n = max(stamps.size - 1, 0)
    expected = {'delta_s_x': (dsx.shape, (n_tracks, n)), 'delta_s_y': (dsy.shape, (n_tags, n)),
                'w': (w.shape, (n,)), 'reward': (r.shape, (n_tracks, n_tags))}
    for name, (got, want) in expected.items():
        if tuple(got) != want:
            msg = f'write_scene_report: {name} has shape {tuple(got)}, expected {want}'
            raise ConfigError(msg)


def _as_2d(a: ArrayLike, rows: int, cols: int) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=np.float64)
    return np.zeros((rows, cols)) if arr.size == 0 else arr


def _shade_weights(ax: Any, t_edges: NDArray[np.float64], w: NDArray[np.float64]) -> None:
    on = np.concatenate([[False], w > 0, [False]])
    starts = np.flatnonzero(on[1:] & ~on[:-1])
    stops = np.flatnonzero(~on[1:] & on[:-1])
    for k, (a, b) in enumerate(zip(starts.tolist(), stops.tolist(), strict=True)):
        ax.axvspan(t_edges[a], t_edges[b], color=_SHADE, lw=0, zorder=0,
                   label='w(t) = 1' if k == 0 else None)


def _colours(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps['tab10' if n <= 10 else 'tab20']
    return [cmap(i % cmap.N) for i in range(n)]


def _profile_axes(ax: Any, t_mid: NDArray[np.float64], profiles: NDArray[np.float64],
                  names: list[str], colour_of: dict[int, Any], marker: str) -> None:
    for i, name in enumerate(names):
        matched = i in colour_of
        ax.plot(t_mid, profiles[i] * _MM_PER_M, marker + '-', ms=2.5,
                lw=1.4 if matched else 0.8, color=colour_of.get(i, _GREY),
                alpha=1.0 if matched else 0.6, label=name, zorder=3 if matched else 2)
    ax.axhline(0.0, color='black', lw=0.5, zorder=1)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='upper right', fontsize=7, framealpha=0.85,
              ncol=max(1, int(np.ceil((len(names) + 1) / 10))))


def _cell_text(raw: float, norm: float | None) -> str:
    return f'{raw:.3g}' if norm is None else f'{norm:.2f}\n({raw:.3g})'


def reward_gaps(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, M) how far each pair's reward stands below the best track of its tag (column): 0
    for a tag's best track, negative for the others, NaN where the reward is not finite.
    Rewards of different tags differ in scale (a tag read more often sums more instants), so
    the heat map colours these rather than the rewards: each column then shows which track its
    tag prefers, and by how much."""
    finite = np.where(np.isfinite(r), r, np.nan)
    has = np.isfinite(finite).any(axis=0)
    best = np.full(r.shape[1], np.nan)
    best[has] = np.nanmax(finite[:, has], axis=0)
    return finite - best[None, :]


def _gap_scale(gaps: NDArray[np.float64]) -> float:
    """The gap at which the heat map's colour saturates: twice the median of the gaps below
    the best (a tag's clear second choices stay apart from its hopeless ones)."""
    below = -gaps[np.isfinite(gaps) & (gaps < 0)]
    return float(2.0 * np.median(below)) if below.size else 1.0


def _heat_map(fig: Any, ax: Any, r: NDArray[np.float64], norm: NDArray[np.float64] | None,
              pairs: list[tuple[int, int]], track_names: list[str], tag_names: list[str],
              ) -> None:
    from matplotlib.patches import Rectangle

    if r.size == 0:
        ax.text(0.5, 0.5, 'no tracks or no tags:\nnothing to match', ha='center', va='center',
                transform=ax.transAxes)
        ax.set_axis_off()
        return
    shown = r if norm is None else norm
    gaps = reward_gaps(r)
    scale = _gap_scale(gaps)
    image = ax.imshow(gaps, cmap='viridis', aspect='auto', interpolation='nearest',
                      vmin=-scale, vmax=0.0)
    fig.colorbar(image, ax=ax, fraction=0.05, pad=0.02,
                 label="raw reward below the tag's best track (0: its best)")
    ax.set_xticks(range(len(tag_names)), tag_names, rotation=60, ha='right', fontsize=7)
    ax.set_yticks(range(len(track_names)), track_names, fontsize=7)
    ax.set_xlabel('tag (EPC)')
    ax.set_ylabel('track')
    if r.size <= _MAX_ANNOTATED_CELLS:
        for (i, j), v in np.ndenumerate(shown):
            text = _cell_text(float(r[i, j]), None if norm is None else float(v))
            dark = not np.isfinite(gaps[i, j]) or gaps[i, j] < -scale / 2
            ax.text(j, i, text, ha='center', va='center', fontsize=8 if r.size <= 30 else 6,
                    color='white' if dark else 'black')
    for i, j in pairs:
        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec='red', lw=2.0))
    what = 'reward' if norm is None else 'normalised reward (raw reward r)'
    ax.set_title(f"cells: {what}; colour: below the tag's best track;\n"
                 'chosen assignment outlined in red', fontsize=9)


def write_scene_report(path_png: str | Path, *, frame_stamps_ns: ArrayLike,
                       delta_s_x: ArrayLike, delta_s_y: ArrayLike, w: ArrayLike,
                       reward: ArrayLike, pairs: Sequence[Any], track_ids: Sequence[int],
                       epcs: Sequence[str], normalised: ArrayLike | None = None,
                       title: str = '') -> Path:
    """Draw the matching report of one scene into a PNG (150 dpi).

    Args:
        path_png: Where to write (parent directories are created).
        frame_stamps_ns: (T,) frame stamps (ns).
        delta_s_x: (K, T-1) differential track profiles (m).
        delta_s_y: (M, T-1) differential tag profiles (m), NaN where missing.
        w: (T-1,) weights w(t).
        reward: (K, M) reward matrix.
        pairs: Chosen assignments: objects with ``track_index`` and ``tag_index`` (e.g.
            :class:`rf_annotate_core.matching.Assignment`) or (track_index, tag_index) pairs.
        track_ids: K track ids, for labels.
        epcs: M EPCs, for labels.
        normalised: Optional (K, M) normalised rewards (e.g.
            ``MatchResult.normalised_matrix``); when given, the heat map shows them (they
            compare tags with different amounts of data) with the raw reward in brackets.
        title: Optional heading (e.g. the recording's name).

    Returns:
        The written path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    stamps = np.asarray(frame_stamps_ns, dtype=np.int64)
    n = max(stamps.size - 1, 0)
    dsx = _as_2d(delta_s_x, len(track_ids), n)
    dsy = _as_2d(delta_s_y, len(epcs), n)
    weights = np.asarray(w, dtype=np.float64)
    r = _as_2d(reward, len(track_ids), len(epcs))
    norm = None if normalised is None else _as_2d(normalised, len(track_ids), len(epcs))
    _check(dsx, dsy, weights, r, stamps, len(track_ids), len(epcs))
    if norm is not None and norm.shape != r.shape:
        msg = f'write_scene_report: normalised has shape {norm.shape}, expected {r.shape}'
        raise ConfigError(msg)
    chosen = _pair_indices(pairs)
    colours = _colours(len(chosen))
    track_colour = {i: colours[k] for k, (i, _j) in enumerate(chosen)}
    tag_colour = {j: colours[k] for k, (_i, j) in enumerate(chosen)}
    partner_of_track = dict(chosen)
    partner_of_tag = {j: i for i, j in chosen}
    track_names = [f'track {tid}' + (f' -> {short_epc(epcs[partner_of_track[i]])}'
                                     if i in partner_of_track else ' (unmatched)')
                   for i, tid in enumerate(track_ids)]
    tag_names = [short_epc(e) + (f' -> track {track_ids[partner_of_tag[j]]}'
                                 if j in partner_of_tag else ' (unmatched)')
                 for j, e in enumerate(epcs)]
    t_edges = (stamps - (stamps[0] if stamps.size else 0)).astype(np.float64) / 1e9
    t_mid = (t_edges[:-1] + t_edges[1:]) / 2

    fig = Figure(figsize=(15.0, 8.5), dpi=DPI)
    FigureCanvasAgg(fig)
    # fixed margins (every label has a bounded length: short EPCs, track numbers), which
    # spares matplotlib's layout engine a dry run of the whole drawing
    grid = fig.add_gridspec(2, 2, width_ratios=(2.1, 1.0), left=0.07, right=0.935,
                            bottom=0.105, top=0.93, wspace=0.16, hspace=0.14)
    ax_x = fig.add_subplot(grid[0, 0])
    ax_y = fig.add_subplot(grid[1, 0], sharex=ax_x, sharey=ax_x)
    for ax in (ax_x, ax_y):
        _shade_weights(ax, t_edges, weights)
    _profile_axes(ax_x, t_mid, dsx, track_names, track_colour, '')
    _profile_axes(ax_y, t_mid, dsy, tag_names, tag_colour, '.')
    ax_x.set_ylabel('track change of distance\nto antenna per frame (mm)')
    ax_y.set_ylabel('tag change of distance\nfrom phase per frame (mm)')
    ax_y.set_xlabel('time since first frame (s)')
    ax_x.set_title(f'differential spatial profiles; w(t) = 1 on {weights.mean():.0%} '
                   'of the instants (shaded)' if weights.size else 'no frame intervals',
                   fontsize=9)
    _heat_map(fig, fig.add_subplot(grid[:, 1]), r, norm, chosen,
              [f'track {t}' for t in track_ids], [short_epc(e) for e in epcs])
    fig.suptitle(title or 'RF-Annotate matching report', fontsize=11)
    return _save(fig, Path(path_png), 'Report')


def _save(fig: Any, out: Path, what: str) -> Path:
    """Write ``fig`` to ``out`` (parents created) as PNG; OutputError naming ``what``.

    The figure is opaque, so it is stored as RGB (its alpha is 255 everywhere) at zlib level 1:
    a 2250 x 1275 report in 64 ms instead of the 200 ms of matplotlib's RGBA at level 6, the
    file no larger (497 against 494 kB) and the same pixels."""
    from PIL import Image

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        Image.fromarray(np.ascontiguousarray(rgb)).save(out, format='PNG', compress_level=1,
                                                        dpi=(DPI, DPI))
    except OSError as err:
        msg = f'{what} {out} cannot be written ({err.strerror})'
        raise OutputError(msg) from err
    return out


FATE_COLOURS = {'right': '#3a9b3a', 'wrong_tag': '#d62728', 'other_object': '#ff7f0e',
                'untagged_track': '#7fb3d5', 'no_track': '#b0b0b0'}
"""Bar colour of each pixel fate (``rf_annotate_core.evaluation.PIXEL_FATES``)."""

_FATE_NAMES = {'right': 'own EPC', 'wrong_tag': 'another EPC on own track (matching)',
               'other_object': "another object's EPC (joined)",
               'untagged_track': 'unlabelled, on an untagged track',
               'no_track': 'unlabelled, on no track (segmentation, registration)'}


def write_pixel_figure(path_png: str | Path, rows: Sequence[tuple[str, Mapping[str, float]]],
                       title: str = '') -> Path:
    """Draw where the tagged objects' pixels went: one stacked bar per row (150 dpi).

    Args:
        path_png: Where to write (parent directories are created).
        rows: (label, shares) from top to bottom; shares hold ``px_<fate>`` for each fate of
            :data:`FATE_COLOURS` and ``px_spill_background`` / ``px_spill_objects`` (NaN or
            missing: an empty bar).
        title: Optional heading.

    Returns:
        The written path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not rows:
        msg = 'write_pixel_figure: no rows to draw'
        raise ConfigError(msg)
    height = 1.35 + 0.32 * len(rows)
    fig = Figure(figsize=(9.0, height), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.3, 0.5 / height, 0.58, 1.0 - 1.25 / height))
    y = np.arange(len(rows))[::-1].astype(np.float64)
    widths = np.array([[_share(shares, fate) for fate in FATE_COLOURS] for _l, shares in rows])
    lefts = np.cumsum(widths, axis=1) - widths
    for f, (fate, colour) in enumerate(FATE_COLOURS.items()):
        ax.barh(y, widths[:, f], left=lefts[:, f], color=colour, height=0.7,
                label=_FATE_NAMES[fate])
    for k, (_label, shares) in enumerate(rows):
        spill = _share(shares, 'spill_background') + _share(shares, 'spill_objects')
        ax.text(1.02, y[k], f'{spill:.2f}', va='center', fontsize=7)
    ax.text(1.02, y[0] + 0.75, 'spill', fontsize=7)
    ax.set_yticks(y, [label for label, _shares in rows], fontsize=7)
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("share of the tagged objects' pixels; spill: labelled pixels off their "
                  'object, as a share of the same', fontsize=7)
    ax.tick_params(axis='x', labelsize=7)
    ax.legend(loc='lower center', bbox_to_anchor=(0.4, 1.0), ncol=3, fontsize=6, frameon=False)
    fig.suptitle(title or 'Where the pixels of the tagged objects went', fontsize=9, y=0.995)
    return _save(fig, Path(path_png), 'Figure')


def _share(shares: Mapping[str, float], fate: str) -> float:
    value = float(shares.get(f'px_{fate}', float('nan')))
    return 0.0 if math.isnan(value) else value
