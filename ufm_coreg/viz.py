"""Plots for co-registration results: overlays, matches, residual vectors, tile maps, MMA curves.

matplotlib is an optional extra (``pip install ufm-coreg[plots]``) imported inside the functions.
Figures are made with :class:`matplotlib.figure.Figure` and an Agg canvas, never through pyplot, so
they work without a display and do not pile up in pyplot's global state. Every function returns the
Figure (Jupyter shows it as the cell's value) and, when ``path`` is given, also writes a PNG there.

Images can be numpy arrays (H×W, or H×W×C: the first channel is shown) or raster paths. Paths are
read **decimated** (``out_shape`` reads that use the overviews, or a GDAL warped VRT onto a coarse
display grid), so a plot never loads a whole big scene: at most ``max_size`` pixels along a side.

Pixel convention (DESIGN.md): x = column, y = row, 0-based, the centre of the top-left pixel is
(0, 0). Images are drawn with ``extent`` in those pixel coordinates, so keypoints and GCPs are drawn
where they are, whatever the display decimation. GCP coordinates are work-grid pixels; residuals are
``T(ref_xy) - mov_xy`` in work-grid pixels.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "DisplayGrid",
    "read_display",
    "plot_overlay",
    "plot_matches",
    "plot_residuals",
    "plot_tile_map",
    "plot_mma",
    "summary_figure",
    "TILE_STATUS_COLOURS",
]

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


# --------------------------------------------------------------------------------------------------
# matplotlib and image helpers
# --------------------------------------------------------------------------------------------------


_FIGURE_CLASS = None


def _figure_class():
    """matplotlib's Figure plus ``_repr_png_``, so Jupyter shows it without pyplot or a backend."""
    global _FIGURE_CLASS
    if _FIGURE_CLASS is None:
        try:
            from matplotlib.figure import Figure
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "ufm_coreg.viz needs matplotlib; install it with: pip install 'ufm-coreg[plots]'"
            ) from exc

        class UfmFigure(Figure):
            """A Figure on an Agg canvas that Jupyter displays as a PNG."""

            def _repr_png_(self) -> bytes:
                return _png_bytes(self)

        _FIGURE_CLASS = UfmFigure
    return _FIGURE_CLASS


def _new_figure(figsize: tuple[float, float]):
    """A Figure on an Agg canvas (no pyplot, no GUI backend, nothing global)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = _figure_class()(figsize=figsize, layout="constrained", dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png_bytes(fig) -> bytes:
    """The figure as PNG bytes, quantised to a 256-colour palette (Pillow, a matplotlib dependency):
    image-heavy figures stay at a few hundred KB without visible loss for these plots."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    buf.seek(0)
    out = io.BytesIO()
    with Image.open(buf) as im:
        im.convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(
            out, format="PNG", optimize=True)
    return out.getvalue()


def _finish(fig, path) -> Any:
    """Save ``fig`` as a PNG at ``path`` (when given) and return it."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(_png_bytes(fig))
        log.info("wrote %s", path)
    return fig


def _stretch(a: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> np.ndarray:
    """Percentile stretch of the finite values to [0, 1]; NaN where invalid."""
    a = np.asarray(a, dtype=np.float64)
    out = np.full(a.shape, np.nan)
    ok = np.isfinite(a)
    if not ok.any():
        return out
    p0, p1 = np.percentile(a[ok], [lo, hi])
    if p1 <= p0:
        p1 = p0 + 1.0
    out[ok] = np.clip((a[ok] - p0) / (p1 - p0), 0.0, 1.0)
    return out


def _extent(shape, scale: float = 1.0) -> tuple[float, float, float, float]:
    """imshow extent (left, right, bottom, top) of an array of ``shape`` whose pixels are ``scale``
    full-resolution pixels wide, in 0-based pixel-centre coordinates of the full resolution."""
    h, w = shape[:2]
    return (-0.5, w * scale - 0.5, h * scale - 0.5, -0.5)


def _gray(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3:
        a = a[..., 0] if a.shape[-1] <= 4 else a[0]
    if a.ndim != 2:
        raise InputError(f"cannot show an array of shape {a.shape}; pass an H×W or H×W×C image")
    return a


# --------------------------------------------------------------------------------------------------
# decimated raster reads
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DisplayGrid:
    """A georeferenced pixel grid (the work grid or a raster's own): ``crs``, rasterio ``transform``
    (corner convention), ``width``, ``height``. Plots read rasters onto a decimated copy of it."""

    crs: Any
    transform: Any
    width: int
    height: int

    @classmethod
    def from_raster(cls, path) -> "DisplayGrid":
        import rasterio

        with rasterio.open(path) as src:
            return cls(src.crs, src.transform, src.width, src.height)

    @classmethod
    def from_dict(cls, d) -> "DisplayGrid":
        """From a report's grid entry or a :class:`~ufm_coreg.geo.grid.GridSpec`: ``crs_wkt`` (or
        ``crs``: WKT/EPSG string), ``transform`` (6 or 9 numbers, affine order a, b, c, d, e, f),
        ``width``, ``height``."""
        from affine import Affine
        from rasterio.crs import CRS

        get = d.get if isinstance(d, Mapping) else (lambda k, default=None: getattr(d, k, default))
        crs = get("crs_wkt") or get("crs")
        t = list(get("transform"))[:6]
        return cls(CRS.from_user_input(crs), Affine(*t), int(get("width")), int(get("height")))

    def decimated(self, max_size: int) -> tuple["DisplayGrid", float]:
        """The same footprint with at most ``max_size`` pixels per side, and the decimation factor."""
        f = max(1.0, max(self.width, self.height) / float(max_size))
        w, h = max(1, int(round(self.width / f))), max(1, int(round(self.height / f)))
        from affine import Affine

        a, b, c, d, e, f_ = tuple(self.transform)[:6]
        sx, sy = self.width / w, self.height / h
        t = Affine(a * sx, b * sy, c, d * sx, e * sy, f_)  # = transform · scale(sx, sy)
        return DisplayGrid(self.crs, t, w, h), sx


def read_display(source, band: int = 1, grid: DisplayGrid | None = None, max_size: int = 800):
    """Read one band for display, decimated to at most ``max_size`` pixels per side.

    ``source``: a raster path, or a numpy array (returned as float, decimated by striding).
    ``grid``: read the raster onto this grid (decimated; through a warped VRT when it is not the
    raster's own grid), e.g. the reference or work grid so that two rasters line up.
    Returns ``(array, scale)``: a float64 H×W array with NaN for nodata and the number of
    ``grid`` (or source) pixels per displayed pixel.
    """
    if isinstance(source, np.ndarray):
        a = _gray(source).astype(np.float64)
        step = max(1, int(math.ceil(max(a.shape) / float(max_size))))
        return a[::step, ::step], float(step)
    import rasterio
    from rasterio.enums import Resampling

    path = Path(source)
    if not path.exists():
        raise InputError(f"cannot plot {path}: the file does not exist; check the path")
    with rasterio.open(path) as src:
        if not 1 <= band <= src.count:
            raise InputError(f"{path} has {src.count} band(s), not band {band}; pick a band in 1..{src.count}")
        own = DisplayGrid(src.crs, src.transform, src.width, src.height)
        target = grid or own
        dgrid, scale = target.decimated(max_size)
        same = grid is None or (
            src.crs == target.crs and src.transform == target.transform
            and (src.width, src.height) == (target.width, target.height)
        )
        if same:
            arr = src.read(band, out_shape=(dgrid.height, dgrid.width), masked=True,
                           resampling=Resampling.average)
        else:
            from rasterio.vrt import WarpedVRT

            with WarpedVRT(src, crs=dgrid.crs, transform=dgrid.transform, width=dgrid.width,
                           height=dgrid.height, resampling=Resampling.bilinear,
                           src_nodata=src.nodata, nodata=np.nan, dtype="float32") as vrt:
                arr = vrt.read(band, masked=True)
    a = np.ma.filled(arr.astype(np.float64), np.nan)
    return a, float(scale)


def _as_display(source, band, grid, max_size):
    if source is None:
        return None, 1.0
    return read_display(source, band=band, grid=grid, max_size=max_size)


# --------------------------------------------------------------------------------------------------
# overlays
# --------------------------------------------------------------------------------------------------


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
        rgb[use_mov] *= np.array([0.80, 0.92, 1.0])
    elif mode == "swipe":
        cut = int(round(np.clip(swipe_at, 0.0, 1.0) * w))
        g = r.copy()
        g[:, cut:] = m[:, cut:]
        rgb = np.stack([g, g, g], axis=-1)
        rgb[:, cut:] *= np.array([0.80, 0.92, 1.0])
    elif mode == "blend":
        rgb = np.stack([m, r, m], axis=-1)
    else:
        raise ValueError(f"unknown overlay mode {mode!r}; use 'checkerboard', 'swipe' or 'blend'")
    return np.clip(rgb, 0.0, 1.0)


def _draw_overlay(ax, ref, mov, mode, n_checks, swipe_at, scale, title):
    rgb = _composite(_stretch(ref), _stretch(mov), mode, n_checks, swipe_at)
    ax.imshow(rgb, extent=_extent(rgb.shape, scale), interpolation="nearest")
    if mode == "swipe":
        x = np.clip(swipe_at, 0, 1) * rgb.shape[1] * scale - 0.5
        ax.axvline(x, color="#e41a1c", lw=1.5)
        ax.text(x, -0.5, " moving \u2192", color="#e41a1c", va="bottom", ha="left", fontsize=8)
        ax.text(x, -0.5, "\u2190 reference ", color="#e41a1c", va="bottom", ha="right", fontsize=8)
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
    (one row each). Returns the Figure (one column for before, one for after).
    """
    modes = [mode] if isinstance(mode, str) else list(mode)
    if grid is None and not isinstance(reference, np.ndarray):
        grid = DisplayGrid.from_raster(reference)
    ref, scale = read_display(reference, band=reference_band, grid=grid, max_size=max_size)
    mov, _ = read_display(moving, band=moving_band, grid=grid, max_size=max_size)
    cols = [("before: reference vs moving", mov, "moving")]
    if aligned is not None:
        ali, _ = read_display(aligned, band=aligned_band or moving_band, grid=grid, max_size=max_size)
        cols.append(("after: reference vs aligned", ali, "aligned"))
    ar = ref.shape[0] / max(1, ref.shape[1])
    fig = _new_figure((4.6 * len(cols), 4.6 * ar * len(modes) + 0.9))
    axes = fig.subplots(len(modes), len(cols), squeeze=False)
    for i, md in enumerate(modes):
        for j, (ttl, other, name) in enumerate(cols):
            _draw_overlay(axes[i][j], ref, other, md, n_checks, swipe_at, scale, f"{ttl} ({md})")
    fig.supxlabel("\n".join(_MODE_HELP[md].format(b="moving/aligned") for md in dict.fromkeys(modes)),
                  fontsize=8)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


# --------------------------------------------------------------------------------------------------
# matches
# --------------------------------------------------------------------------------------------------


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
    fig = _new_figure((9.5, 8.6 * max(h0, h1) / (w0 + gap + w1) + 1.0))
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


# --------------------------------------------------------------------------------------------------
# residual vectors
# --------------------------------------------------------------------------------------------------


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
            from .geo.transforms import Transform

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

    ax.add_patch(FancyBboxPatch((0.56, 0.015), 0.425, 0.065, boxstyle="round,pad=0.005",
                                transform=ax.transAxes, facecolor="white", alpha=0.85, zorder=4))
    ax.quiverkey(q, 0.95, 0.047, key_len, f"key: {key_len:g} px (arrows \u00d7{exaggeration:.3g})",
                 labelpos="W", coordinates="axes", fontproperties={"size": 8}, zorder=5)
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
    ax.set_title(title or f"{what.split(' ', 1)[0]}s at {int(keep.sum())} GCPs (RMS {rms:.3g} px)",
                 fontsize=10)
    return _finish(fig, path) if own else fig


# --------------------------------------------------------------------------------------------------
# tile map
# --------------------------------------------------------------------------------------------------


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
            ax.text(x + w / 2 - 0.5, y + h / 2 - 0.5, str(c), ha="center", va="center", fontsize=8,
                    zorder=3, color="black")
        xmax, ymax = max(xmax, x + w), max(ymax, y + h)
    order = list(TILE_STATUS_COLOURS)
    handles = [Patch(facecolor=TILE_STATUS_COLOURS.get(s, "#737373"), edgecolor="black",
                     label=f"{TILE_STATUS_LABELS.get(s, s.replace('_', ' '))} ({k})")
               for s, k in sorted(counts.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else 99)]
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                  title="tile status", title_fontsize=8, borderaxespad=0)
    ax.set_xlim(-0.5, xmax - 0.5)
    ax.set_ylim(ymax - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("work-grid column (px)")
    ax.set_ylabel("work-grid row (px)")
    ok = counts.get("ok", 0)
    ax.set_title(title or f"tiles: {ok} of {len(tiles)} gave GCPs (numbers: GCPs kept per tile)", fontsize=10)
    return _finish(fig, path) if own else fig


# --------------------------------------------------------------------------------------------------
# MMA curves
# --------------------------------------------------------------------------------------------------


def _mma_curve(v, thresholds):
    if isinstance(v, Mapping):
        thr = v.get("thresholds", thresholds)
        vals = v["mma"]
    else:
        thr, vals = thresholds, v
    vals = np.asarray(vals, float).reshape(-1)
    thr = np.arange(1, len(vals) + 1, dtype=float) if thr is None else np.asarray(thr, float).reshape(-1)
    if len(thr) != len(vals):
        raise ValueError(f"{len(vals)} MMA values but {len(thr)} thresholds")
    return thr, vals


def _from_evaluation(results: Mapping, set_name: str | None):
    """``{category: {matcher (n=..): mma}}`` and the thresholds from :func:`ufm_coreg.eval.runner.evaluate`
    output (``summary[matcher][set][category]["mma"]``)."""
    summary = results["summary"]
    sets = list(dict.fromkeys(s for per_set in summary.values() for s in per_set))
    if not sets:
        raise ValueError("the evaluation results hold no scored pairs")
    if set_name is None:
        set_name = sets[0]
    elif set_name not in sets:
        raise ValueError(f"no evaluation set {set_name!r} in the results; use one of {', '.join(sets)}")
    cats = [c for c in dict.fromkeys(c for ps in summary.values() for c in ps.get(set_name, {})) if c != "overall"]
    groups: dict = {}
    for cat in cats + ["overall"]:
        for name, per_set in summary.items():
            agg = per_set.get(set_name, {}).get(cat)
            if agg and agg.get("n_pairs") and agg.get("mma") is not None:
                groups.setdefault(cat, {})[f"{name} (n={agg['n_pairs']})"] = agg["mma"]
    thr = results.get("config", {}).get("mma_thresholds_px")
    return groups, thr, set_name


def plot_mma(
    results: Mapping,
    thresholds: Sequence[float] | None = None,
    *,
    set_name: str | None = None,
    title: str | None = None,
    path=None,
):
    """MMA curves: fraction of matches within t px of the ground truth, against t.

    ``results``: ``{method: values}`` (one panel), ``{group: {method: values}}`` (one panel per group,
    e.g. per SRIF category), or the dict returned by :func:`ufm_coreg.eval.runner.evaluate` (one panel
    per category of ``set_name``, default its first set, plus "overall"). ``values``: a sequence of MMA
    in [0, 1] at ``thresholds`` (default 1..N px), or a dict with ``mma`` (and optionally
    ``thresholds``), as :func:`ufm_coreg.eval.metrics.mma` computes. One Line2D per method per panel.
    """
    if not results:
        raise ValueError("plot_mma needs at least one method's results")
    if "summary" in results and isinstance(results["summary"], Mapping):
        groups, thr, set_name = _from_evaluation(results, set_name)
        thresholds = thresholds if thresholds is not None else thr
        title = title or f"mean matching accuracy, {set_name}"
    else:
        first = next(iter(results.values()))
        nested = isinstance(first, Mapping) and "mma" not in first
        groups = dict(results) if nested else {"": results}
    n = len(groups)
    if n == 0:
        raise ValueError("no MMA values to plot")
    ncol = min(n, 3)
    nrow = int(math.ceil(n / ncol))
    fig = _new_figure((4.2 * ncol, 3.4 * nrow))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, (gname, methods) in zip(axes, groups.items()):
        for mname, v in methods.items():
            thr, vals = _mma_curve(v, thresholds)
            ax.plot(thr, vals, marker="o", ms=3, label=str(mname))
        ax.set_ylim(0, 1.02)
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
        ax.set_xlabel("threshold (px)")
        ax.set_ylabel("MMA (fraction of matches)")
        if gname:
            ax.set_title(str(gname), fontsize=10)
        ax.legend(fontsize=8, loc="lower right")
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(title or "mean matching accuracy", fontsize=11)
    return _finish(fig, path)


# --------------------------------------------------------------------------------------------------
# summary
# --------------------------------------------------------------------------------------------------


def _report_of(result_or_report) -> dict:
    if isinstance(result_or_report, Mapping):
        return dict(result_or_report)
    rep = getattr(result_or_report, "report", None)
    if isinstance(rep, Mapping):
        return dict(rep)
    if isinstance(result_or_report, (str, Path)):
        import json

        return json.loads(Path(result_or_report).read_text())
    raise InputError("summary_figure needs a CoregResult, a report dict or a report JSON path")


def _get(d: Mapping, *keys, default=None):
    """First present key, allowing dotted paths ("inputs.moving.path")."""
    for k in keys:
        cur: Any = d
        for part in k.split("."):
            if isinstance(cur, Mapping) and part in cur:
                cur = cur[part]
            else:
                cur = None
                break
        if cur is not None:
            return cur
    return default


def _summary_text(rep: Mapping) -> str:
    """The key numbers of a report on one line (missing entries left out)."""
    parts = []
    for label, keys, fmt in (
        ("status", ("status",), "{}"),
        ("verdict", ("verdict.status", "verdict"), "{}"),
        ("matcher", ("matcher.name", "matcher"), "{}"),
        ("transform", ("fit.chosen", "transform.kind"), "{}"),
        ("GCPs", ("accuracy.n_gcps", "gcps.n_final", "n_gcps"), "{}"),
        ("RMSE", ("accuracy.rmse_px", "rmse_px"), "{:.3f} px"),
        ("CE90", ("accuracy.ce90_px",), "{:.3f} px"),
        ("mean shift", ("accuracy.mean_shift_px", "shift_px"), "{}"),
    ):
        v = _get(rep, *keys)
        if v is None or isinstance(v, Mapping):
            continue
        if isinstance(v, (list, tuple)):
            v = "(" + ", ".join(f"{float(x):+.2f}" for x in v) + ") px"
            fmt = "{}"
        try:
            parts.append(f"{label} {fmt.format(v)}")
        except (ValueError, TypeError):
            parts.append(f"{label} {v}")
    return " \u00b7 ".join(parts)


def summary_figure(
    result_or_report,
    path=None,
    *,
    moving=None,
    reference=None,
    aligned=None,
    gcps=None,
    transform=None,
    moving_band: int | None = None,
    reference_band: int | None = None,
    max_size: int = 600,
):
    """One figure for a run: before/after checkerboard, residual vectors at the GCPs, tile map, and
    the key numbers (status, verdict, transform, GCPs, RMSE). Used by ``ufm-coreg --plot``.

    ``result_or_report``: a :class:`~ufm_coreg.api.CoregResult`, its ``report`` dict or a report JSON
    path. Raster paths, GCPs and the transform are taken from the result/report unless given:
    ``moving``/``reference``/``aligned`` paths, ``gcps`` (GCPSet or dict ``ref_xy``/``mov_xy``),
    ``transform`` (a Transform or its dict). Everything is read decimated (``max_size`` px a side).
    Panels whose inputs are missing say so instead of failing.
    """
    rep = _report_of(result_or_report)
    res = None if isinstance(result_or_report, (Mapping, str, Path)) else result_or_report
    moving = moving or _get(rep, "inputs.moving.path", "moving.path", "moving")
    reference = reference or _get(rep, "inputs.reference.path", "reference.path", "reference")
    aligned = aligned or getattr(res, "output", None) or _get(rep, "outputs.raster", "output")
    if isinstance(aligned, Mapping):  # the report's raster summary
        aligned = aligned.get("path") or aligned.get("raster") or aligned.get("output")
    def _band(side):
        b = _get(rep, f"inputs.{side}.bands", f"inputs.{side}.band", default=1)
        return int((b[0] if isinstance(b, (list, tuple)) and b else b) or 1)

    mb = moving_band or _band("moving")
    rb = reference_band or _band("reference")
    if gcps is None:
        gcps = getattr(res, "gcps", None)
        if gcps is None and isinstance(rep.get("gcps"), Mapping) and "ref_xy" in rep["gcps"]:
            gcps = rep["gcps"]  # the report itself holds only counts; coordinates come from the result
    transform = transform if transform is not None else (
        getattr(res, "transform", None) or _get(rep, "solution.transform", "transform"))
    wg = _get(rep, "work_grid", "grid", "grids.work")
    grid = DisplayGrid.from_dict(wg) if isinstance(wg, Mapping) and "transform" in wg else None

    def _exists(p):
        return isinstance(p, (str, Path)) and Path(p).exists()

    fig = _new_figure((12.5, 10.5))
    fig.get_layout_engine().set(w_pad=0.1, wspace=0.08)
    axes = fig.subplots(2, 2)
    text = _summary_text(rep)
    # 1-2: before / after overlay on the reference grid
    if _exists(reference) and _exists(moving):
        rgrid = DisplayGrid.from_raster(reference)
        ref, sc = read_display(reference, band=rb, grid=rgrid, max_size=max_size)
        mov, _ = read_display(moving, band=mb, grid=rgrid, max_size=max_size)
        _draw_overlay(axes[0][0], ref, mov, "checkerboard", 8, 0.5, sc, "before: reference vs moving")
        if _exists(aligned):
            ali, _ = read_display(aligned, band=mb, grid=rgrid, max_size=max_size)
            _draw_overlay(axes[0][1], ref, ali, "checkerboard", 8, 0.5, sc, "after: reference vs aligned")
        else:
            _placeholder(axes[0][1], "after: no aligned raster written")
    else:
        _placeholder(axes[0][0], "before: moving/reference rasters not found")
        _placeholder(axes[0][1], "after: moving/reference rasters not found")
    # 3: residual vectors
    bg = reference if _exists(reference) and grid is not None else None
    if gcps is not None and len(_residual_vectors(gcps, None, None)[0]) > 0:  # coordinates known
        inl = None
        if isinstance(gcps, Mapping) and gcps.get("inlier") is not None:
            inl = gcps["inlier"]
        t = transform if (transform is None or callable(transform) or
                          (isinstance(transform, Mapping) and "kind" in transform)) else None
        try:
            plot_residuals(gcps, t, inliers=inl, background=bg, background_band=rb, grid=grid,
                           max_size=max_size, ax=axes[1][0])
        except Exception as exc:  # a transform dict this version cannot rebuild: show displacements
            log.warning("residual plot without the transform (%s)", exc)
            axes[1][0].clear()
            plot_residuals(gcps, None, inliers=inl, background=bg, background_band=rb, grid=grid,
                           max_size=max_size, ax=axes[1][0])
    else:
        _placeholder(axes[1][0], "residuals: no GCP coordinates (the report holds only counts;\n"
                                 "pass the CoregResult or gcps=)")
    # 4: tile map
    if rep.get("tiles"):
        plot_tile_map(rep, background=bg, background_band=rb, grid=grid, max_size=max_size, ax=axes[1][1])
    else:
        _placeholder(axes[1][1], "tiles: the report lists no tiles")
    fig.suptitle("ufm-coreg summary" + (f"\n{text}" if text else ""), fontsize=11)
    return _finish(fig, path)


def _placeholder(ax, message: str) -> None:
    ax.text(0.5, 0.5, message, ha="center", va="center", fontsize=9, transform=ax.transAxes, wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])
