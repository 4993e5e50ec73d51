"""Image plots: before/after overlays (checkerboard, swipe, blend) and matches across two images."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..errors import InputError
from ._base import DisplayGrid, _equalize, _extent, _finish, _new_figure, _stretch, read_display


def _composite(ref: np.ndarray, mov: np.ndarray, mode: str, n_checks: int, swipe_at: float) -> np.ndarray:
    """RGB composite of two stretched H×W images (NaN = invalid, drawn black)."""
    h, w = ref.shape
    if mov.shape != ref.shape:  # arrays given directly with slightly different shapes
        hh, ww = min(h, mov.shape[0]), min(w, mov.shape[1])
        ref, mov, h, w = ref[:hh, :ww], mov[:hh, :ww], hh, ww
    r, m = np.nan_to_num(ref, nan=0.0), np.nan_to_num(mov, nan=0.0)
    if mode == "checkerboard":
        size = max(1, int(math.ceil(max(h, w) / float(n_checks))))
        yy, xx = np.mgrid[0:h, 0:w]
        use_mov = ((yy // size + xx // size) % 2).astype(bool)
        g = np.where(use_mov, m, r)
        rgb = np.stack([g, g, g], axis=-1)
        # tint the moving squares slightly so the two sources stay apart
        rgb[use_mov] *= np.array([0.84, 0.94, 1.0])
    elif mode == "swipe":
        cut = int(round(np.clip(swipe_at, 0.0, 1.0) * w))
        g = r.copy()
        g[:, cut:] = m[:, cut:]
        rgb = np.stack([g, g, g], axis=-1)
        rgb[:, cut:] *= np.array([0.84, 0.94, 1.0])
    elif mode == "blend":
        rgb = np.stack([m, r, m], axis=-1)
    else:
        raise ValueError(f"unknown overlay mode {mode!r}; use 'checkerboard', 'swipe' or 'blend'")
    return np.clip(rgb, 0.0, 1.0)


def _draw_overlay(ax, ref, mov, mode, n_checks, swipe_at, scale, title, offset=(0.0, 0.0), stretch="equalize"):
    if stretch not in ("equalize", "linear"):
        raise ValueError(f"unknown stretch {stretch!r}; use 'equalize' or 'linear'")
    f = _equalize if stretch == "equalize" else _stretch
    rgb = _composite(f(ref), f(mov), mode, n_checks, swipe_at)
    l, r, b, t = _extent(rgb.shape, scale)
    ox, oy = offset
    ax.imshow(rgb, extent=(l + ox, r + ox, b + oy, t + oy), interpolation="nearest")
    if mode == "swipe":
        x = np.clip(swipe_at, 0, 1) * rgb.shape[1] * scale - 0.5 + ox
        ax.axvline(x, color="#e41a1c", lw=1.5)
        box = dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.8, lw=0)
        y = oy + 0.03 * (b - t)
        ax.text(x, y, " moving \u2192", color="#e41a1c", va="top", ha="left", fontsize=8, bbox=box)
        ax.text(x, y, "\u2190 reference ", color="#e41a1c", va="top", ha="right", fontsize=8, bbox=box)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("column (px)")
    ax.set_ylabel("row (px)")


_MODE_HELP = {
    "checkerboard": "checkerboard: plain squares = reference, blue-tinted squares = {b}",
    "swipe": "swipe: left of the red line = reference, right = {b}",
    "blend": "blend: green = reference, magenta = {b}, grey where they agree",
}


def plot_overlay(
    reference,
    moving,
    aligned=None,
    *,
    mode: str | Sequence[str] = "checkerboard",
    n_checks: int = 8,
    swipe_at: float = 0.5,
    reference_band: int = 1,
    moving_band: int = 1,
    aligned_band: int | None = None,
    grid: DisplayGrid | None = None,
    window: Sequence[float] | None = None,
    stretch: str = "equalize",
    max_size: int = 800,
    title: str | None = None,
    path=None,
):
    """Before/after overlay: reference vs moving (before) and, when given, reference vs aligned (after).

    ``reference``/``moving``/``aligned``: raster paths or H×W arrays. Paths are read onto ``grid``
    (default: the reference raster's own grid, so the moving image appears with its current, possibly
    wrong, georeferencing) at most ``max_size`` px per side. Arrays must already share a grid.
    ``mode``: ``"checkerboard"`` (``n_checks`` squares along the longer side), ``"swipe"`` (left of
    ``swipe_at`` × width = reference), ``"blend"`` (green/magenta false colour) or a sequence of them
    (one row each). ``stretch``: ``"equalize"`` (default: each image rank-equalised, so that two
    radiometries look alike and only geometry differs) or ``"linear"`` (2-98 % percentile stretch).
    ``window`` = (col, row, width, height) zooms on part of the grid (paths only):
    a misregistration of a few pixels is easier to see at full resolution. Axes are in pixels of
    the grid (of the window's top-left corner when zoomed). Returns the Figure (one column for
    before, one for after).
    """
    modes = [mode] if isinstance(mode, str) else list(mode)
    if grid is None and not isinstance(reference, np.ndarray):
        grid = DisplayGrid.from_raster(reference)
    offset = (0.0, 0.0)
    if window is not None:
        if grid is None:
            raise InputError("window= needs raster paths (or grid=); crop arrays before plotting them")
        full = grid
        grid = grid.crop(window)
        offset = (round((grid.transform.c - full.transform.c) / full.transform.a),
                  round((grid.transform.f - full.transform.f) / full.transform.e))
    ref, scale = read_display(reference, band=reference_band, grid=grid, max_size=max_size)
    mov, _ = read_display(moving, band=moving_band, grid=grid, max_size=max_size)
    cols = [("before: reference vs moving", mov, "moving")]
    if aligned is not None:
        ali, _ = read_display(aligned, band=aligned_band or moving_band, grid=grid, max_size=max_size)
        cols.append(("after: reference vs aligned", ali, "aligned"))
    ar = ref.shape[0] / max(1, ref.shape[1])
    width = 4.6 * len(cols) if len(cols) > 1 else 5.6
    fig = _new_figure((width, (width / len(cols)) * ar * len(modes) + 1.0))
    axes = fig.subplots(len(modes), len(cols), squeeze=False)
    for i, md in enumerate(modes):
        for j, (ttl, other, name) in enumerate(cols):
            _draw_overlay(axes[i][j], ref, other, md, n_checks, swipe_at, scale, f"{ttl} ({md})", offset, stretch)
    fig.supxlabel("\n".join(_MODE_HELP[md].format(b="moving/aligned") for md in dict.fromkeys(modes)),
                  fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10, wrap=True)
    return _finish(fig, path)


def _match_arrays(matches, keypoints1=None, confidence=None):
    """(kpts0, kpts1, confidence) from a MatchResult, a GCPSet (moving, reference) or arrays."""
    if hasattr(matches, "keypoints0"):
        return matches.keypoints0, matches.keypoints1, matches.confidence
    if hasattr(matches, "mov_xy"):
        return matches.mov_xy, matches.ref_xy, matches.confidence
    k0 = np.asarray(matches, dtype=np.float64).reshape(-1, 2)
    if keypoints1 is None:
        raise ValueError("plot_matches needs keypoints1 when keypoints0 is an array")
    k1 = np.asarray(keypoints1, dtype=np.float64).reshape(-1, 2)
    return k0, k1, confidence


def plot_matches(
    image0,
    image1,
    matches,
    keypoints1=None,
    confidence=None,
    *,
    band0: int = 1,
    band1: int = 1,
    grid: DisplayGrid | None = None,
    max_lines: int = 400,
    max_size: int = 800,
    cmap: str = "viridis",
    labels: tuple[str, str] = ("image0 (moving)", "image1 (reference)"),
    title: str | None = None,
    seed: int = 0,
    path=None,
):
    """The two images side by side with one line per match, coloured by confidence.

    ``matches``: a :class:`~ufm_coreg.matching.base.MatchResult` (``keypoints0`` in ``image0``), a
    :class:`~ufm_coreg.geo.gcps.GCPSet` (``mov_xy`` in image0 = moving, ``ref_xy`` in image1 =
    reference) or an (N, 2) array ``keypoints0`` with ``keypoints1`` and ``confidence``.
    Keypoints are (x = column, y = row) pixels of the full-resolution images, or of ``grid`` when
    given: both raster paths are then read onto it (pass the work grid,
    ``DisplayGrid.from_dict(result.report["work_grid"])``, to draw a result's GCPs). At most
    ``max_lines`` matches are drawn (a seeded random subset; the title says how many). The match
    lines are one LineCollection, the figure's first collection.
    """
    from matplotlib.collections import LineCollection

    k0, k1, conf = _match_arrays(matches, keypoints1, confidence)
    k0, k1 = np.asarray(k0, float).reshape(-1, 2), np.asarray(k1, float).reshape(-1, 2)
    n = len(k0)
    conf = np.ones(n) if conf is None else np.asarray(conf, float).reshape(-1)
    if len(k1) != n or len(conf) != n:
        raise ValueError(f"keypoints0 ({n}), keypoints1 ({len(k1)}) and confidence ({len(conf)}) differ in length")
    sel = np.arange(n)
    if n > max_lines:
        sel = np.sort(np.random.default_rng(seed).choice(n, size=max_lines, replace=False))
    a0, s0 = read_display(image0, band=band0, grid=grid, max_size=max_size)
    a1, s1 = read_display(image1, band=band1, grid=grid, max_size=max_size)
    w0, h0 = a0.shape[1] * s0, a0.shape[0] * s0
    w1, h1 = a1.shape[1] * s1, a1.shape[0] * s1
    gap = 0.04 * max(w0, w1)
    off = w0 + gap
    fig = _new_figure((9.5, 8.0 * max(h0, h1) / (w0 + gap + w1) + 0.9))
    ax = fig.add_subplot()
    segs = np.stack([k0[sel], k1[sel] + [off, 0.0]], axis=1)
    lc = LineCollection(segs, cmap=cmap, linewidths=0.8, alpha=0.85)
    lc.set_array(conf[sel])
    lc.set_clim(0.0, 1.0)
    ax.add_collection(lc)
    ax.imshow(_stretch(a0), cmap="gray", extent=_extent(a0.shape, s0), vmin=0, vmax=1, zorder=0)
    l1, r1, b1, t1 = _extent(a1.shape, s1)
    ax.imshow(_stretch(a1), cmap="gray", extent=(l1 + off, r1 + off, b1, t1), vmin=0, vmax=1, zorder=0)
    ax.scatter(k0[sel, 0], k0[sel, 1], s=4, c=conf[sel], cmap=cmap, vmin=0, vmax=1, zorder=3)
    ax.scatter(k1[sel, 0] + off, k1[sel, 1], s=4, c=conf[sel], cmap=cmap, vmin=0, vmax=1, zorder=3)
    ax.set_xlim(-0.5, off + w1 - 0.5)
    ax.set_ylim(max(h0, h1) - 0.5, -0.5)
    ax.set_xticks([0.5 * w0, off + 0.5 * w1], list(labels))
    ax.set_ylabel("row (px)")
    cb = fig.colorbar(lc, ax=ax, shrink=0.8, pad=0.01)
    cb.set_label("match confidence")
    shown = f"{len(sel)} of {n} matches" if len(sel) < n else f"{n} matches"
    ax.set_title(f"{title + ': ' if title else ''}{shown}, coloured by confidence", fontsize=10)
    return _finish(fig, path)
