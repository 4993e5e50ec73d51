"""Map plots on the work grid: residual vectors at the GCPs and the per-tile success map."""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from ..errors import InputError
from ._base import DisplayGrid, _extent, _finish, _new_figure, _stretch, read_display

#: colours and legend labels of the per-tile statuses in :func:`plot_tile_map` (others: grey)
TILE_STATUS_COLOURS = {
    "ok": "#1a9850",
    "few_matches": "#fdae61",
    "rejected": "#7b3294",
    "no_matches": "#d73027",
    "failed": "#a50026",
    "skipped": "#bdbdbd",
    "not_selected": "#f0f0f0",
}
TILE_STATUS_LABELS = {
    "ok": "matched, GCPs kept",
    "few_matches": "too few matches",
    "rejected": "matched, all GCPs filtered out",
    "no_matches": "no matches",
    "failed": "matcher failed",
    "skipped": "skipped: too little valid data",
    "not_selected": "not selected (max tiles)",
}
_STATUS_ALIASES = {
    "matched": "ok", "success": "ok", "good": "ok", "used": "ok",
    "too_few": "few_matches", "too_few_matches": "few_matches", "few": "few_matches",
    "empty": "no_matches", "none": "no_matches", "no_match": "no_matches",
    "outliers": "rejected", "filtered": "rejected",
    "error": "failed",
    "nodata": "skipped", "no_data": "skipped", "invalid": "skipped", "low_valid": "skipped",
    "masked": "skipped", "pending": "not_selected",
}



def _nice(v: float) -> float:
    """1, 2 or 5 × 10^k closest below-or-at ``v`` (v > 0)."""
    e = math.floor(math.log10(v))
    for m in (5, 2, 1):
        if m * 10**e <= v:
            return m * 10**e
    return 10**e


def _residual_vectors(gcps, transform, residuals):
    """(positions, vectors, what) with positions = ref_xy and vectors = T(ref) - mov (or mov - ref)."""
    if hasattr(gcps, "ref_xy"):
        ref, mov = gcps.ref_xy, gcps.mov_xy
    elif isinstance(gcps, Mapping):
        ref = np.asarray(gcps["ref_xy"], float).reshape(-1, 2)
        mov = np.asarray(gcps["mov_xy"], float).reshape(-1, 2)
    else:
        ref, mov = np.asarray(gcps[0], float).reshape(-1, 2), np.asarray(gcps[1], float).reshape(-1, 2)
    if residuals is not None:
        return ref, np.asarray(residuals, float).reshape(-1, 2), "residual T(ref) \u2212 mov"
    if transform is not None:
        if isinstance(transform, Mapping):
            from ..geo.transforms import Transform

            transform = Transform.from_dict(transform)
        return ref, np.asarray(transform(ref), float) - mov, "residual T(ref) \u2212 mov"
    return ref, mov - ref, "displacement mov \u2212 ref"


def plot_residuals(
    gcps,
    transform=None,
    *,
    residuals=None,
    inliers=None,
    background=None,
    background_band: int = 1,
    grid: DisplayGrid | None = None,
    exaggeration: float | None = None,
    max_size: int = 800,
    title: str | None = None,
    ax=None,
    path=None,
):
    """Residual vectors at the GCPs on a map (work-grid pixels), scaled, with a scale key in px.

    ``gcps``: a GCPSet, a dict with ``ref_xy``/``mov_xy`` or a pair of (N, 2) arrays (ref, mov).
    Vectors: ``residuals`` if given, else ``transform(ref_xy) - mov_xy`` (``transform`` a fitted
    :class:`~ufm_coreg.geo.transforms.Transform`, any callable, or its ``to_dict()``), else the raw
    displacements ``mov_xy - ref_xy``. Arrows start at ``ref_xy``, are drawn ``exaggeration`` times
    longer than they are (default: chosen so the 90th-percentile arrow is ~6 % of the map) and are
    coloured by length in px (colour bar). ``inliers`` (bool, N) draws the others as red crosses.
    ``background``: an array on the work grid, or a raster path read onto ``grid`` (the work grid).
    The arrows are the axes' one Quiver (``len(quiver.U)`` = number of vectors drawn).
    """
    pos, vec, what = _residual_vectors(gcps, transform, residuals)
    n = len(pos)
    keep = np.ones(n, bool) if inliers is None else np.asarray(inliers, bool).reshape(-1)
    if len(keep) != n or len(vec) != n:
        raise ValueError(f"gcps ({n}), residuals ({len(vec)}) and inliers ({len(keep)}) differ in length")
    own = ax is None
    if own:
        fig = _new_figure((6.4, 5.6))
        ax = fig.add_subplot()
    fig = ax.figure
    if background is not None:
        bg, bscale = read_display(background, band=background_band, grid=grid, max_size=max_size)
        ax.imshow(_stretch(bg), cmap="gray", vmin=0, vmax=1, extent=_extent(bg.shape, bscale), alpha=0.75, zorder=0)
        xmax, ymax = bg.shape[1] * bscale, bg.shape[0] * bscale
    elif grid is not None:
        xmax, ymax = grid.width, grid.height
    else:
        xmax = float(pos[:, 0].max()) + 1 if n else 1.0
        ymax = float(pos[:, 1].max()) + 1 if n else 1.0
    span = max(xmax, ymax)
    mag = np.hypot(vec[:, 0], vec[:, 1])
    ref_len = float(np.percentile(mag[keep], 90)) if keep.any() else 0.0
    if exaggeration is None:
        exaggeration = 0.06 * span / ref_len if ref_len > 0 else 1.0
    key_len = _nice(ref_len) if ref_len > 0 else 1.0
    p, v = pos[keep], vec[keep]
    q = ax.quiver(p[:, 0], p[:, 1], v[:, 0], v[:, 1], mag[keep], cmap="plasma", angles="xy",
                  scale_units="xy", scale=1.0 / exaggeration, width=0.004, zorder=3)
    cb = fig.colorbar(q, ax=ax, shrink=0.85, pad=0.02)
    cb.set_label(f"|{what.split(' ', 1)[1]}| (px)")
    from matplotlib.patches import FancyBboxPatch

    ax.add_patch(FancyBboxPatch((0.74, 0.015), 0.245, 0.06, boxstyle="round,pad=0.005",
                                transform=ax.transAxes, facecolor="white", alpha=0.85, zorder=4))
    ax.quiverkey(q, 0.93, 0.045, key_len, f"{key_len:g} px", labelpos="W", coordinates="axes",
                 fontproperties={"size": 8}, zorder=5)
    if (~keep).any():
        ax.scatter(pos[~keep, 0], pos[~keep, 1], marker="x", c="#e41a1c", s=14, lw=1,
                   label=f"rejected ({int((~keep).sum())})", zorder=4)
        ax.legend(loc="lower left", fontsize=8)
    ax.set_xlim(-0.5, xmax - 0.5)
    ax.set_ylim(ymax - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("work-grid column (px)")
    ax.set_ylabel("work-grid row (px)")
    rms = float(np.sqrt(np.mean(mag[keep] ** 2))) if keep.any() else float("nan")
    ax.set_title(title or f"{what.split(' ', 1)[0]}s at {int(keep.sum())} GCPs (RMS {rms:.3g} px)\n"
                 f"arrows drawn \u00d7{exaggeration:.3g}; key, lower right: {key_len:g} px", fontsize=10)
    return _finish(fig, path) if own else fig


def _tiles_of(report_or_tiles) -> list[dict]:
    if isinstance(report_or_tiles, Mapping):
        tiles = report_or_tiles.get("tiles")
        if isinstance(tiles, Mapping):  # the report's {"n_total": .., "items": [...]}
            tiles = tiles.get("items")
        if tiles is None:
            raise InputError("the report has no 'tiles' entry; pass a report written by ufm-coreg")
    else:
        tiles = report_or_tiles
    return [dict(t) for t in tiles]


def _tile_window(t: Mapping) -> tuple[float, float, float, float]:
    """(col_off, row_off, width, height) of a tile entry in work-grid pixels."""
    w = t.get("window", t.get("tile"))
    if w is not None:
        if isinstance(w, Mapping):
            return _tile_window(w)
        return tuple(float(x) for x in w)  # type: ignore[return-value]
    for keys in (("col", "row", "width", "height"), ("col_off", "row_off", "width", "height"),
                 ("x", "y", "width", "height"),
                 ("x0", "y0", "w", "h")):
        if all(k in t for k in keys):
            return tuple(float(t[k]) for k in keys)  # type: ignore[return-value]
    if "bounds" in t:  # (x0, y0, x1, y1)
        x0, y0, x1, y1 = (float(v) for v in t["bounds"])
        return x0, y0, x1 - x0, y1 - y0
    raise InputError(f"tile entry without a window: {sorted(t)}; expected 'window' or col_off/row_off/width/height")


def _tile_status(t: Mapping) -> str:
    """Status category: the part before ':' ("skipped: 40% valid ..." -> skipped); a matched tile
    none of whose GCPs survived the filters (``n_kept`` 0) is ``rejected``."""
    s = str(t.get("status", "ok")).split(":", 1)[0].strip().lower().replace(" ", "_").replace("-", "_")
    s = _STATUS_ALIASES.get(s, s)
    if s == "ok" and t.get("n_kept") == 0 and t.get("n_matches"):
        return "rejected"
    return s


def _tile_count(t: Mapping):
    for k in ("n_gcps", "n_kept", "n_inliers", "n_matches"):
        if t.get(k) is not None:
            return int(t[k])
    return None


def plot_tile_map(
    report_or_tiles,
    *,
    background=None,
    background_band: int = 1,
    grid: DisplayGrid | None = None,
    max_size: int = 800,
    title: str | None = None,
    ax=None,
    path=None,
):
    """Per-tile success map: each tile's window on the work grid filled by its status, with its
    count of GCPs (``n_gcps``, else ``n_inliers``/``n_matches``) written inside.

    ``report_or_tiles``: a report dict (its ``tiles`` list) or the list itself. A tile entry holds a
    window in work-grid pixels (``window`` = dict/list col_off, row_off, width, height, or those keys
    at top level) and a ``status`` (``ok``, ``few_matches``, ``no_matches``, ``rejected``,
    ``failed``, ``skipped``; others are drawn grey). The tiles are the axes' Rectangle patches.
    """
    from matplotlib.patches import Patch, Rectangle

    tiles = _tiles_of(report_or_tiles)
    own = ax is None
    if own:
        fig = _new_figure((6.4, 5.6))
        ax = fig.add_subplot()
    fig = ax.figure
    xmax = ymax = 1.0
    if background is not None:
        bg, bscale = read_display(background, band=background_band, grid=grid, max_size=max_size)
        ax.imshow(_stretch(bg), cmap="gray", vmin=0, vmax=1, extent=_extent(bg.shape, bscale), alpha=0.75, zorder=0)
        xmax, ymax = bg.shape[1] * bscale, bg.shape[0] * bscale
    elif grid is not None:
        xmax, ymax = grid.width, grid.height
    counts: dict[str, int] = {}
    for t in tiles:
        x, y, w, h = _tile_window(t)
        st = _tile_status(t)
        counts[st] = counts.get(st, 0) + 1
        col = TILE_STATUS_COLOURS.get(st, "#737373")
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), w, h, facecolor=col, edgecolor="black",
                               alpha=0.45 if background is not None else 0.8, lw=0.8, zorder=2))
        c = _tile_count(t)
        if c is not None:
            ax.text(x + w / 2 - 0.5, y + h / 2 - 0.5, str(c), ha="center", va="center", fontsize=9,
                    zorder=3, color="black",
                    bbox=dict(boxstyle="round,pad=0.2", facecolor="white", alpha=0.75, lw=0))
        xmax, ymax = max(xmax, x + w), max(ymax, y + h)
    order = list(TILE_STATUS_COLOURS)
    handles = [Patch(facecolor=TILE_STATUS_COLOURS.get(s, "#737373"), edgecolor="black",
                     label=f"{TILE_STATUS_LABELS.get(s, s.replace('_', ' '))} ({k})")
               for s, k in sorted(counts.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else 99)]
    if handles:
        # below the map: beside it, the legend of a right-hand panel could leave the figure
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14), fontsize=8,
                  ncol=min(2, len(handles)), title="tile status", title_fontsize=8, borderaxespad=0)
    ax.set_xlim(-0.5, xmax - 0.5)
    ax.set_ylim(ymax - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("work-grid column (px)")
    ax.set_ylabel("work-grid row (px)")
    ok = counts.get("ok", 0)
    ax.set_title(title or f"tiles: {ok} of {len(tiles)} gave GCPs (numbers: GCPs kept per tile)", fontsize=10)
    return _finish(fig, path) if own else fig
